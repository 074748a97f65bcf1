//! The built-in RGB-D tracker: frame-to-keyframe dense odometry
//! (`rgbd_odometry.rs`) with a constant-velocity prediction, keyframes
//! by motion or by loss of overlap, covisibility by depth reprojection, and
//! loop closure: when a new keyframe comes back near a much older one (by
//! its estimated pose, within `loop_radius` plus `loop_radius_per_metre`
//! for every metre travelled since, and 45 degrees of view direction), the
//! two are aligned directly (geometric verification: inlier
//! ratio and photometric residual), and a verified loop is closed by the
//! pose graph of `../posegraph.rs` over the keyframes between them. The
//! graph has the odometry chain, the loop, and covisibility edges: each new
//! keyframe is also aligned directly to up to `pose_graph_edges` of its most
//! covisible recent keyframes (within `loop_min_gap`). They measure the
//! shape a second time, so the closure is spread by what the alignments
//! agree on rather than evenly along the chain, and an odometry step that
//! went wrong is outvoted by the edges that span it.
//! Once a loop is closed, a frame that comes back to a keyframe made before
//! it is tracked against that keyframe instead of becoming a new one, so
//! going round a mapped place adds no keyframes (`reuse_keyframes`); a new
//! keyframe made from such an old reference gets the odometry step from
//! it as an edge of the graph.
//! Poses start at the identity: this tracker never sees ground truth.

use super::rgbd_odometry::{align, OdometryConfig, Pyramid, SavedPyramid};
use super::{FrameIn, FrameKind};
use crate::covisibility::{pose_from_bits, pose_to_bits, DepthKeyframe, SavedKeyframe};
use crate::posegraph::{chain_edges, optimize, Edge, EdgeVariance};
use crate::{Keyframing, LoopClosure, NewKeyframe, SavedTracker, Tracked};
use newton_dataflow::Blobs;
use newton_geom::{Camera, Pose};

/// Settings of the RGB-D tracker (from `[stages.tracker]`).
#[derive(Debug, Clone)]
pub struct RgbdConfig {
    /// When a frame becomes a keyframe and which keyframes are covisible,
    /// as for the other kinds...
    pub keyframing: Keyframing,
    /// ...and a frame whose overlap with its keyframe falls under this
    /// becomes one too.
    pub keyframe_min_inliers: f64,
    pub loop_closure: bool,
    pub loop_radius: f64,
    /// The radius grows by this per metre travelled since the old keyframe.
    pub loop_radius_per_metre: f64,
    pub loop_min_gap: usize,
    /// Geometric verification: least inlier ratio of the direct alignment.
    pub loop_min_inliers: f64,
    /// ... and largest photometric RMS (grey levels in [0, 1]).
    pub loop_max_photometric: f64,
    pub pyramid_levels: usize,
    /// The odometry ignores depth beyond this (m).
    pub odometry_max_depth: f64,
    /// Covisibility edges a new keyframe gets in the pose graph, at most.
    pub pose_graph_edges: usize,
    /// ... each an alignment agreeing on at least this fraction of pixels.
    pub pose_graph_min_inliers: f64,
    /// Back where the map is already consistent (keyframes up to the last
    /// closed loop, and just after it), track against the old keyframe
    /// there instead of adding a new one (`RgbdTracker::revisit`).
    pub reuse_keyframes: bool,
}

/// A direct alignment between two keyframes that are not neighbours in the
/// chain: a covisibility edge of the pose graph.
struct CovisibilityEdge {
    older: usize,
    newer: usize,
    /// older_from_newer.
    measured: Pose,
    /// Odometry distance between the two (m).
    baseline: f64,
}

/// Whether a direct alignment `measured` between two keyframes `baseline`
/// metres apart agrees with the odometry's `estimated` relative pose within
/// 1 cm and 0.25 degrees plus five standard deviations of
/// [`variance_over`]. Over the few keyframes a covisibility edge spans the
/// odometry drifts little, so a larger disagreement is an alignment that
/// converged to a wrong pose: on the generated building, the edges kept
/// without this check that were off by 4 to 25 cm (measured against
/// ground truth) disagreed by 4 cm or more, the good ones by at most 1.1
/// cm (README, "The default job").
fn agrees_with_odometry(measured: &Pose, estimated: &Pose, baseline: f64) -> bool {
    let var = variance_over(baseline);
    let (dt, dr) = measured.distance_to(estimated);
    dt <= 0.01 + 5.0 * var.translation.sqrt() && dr <= 0.25f64.to_radians() + 5.0 * var.rotation.sqrt()
}

/// The variance of a measurement between keyframes `d` metres apart by
/// odometry: 1 cm and 0.5 degrees per metre, squared (the odometry's drift).
fn variance_over(d: f64) -> EdgeVariance {
    let d = d.max(0.01);
    EdgeVariance { translation: (0.01 * d).powi(2), rotation: (0.5f64.to_radians() * d).powi(2) }
}

struct Keyframe {
    pose: Pose,
    pyramid: Pyramid,
    depth: DepthKeyframe,
    /// Distance travelled from the previous keyframe (m).
    travelled: f64,
    /// ... and from the first keyframe (m), by odometry.
    odometer: f64,
}

pub struct RgbdTracker {
    cfg: RgbdConfig,
    odometry: OdometryConfig,
    keyframes: Vec<Keyframe>,
    edges: Vec<CovisibilityEdge>,
    /// The keyframe tracked against: the newest, or an old one a revisit
    /// went back to ([`RgbdTracker::revisit`]).
    reference: usize,
    /// current_from_reference of the last frame and of the one before.
    last: Pose,
    previous: Pose,
    loops: usize,
    /// Times tracking went back to an old keyframe instead of adding one.
    reused: usize,
    /// Keyframe of the last loop closure: no other within `loop_min_gap`.
    last_loop: Option<usize>,
}

/// What an [`RgbdTracker`] holds, as data (tracker snapshots; floats as
/// bits, so restoring is exact).
#[derive(serde::Serialize, serde::Deserialize)]
pub struct SavedRgbd {
    keyframes: Vec<SavedRgbdKeyframe>,
    /// (older, newer, older_from_newer, baseline) of each covisibility edge.
    edges: Vec<(usize, usize, [u64; 7], u64)>,
    last: [u64; 7],
    previous: [u64; 7],
    loops: usize,
    last_loop: Option<usize>,
    /// The keyframe tracked against. (bincode has no optional fields: a
    /// state saved before keyframe reuse does not restore.)
    reference: usize,
    reused: usize,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct SavedRgbdKeyframe {
    pose: [u64; 7],
    pyramid: Stored<SavedPyramid>,
    depth: SavedKeyframe,
    travelled: u64,
    odometer: u64,
}

/// What never changes once made (a keyframe's image pyramid): in the saved
/// state, or stored once beside the checkpoints and named ([`Blobs`]).
#[derive(serde::Serialize, serde::Deserialize)]
enum Stored<T> {
    Here(T),
    Blob(String),
}

impl RgbdTracker {
    /// Everything it holds but its configuration ([`RgbdTracker::restore_state`]);
    /// with `blobs`, each keyframe's pyramid stored there once.
    pub fn save_state(&self, blobs: Option<&dyn Blobs>) -> std::io::Result<SavedRgbd> {
        let mut keyframes = Vec::with_capacity(self.keyframes.len());
        for (i, k) in self.keyframes.iter().enumerate() {
            let pyramid = match blobs {
                None => Stored::Here(k.pyramid.save()),
                Some(b) => {
                    let name = format!("pyramid-{i}");
                    if !b.has(&name) {
                        b.put(&name, &bincode::serialize(&k.pyramid.save()).map_err(std::io::Error::other)?)?;
                    }
                    Stored::Blob(name)
                }
            };
            keyframes.push(SavedRgbdKeyframe {
                pose: pose_to_bits(&k.pose),
                pyramid,
                depth: SavedKeyframe::from(&k.depth),
                travelled: k.travelled.to_bits(),
                odometer: k.odometer.to_bits(),
            });
        }
        Ok(SavedRgbd {
            keyframes,
            edges: self
                .edges
                .iter()
                .map(|e| (e.older, e.newer, pose_to_bits(&e.measured), e.baseline.to_bits()))
                .collect(),
            last: pose_to_bits(&self.last),
            previous: pose_to_bits(&self.previous),
            loops: self.loops,
            last_loop: self.last_loop,
            reference: self.reference,
            reused: self.reused,
        })
    }

    /// Takes the state [`RgbdTracker::save_state`] saved; an error says what in
    /// it is malformed.
    pub fn restore_state(&mut self, saved: SavedRgbd, blobs: Option<&dyn Blobs>) -> Result<(), String> {
        let pose = |b: [u64; 7]| pose_from_bits(b).ok_or("a pose is malformed");
        let mut keyframes = Vec::with_capacity(saved.keyframes.len());
        for k in saved.keyframes {
            let pyramid = match k.pyramid {
                Stored::Here(p) => p,
                Stored::Blob(name) => {
                    let b = blobs.ok_or("its image pyramids are stored beside the checkpoint")?;
                    let bytes = b.get(&name).map_err(|e| format!("image pyramid {name}: {e}"))?;
                    bincode::deserialize(&bytes).map_err(|e| format!("image pyramid {name}: {e}"))?
                }
            };
            keyframes.push(Keyframe {
                pose: pose(k.pose)?,
                pyramid: pyramid.restore().ok_or("a keyframe's image pyramid is malformed")?,
                depth: k.depth.restore().ok_or("a keyframe's depth samples are malformed")?,
                travelled: f64::from_bits(k.travelled),
                odometer: f64::from_bits(k.odometer),
            });
        }
        let mut edges = Vec::with_capacity(saved.edges.len());
        for (older, newer, measured, baseline) in saved.edges {
            if older >= newer || newer >= keyframes.len() {
                return Err(format!("an edge {older} -> {newer} between keyframes that do not exist"));
            }
            edges.push(CovisibilityEdge {
                older,
                newer,
                measured: pose(measured)?,
                baseline: f64::from_bits(baseline),
            });
        }
        if saved.last_loop.is_some_and(|l| l >= keyframes.len()) {
            return Err("the last loop names a keyframe that does not exist".into());
        }
        let reference = saved.reference;
        if !keyframes.is_empty() && reference >= keyframes.len() {
            return Err("the keyframe tracked against does not exist".into());
        }
        let (last, previous) = (pose(saved.last)?, pose(saved.previous)?);
        self.keyframes = keyframes;
        self.edges = edges;
        self.last = last;
        self.previous = previous;
        self.loops = saved.loops;
        self.last_loop = saved.last_loop;
        self.reference = reference;
        self.reused = saved.reused;
        Ok(())
    }

    pub fn new(cfg: RgbdConfig) -> Self {
        RgbdTracker {
            odometry: OdometryConfig { max_depth: cfg.odometry_max_depth, ..OdometryConfig::default() },
            cfg,
            keyframes: Vec::new(),
            edges: Vec::new(),
            reference: 0,
            last: Pose::IDENTITY,
            previous: Pose::IDENTITY,
            loops: 0,
            reused: 0,
            last_loop: None,
        }
    }

    pub fn keyframes(&self) -> usize {
        self.keyframes.len()
    }

    pub fn loops_closed(&self) -> usize {
        self.loops
    }

    /// Times tracking went back to an old keyframe instead of adding one.
    pub fn keyframes_reused(&self) -> usize {
        self.reused
    }

    fn add_keyframe(
        &mut self,
        pose: Pose,
        camera: &Camera,
        pyramid: Pyramid,
        depth: &[f32],
        travelled: f64,
    ) -> NewKeyframe {
        let id = self.keyframes.len() as u64;
        let dk = DepthKeyframe::new(id, pose, *camera, depth, self.cfg.keyframing.covisibility_stride);
        let mut covisible: Vec<(u64, f64)> = self
            .keyframes
            .iter()
            .map(|k| (k.depth.id, dk.overlap_with(&k.depth, self.cfg.keyframing.depth_tolerance)))
            .filter(|&(_, w)| w >= self.cfg.keyframing.covisibility_min && w > 0.0)
            .collect();
        covisible.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let odometer = self.keyframes.last().map_or(0.0, |k| k.odometer) + travelled;
        self.align_covisible(id as usize, pose, &pyramid, odometer, &covisible);
        self.keyframes.push(Keyframe { pose, pyramid, depth: dk, travelled, odometer });
        self.reference = id as usize;
        NewKeyframe { id, pose, covisible }
    }

    /// Adds the covisibility edges of new keyframe `newer`: direct
    /// alignments to its most covisible recent keyframes (not its chain
    /// predecessor) that agree on `pose_graph_min_inliers` of their pixels,
    /// within a loop's photometric error, and with the odometry.
    fn align_covisible(
        &mut self,
        newer: usize,
        pose: Pose,
        pyramid: &Pyramid,
        odometer: f64,
        covisible: &[(u64, f64)],
    ) {
        let recent = |&&(k, _): &&(u64, f64)| {
            let k = k as usize;
            k + 1 < newer && newer - k <= self.cfg.loop_min_gap
        };
        let mut added = Vec::new();
        for &(k, _) in covisible.iter().filter(recent).take(self.cfg.pose_graph_edges) {
            let old = &self.keyframes[k as usize];
            let estimated = pose.inverse().compose(&old.pose); // newer_from_older
            let a = align(&old.pyramid, pyramid, estimated, &self.odometry);
            let baseline = odometer - old.odometer;
            let verified = a.inlier_ratio >= self.cfg.pose_graph_min_inliers
                && a.photometric_rms <= self.cfg.loop_max_photometric
                && agrees_with_odometry(&a.current_from_reference, &estimated, baseline);
            let older_from_newer = a.current_from_reference.inverse();
            log::debug!(
                "tracker: covisibility edge {k} -> {newer}: inliers {:.2}, photometric rms {:.3}, {}; older_from_newer t {:?} r {:?}",
                a.inlier_ratio,
                a.photometric_rms,
                if verified { "kept" } else { "rejected" },
                older_from_newer.translation.to_array(),
                older_from_newer.rotation.to_scaled_axis().to_array()
            );
            if verified {
                added.push(CovisibilityEdge { older: k as usize, newer, measured: older_from_newer, baseline });
            }
        }
        self.edges.extend(added);
    }

    /// Tracks one frame (RGB8 colour, z-depth in metres). A new keyframe
    /// is reported with its pose before any loop correction it triggers.
    pub fn track_rgbd(&mut self, camera: &Camera, rgb: &[u8], depth: &[f32]) -> Tracked {
        let pyramid = Pyramid::new(camera, rgb, depth, self.cfg.pyramid_levels);
        let Some(kf) = self.keyframes.get(self.reference) else {
            let kf = self.add_keyframe(Pose::IDENTITY, camera, pyramid, depth, 0.0);
            return Tracked { pose: Pose::IDENTITY, keyframe: Some(kf), loop_closure: None };
        };
        // Constant velocity in the keyframe's frame.
        let velocity = self.last.compose(&self.previous.inverse());
        let predicted = velocity.compose(&self.last);
        let a = align(&kf.pyramid, &pyramid, predicted, &self.odometry);
        let current_from_kf = a.current_from_reference;
        let pose = kf.pose.compose(&current_from_kf.inverse());
        let (dt, dr) = Pose::IDENTITY.distance_to(&current_from_kf);
        let new_kf = dt > self.cfg.keyframing.translation
            || dr.to_degrees() > self.cfg.keyframing.rotation_deg
            || a.inlier_ratio < self.cfg.keyframe_min_inliers;
        if !new_kf {
            self.previous = self.last;
            self.last = current_from_kf;
            return Tracked { pose, keyframe: None, loop_closure: None };
        }
        // The motion so far carries over to the new reference.
        let previous_from_current = self.last.compose(&current_from_kf.inverse());
        if let Some((k, current_from_old)) = self.revisit(&pose, &pyramid, dt) {
            let pose = self.keyframes[k].pose.compose(&current_from_old.inverse());
            self.reference = k;
            self.reused += 1;
            self.previous = previous_from_current.compose(&current_from_old);
            self.last = current_from_old;
            return Tracked { pose, keyframe: None, loop_closure: None };
        }
        // Back from a revisit, the chain's last step is from the newest
        // keyframe to here: as far as the old reference is from it, and on.
        let reference = self.reference;
        let newest = self.keyframes.len() - 1;
        let detour = self.keyframes[newest].pose.translation.distance(self.keyframes[reference].pose.translation);
        let keyframe = self.add_keyframe(pose, camera, pyramid, depth, dt + detour);
        let aligned = self.edges.iter().any(|e| (e.older, e.newer) == (reference, newest + 1));
        if reference != newest && !aligned {
            // What the odometry measured is the step from the old reference
            // (unless the covisibility alignments already measured it).
            self.edges.push(CovisibilityEdge {
                older: reference,
                newer: newest + 1,
                measured: current_from_kf.inverse(),
                baseline: dt,
            });
        }
        self.previous = previous_from_current;
        self.last = Pose::IDENTITY;
        let loop_closure = if self.cfg.loop_closure { self.try_close_loop() } else { None };
        Tracked { pose, keyframe: Some(keyframe), loop_closure }
    }

    /// An old keyframe that can take over as the reference of a frame at
    /// `pose` that would otherwise become a keyframe: one up to the last
    /// closed loop or made within `loop_radius` of travel after it (so its
    /// pose and the frame's agree, drift corrected; before the first loop
    /// the return must close it instead), within the keyframe thresholds
    /// of the frame, whose direct alignment
    /// overlaps as a reference must (`keyframe_min_inliers`), is within a
    /// loop's photometric error, and is itself within the thresholds. The
    /// alignment must agree with the estimate as over the odometry from
    /// the reference (`travelled` m) and on to the old keyframe: the
    /// estimate composes the two. The nearest two are tried. Returns the
    /// keyframe and current_from_old.
    fn revisit(&self, pose: &Pose, pyramid: &Pyramid, travelled: f64) -> Option<(usize, Pose)> {
        let closed = self.last_loop.filter(|_| self.cfg.reuse_keyframes)?;
        let settled_up_to = self.keyframes[closed].odometer + self.cfg.loop_radius;
        let near = |p: &Pose| {
            let (dt, dr) = p.distance_to(pose);
            (dt < self.cfg.keyframing.translation && dr.to_degrees() < self.cfg.keyframing.rotation_deg).then_some(dt)
        };
        let mut candidates: Vec<(usize, f64)> = self
            .keyframes
            .iter()
            .enumerate()
            .filter(|&(k, kf)| k != self.reference && (k <= closed || kf.odometer <= settled_up_to))
            .filter_map(|(k, kf)| near(&kf.pose).map(|d| (k, d)))
            .collect();
        candidates.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        candidates.into_iter().take(2).find_map(|(k, d)| {
            let old = &self.keyframes[k];
            let estimated = pose.inverse().compose(&old.pose); // current_from_old
            let a = align(&old.pyramid, pyramid, estimated, &self.odometry);
            let (dt, dr) = Pose::IDENTITY.distance_to(&a.current_from_reference);
            let taken = a.inlier_ratio >= self.cfg.keyframe_min_inliers
                && a.photometric_rms <= self.cfg.loop_max_photometric
                && agrees_with_odometry(&a.current_from_reference, &estimated, travelled + d)
                && dt <= self.cfg.keyframing.translation
                && dr.to_degrees() <= self.cfg.keyframing.rotation_deg;
            log::debug!(
                "tracker: revisit of keyframe {k}: inliers {:.2}, photometric rms {:.3}, {}",
                a.inlier_ratio,
                a.photometric_rms,
                if taken { "tracking against it" } else { "rejected" }
            );
            taken.then_some((k, a.current_from_reference))
        })
    }

    /// Looks for an old keyframe the newest one sees again; verifies it by
    /// direct alignment and closes the loop.
    fn try_close_loop(&mut self) -> Option<LoopClosure> {
        let m = self.keyframes.len() - 1;
        if self.last_loop.is_some_and(|l| m < l + self.cfg.loop_min_gap) {
            return None;
        }
        let cur = &self.keyframes[m];
        let axis = |p: &Pose| p.rotation * glam::DVec3::Z;
        let mut best: Option<(usize, Pose, f64)> = None;
        for (i, old) in self.keyframes[..m.saturating_sub(self.cfg.loop_min_gap)].iter().enumerate() {
            let radius = self.cfg.loop_radius + self.cfg.loop_radius_per_metre * (cur.odometer - old.odometer);
            if old.pose.translation.distance(cur.pose.translation) > radius
                || axis(&old.pose).angle_between(axis(&cur.pose)).to_degrees() > 45.0
            {
                continue;
            }
            // Two starting points: the estimated relative pose (right when
            // drift is small) and the identity (right for a true revisit of
            // the same view, whatever the drift); keep the better fit.
            let estimated = cur.pose.inverse().compose(&old.pose); // current_from_old
            let a = [estimated, Pose::IDENTITY]
                .into_iter()
                .map(|init| align(&old.pyramid, &cur.pyramid, init, &self.odometry))
                .max_by(|x, y| x.inlier_ratio.total_cmp(&y.inlier_ratio))?;
            let verified =
                a.inlier_ratio >= self.cfg.loop_min_inliers && a.photometric_rms <= self.cfg.loop_max_photometric;
            log::debug!(
                "tracker: loop candidate {i} for keyframe {m}: inliers {:.2}, photometric rms {:.3}, {}",
                a.inlier_ratio,
                a.photometric_rms,
                if verified { "verified" } else { "rejected" }
            );
            if verified && best.as_ref().is_none_or(|b| a.inlier_ratio > b.2) {
                best = Some((i, a.current_from_reference, a.inlier_ratio));
            }
        }
        let (i, current_from_old, _) = best?;
        let chain: Vec<Pose> = self.keyframes[i..=m].iter().map(|k| k.pose).collect();
        let var: Vec<EdgeVariance> = self.keyframes[i + 1..=m].iter().map(|k| variance_over(k.travelled)).collect();
        let measured = current_from_old.inverse(); // old_from_current
        let loop_var = EdgeVariance { translation: 1e-6, rotation: 1e-6 };
        let covisibility = self.edges.iter().filter(|e| e.older >= i).map(|e| Edge {
            a: e.older - i,
            b: e.newer - i,
            measured: e.measured,
            var: variance_over(e.baseline),
        });
        let graph = chain_edges(&chain, &var).map(|mut edges| {
            edges.extend(covisibility);
            edges.push(Edge { a: 0, b: m - i, measured, var: loop_var });
            edges
        });
        log::debug!(
            "tracker: pose graph of {} keyframes, {} edges",
            chain.len(),
            graph.as_ref().map_or(0, |g| g.len())
        );
        let correction = match graph.and_then(|edges| optimize(&chain, &edges)) {
            Ok(c) => c,
            Err(e) => {
                log::warn!("tracker: loop closure with keyframe {i} failed: {e}");
                return None;
            }
        };
        let before = self.keyframes[m].pose;
        let distance = self.keyframes[i].pose.translation.distance(before.translation);
        for (k, p) in self.keyframes[i..=m].iter_mut().zip(correction.poses) {
            k.pose = p;
            k.depth.set_pose(p);
        }
        self.loops += 1;
        self.last_loop = Some(m);
        let moved = before.distance_to(&self.keyframes[m].pose);
        log::info!(
            "tracker: loop verified and closed between keyframes {i} and {m}; keyframe {m} moved {:.3} m, {:.2} deg",
            moved.0,
            moved.1.to_degrees()
        );
        Some(LoopClosure {
            keyframe: m as u64,
            matched: i as u64,
            distance,
            correction: moved,
            poses: self.keyframes.iter().enumerate().map(|(k, kf)| (k as u64, kf.pose)).collect(),
        })
    }
}

impl FrameKind for RgbdTracker {
    fn track(&mut self, frame: &FrameIn) -> newton_dataflow::Result<Option<Tracked>> {
        Ok(Some(self.track_rgbd(&frame.camera, &frame.frame.rgb, &frame.depth())))
    }

    fn keyframes(&self) -> usize {
        RgbdTracker::keyframes(self)
    }

    fn loops(&self) -> u64 {
        self.loops as u64
    }

    fn finish(&self, frames: u64) {
        log::info!(
            "tracker: {frames} frames, {} keyframes, {} loops closed, {} times back on an old keyframe instead of a new one",
            RgbdTracker::keyframes(self),
            self.loops_closed(),
            self.keyframes_reused()
        );
    }

    fn save(&self, saved: &mut SavedTracker, blobs: Option<&dyn Blobs>) -> newton_dataflow::Result<()> {
        saved.rgbd = Some(self.save_state(blobs)?);
        Ok(())
    }

    fn restore(&mut self, saved: SavedTracker, blobs: Option<&dyn Blobs>) -> Result<(), String> {
        let part = saved.rgbd.ok_or("it holds no rgbd tracker state")?;
        self.restore_state(part, blobs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DQuat, DVec3};

    /// The gate takes what the odometry's own error allows over the
    /// baseline (1 cm + 5 sigma at 1% of it, 0.25 deg + 5 sigma at 0.5 deg
    /// per metre) and refuses more.
    #[test]
    fn an_alignment_must_agree_with_the_odometry() {
        let estimated = Pose::new(DQuat::from_rotation_y(0.1), DVec3::new(0.0, 0.0, 0.25));
        let off = |t: f64, deg: f64| {
            estimated.compose(&Pose::new(DQuat::from_rotation_x(deg.to_radians()), DVec3::new(t, 0.0, 0.0)))
        };
        // At 0.25 m: 1 cm + 1.25 cm, 0.25 deg + 0.625 deg.
        assert!(agrees_with_odometry(&off(0.02, 0.0), &estimated, 0.25));
        assert!(!agrees_with_odometry(&off(0.025, 0.0), &estimated, 0.25));
        assert!(agrees_with_odometry(&off(0.0, 0.8), &estimated, 0.25));
        assert!(!agrees_with_odometry(&off(0.0, 1.0), &estimated, 0.25));
        // A longer baseline allows more.
        assert!(agrees_with_odometry(&off(0.025, 0.0), &estimated, 1.0));
    }
}
