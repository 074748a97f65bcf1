//! The tracker adapter: turns `ingest/frames` into keyframes with a
//! covisibility graph (`tracker/keyframe`), per-frame status, and pose
//! snapshots after global changes (`tracker/poses`).
//!
//! This first kind, `groundtruth`, takes each frame's ground-truth pose,
//! selects keyframes by translation/rotation thresholds, and weighs
//! covisibility by depth reprojection overlap ([`covisibility`]). The
//! algorithm ([`GroundTruthTracker`]) is a plain struct; [`TrackerStage`]
//! only adapts messages to it. It knows nothing about models or fields.

pub mod covisibility;

use covisibility::{DepthKeyframe, SavedKeyframe};
use newton_dataflow::{DataflowError, Envelope, Outbox, Result, Stage};
use newton_geom::{Camera, Pose};
use newton_msgs::{foxglove_msgs, pb, topics, Topic};
use serde::Deserialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackerKind {
    /// Poses from the data set's ground truth.
    Groundtruth,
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

impl TrackerConfig {
    /// Checks values; the error names the key.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |k: &str, why: &str| Err((format!("stages.tracker.{k}"), why.to_string()));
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
        Ok(())
    }
}

/// A keyframe decision for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct NewKeyframe {
    pub id: u64,
    pub pose: Pose,
    /// (keyframe id, overlap weight), strongest first.
    pub covisible: Vec<(u64, f64)>,
}

/// Ground-truth tracking: keyframes by motion thresholds, covisibility by
/// depth overlap.
pub struct GroundTruthTracker {
    cfg: TrackerConfig,
    keyframes: Vec<DepthKeyframe>,
    last_pose: Option<Pose>,
}

impl GroundTruthTracker {
    pub fn new(cfg: TrackerConfig) -> Self {
        GroundTruthTracker { cfg, keyframes: Vec::new(), last_pose: None }
    }

    pub fn keyframes(&self) -> usize {
        self.keyframes.len()
    }

    /// Tracks one frame; returns the keyframe it became, if it did.
    pub fn track(&mut self, pose: Pose, camera: &Camera, depth: &[f32]) -> Option<NewKeyframe> {
        if let Some(last) = self.last_pose {
            let (dt, dr) = last.distance_to(&pose);
            if dt < self.cfg.keyframe_translation && dr.to_degrees() < self.cfg.keyframe_rotation_deg {
                return None;
            }
        }
        let id = self.keyframes.len() as u64;
        let kf = DepthKeyframe::new(id, pose, *camera, depth, self.cfg.covisibility_stride);
        let mut covisible: Vec<(u64, f64)> = self
            .keyframes
            .iter()
            .map(|old| (old.id, kf.overlap_with(old, self.cfg.depth_tolerance)))
            .filter(|&(_, w)| w >= self.cfg.covisibility_min && w > 0.0)
            .collect();
        covisible.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        self.keyframes.push(kf);
        self.last_pose = Some(pose);
        Some(NewKeyframe { id, pose, covisible })
    }
}

/// The tracker stage: `ingest/frames` in, keyframes and status out.
pub struct TrackerStage {
    tracker: GroundTruthTracker,
    frames: u64,
}

impl TrackerStage {
    pub fn new(cfg: &TrackerConfig) -> Self {
        TrackerStage { tracker: GroundTruthTracker::new(cfg.clone()), frames: 0 }
    }
}

/// What the tracker stage remembers, as saved by [`Stage::snapshot`].
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedTracker {
    frames: u64,
    last_pose: Option<[f64; 7]>,
    keyframes: Vec<SavedKeyframe>,
}

impl Stage for TrackerStage {
    fn name(&self) -> &str {
        "tracker"
    }

    fn inputs(&self) -> Vec<Topic> {
        vec![topics::INGEST_FRAMES]
    }

    fn outputs(&self) -> Vec<Topic> {
        vec![topics::TRACKER_KEYFRAME, topics::TRACKER_POSES, topics::TRACKER_STATUS, topics::TRACKER_CAMERA]
    }

    fn on_message(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()> {
        let frame: pb::RgbdFrame = newton_msgs::decode(&msg.topic.name(), &msg.payload)?;
        let cam = frame.camera.unwrap_or_default();
        let camera = Camera { width: cam.width, height: cam.height, fx: cam.fx, fy: cam.fy, cx: cam.cx, cy: cam.cy };
        let pose = frame.gt_pose.as_ref().and_then(|p| Pose::from_tum(p.to_array())).ok_or_else(|| {
            DataflowError::stage(
                "tracker",
                format!("frame {} ({}) has no valid ground-truth pose; the groundtruth tracker needs one per frame", frame.frame_index, frame.source),
            )
        })?;
        let depth = newton_msgs::codec::depth_from_bytes(&frame.depth);
        self.frames += 1;
        let kf = self.tracker.track(pose, &camera, &depth);
        if let Some(kf) = &kf {
            let wire_pose = pb::Pose::from_array(kf.pose.to_tum());
            out.emit(topics::TRACKER_KEYFRAME, |header| pb::Keyframe {
                header: Some(header),
                keyframe_id: kf.id,
                frame_index: frame.frame_index,
                frame_seq: msg.seq,
                pose: Some(wire_pose),
                covisible: kf.covisible.iter().map(|&(keyframe_id, weight)| pb::Covisibility { keyframe_id, weight }).collect(),
            })?;
            out.emit_plain(topics::TRACKER_CAMERA, &foxglove_msgs::pose_in_world(out.clock(), &wire_pose))?;
        }
        let (frames, keyframes) = (self.frames, self.tracker.keyframes() as u64);
        out.emit(topics::TRACKER_STATUS, |header| pb::TrackerStatus {
            header: Some(header),
            frames_tracked: frames,
            keyframes,
            frame_index: frame.frame_index,
            is_keyframe: kf.is_some(),
        })
    }

    fn snapshot(&self) -> Option<Vec<u8>> {
        let t = &self.tracker;
        let saved = SavedTracker {
            frames: self.frames,
            last_pose: t.last_pose.map(|p| p.to_tum()),
            keyframes: t.keyframes.iter().map(SavedKeyframe::from).collect(),
        };
        serde_json::to_vec(&saved).ok()
    }

    fn restore(&mut self, state: &[u8]) -> Result<()> {
        let bad = |why: String| DataflowError::stage("tracker", format!("cannot restore: {why}"));
        let saved: SavedTracker = serde_json::from_slice(state).map_err(|e| bad(e.to_string()))?;
        let keyframes = saved.keyframes.into_iter().map(|k| k.restore()).collect::<Option<Vec<_>>>().ok_or_else(|| bad("a keyframe is malformed".into()))?;
        self.frames = saved.frames;
        self.tracker.keyframes = keyframes;
        self.tracker.last_pose = saved.last_pose.and_then(Pose::from_tum);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DQuat, DVec3};

    fn cfg() -> TrackerConfig {
        TrackerConfig {
            kind: TrackerKind::Groundtruth,
            keyframe_translation: 0.1,
            keyframe_rotation_deg: 10.0,
            covisibility_min: 0.05,
            covisibility_stride: 4,
            depth_tolerance: 0.1,
        }
    }

    fn wall_depth(cam: &Camera, z: f32) -> Vec<f32> {
        vec![z; (cam.width * cam.height) as usize]
    }

    #[test]
    fn keyframes_follow_motion_thresholds_and_overlap_falls_with_distance() {
        let cam = Camera { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
        let depth = wall_depth(&cam, 2.0);
        let mut t = GroundTruthTracker::new(cfg());
        let at = |x: f64| Pose::new(DQuat::IDENTITY, DVec3::new(x, 0.0, 0.0));
        assert_eq!(t.track(at(0.0), &cam, &depth).map(|k| k.id), Some(0));
        assert!(t.track(at(0.05), &cam, &depth).is_none(), "5 cm is under the threshold");
        let k1 = t.track(at(0.5), &cam, &depth).unwrap();
        assert_eq!(k1.covisible.len(), 1);
        // Camera moved 0.5 m sideways in front of a wall 2 m away with a
        // 2*2*31.5/50 = 2.52 m wide view: about 80% overlap.
        let w = k1.covisible[0].1;
        assert!((w - 0.8).abs() < 0.05, "overlap {w}");
        let k2 = t.track(at(5.0), &cam, &depth).unwrap();
        assert!(k2.covisible.is_empty(), "5 m away sees nothing in common");
        let turned = Pose::new(DQuat::from_rotation_y(15f64.to_radians()), DVec3::new(5.0, 0.0, 0.0));
        assert!(t.track(turned, &cam, &depth).is_some(), "15 degrees of rotation make a keyframe");
    }

    #[test]
    fn snapshot_and_restore_continue_identically() {
        let cam = pb::Camera { width: 32, height: 24, fx: 25.0, fy: 25.0, cx: 15.5, cy: 11.5 };
        let frame = |i: u64| {
            let msg = pb::RgbdFrame {
                header: Some(pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, seq: i, stamp_ns: i, ..Default::default() }),
                frame_index: i,
                camera: Some(cam),
                rgb: vec![0; 32 * 24 * 3],
                depth: newton_msgs::codec::depth_to_bytes(&vec![2.0; 32 * 24]),
                gt_pose: Some(pb::Pose { tx: i as f64 * 0.15, qw: 1.0, ..Default::default() }),
                source: String::new(),
            };
            Envelope { topic: topics::INGEST_FRAMES, seq: i, stamp_ns: i, payload: newton_msgs::encode(&msg).into() }
        };
        let inputs: Vec<Envelope> = (0..8).map(frame).collect();
        let run = |stage: &mut TrackerStage, msgs: &[Envelope], out: &mut Outbox| {
            for m in msgs {
                out.consume(m);
                stage.on_message(m, out).unwrap();
            }
        };
        let mut whole = TrackerStage::new(&cfg());
        let mut out = Outbox::new("tracker", whole.outputs());
        run(&mut whole, &inputs, &mut out);
        let expected: Vec<_> = out.take().into_iter().map(|e| e.payload).collect();
        let mut first = TrackerStage::new(&cfg());
        let mut out = Outbox::new("tracker", first.outputs());
        run(&mut first, &inputs[..3], &mut out);
        let mut second = TrackerStage::new(&cfg());
        second.restore(&first.snapshot().unwrap()).unwrap();
        run(&mut second, &inputs[3..], &mut out);
        let got: Vec<_> = out.take().into_iter().map(|e| e.payload).collect();
        assert_eq!(got, expected);
    }

    #[test]
    fn config_errors_name_the_key() {
        let mut c = cfg();
        c.covisibility_min = 2.0;
        assert_eq!(c.validate().unwrap_err().0, "stages.tracker.covisibility_min");
    }
}
