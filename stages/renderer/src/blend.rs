//! Which models render a view, and how their images are blended
//! (DESIGN.md section 5, "Rendering a view").
//!
//! The training keyframe nearest to the query camera picks the models:
//! the `k` whose nearest training view is closest to that keyframe. Each
//! model's image gets the weight `||o - t_i||^-power`, `o` the query
//! camera centre and `t_i` model `i`'s training view nearest to `o`; per
//! pixel the weights are multiplied by each model's accumulated opacity
//! (a model that saw nothing along a ray does not dilute the others), and
//! normalised. Where no model has opacity the plain weights are used.

use glam::DVec3;

/// A model as the selection sees it: id and its training views' centres.
#[derive(Debug, Clone)]
pub struct Candidate<'a> {
    pub id: u64,
    /// Centre of the anchor keyframe.
    pub anchor: DVec3,
    pub views: &'a [DVec3],
}

fn nearest_distance(views: &[DVec3], p: DVec3) -> f64 {
    views.iter().map(|v| v.distance(p)).fold(f64::INFINITY, f64::min)
}

/// The models rendering a view at `camera`, with their blend weights
/// (normalised to sum to 1), nearest first. Candidates without views are
/// ignored. Several models often train on the nearest keyframe itself
/// (the older covisible ones train on it too): ties break by the distance
/// of the model's anchor to that keyframe, then by id.
pub fn select(candidates: &[Candidate<'_>], camera: DVec3, k: usize, power: f64) -> Vec<(u64, f64)> {
    let all_views = candidates.iter().flat_map(|c| c.views.iter().copied());
    let Some(key) = all_views.min_by(|a, b| a.distance(camera).total_cmp(&b.distance(camera))) else {
        return Vec::new();
    };
    let mut ranked: Vec<(f64, f64, u64, f64)> = candidates
        .iter()
        .filter(|c| !c.views.is_empty())
        .map(|c| (nearest_distance(c.views, key), c.anchor.distance(key), c.id, nearest_distance(c.views, camera)))
        .collect();
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
    ranked.truncate(k);
    // A camera on a training view would get an infinite weight: floor at 1 mm.
    let raw: Vec<(u64, f64)> = ranked.iter().map(|&(_, _, id, d)| (id, d.max(1e-3).powf(-power))).collect();
    let total: f64 = raw.iter().map(|r| r.1).sum();
    raw.into_iter().map(|(id, w)| (id, w / total)).collect()
}

/// One model's render of a view.
pub struct Layer<'a> {
    pub weight: f64,
    pub rgb: &'a [f32],
    pub depth: &'a [f32],
    pub acc: &'a [f32],
}

/// Per-pixel blend of `layers` (all of `pixels` pixels): RGB and z-depth.
pub fn blend(layers: &[Layer<'_>], pixels: usize) -> (Vec<f32>, Vec<f32>) {
    let mut rgb = vec![0.0f32; 3 * pixels];
    let mut depth = vec![0.0f32; pixels];
    for p in 0..pixels {
        let opaque: f64 = layers.iter().map(|l| l.weight * l.acc[p] as f64).sum();
        let plain = opaque <= 1e-6;
        let norm = if plain { layers.iter().map(|l| l.weight).sum::<f64>() } else { opaque };
        let (mut c, mut z) = ([0.0f64; 3], 0.0f64);
        for l in layers {
            let w = if plain { l.weight } else { l.weight * l.acc[p] as f64 } / norm.max(1e-12);
            for (ch, v) in c.iter_mut().enumerate() {
                *v += w * l.rgb[3 * p + ch] as f64;
            }
            z += w * l.depth[p] as f64;
        }
        for ch in 0..3 {
            rgb[3 * p + ch] = c[ch] as f32;
        }
        depth[p] = z as f32;
    }
    (rgb, depth)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_models_by_the_nearest_keyframe_with_inverse_distance_weights() {
        let a = [DVec3::new(0.0, 0.0, 0.0), DVec3::new(1.0, 0.0, 0.0)];
        let b = [DVec3::new(2.0, 0.0, 0.0)];
        let c = [DVec3::new(10.0, 0.0, 0.0)];
        let d = [DVec3::new(4.0, 0.0, 0.0)];
        let at = |x: f64| DVec3::new(x, 0.0, 0.0);
        let cands = [
            Candidate { id: 0, anchor: at(0.0), views: &a },
            Candidate { id: 1, anchor: at(2.0), views: &b },
            Candidate { id: 2, anchor: at(10.0), views: &c },
            Candidate { id: 3, anchor: at(4.0), views: &d },
            Candidate { id: 4, anchor: at(1.0), views: &[] },
        ];
        let s = select(&cands, DVec3::new(1.5, 0.0, 0.0), 3, 4.0);
        assert_eq!(s.iter().map(|x| x.0).collect::<Vec<_>>(), vec![0, 1, 3]);
        // Two models training on the nearest keyframe: the nearer anchor first.
        let shared = [DVec3::new(1.0, 0.0, 0.0)];
        let tie = [
            Candidate { id: 0, anchor: at(-3.0), views: &shared },
            Candidate { id: 1, anchor: at(1.2), views: &shared },
        ];
        assert_eq!(select(&tie, at(1.0), 1, 4.0), vec![(1, 1.0)]);
        // Distances from the camera: 0.5, 0.5, 2.5 -> weights 1 : 1 : 0.2^4.
        let w3 = 0.2f64.powi(4);
        assert!((s[0].1 - 1.0 / (2.0 + w3)).abs() < 1e-12 && (s[2].1 - w3 / (2.0 + w3)).abs() < 1e-12);
        assert!(select(&[], DVec3::ZERO, 3, 4.0).is_empty());
    }

    #[test]
    fn blend_uses_opacity_and_falls_back_to_weights() {
        let l0 = Layer { weight: 0.5, rgb: &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0], depth: &[1.0, 1.0], acc: &[1.0, 0.0] };
        let l1 = Layer { weight: 0.5, rgb: &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], depth: &[3.0, 3.0], acc: &[0.0, 0.0] };
        let (rgb, depth) = blend(&[l0, l1], 2);
        assert_eq!(&rgb[..3], &[1.0, 1.0, 1.0], "the transparent layer does not dilute pixel 0");
        assert_eq!(depth[0], 1.0);
        assert_eq!((rgb[3], depth[1]), (0.5, 2.0), "no opacity anywhere: plain weights");
    }
}
