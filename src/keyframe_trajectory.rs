//! After a run: the keyframe trajectory in TUM format beside the recording
//! (`keyframes.tum`, with the tracker's final poses, i.e. after every
//! `tracker/poses` correction), and the ground truth of the same keyframes
//! (`keyframes_groundtruth.tum`) when the input had it, so evo, the TUM
//! tools or `newton eval-trajectory` can compare them. Also each loop
//! closure's keyframe poses just before and just after it, for the report.

use anyhow::{Context, Result};
use newton_dataflow::replay::LoadedRecording;
use newton_geom::trajectory::{ate, write_tum, AteResult, Trajectory};
use newton_geom::Pose;
use newton_msgs::{pb, topics};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const ESTIMATE_FILE: &str = "keyframes.tum";
pub const GROUND_TRUTH_FILE: &str = "keyframes_groundtruth.tum";

/// A keyframe as the tracker published it, with the input's ground truth.
struct PublishedKeyframe {
    stamp_ns: u64,
    pose: Pose,
    truth: Option<Pose>,
}

/// The keyframes in the order published, by id.
fn published_keyframes(rec: &LoadedRecording) -> Result<BTreeMap<u64, PublishedKeyframe>> {
    let mut out = BTreeMap::new();
    let Some(kfs) = rec.topics.get(&topics::TRACKER_KEYFRAME) else { return Ok(out) };
    let frames = rec.topics.get(&topics::INGEST_FRAMES);
    for m in kfs {
        let kf: pb::Keyframe = topics::TRACKER_KEYFRAME.decode(m.topic, &m.payload)?;
        let Some(pose) = kf.pose.and_then(|p| Pose::from_tum(p.to_array())) else { continue };
        let mut truth = None;
        if let Some(f) = frames.and_then(|f| f.iter().find(|e| e.seq == kf.frame_seq)) {
            // The report keeps a keyframe's frame without its pixels.
            let f = crate::report::frame_of(f)
                .with_context(|| format!("ingest/frames seq {}: not a frame message", kf.frame_seq))?;
            truth = f.gt_pose.and_then(|p| Pose::from_tum(p.to_array()));
        }
        out.insert(kf.keyframe_id, PublishedKeyframe { stamp_ns: m.stamp_ns, pose, truth });
    }
    Ok(out)
}

fn secs(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Each keyframe's (time, pose) after the last `tracker/poses` correction.
fn final_poses(
    rec: &LoadedRecording,
    published: &BTreeMap<u64, PublishedKeyframe>,
) -> Result<BTreeMap<u64, (f64, Pose)>> {
    let mut est = published.iter().map(|(&id, k)| (id, (secs(k.stamp_ns), k.pose))).collect();
    apply_last_correction(rec, &mut est, |e| &mut e.1)?;
    Ok(est)
}

/// Writes the files into `dir`; returns the paths written.
pub fn write(rec: &LoadedRecording, dir: &Path) -> Result<Vec<PathBuf>> {
    let published = published_keyframes(rec)?;
    let gt: Vec<(f64, Pose)> = published.values().filter_map(|k| Some((secs(k.stamp_ns), k.truth?))).collect();
    let est = final_poses(rec, &published)?;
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

/// The keyframes' final poses against their ground truth (Horn alignment):
/// its `alignment` takes the map's frame into the ground truth's. None
/// when the input had no ground truth.
pub fn against_truth(rec: &LoadedRecording) -> Result<Option<AteResult>> {
    let published = published_keyframes(rec)?;
    let est = final_poses(rec, &published)?;
    let pairs: Vec<((f64, Pose), (f64, Pose))> =
        est.iter().filter_map(|(id, e)| Some(((e.0, published.get(id)?.truth?), *e))).collect();
    if pairs.is_empty() {
        return Ok(None);
    }
    let (gt, est): (Vec<_>, Vec<_>) = pairs.into_iter().unzip();
    Ok(Some(ate(&Trajectory::new(gt)?, &Trajectory::new(est)?, 1e-6)?))
}

/// One keyframe of a loop closure: its pose just before the closure (as
/// published, or as an earlier correction left it) and after.
pub struct ClosedKeyframe {
    pub stamp_s: f64,
    pub before: Pose,
    pub after: Pose,
    pub truth: Option<Pose>,
}

/// A `tracker/poses` snapshot caused by a loop closure, seen against the
/// poses it replaced.
pub struct LoopClosure {
    pub stamp_ns: u64,
    /// Every keyframe published by then that the snapshot holds.
    pub keyframes: Vec<ClosedKeyframe>,
}

impl LoopClosure {
    /// The largest change of a keyframe's position (m) and orientation (deg).
    pub fn largest_change(&self) -> (f64, f64) {
        self.keyframes.iter().fold((0.0, 0.0), |(t, r), k| {
            let dt = (k.after.translation - k.before.translation).length();
            let dr = k.after.rotation.angle_between(k.before.rotation).to_degrees();
            (f64::max(t, dt), f64::max(r, dr))
        })
    }

    /// ATE (Horn alignment) of these keyframes before and after the
    /// closure, over those with ground truth; None without it.
    pub fn ate(&self) -> Option<(AteResult, AteResult)> {
        let with_truth: Vec<&ClosedKeyframe> = self.keyframes.iter().filter(|k| k.truth.is_some()).collect();
        let trajectory = |pose: &dyn Fn(&ClosedKeyframe) -> Option<Pose>| {
            Trajectory::new(with_truth.iter().filter_map(|k| Some((k.stamp_s, pose(k)?))).collect()).ok()
        };
        let truth = trajectory(&|k| k.truth)?;
        let before = ate(&truth, &trajectory(&|k| Some(k.before))?, 1e-6).ok()?;
        let after = ate(&truth, &trajectory(&|k| Some(k.after))?, 1e-6).ok()?;
        Some((before, after))
    }
}

/// The tracker's loop closures in order. Snapshots and keyframes are taken
/// in stamp order, a keyframe before a snapshot of the same stamp (the
/// keyframe that closed the loop is in its snapshot).
pub fn loop_closures(rec: &LoadedRecording) -> Result<Vec<LoopClosure>> {
    let published = published_keyframes(rec)?;
    let mut order: Vec<(u64, u64)> = published.iter().map(|(&id, k)| (k.stamp_ns, id)).collect();
    order.sort_unstable();
    let mut next = order.into_iter().peekable();
    let mut current: BTreeMap<u64, Pose> = BTreeMap::new();
    let mut closures = Vec::new();
    for m in rec.topics.get(&topics::TRACKER_POSES).map(Vec::as_slice).unwrap_or(&[]) {
        while let Some((_, id)) = next.next_if(|&(stamp, _)| stamp <= m.stamp_ns) {
            if let Some(k) = published.get(&id) {
                current.insert(id, k.pose);
            }
        }
        let snap: pb::PoseSnapshot = topics::TRACKER_POSES.decode(m.topic, &m.payload)?;
        let mut keyframes = Vec::new();
        for kp in &snap.poses {
            let (Some(k), Some(before), Some(after)) = (
                published.get(&kp.keyframe_id),
                current.get(&kp.keyframe_id).copied(),
                kp.pose.as_ref().and_then(|p| Pose::from_tum(p.to_array())),
            ) else {
                continue;
            };
            keyframes.push(ClosedKeyframe { stamp_s: secs(k.stamp_ns), before, after, truth: k.truth });
            current.insert(kp.keyframe_id, after);
        }
        if snap.cause == pb::PoseUpdateCause::LoopClosure as i32 {
            closures.push(LoopClosure { stamp_ns: m.stamp_ns, keyframes });
        }
    }
    Ok(closures)
}

/// Replaces the poses of `keyframes` (by keyframe id) with the latest
/// `tracker/poses` snapshot's, which holds every keyframe's corrected pose.
pub fn apply_last_correction<T>(
    rec: &LoadedRecording,
    keyframes: &mut BTreeMap<u64, T>,
    pose_of: impl Fn(&mut T) -> &mut Pose,
) -> Result<()> {
    if let Some(last) = rec.topics.get(&topics::TRACKER_POSES).and_then(|v| v.last()) {
        let snap: pb::PoseSnapshot = topics::TRACKER_POSES.decode(last.topic, &last.payload)?;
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
