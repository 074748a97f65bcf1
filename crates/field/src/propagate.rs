//! Feature propagation: a new field starts from its covisible predecessor
//! (DESIGN.md §5). For every dense (collision-free) level of the target,
//! each grid corner `(x, y, z)` is the point `(θ, φ, u) = (x, y, z) / res`
//! of the target's anchor frame; it is carried through both anchors into
//! the source's frame, mapped to the source's `(θ, φ, u)`, and the
//! source's same level is interpolated there (trilinearly, θ wrapping, as
//! the encoding does). Both MLPs' weights are copied. Hashed levels keep
//! the target's fresh initialisation: their rows hold no particular place
//! in space, so there is nothing to carry over. A proposal network is
//! carried over the same way (dense levels resampled, MLP copied).
//!
//! Corners at `u = 0` are points at infinity: only their direction
//! matters, which the relative rotation carries (translation cannot move
//! a point at infinity), and they stay at `u = 0`. Corners at `u = 1` (the
//! anchor's centre, where the direction is undefined) are taken a
//! nanometre out along their direction, so identical anchors copy every
//! corner as it is.

use newton_geom::Pose;
use rayon::prelude::*;

use crate::encoding::GridLayout;
use crate::field::Field;
use crate::sphere::{from_spherical, to_spherical};
use crate::FieldError;

/// How far from the centre corners at `u = 1` are taken, in `u`.
const CENTRE_OFFSET: f64 = 1e-9;

/// Initialises `target`'s dense levels and MLPs from `source` (see the
/// module notes). The two fields must have the same configuration.
pub fn propagate(
    source: &Field<f32>,
    world_from_source: &Pose,
    target: &mut Field<f32>,
    world_from_target: &Pose,
) -> Result<(), FieldError> {
    if source.config != target.config {
        return Err(FieldError::InvalidConfig(format!(
            "propagate: source and target configurations differ ({:?} vs {:?})",
            source.config, target.config
        )));
    }
    let source_from_target = world_from_source.inverse().compose(world_from_target);
    propagate_grid(&source.grid, &source.table, &source_from_target, &target.grid, &mut target.table);
    target.density.params.clone_from(&source.density.params);
    target.color.params.clone_from(&source.color.params);
    if let (Some(sp), Some(tp)) = (&source.proposal, &mut target.proposal) {
        propagate_grid(&sp.grid, &sp.table, &source_from_target, &tp.grid, &mut tp.table);
        tp.mlp.params.clone_from(&sp.mlp.params);
    }
    Ok(())
}

/// The source's `(θ, φ, u)` of the target's grid corner `(θ, φ, u)`.
fn carry(source_from_target: &Pose, c: [f64; 3]) -> [f64; 3] {
    let [theta, phi, u] = c;
    if u <= 0.0 {
        let d = from_spherical([theta, phi, 0.5]);
        let d = source_from_target.rotation * glam::DVec3::new(d[0], d[1], d[2]);
        let s = to_spherical([d.x, d.y, d.z]);
        return [s[0], s[1], 0.0];
    }
    let p = from_spherical([theta, phi, u.min(1.0 - CENTRE_OFFSET)]);
    let q = source_from_target.transform_point(glam::DVec3::new(p[0], p[1], p[2]));
    to_spherical([q.x, q.y, q.z])
}

/// Fills every dense level of `target_table` (layout `target`) from the
/// same level of `source_table` (layout `source`, the same shape).
pub(crate) fn propagate_grid(
    source: &GridLayout,
    source_table: &[f32],
    source_from_target: &Pose,
    target: &GridLayout,
    target_table: &mut [f32],
) {
    let f = target.config.features;
    for (l, level) in target.levels.iter().enumerate() {
        if !level.dense || l >= source.levels.len() {
            continue;
        }
        let res = level.resolution as usize;
        let side = res + 1;
        let src = &source.levels[l];
        let src_table = &source_table[src.offset * f..(src.offset + src.rows) * f];
        let rows = &mut target_table[level.offset * f..(level.offset + level.rows) * f];
        // One task per u-slice of corners; each writes its own rows.
        rows.par_chunks_mut(side * side * f).enumerate().for_each(|(z, slice)| {
            for y in 0..side {
                for x in 0..side {
                    let c = [x as f64 / res as f64, y as f64 / res as f64, z as f64 / res as f64];
                    let s = carry(source_from_target, c);
                    let corners = source.corners::<f64>(l, s);
                    let out = &mut slice[(x + side * y) * f..(x + side * y + 1) * f];
                    for (j, o) in out.iter_mut().enumerate() {
                        let mut v = 0.0f64;
                        for k in 0..8 {
                            v += corners.weights[k] * src_table[corners.rows[k] as usize * f + j] as f64;
                        }
                        *o = v as f32;
                    }
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use glam::{DQuat, DVec3};

    use super::*;
    use crate::encoding::GridConfig;
    use crate::field::FieldConfig;
    use crate::proposal::ProposalConfig;
    use newton_rng::{uniform, Purpose};

    fn config() -> FieldConfig {
        FieldConfig {
            grid: GridConfig { levels: 5, features: 2, log2_table: 12, base_resolution: 4, top_resolution: 40 },
            density_width: 16,
            density_layers: 1,
            geo_features: 7,
            color_width: 16,
            color_layers: 2,
            proposal: Some(ProposalConfig {
                grid: GridConfig { levels: 3, features: 2, log2_table: 10, base_resolution: 4, top_resolution: 20 },
                width: 8,
                layers: 1,
            }),
        }
    }

    fn busy(seed: u64) -> Field<f32> {
        let mut f = Field::<f32>::new(config(), seed).unwrap();
        for (i, v) in f.table.iter_mut().enumerate() {
            *v = (uniform(seed, Purpose::Init, [9, i as u64, 0]) - 0.5) as f32;
        }
        if let Some(p) = &mut f.proposal {
            for (i, v) in p.table.iter_mut().enumerate() {
                *v = (uniform(seed, Purpose::Init, [10, i as u64, 0]) - 0.5) as f32;
            }
        }
        f
    }

    #[test]
    fn identical_anchors_copy_the_dense_levels() {
        let source = busy(1);
        let mut target = Field::<f32>::new(config(), 2).unwrap();
        let fresh = target.clone();
        let anchor =
            Pose::new(DQuat::from_axis_angle(DVec3::new(0.2, 1.0, 0.1).normalize(), 0.7), DVec3::new(1.0, -2.0, 0.5));
        propagate(&source, &anchor, &mut target, &anchor).unwrap();
        assert_eq!(target.density, source.density);
        assert_eq!(target.color, source.color);
        let (sp, tp, fp) =
            (source.proposal.as_ref().unwrap(), target.proposal.as_ref().unwrap(), fresh.proposal.as_ref().unwrap());
        assert_eq!(tp.mlp, sp.mlp);
        for (grid, s, t, fr) in
            [(&target.grid, &source.table, &target.table, &fresh.table), (&tp.grid, &sp.table, &tp.table, &fp.table)]
        {
            let f = grid.config.features;
            let mut dense = 0;
            let mut worst = 0.0f32;
            for level in &grid.levels {
                let r = level.offset * f..(level.offset + level.rows) * f;
                if level.dense {
                    dense += 1;
                    let side = level.resolution as usize + 1;
                    for (i, (a, b)) in t[r.clone()].iter().zip(&s[r]).enumerate() {
                        // Corners at θ = 1 are never read (θ wraps to corner 0).
                        if (i / f) % side != side - 1 {
                            worst = worst.max((a - b).abs());
                        }
                    }
                } else {
                    assert_eq!(t[r.clone()], fr[r]);
                }
            }
            eprintln!("propagation with identical anchors: {dense} dense levels, worst |difference| {worst:e}");
            assert!(dense >= 1 && dense < grid.levels.len());
            assert!(worst < 1e-6, "{worst}");
        }
    }

    /// A rotation about the camera's vertical axis by a whole number of θ
    /// cells maps corners onto corners: every level's values move by that
    /// many cells, exactly, including the corners at infinity.
    #[test]
    fn rotation_by_whole_cells_shifts_corners() {
        let source = busy(3);
        let mut target = Field::<f32>::new(config(), 4).unwrap();
        let level = target.grid.levels[1];
        let res = level.resolution as usize;
        // θ = atan2(z, x) / 2π; the target's +x is the source's θ = 1/res.
        let rot = DQuat::from_rotation_y(-std::f64::consts::TAU / res as f64);
        propagate(&source, &Pose::IDENTITY, &mut target, &Pose::new(rot, DVec3::ZERO)).unwrap();
        let f = config().grid.features;
        let side = res + 1;
        let mut worst = 0.0f32;
        for z in 0..side {
            for y in 1..side - 1 {
                for x in 0..res {
                    let t = level.offset + x + side * (y + side * z);
                    let s = level.offset + (x + 1) % res + side * (y + side * z);
                    for j in 0..f {
                        worst = worst.max((target.table[t * f + j] - source.table[s * f + j]).abs());
                    }
                }
            }
        }
        assert!(worst < 1e-5, "{worst}");
        // Different configurations are refused.
        let mut other = config();
        other.proposal = None;
        let mut t2 = Field::<f32>::new(other, 0).unwrap();
        assert!(matches!(
            propagate(&source, &Pose::IDENTITY, &mut t2, &Pose::IDENTITY),
            Err(FieldError::InvalidConfig(_))
        ));
    }
}
