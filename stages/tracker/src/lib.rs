//! The tracker adapter: turns `ingest/frames` into keyframes with a
//! covisibility graph (`tracker/keyframe`), per-frame status
//! (`tracker/status`), and pose snapshots after global changes
//! (`tracker/poses`). Every kind publishes the same messages, so kinds can
//! be swapped in `pipeline.toml` with nothing else changed. The algorithm
//! ([`Tracker`]) is a plain struct; [`TrackerStage`] only adapts messages to
//! it. It knows nothing about models or fields.
//!
//! Kinds (`[stages.tracker] kind`):
//! - `groundtruth`: each frame's ground-truth pose, optionally with
//!   simulated drift and loop closure (below).
//! - `trajectory`: the poses another SLAM system wrote to a TUM file
//!   (`trajectory_path`), associated to frames by timestamp within `max_dt`
//!   seconds, nearest stamp (`trajectory.rs`). Frames without a pose are not
//!   tracked (not keyframe candidates, not counted in
//!   `TrackerStatus.frames_tracked`); the first is logged as a warning and
//!   the total at the end of the stream. The file's poses are used as they
//!   are: its system's own loop closures are already in them, so the drift
//!   and loop-closure keys are ignored (with a warning) for this kind.
//!
//! Common to all kinds: a tracked frame becomes a keyframe once its pose
//! moved `keyframe_translation` metres or turned `keyframe_rotation_deg`
//! from the last keyframe's; covisibility is weighed by depth reprojection
//! overlap with every earlier keyframe at the poses the tracker holds then
//! (`covisibility.rs`).
//!
//! **Drift** (`groundtruth`, `drift_translation` m and `drift_rotation_deg`
//! degrees of error std per axis after one metre of travel, both 0 = off):
//! the estimate is accumulated noisy odometry, `est_i = est_{i-1} *
//! (gt_{i-1}^-1 gt_i) * noise_i`, starting at the first frame's ground
//! truth, with `noise_i` a small random rigid motion whose variance is
//! proportional to the distance moved in that step: a random walk in
//! distance travelled, so the error's std grows with the square root of
//! the path length from translation noise and faster from rotation noise
//! (details in `drift.rs`). The random numbers are a counter-based hash of
//! (`seed`, "tracker", draw counter). Keyframes carry the drifted pose.
//! With drift off the estimate is the ground truth itself, bit for bit.
//!
//! **Loop closure** (`groundtruth`, `loop_closure = true`): after a new
//! keyframe `k` is published, if its ground-truth position is within
//! `loop_radius` metres of an earlier keyframe `j` with `j <= k -
//! loop_min_gap` (the nearest such one), and no loop was closed in the last
//! `loop_min_gap` keyframes, the camera truly came back: a real system
//! would find it by place recognition, here it is known. The loop is then
//! closed by an SE(3) pose graph over the keyframes `j..=k` (`posegraph.rs`):
//! `j` and everything before it stay fixed; odometry edges between
//! consecutive keyframes keep their current relative poses with variances
//! from the drift model (`drift^2 * distance travelled between them`,
//! floored at 1e-8 m^2, 1e-10 rad^2 and 1 mm so the graph stays well posed
//! without drift or for a turn on the spot); the
//! loop edge `j -> k` has the true relative pose `gt_j^-1 gt_k` (what
//! geometric verification would measure) and a variance 1e-4 of the
//! smallest odometry one. Gauss-Newton on that chain (banded
//! normal equations, solved exactly) spreads the accumulated error over
//! the keyframes between `j` and `k`, in proportion to how much each
//! odometry edge could have drifted. A `tracker/poses` snapshot with cause
//! `POSE_UPDATE_CAUSE_LOOP_CLOSURE` then carries every keyframe's pose, and
//! tracking continues from `k`'s corrected pose. The loop keyframe's own
//! `tracker/keyframe` message (and its covisibility) still has the pose
//! from before the correction, as a mapper receives it from ORB-SLAM.
//! Earlier loops inside `j..=k` are kept only through the chain's shape
//! (their edges are not re-added), which is exact for one loop and a close
//! approximation when the camera goes round again.

mod covisibility;
mod drift;
mod posegraph;
mod rgbd;
mod rgbd_odometry;
mod trajectory;

pub use rgbd::{RgbdConfig, RgbdTracker};

use covisibility::{pose_from_bits, pose_to_bits, DepthKeyframe, SavedKeyframe};
use drift::{DriftModel, DRAWS_PER_STEP};
use newton_dataflow::{Blobs, DataflowError, Envelope, InvalidKey, Outbox, Ports, Result, Stage};
use newton_geom::{Camera, Pose};
use newton_msgs::{foxglove_msgs, pb, topics, Topic};
use posegraph::{close_loop, EdgeVariance};
use serde::Deserialize;
use std::path::PathBuf;
use trajectory::PoseFile;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackerKind {
    /// Poses from the data set's ground truth, optionally drifted.
    Groundtruth,
    /// Poses from another system's TUM trajectory file.
    Trajectory,
    /// The built-in tracker: dense RGB-D odometry with loop closure.
    Rgbd,
    /// Another process publishes `external/keyframe` and `external/poses`
    /// (see `newton_msgs::topics::EXTERNAL`); this stage validates and forwards them.
    External,
}

impl TrackerKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            TrackerKind::Groundtruth => "groundtruth",
            TrackerKind::Trajectory => "trajectory",
            TrackerKind::Rgbd => "rgbd",
            TrackerKind::External => "external",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackerConfig {
    pub kind: TrackerKind,
    /// A frame becomes a keyframe once it moved this far (m) from the last one...
    #[serde(default = "default_translation")]
    pub keyframe_translation: f64,
    /// ...or turned this much (degrees).
    #[serde(default = "default_rotation")]
    pub keyframe_rotation_deg: f64,
    /// Keyframes overlapping less than this fraction are not covisible.
    #[serde(default = "default_min_overlap")]
    pub covisibility_min: f64,
    /// Pixel step of the depth samples used for covisibility.
    #[serde(default = "default_stride")]
    pub covisibility_stride: u32,
    /// Relative depth difference under which a reprojected point agrees.
    #[serde(default = "default_depth_tolerance")]
    pub depth_tolerance: f64,
    /// Seeds the tracker's counter-based random numbers (simulated drift).
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// `groundtruth`: translation drift, m of error std per axis after one
    /// metre travelled (random walk); 0 = none.
    #[serde(default)]
    pub drift_translation: f64,
    /// `groundtruth`: rotation drift, degrees of error std per axis after
    /// one metre travelled (random walk); 0 = none.
    #[serde(default)]
    pub drift_rotation_deg: f64,
    /// Close loops when the camera returns to an old keyframe: `rgbd` finds
    /// and verifies them (on unless set false), `groundtruth` simulates them
    /// (off unless set true). Read it with [`TrackerConfig::closes_loops`].
    #[serde(default)]
    pub loop_closure: Option<bool>,
    /// Distance (m) to an old keyframe that counts as a return: by ground
    /// truth for `groundtruth`, by the estimated poses for `rgbd`.
    #[serde(default = "default_loop_radius")]
    pub loop_radius: f64,
    /// `rgbd`: the search radius grows by this much (m) per metre travelled
    /// since the old keyframe, so odometry drift does not hide a return.
    #[serde(default = "default_loop_radius_per_metre")]
    pub loop_radius_per_metre: f64,
    /// A loop needs the old keyframe at least this many keyframes back, and
    /// this many keyframes since the last loop closure.
    #[serde(default = "default_loop_min_gap")]
    pub loop_min_gap: u64,
    /// `trajectory`: the TUM file (`timestamp tx ty tz qx qy qz qw`);
    /// relative paths are relative to the working directory.
    #[serde(default)]
    pub trajectory_path: Option<PathBuf>,
    /// `trajectory`: largest |frame stamp - pose stamp| (s) of an association.
    #[serde(default = "default_max_dt")]
    pub max_dt: f64,
    /// `rgbd`: a frame overlapping its keyframe less than this becomes one.
    #[serde(default = "default_keyframe_min_inliers")]
    pub keyframe_min_inliers: f64,
    /// `rgbd`: geometric verification of a loop, least inlier ratio of the
    /// direct alignment...
    #[serde(default = "default_loop_min_inliers")]
    pub loop_min_inliers: f64,
    /// ...and largest photometric RMS (grey levels in [0, 1]).
    #[serde(default = "default_loop_max_photometric")]
    pub loop_max_photometric: f64,
    /// `rgbd`: pyramid levels of the odometry (coarse to fine).
    #[serde(default = "default_pyramid_levels")]
    pub pyramid_levels: usize,
    /// `rgbd`: the odometry ignores depth beyond this (m), as Open3D's does.
    #[serde(default = "default_odometry_max_depth")]
    pub odometry_max_depth: f64,
    /// `rgbd`: each new keyframe is aligned directly to up to this many of
    /// its most covisible recent keyframes; the verified alignments are
    /// the loop pose graph's covisibility edges (0: the chain alone).
    #[serde(default = "default_pose_graph_edges")]
    pub pose_graph_edges: usize,
    /// `rgbd`: a covisibility edge's alignment must agree on at least this
    /// fraction of pixels (it must agree with the odometry as well, which a
    /// loop candidate cannot, so this is lower than `loop_min_inliers`).
    #[serde(default = "default_pose_graph_min_inliers")]
    pub pose_graph_min_inliers: f64,
    /// `rgbd`: back in a place mapped before the last closed loop, track
    /// against the old keyframe there instead of adding a new one, so going
    /// round a mapped place adds no keyframes (and no work or memory).
    #[serde(default = "default_reuse_keyframes")]
    pub reuse_keyframes: bool,
}

fn default_reuse_keyframes() -> bool {
    true
}

fn default_pose_graph_edges() -> usize {
    3
}
fn default_pose_graph_min_inliers() -> f64 {
    0.4
}

fn default_keyframe_min_inliers() -> f64 {
    0.6
}
fn default_loop_min_inliers() -> f64 {
    0.6
}
fn default_loop_max_photometric() -> f64 {
    0.06
}
fn default_pyramid_levels() -> usize {
    3
}

fn default_translation() -> f64 {
    0.1
}
fn default_rotation() -> f64 {
    10.0
}
fn default_min_overlap() -> f64 {
    0.05
}
fn default_stride() -> u32 {
    8
}
fn default_depth_tolerance() -> f64 {
    0.1
}
fn default_seed() -> u64 {
    1
}
fn default_loop_radius() -> f64 {
    0.5
}
fn default_loop_radius_per_metre() -> f64 {
    0.02
}
fn default_odometry_max_depth() -> f64 {
    4.0
}
fn default_loop_min_gap() -> u64 {
    30
}
fn default_max_dt() -> f64 {
    0.02
}

impl TrackerConfig {
    /// The defaults of every optional key, for `kind`.
    pub fn new(kind: TrackerKind) -> Self {
        TrackerConfig {
            kind,
            keyframe_translation: default_translation(),
            keyframe_rotation_deg: default_rotation(),
            covisibility_min: default_min_overlap(),
            covisibility_stride: default_stride(),
            depth_tolerance: default_depth_tolerance(),
            seed: default_seed(),
            drift_translation: 0.0,
            drift_rotation_deg: 0.0,
            loop_closure: None,
            loop_radius: default_loop_radius(),
            loop_radius_per_metre: default_loop_radius_per_metre(),
            loop_min_gap: default_loop_min_gap(),
            trajectory_path: None,
            max_dt: default_max_dt(),
            keyframe_min_inliers: default_keyframe_min_inliers(),
            loop_min_inliers: default_loop_min_inliers(),
            loop_max_photometric: default_loop_max_photometric(),
            pyramid_levels: default_pyramid_levels(),
            odometry_max_depth: default_odometry_max_depth(),
            pose_graph_edges: default_pose_graph_edges(),
            pose_graph_min_inliers: default_pose_graph_min_inliers(),
            reuse_keyframes: default_reuse_keyframes(),
        }
    }

    /// Whether the tracker closes loops: `loop_closure` where set, else on
    /// for `rgbd` (a real tracker closes the loops it verifies) and off for
    /// the others.
    pub fn closes_loops(&self) -> bool {
        self.loop_closure.unwrap_or(self.kind == TrackerKind::Rgbd)
    }

    /// The settings of the `rgbd` kind.
    pub fn rgbd(&self) -> rgbd::RgbdConfig {
        rgbd::RgbdConfig {
            keyframe_translation: self.keyframe_translation,
            keyframe_rotation_deg: self.keyframe_rotation_deg,
            keyframe_min_inliers: self.keyframe_min_inliers,
            covisibility_min: self.covisibility_min,
            covisibility_stride: self.covisibility_stride,
            depth_tolerance: self.depth_tolerance,
            loop_closure: self.closes_loops(),
            loop_radius: self.loop_radius,
            loop_radius_per_metre: self.loop_radius_per_metre,
            loop_min_gap: self.loop_min_gap as usize,
            loop_min_inliers: self.loop_min_inliers,
            loop_max_photometric: self.loop_max_photometric,
            pyramid_levels: self.pyramid_levels,
            odometry_max_depth: self.odometry_max_depth,
            pose_graph_edges: self.pose_graph_edges,
            pose_graph_min_inliers: self.pose_graph_min_inliers,
            reuse_keyframes: self.reuse_keyframes,
        }
    }

    /// Checks values (and, for `trajectory`, that the file reads); the
    /// error names the key.
    pub fn validate(&self) -> std::result::Result<(), InvalidKey> {
        let bad = |k: &str, why: &str| Err(InvalidKey::new(format!("stages.tracker.{k}"), why));
        if self.keyframe_translation.is_nan() || self.keyframe_translation < 0.0 {
            return bad("keyframe_translation", "must be a distance in metres, 0 or more");
        }
        if self.keyframe_rotation_deg.is_nan() || self.keyframe_rotation_deg < 0.0 {
            return bad("keyframe_rotation_deg", "must be an angle in degrees, 0 or more");
        }
        if !(0.0..=1.0).contains(&self.covisibility_min) {
            return bad("covisibility_min", "must be a fraction in [0, 1]");
        }
        if self.covisibility_stride == 0 {
            return bad("covisibility_stride", "must be at least 1");
        }
        if self.depth_tolerance.is_nan() || self.depth_tolerance <= 0.0 {
            return bad("depth_tolerance", "must be positive");
        }
        if !self.drift_translation.is_finite() || self.drift_translation < 0.0 {
            return bad("drift_translation", "must be metres of error per metre travelled, 0 (off) or more");
        }
        if !self.drift_rotation_deg.is_finite() || self.drift_rotation_deg < 0.0 {
            return bad("drift_rotation_deg", "must be degrees of error per metre travelled, 0 (off) or more");
        }
        if !self.loop_radius.is_finite() || self.loop_radius <= 0.0 {
            return bad("loop_radius", "must be a positive distance in metres");
        }
        if !self.loop_radius_per_metre.is_finite() || self.loop_radius_per_metre < 0.0 {
            return bad(
                "loop_radius_per_metre",
                "must be metres of radius per metre travelled, 0 (fixed radius) or more",
            );
        }
        if !self.odometry_max_depth.is_finite() || self.odometry_max_depth <= 0.0 {
            return bad("odometry_max_depth", "must be a positive depth in metres");
        }
        if self.loop_min_gap == 0 {
            return bad("loop_min_gap", "must be at least 1 keyframe");
        }
        if self.pose_graph_edges > 16 {
            return bad("pose_graph_edges", "must be 0 (the odometry chain alone) to 16 edges a keyframe");
        }
        for (k, v) in [
            ("keyframe_min_inliers", self.keyframe_min_inliers),
            ("loop_min_inliers", self.loop_min_inliers),
            ("pose_graph_min_inliers", self.pose_graph_min_inliers),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(k, "must be a fraction in [0, 1]");
            }
        }
        if !self.loop_max_photometric.is_finite() || self.loop_max_photometric <= 0.0 {
            return bad("loop_max_photometric", "must be a positive RMS in grey levels of [0, 1]");
        }
        if !(1..=6).contains(&self.pyramid_levels) {
            return bad("pyramid_levels", "must be 1 to 6");
        }
        if !self.max_dt.is_finite() || self.max_dt < 0.0 {
            return bad("max_dt", "must be a time difference in seconds, 0 or more");
        }
        if self.kind == TrackerKind::Trajectory {
            let Some(path) = &self.trajectory_path else {
                return bad(
                    "trajectory_path",
                    "the trajectory tracker needs a TUM trajectory file (`timestamp tx ty tz qx qy qz qw` per line)",
                );
            };
            if let Err(why) = PoseFile::load(path, self.max_dt) {
                return bad("trajectory_path", &why);
            }
        }
        Ok(())
    }

    fn drift_model(&self) -> DriftModel {
        DriftModel { translation: self.drift_translation, rotation: self.drift_rotation_deg.to_radians() }
    }
}

/// A keyframe decision for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct NewKeyframe {
    pub id: u64,
    /// The tracker's (possibly drifted) pose when the keyframe was made.
    pub pose: Pose,
    /// (keyframe id, overlap weight), strongest first.
    pub covisible: Vec<(u64, f64)>,
}

/// A loop closed by the pose graph.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopClosure {
    /// The new keyframe that came back...
    pub keyframe: u64,
    /// ...to this old one.
    pub matched: u64,
    /// Distance between the two (m): ground truth for `groundtruth`, the
    /// estimate for `rgbd`.
    pub distance: f64,
    /// How far the correction moved the new keyframe (m, radians).
    pub correction: (f64, f64),
    /// Every keyframe's pose after the correction, by id.
    pub poses: Vec<(u64, Pose)>,
}

/// What tracking one frame gave.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracked {
    /// The frame's estimated pose (before any loop correction).
    pub pose: Pose,
    pub keyframe: Option<NewKeyframe>,
    pub loop_closure: Option<LoopClosure>,
}

/// A keyframe the tracker keeps: depth and estimated pose, ground truth
/// (for loop detection), and the path length travelled when it was made.
#[derive(Debug, Clone, PartialEq)]
struct KeptKeyframe {
    depth: DepthKeyframe,
    gt: Option<Pose>,
    travelled: f64,
}

/// The previous tracked frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LastFrame {
    gt: Option<Pose>,
    est: Pose,
}

/// Keyframing, covisibility, simulated drift and loop closure over a
/// stream of poses (see the crate doc).
pub struct Tracker {
    cfg: TrackerConfig,
    drift: DriftModel,
    keyframes: Vec<KeptKeyframe>,
    last: Option<LastFrame>,
    /// Path length so far (m).
    travelled: f64,
    /// Random draws used so far (the counter of the counter-based RNG).
    draws: u64,
    /// Index of the keyframe that closed the latest loop.
    last_loop: Option<u64>,
    loops: u64,
}

impl Tracker {
    pub fn new(cfg: TrackerConfig) -> Self {
        let drift = cfg.drift_model();
        Tracker { cfg, drift, keyframes: Vec::new(), last: None, travelled: 0.0, draws: 0, last_loop: None, loops: 0 }
    }

    pub fn keyframes(&self) -> usize {
        self.keyframes.len()
    }

    /// Loops closed so far.
    pub fn loops(&self) -> u64 {
        self.loops
    }

    /// Every keyframe's current pose, by id.
    pub fn keyframe_poses(&self) -> Vec<(u64, Pose)> {
        self.keyframes.iter().map(|k| (k.depth.id, k.depth.pose())).collect()
    }

    /// `groundtruth`: tracks a frame from its ground-truth pose (drifted
    /// when drift is on, see the crate doc).
    pub fn track_groundtruth(&mut self, gt: Pose, camera: &Camera, depth: &[f32]) -> Tracked {
        let est = match self.last {
            None => gt,
            Some(last) => {
                let prev_gt = last.gt.unwrap_or(last.est);
                let step = prev_gt.inverse().compose(&gt);
                let distance = step.translation.length();
                self.travelled += distance;
                if self.drift.is_on() {
                    let noise = self.drift.perturbation(self.cfg.seed, self.draws, distance);
                    self.draws += DRAWS_PER_STEP;
                    last.est.compose(&step).compose(&noise)
                } else {
                    gt
                }
            }
        };
        let closes = self.cfg.closes_loops();
        self.observe(est, Some(gt), camera, depth, closes)
    }

    /// `trajectory`: tracks a frame whose pose another system estimated
    /// (`gt`, if the data set has it, is only kept for reference).
    pub fn track_pose(&mut self, pose: Pose, gt: Option<Pose>, camera: &Camera, depth: &[f32]) -> Tracked {
        if let Some(last) = self.last {
            self.travelled += (pose.translation - last.est.translation).length();
        }
        self.observe(pose, gt, camera, depth, false)
    }

    fn observe(&mut self, est: Pose, gt: Option<Pose>, camera: &Camera, depth: &[f32], closes: bool) -> Tracked {
        self.last = Some(LastFrame { gt, est });
        if let Some(last_kf) = self.keyframes.last() {
            let (dt, dr) = last_kf.depth.pose().distance_to(&est);
            if dt < self.cfg.keyframe_translation && dr.to_degrees() < self.cfg.keyframe_rotation_deg {
                return Tracked { pose: est, keyframe: None, loop_closure: None };
            }
        }
        let id = self.keyframes.len() as u64;
        let kf = DepthKeyframe::new(id, est, *camera, depth, self.cfg.covisibility_stride);
        let mut covisible: Vec<(u64, f64)> = self
            .keyframes
            .iter()
            .map(|old| (old.depth.id, kf.overlap_with(&old.depth, self.cfg.depth_tolerance)))
            .filter(|&(_, w)| w >= self.cfg.covisibility_min && w > 0.0)
            .collect();
        covisible.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        self.keyframes.push(KeptKeyframe { depth: kf, gt, travelled: self.travelled });
        let loop_closure = if closes { self.close_loop_at(id as usize) } else { None };
        Tracked { pose: est, keyframe: Some(NewKeyframe { id, pose: est, covisible }), loop_closure }
    }

    /// The old keyframe the camera returned to at keyframe `k`, if any:
    /// (index, ground-truth distance).
    fn loop_candidate(&self, k: usize) -> Option<(usize, f64)> {
        let gap = usize::try_from(self.cfg.loop_min_gap).unwrap_or(usize::MAX);
        if let Some(l) = self.last_loop {
            if (k as u64) < l.saturating_add(self.cfg.loop_min_gap) {
                return None;
            }
        }
        let here = self.keyframes.get(k)?.gt?.translation;
        let newest_old = k.checked_sub(gap)?;
        let mut best: Option<(usize, f64)> = None;
        for (j, old) in self.keyframes.iter().enumerate().take(newest_old + 1) {
            let Some(g) = old.gt else { continue };
            let d = (g.translation - here).length();
            if d <= self.cfg.loop_radius && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((j, d));
            }
        }
        best
    }

    fn close_loop_at(&mut self, k: usize) -> Option<LoopClosure> {
        let (j, distance) = self.loop_candidate(k)?;
        let (gj, gk) = (self.keyframes[j].gt?, self.keyframes[k].gt?);
        let chain: Vec<Pose> = self.keyframes[j..=k].iter().map(|kf| kf.depth.pose()).collect();
        let (st2, sr2) = (self.drift.translation.powi(2).max(1e-8), self.drift.rotation.powi(2).max(1e-10));
        let odo_var: Vec<EdgeVariance> = self.keyframes[j..=k]
            .windows(2)
            .map(|w| {
                let ds = (w[1].travelled - w[0].travelled).max(1e-3);
                EdgeVariance { translation: st2 * ds, rotation: sr2 * ds }
            })
            .collect();
        let smallest = |f: fn(&EdgeVariance) -> f64| odo_var.iter().map(f).fold(f64::INFINITY, f64::min);
        let loop_var =
            EdgeVariance { translation: 1e-4 * smallest(|v| v.translation), rotation: 1e-4 * smallest(|v| v.rotation) };
        let measured = gj.inverse().compose(&gk);
        let c = match close_loop(&chain, &odo_var, measured, loop_var) {
            Ok(c) => c,
            Err(e) => {
                log::warn!("tracker: loop between keyframes {k} and {j} not closed: {e}");
                return None;
            }
        };
        let before = self.keyframes[k].depth.pose();
        for (kf, pose) in self.keyframes[j..=k].iter_mut().zip(&c.poses).skip(1) {
            kf.depth.set_pose(*pose);
        }
        let after = self.keyframes[k].depth.pose();
        if let Some(last) = &mut self.last {
            last.est = after;
        }
        self.last_loop = Some(k as u64);
        self.loops += 1;
        let correction = before.distance_to(&after);
        log::info!(
            "tracker: loop closed between keyframes {k} and {j} ({distance:.3} m apart); {} keyframes corrected, keyframe {k} moved {:.3} m and {:.2} deg ({} Gauss-Newton iterations)",
            k - j,
            correction.0,
            correction.1.to_degrees(),
            c.iterations
        );
        Some(LoopClosure { keyframe: k as u64, matched: j as u64, distance, correction, poses: self.keyframe_poses() })
    }
}

/// Where the stage's poses come from.
enum Source {
    GroundTruth,
    /// Keyframes forwarded from another process; the next keyframe id expected.
    External(u64),
    Rgbd(Box<rgbd::RgbdTracker>),
    Trajectory(PoseFile),
    /// The trajectory file could not be read (reported on the first frame).
    Unreadable(String),
}

/// The tracker stage: `ingest/frames` in, keyframes, pose snapshots and
/// status out.
pub struct TrackerStage {
    tracker: Tracker,
    kind: TrackerKind,
    source: Source,
    /// Frames tracked (that had a pose).
    frames: u64,
    /// Frames without a pose (`trajectory`), not tracked.
    skipped: u64,
}

impl TrackerStage {
    /// Builds the stage; for `trajectory` an unreadable file is reported
    /// when the first frame arrives ([`TrackerStage::try_new`] reports it now).
    pub fn new(cfg: &TrackerConfig) -> Self {
        let source = match cfg.kind {
            TrackerKind::Groundtruth => Source::GroundTruth,
            TrackerKind::External => Source::External(0),
            TrackerKind::Rgbd => {
                if cfg.drift_translation > 0.0 || cfg.drift_rotation_deg > 0.0 {
                    log::warn!("stages.tracker: simulated drift applies to kind groundtruth only; the rgbd tracker has its own");
                }
                Source::Rgbd(Box::new(rgbd::RgbdTracker::new(cfg.rgbd())))
            }
            TrackerKind::Trajectory => {
                if cfg.drift_translation > 0.0 || cfg.drift_rotation_deg > 0.0 || cfg.loop_closure == Some(true) {
                    log::warn!("stages.tracker: drift and loop closure apply to kind groundtruth only; kind trajectory uses the file's poses as they are");
                }
                match &cfg.trajectory_path {
                    None => Source::Unreadable("stages.tracker.trajectory_path is not set".into()),
                    Some(path) => match PoseFile::load(path, cfg.max_dt) {
                        Ok(f) => Source::Trajectory(f),
                        Err(why) => Source::Unreadable(why),
                    },
                }
            }
        };
        TrackerStage { tracker: Tracker::new(cfg.clone()), kind: cfg.kind, source, frames: 0, skipped: 0 }
    }

    /// As [`TrackerStage::new`], failing if the trajectory file cannot be read.
    pub fn try_new(cfg: &TrackerConfig) -> Result<Self> {
        let stage = TrackerStage::new(cfg);
        if let Source::Unreadable(why) = &stage.source {
            return Err(DataflowError::Config(format!("stages.tracker.trajectory_path: {why}")));
        }
        Ok(stage)
    }

    /// The algorithm underneath.
    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    /// Frames tracked and frames skipped for want of a pose.
    pub fn counts(&self) -> (u64, u64) {
        (self.frames, self.skipped)
    }
}

/// One kept keyframe, as saved by [`Stage::snapshot`].
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedKept {
    keyframe: SavedKeyframe,
    gt: Option<[u64; 7]>,
    travelled: u64,
}

/// What the tracker stage remembers, as saved by [`Stage::snapshot`]
/// (bincode; floating-point values as bit patterns).
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedTracker {
    frames: u64,
    skipped: u64,
    keyframes: Vec<SavedKept>,
    /// The previous frame: ground truth and the (drifted) estimate.
    last_gt: Option<[u64; 7]>,
    last_est: Option<[u64; 7]>,
    travelled: u64,
    draws: u64,
    last_loop: Option<u64>,
    loops: u64,
    /// Kind `rgbd`: everything that tracker holds.
    rgbd: Option<rgbd::SavedRgbd>,
    /// Kind `external`: the next keyframe id it accepts.
    external_next: Option<u64>,
}

/// A pose from another process: finite, with a unit quaternion.
fn valid_pose(p: Option<&pb::Pose>) -> std::result::Result<pb::Pose, String> {
    let p = p.ok_or("no pose")?;
    let v = p.to_array();
    let norm = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt();
    if v.iter().any(|x| !x.is_finite()) || (norm - 1.0).abs() > 1e-3 {
        return Err(format!("pose {v:?} is not finite or its quaternion is not unit length"));
    }
    Ok(*p)
}

/// Kind `external`: checks a keyframe or pose snapshot from another process
/// (strict decoding, consecutive keyframe ids from 0, covisible keyframes
/// that exist with weights in [0, 1], valid poses, snapshots of known
/// keyframes only) and republishes it as this stage's own.
fn forward_external(msg: &Envelope, next: &mut u64, out: &mut Outbox) -> Result<()> {
    let name = msg.topic.name();
    let bad = |why: String| DataflowError::stage("tracker", format!("{name} seq {}: {why}", msg.seq));
    if msg.topic == topics::EXTERNAL_KEYFRAME {
        let k: pb::Keyframe = newton_msgs::decode(&name, &msg.payload)?;
        if k.keyframe_id != *next {
            return Err(bad(format!(
                "keyframe id {}, expected {} (ids must be consecutive from 0)",
                k.keyframe_id, next
            )));
        }
        let pose = valid_pose(k.pose.as_ref()).map_err(&bad)?;
        if let Some(c) = k.covisible.iter().find(|c| c.keyframe_id >= k.keyframe_id || !(0.0..=1.0).contains(&c.weight))
        {
            return Err(bad(format!(
                "covisible keyframe {} with weight {} (must be an older keyframe, weight in [0, 1])",
                c.keyframe_id, c.weight
            )));
        }
        *next += 1;
        out.emit(topics::TRACKER_KEYFRAME, |header| pb::Keyframe { header: Some(header), ..k.clone() })?;
        out.emit_plain(topics::TRACKER_CAMERA, &foxglove_msgs::pose_in_world(out.clock(), &pose))?;
        let keyframes = *next;
        return out.emit(topics::TRACKER_STATUS, |header| pb::TrackerStatus {
            header: Some(header),
            frames_tracked: keyframes,
            keyframes,
            frame_index: k.frame_index,
            is_keyframe: true,
        });
    }
    let snap: pb::PoseSnapshot = newton_msgs::decode(&name, &msg.payload)?;
    for kp in &snap.poses {
        if kp.keyframe_id >= *next {
            return Err(bad(format!("snapshot names keyframe {}, which was never published", kp.keyframe_id)));
        }
        valid_pose(kp.pose.as_ref()).map_err(&bad)?;
    }
    out.emit(topics::TRACKER_POSES, |header| pb::PoseSnapshot { header: Some(header), ..snap })
}

/// What a tracker of `kind` consumes (an external tracker's keyframes and
/// poses, or ingest's frames) and publishes.
pub fn ports(kind: TrackerKind) -> Ports {
    let inputs = match kind {
        TrackerKind::External => vec![topics::EXTERNAL_KEYFRAME, topics::EXTERNAL_POSES],
        _ => vec![topics::INGEST_FRAMES],
    };
    Ports {
        inputs,
        outputs: vec![topics::TRACKER_KEYFRAME, topics::TRACKER_POSES, topics::TRACKER_STATUS, topics::TRACKER_CAMERA],
    }
}

impl Stage for TrackerStage {
    fn name(&self) -> &str {
        "tracker"
    }

    fn inputs(&self) -> Vec<Topic> {
        ports(self.kind).inputs
    }

    fn outputs(&self) -> Vec<Topic> {
        ports(self.kind).outputs
    }

    fn on_message(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()> {
        if let Source::External(next) = &mut self.source {
            return forward_external(msg, next, out);
        }
        let frame: pb::RgbdFrame = newton_msgs::decode(&msg.topic.name(), &msg.payload)?;
        let cam = frame.camera.unwrap_or_default();
        let camera = Camera { width: cam.width, height: cam.height, fx: cam.fx, fy: cam.fy, cx: cam.cx, cy: cam.cy };
        let gt = frame.gt_pose.as_ref().and_then(|p| Pose::from_tum(p.to_array()));
        let tracked = match &mut self.source {
            Source::GroundTruth => {
                let gt = gt.ok_or_else(|| {
                    DataflowError::stage(
                        "tracker",
                        format!(
                            "frame {} ({}) has no valid ground-truth pose; the groundtruth tracker needs one per frame",
                            frame.frame_index, frame.source
                        ),
                    )
                })?;
                let depth = newton_msgs::codec::frame_depth(&frame);
                Some(self.tracker.track_groundtruth(gt, &camera, &depth))
            }
            Source::Trajectory(file) => {
                let stamp_ns = frame.header.as_ref().map_or(msg.stamp_ns, |h| h.stamp_ns);
                let t = stamp_ns as f64 / 1e9;
                match file.lookup(t) {
                    Some((_, pose)) => {
                        let depth = newton_msgs::codec::frame_depth(&frame);
                        Some(self.tracker.track_pose(pose, gt, &camera, &depth))
                    }
                    None => {
                        if self.skipped == 0 {
                            log::warn!(
                                "tracker: frame {} (t = {t:.6} s) has no pose in the trajectory file within max_dt; skipped for keyframing (later ones are counted, not logged)",
                                frame.frame_index
                            );
                        }
                        self.skipped += 1;
                        None
                    }
                }
            }
            Source::Rgbd(t) => {
                let depth = newton_msgs::codec::frame_depth(&frame);
                Some(t.track(&camera, &frame.rgb, &depth))
            }
            Source::Unreadable(why) => {
                return Err(DataflowError::stage("tracker", format!("stages.tracker.trajectory_path: {why}")))
            }
            Source::External(_) => return Ok(()), // handled above
        };

        if tracked.is_some() {
            self.frames += 1;
        }
        let kf = tracked.as_ref().and_then(|t| t.keyframe.as_ref());
        if let Some(kf) = kf {
            let wire_pose = pb::Pose::from_pose(&kf.pose);
            out.emit(topics::TRACKER_KEYFRAME, |header| pb::Keyframe {
                header: Some(header),
                keyframe_id: kf.id,
                frame_index: frame.frame_index,
                frame_seq: msg.seq,
                pose: Some(wire_pose),
                covisible: kf
                    .covisible
                    .iter()
                    .map(|&(keyframe_id, weight)| pb::Covisibility { keyframe_id, weight })
                    .collect(),
            })?;
            out.emit_plain(topics::TRACKER_CAMERA, &foxglove_msgs::pose_in_world(out.clock(), &wire_pose))?;
        }
        if let Some(lc) = tracked.as_ref().and_then(|t| t.loop_closure.as_ref()) {
            out.emit(topics::TRACKER_POSES, |header| pb::PoseSnapshot {
                header: Some(header),
                cause: pb::PoseUpdateCause::LoopClosure as i32,
                poses: lc
                    .poses
                    .iter()
                    .map(|(keyframe_id, p)| pb::KeyframePose {
                        keyframe_id: *keyframe_id,
                        pose: Some(pb::Pose::from_pose(p)),
                    })
                    .collect(),
            })?;
        }
        let keyframes = match &self.source {
            Source::Rgbd(t) => t.keyframes(),
            _ => self.tracker.keyframes(),
        } as u64;
        let (frames, is_keyframe) = (self.frames, kf.is_some());
        out.emit(topics::TRACKER_STATUS, |header| pb::TrackerStatus {
            header: Some(header),
            frames_tracked: frames,
            keyframes,
            frame_index: frame.frame_index,
            is_keyframe,
        })
    }

    fn finish(&mut self, _out: &mut Outbox) -> Result<()> {
        if let Source::Rgbd(t) = &self.source {
            log::info!(
                "tracker: {} frames, {} keyframes, {} loops closed, {} times back on an old keyframe instead of a new one",
                self.frames,
                t.keyframes(),
                t.loops_closed(),
                t.keyframes_reused()
            );
        }
        if self.skipped > 0 {
            log::warn!(
                "tracker: {} of {} frames had no pose in the trajectory file and were skipped",
                self.skipped,
                self.skipped + self.frames
            );
        }
        Ok(())
    }

    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<bool> {
        self.save_state(into, None)
    }

    fn snapshot_with(&self, into: &mut dyn std::io::Write, blobs: &dyn Blobs) -> Result<bool> {
        self.save_state(into, Some(blobs))
    }

    fn restore_from(&mut self, from: &mut dyn std::io::Read) -> Result<()> {
        self.restore_state(from, None)
    }

    fn restore_with(&mut self, from: &mut dyn std::io::Read, blobs: &dyn Blobs) -> Result<()> {
        self.restore_state(from, Some(blobs))
    }
}

impl TrackerStage {
    /// Its state (see [`Stage::snapshot_with`]): the rgbd kind's image
    /// pyramids into `blobs`, when given, once each.
    fn save_state(&self, into: &mut dyn std::io::Write, blobs: Option<&dyn Blobs>) -> Result<bool> {
        let t = &self.tracker;
        let saved = SavedTracker {
            frames: self.frames,
            skipped: self.skipped,
            keyframes: t
                .keyframes
                .iter()
                .map(|k| SavedKept {
                    keyframe: SavedKeyframe::from(&k.depth),
                    gt: k.gt.as_ref().map(pose_to_bits),
                    travelled: k.travelled.to_bits(),
                })
                .collect(),
            last_gt: t.last.and_then(|l| l.gt).as_ref().map(pose_to_bits),
            last_est: t.last.map(|l| pose_to_bits(&l.est)),
            travelled: t.travelled.to_bits(),
            draws: t.draws,
            last_loop: t.last_loop,
            loops: t.loops,
            rgbd: match &self.source {
                Source::Rgbd(r) => Some(r.save(blobs)?),
                _ => None,
            },
            external_next: match self.source {
                Source::External(next) => Some(next),
                _ => None,
            },
        };
        bincode::serialize_into(into, &saved)
            .map_err(|e| DataflowError::stage("tracker", format!("cannot save its state: {e}")))?;
        Ok(true)
    }

    fn restore_state(&mut self, from: &mut dyn std::io::Read, blobs: Option<&dyn Blobs>) -> Result<()> {
        let bad = |why: &str| DataflowError::stage("tracker", format!("cannot restore: {why}"));
        let saved: SavedTracker = bincode::deserialize_from(from).map_err(|e| bad(&e.to_string()))?;
        let pose =
            |b: Option<[u64; 7]>| b.map(|b| pose_from_bits(b).ok_or_else(|| bad("a pose is malformed"))).transpose();
        let mut keyframes = Vec::with_capacity(saved.keyframes.len());
        for k in saved.keyframes {
            let depth = k.keyframe.restore().ok_or_else(|| bad("a keyframe is malformed"))?;
            keyframes.push(KeptKeyframe { depth, gt: pose(k.gt)?, travelled: f64::from_bits(k.travelled) });
        }
        let last_gt = pose(saved.last_gt)?;
        let last = pose(saved.last_est)?.map(|est| LastFrame { gt: last_gt, est });
        // The kind's own part last: it is restored whole or not at all.
        match (&mut self.source, saved.rgbd, saved.external_next) {
            (Source::Rgbd(r), Some(s), None) => r.restore(s, blobs).map_err(|why| bad(&why))?,
            (Source::External(next), None, Some(n)) => *next = n,
            (Source::Rgbd(_) | Source::External(_), _, _) | (_, Some(_), _) | (_, _, Some(_)) => {
                return Err(bad(&format!("it was saved by a tracker of another kind than `{}`", self.kind.as_str())))
            }
            _ => {}
        }
        let t = &mut self.tracker;
        t.keyframes = keyframes;
        t.last = last;
        t.travelled = f64::from_bits(saved.travelled);
        t.draws = saved.draws;
        t.last_loop = saved.last_loop;
        t.loops = saved.loops;
        self.frames = saved.frames;
        self.skipped = saved.skipped;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
