//! The tracker adapter: turns `ingest/frames` into keyframes with a
//! covisibility graph (`tracker/keyframe`), per-frame status
//! (`tracker/status`), and pose snapshots after global changes
//! (`tracker/poses`). Every kind publishes the same messages, so kinds can
//! be swapped in `pipeline.toml` with nothing else changed. The algorithms
//! (each kind's, and [`PoseKeyframer`] over given poses) are plain structs;
//! [`TrackerStage`] only adapts messages to them. It knows nothing about
//! models or fields.
//!
//! Kinds (`[stages.tracker] kind`), one module each in `kinds/` (`rgbd`,
//! the default, and `external` have their own docs there):
//! - `groundtruth`: each frame's ground-truth pose, optionally with
//!   simulated drift and loop closure (below).
//! - `trajectory`: the poses another SLAM system wrote to a TUM file
//!   (`trajectory_path`), associated to frames by timestamp within `max_dt`
//!   seconds, nearest stamp (`kinds/trajectory.rs`). Frames without a pose are not
//!   tracked (not keyframe candidates, not counted in
//!   `TrackerStatus.frames_tracked`); the first is logged as a warning and
//!   the total at the end of the stream. The file's poses are used as they
//!   are: its system's own loop closures are already in them, so the drift
//!   and loop-closure keys are refused for this kind.
//!
//! Each kind reads its own keys (`config.rs`): a key only another kind
//! reads is an error that names it, its line and the kinds that read it.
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
//! (details in `drift.rs`). The random numbers are
//! `newton_rng::gaussian(seed, Purpose::Drift, [draw counter])`. Keyframes
//! carry the drifted pose.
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

mod config;
mod covisibility;
mod drift;
mod kinds;
mod posegraph;

pub use config::{GroundtruthConfig, Keyframing, LoopSearch, TrackerConfig, TrackerKind, TrajectoryConfig};
pub use kinds::rgbd::{RgbdConfig, RgbdTracker};
pub use kinds::PoseKeyframer;

use covisibility::SavedKeyframe;
use kinds::{External, FrameIn, FrameKind};
use newton_dataflow::{Blobs, Consumer, DataflowError, Envelope, Outbox, Ports, Result, Stage, StageRole, Stateful};
use newton_geom::{Camera, Pose};
use newton_msgs::{foxglove_msgs, pb, topics, Topic};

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

/// Where the stage's poses come from.
enum Source {
    /// A kind that tracks `ingest/frames`.
    Frames(Box<dyn FrameKind>),
    /// Keyframes forwarded from another process.
    External(External),
}

/// The tracker stage: `ingest/frames` in, keyframes, pose snapshots and
/// status out.
pub struct TrackerStage {
    kind: TrackerKind,
    source: Source,
    /// Frames tracked (that had a pose).
    frames: u64,
}

impl TrackerStage {
    pub fn new(cfg: &TrackerConfig) -> Self {
        let source = match kinds::frame_kind(cfg) {
            Some(kind) => Source::Frames(kind),
            None => Source::External(External::default()),
        };
        TrackerStage { kind: cfg.kind(), source, frames: 0 }
    }

    /// Loops closed so far.
    pub fn loops(&self) -> u64 {
        match &self.source {
            Source::Frames(k) => k.loops(),
            Source::External(_) => 0,
        }
    }

    /// Frames tracked and frames skipped for want of a pose.
    pub fn counts(&self) -> (u64, u64) {
        match &self.source {
            Source::Frames(k) => (self.frames, k.untracked()),
            Source::External(_) => (self.frames, 0),
        }
    }
}

/// One kept keyframe, as saved by [`Stateful::snapshot`].
#[derive(serde::Serialize, serde::Deserialize)]
pub(crate) struct SavedKept {
    pub(crate) keyframe: SavedKeyframe,
    pub(crate) gt: Option<[u64; 7]>,
    pub(crate) travelled: u64,
}

/// What the tracker stage remembers, as saved by [`Stateful::snapshot`]
/// (bincode; floating-point values as bit patterns). Every kind writes
/// its own part ([`FrameKind::save`]); the rest stays at its default, so
/// the layout is the same for every kind.
#[derive(serde::Serialize, serde::Deserialize, Default)]
pub(crate) struct SavedTracker {
    pub(crate) frames: u64,
    pub(crate) skipped: u64,
    pub(crate) keyframes: Vec<SavedKept>,
    /// The previous frame: ground truth and the (drifted) estimate.
    pub(crate) last_gt: Option<[u64; 7]>,
    pub(crate) last_est: Option<[u64; 7]>,
    pub(crate) travelled: u64,
    pub(crate) draws: u64,
    pub(crate) last_loop: Option<u64>,
    pub(crate) loops: u64,
    /// Kind `rgbd`: everything that tracker holds.
    pub(crate) rgbd: Option<kinds::rgbd::SavedRgbd>,
    /// Kind `external`: the next keyframe id it accepts.
    pub(crate) external_next: Option<u64>,
}

/// What a tracker of `kind` consumes (an external tracker's keyframes and
/// poses, or ingest's frames) and publishes.
pub fn ports(kind: TrackerKind) -> Ports {
    let inputs = match kind {
        TrackerKind::External => vec![topics::EXTERNAL_KEYFRAME.topic(), topics::EXTERNAL_POSES.topic()],
        _ => vec![topics::INGEST_FRAMES.topic()],
    };
    Ports {
        inputs,
        outputs: vec![
            topics::TRACKER_KEYFRAME.topic(),
            topics::TRACKER_POSES.topic(),
            topics::TRACKER_STATUS.topic(),
            topics::TRACKER_CAMERA.topic(),
        ],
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

    fn role(&mut self) -> StageRole<'_> {
        StageRole::Consumer(self)
    }

    fn state(&mut self) -> Option<&mut dyn Stateful> {
        Some(self)
    }
}

impl Consumer for TrackerStage {
    fn on_message(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()> {
        let kind = match &mut self.source {
            Source::External(e) => return e.forward(msg, out),
            Source::Frames(kind) => kind,
        };
        let Some(frame) = msg.read(topics::INGEST_FRAMES)? else { return Err(msg.not_an_input("tracker")) };
        let cam = frame.camera.unwrap_or_default();
        let input = FrameIn {
            frame: &frame,
            camera: Camera { width: cam.width, height: cam.height, fx: cam.fx, fy: cam.fy, cx: cam.cx, cy: cam.cy },
            gt: frame.gt_pose.as_ref().and_then(|p| Pose::from_tum(p.to_array())),
            stamp_ns: frame.header.as_ref().map_or(msg.stamp_ns, |h| h.stamp_ns),
        };
        let tracked = kind.track(&input)?;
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
        let keyframes = kind.keyframes() as u64;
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
        if let Source::Frames(kind) = &self.source {
            kind.finish(self.frames);
        }
        Ok(())
    }
}

impl Stateful for TrackerStage {
    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<()> {
        self.save_state(into, None)
    }

    fn snapshot_with(&self, into: &mut dyn std::io::Write, blobs: &dyn Blobs) -> Result<()> {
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
    /// Its state (see [`Stateful::snapshot_with`]): the rgbd kind's image
    /// pyramids into `blobs`, when given, once each.
    fn save_state(&self, into: &mut dyn std::io::Write, blobs: Option<&dyn Blobs>) -> Result<()> {
        let mut saved = SavedTracker { frames: self.frames, ..SavedTracker::default() };
        match &self.source {
            Source::Frames(kind) => kind.save(&mut saved, blobs)?,
            Source::External(e) => saved.external_next = Some(e.next),
        }
        bincode::serialize_into(into, &saved)
            .map_err(|e| DataflowError::stage("tracker", format!("cannot save its state: {e}")))
    }

    fn restore_state(&mut self, from: &mut dyn std::io::Read, blobs: Option<&dyn Blobs>) -> Result<()> {
        let bad = |why: &str| DataflowError::stage("tracker", format!("cannot restore: {why}"));
        let saved: SavedTracker = bincode::deserialize_from(from).map_err(|e| bad(&e.to_string()))?;
        // Only the rgbd and external kinds write a part of their own.
        let same_kind = match self.kind {
            TrackerKind::Rgbd => saved.rgbd.is_some() && saved.external_next.is_none(),
            TrackerKind::External => saved.rgbd.is_none() && saved.external_next.is_some(),
            TrackerKind::Groundtruth | TrackerKind::Trajectory => saved.rgbd.is_none() && saved.external_next.is_none(),
        };
        if !same_kind {
            return Err(bad(&format!("it was saved by a tracker of another kind than `{}`", self.kind.as_str())));
        }
        let frames = saved.frames;
        match &mut self.source {
            Source::Frames(kind) => kind.restore(saved, blobs).map_err(|why| bad(&why))?,
            Source::External(e) => e.next = saved.external_next.unwrap_or_default(),
        }
        self.frames = frames;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
