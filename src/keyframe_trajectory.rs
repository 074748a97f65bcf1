//! After a run: the keyframe trajectory in TUM format beside the recording
//! (`keyframes.tum`, with the tracker's final poses, i.e. after every
//! `tracker/poses` correction), and the ground truth of the same keyframes
//! (`keyframes_groundtruth.tum`) when the input had it, so evo, the TUM
//! tools or `newton eval-trajectory` can compare them.

use anyhow::{Context, Result};
use newton_dataflow::replay::LoadedRecording;
use newton_geom::trajectory::{write_tum, Trajectory};
use newton_geom::Pose;
use newton_msgs::{pb, topics};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const ESTIMATE_FILE: &str = "keyframes.tum";
pub const GROUND_TRUTH_FILE: &str = "keyframes_groundtruth.tum";

/// Writes the files into `dir`; returns the paths written.
pub fn write(rec: &LoadedRecording, dir: &Path) -> Result<Vec<PathBuf>> {
    let Some(kfs) = rec.topics.get(&topics::TRACKER_KEYFRAME) else { return Ok(vec![]) };
    let frames = rec.topics.get(&topics::INGEST_FRAMES);
    let mut est: BTreeMap<u64, (f64, Pose)> = BTreeMap::new();
    let mut gt = Vec::new();
    for m in kfs {
        let kf: pb::Keyframe = newton_msgs::decode(&m.topic.name(), &m.payload)?;
        let t = m.stamp_ns as f64 * 1e-9;
        let Some(pose) = kf.pose.and_then(|p| Pose::from_tum(p.to_array())) else { continue };
        est.insert(kf.keyframe_id, (t, pose));
        let frame = frames.and_then(|f| f.iter().find(|e| e.seq == kf.frame_seq));
        if let Some(f) = frame {
            let f: pb::RgbdFrame = newton_msgs::decode(&f.topic.name(), &f.payload)?;
            if let Some(p) = f.gt_pose.and_then(|p| Pose::from_tum(p.to_array())) {
                gt.push((t, p));
            }
        }
    }
    apply_last_correction(rec, &mut est, |e| &mut e.1)?;
    let mut written = Vec::new();
    if !est.is_empty() {
        let path = dir.join(ESTIMATE_FILE);
        write_tum(&path, &Trajectory::new(est.into_values().collect())?)
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    if !gt.is_empty() {
        let path = dir.join(GROUND_TRUTH_FILE);
        write_tum(&path, &Trajectory::new(gt)?).with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

/// Replaces the poses of `keyframes` (by keyframe id) with the latest
/// `tracker/poses` snapshot's, which holds every keyframe's corrected pose.
pub fn apply_last_correction<T>(
    rec: &LoadedRecording,
    keyframes: &mut BTreeMap<u64, T>,
    pose_of: impl Fn(&mut T) -> &mut Pose,
) -> Result<()> {
    if let Some(last) = rec.topics.get(&topics::TRACKER_POSES).and_then(|v| v.last()) {
        let snap: pb::PoseSnapshot = newton_msgs::decode(&last.topic.name(), &last.payload)?;
        for kp in snap.poses {
            if let (Some(k), Some(p)) =
                (keyframes.get_mut(&kp.keyframe_id), kp.pose.and_then(|p| Pose::from_tum(p.to_array())))
            {
                *pose_of(k) = p;
            }
        }
    }
    Ok(())
}
