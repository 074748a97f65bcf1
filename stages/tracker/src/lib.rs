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

mod config;
mod covisibility;
mod drift;
mod posegraph;
mod rgbd;
mod rgbd_odometry;
mod trajectory;

pub use config::{GroundtruthConfig, Keyframing, LoopSearch, TrackerConfig, TrackerKind, TrajectoryConfig};
pub use rgbd::{RgbdConfig, RgbdTracker};

use covisibility::{pose_from_bits, pose_to_bits, DepthKeyframe, SavedKeyframe};
use drift::{DriftModel, DRAWS_PER_STEP};
use newton_dataflow::{Blobs, DataflowError, Envelope, Outbox, Ports, Result, Stage};
use newton_geom::{Camera, Pose};
use newton_msgs::{foxglove_msgs, pb, topics, Topic};
use posegraph::{close_loop, EdgeVariance};
use trajectory::PoseFile;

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
    keyframing: Keyframing,
    /// Kind `groundtruth`: the simulated drift and its seed...
    drift: DriftModel,
    seed: u64,
    /// ...and the simulated loop closure, when on.
    loop_search: Option<LoopSearch>,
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
    /// Kind `groundtruth`: ground-truth poses, drifted and with simulated
    /// loop closure as `cfg` says.
    pub fn groundtruth(cfg: &GroundtruthConfig) -> Self {
        Tracker {
            drift: cfg.drift(),
            seed: cfg.seed,
            loop_search: cfg.loops,
            ..Tracker::following(cfg.keyframing.clone())
        }
    }

    /// Poses another system estimated (kind `trajectory`), used as they are.
    pub fn following(keyframing: Keyframing) -> Self {
        Tracker {
            keyframing,
            drift: DriftModel { translation: 0.0, rotation: 0.0 },
            seed: 0,
            loop_search: None,
            keyframes: Vec::new(),
            last: None,
            travelled: 0.0,
            draws: 0,
            last_loop: None,
            loops: 0,
        }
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
                    let noise = self.drift.perturbation(self.seed, self.draws, distance);
                    self.draws += DRAWS_PER_STEP;
                    last.est.compose(&step).compose(&noise)
                } else {
                    gt
                }
            }
        };
        let closes = self.loop_search.is_some();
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
            if dt < self.keyframing.translation && dr.to_degrees() < self.keyframing.rotation_deg {
                return Tracked { pose: est, keyframe: None, loop_closure: None };
            }
        }
        let id = self.keyframes.len() as u64;
        let kf = DepthKeyframe::new(id, est, *camera, depth, self.keyframing.covisibility_stride);
        let mut covisible: Vec<(u64, f64)> = self
            .keyframes
            .iter()
            .map(|old| (old.depth.id, kf.overlap_with(&old.depth, self.keyframing.depth_tolerance)))
            .filter(|&(_, w)| w >= self.keyframing.covisibility_min && w > 0.0)
            .collect();
        covisible.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        self.keyframes.push(KeptKeyframe { depth: kf, gt, travelled: self.travelled });
        let loop_closure = if closes { self.close_loop_at(id as usize) } else { None };
        Tracked { pose: est, keyframe: Some(NewKeyframe { id, pose: est, covisible }), loop_closure }
    }

    /// The old keyframe the camera returned to at keyframe `k`, if any:
    /// (index, ground-truth distance).
    fn loop_candidate(&self, k: usize) -> Option<(usize, f64)> {
        let search = self.loop_search?;
        let gap = usize::try_from(search.min_gap).unwrap_or(usize::MAX);
        if let Some(l) = self.last_loop {
            if (k as u64) < l.saturating_add(search.min_gap) {
                return None;
            }
        }
        let here = self.keyframes.get(k)?.gt?.translation;
        let newest_old = k.checked_sub(gap)?;
        let mut best: Option<(usize, f64)> = None;
        for (j, old) in self.keyframes.iter().enumerate().take(newest_old + 1) {
            let Some(g) = old.gt else { continue };
            let d = (g.translation - here).length();
            if d <= search.radius && best.is_none_or(|(_, bd)| d < bd) {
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
    pub fn new(cfg: &TrackerConfig) -> Self {
        let (source, tracker) = match cfg {
            TrackerConfig::Groundtruth(g) => (Source::GroundTruth, Tracker::groundtruth(g)),
            TrackerConfig::Trajectory(t) => {
                (Source::Trajectory(t.poses.clone()), Tracker::following(t.keyframing.clone()))
            }
            TrackerConfig::Rgbd(r) => {
                (Source::Rgbd(Box::new(rgbd::RgbdTracker::new(r.clone()))), Tracker::following(Keyframing::default()))
            }
            TrackerConfig::External => (Source::External(0), Tracker::following(Keyframing::default())),
        };
        TrackerStage { tracker, kind: cfg.kind(), source, frames: 0, skipped: 0 }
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
