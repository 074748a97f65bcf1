//! The `trajectory` kind's source: poses of another SLAM system from a TUM
//! file (`timestamp tx ty tz qx qy qz qw`, world_from_camera, as ORB-SLAM3
//! writes CameraTrajectory.txt and KeyFrameTrajectory.txt), looked up by
//! frame timestamp.
//!
//! Association: a frame at `t` seconds (its `stamp_ns` / 1e9) takes the
//! pose with the nearest timestamp if `|t - t_pose| <= max_dt` (ties: the
//! earlier pose); otherwise it has no pose. The lookup is causal (it does
//! not wait for later frames), so two frames may share a pose when the file
//! is sparser than `max_dt`; a file that only holds keyframes
//! (KeyFrameTrajectory.txt) leaves most frames without a pose, and every
//! frame that has one is a keyframe candidate.

use super::{FrameIn, FrameKind, PoseKeyframer};
use crate::{SavedTracker, Tracked, TrajectoryConfig};
use newton_dataflow::{Blobs, Result};
use newton_geom::trajectory::{read_tum_with_repeats, Trajectory};
use newton_geom::Pose;
use std::path::Path;

/// Poses sorted by timestamp (seconds), and the association tolerance.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseFile {
    poses: Vec<(f64, Pose)>,
    max_dt: f64,
}

impl PoseFile {
    /// Reads a TUM file; the error says which file and line is wrong.
    pub fn load(path: &Path, max_dt: f64) -> Result<PoseFile, String> {
        let (t, repeats) = read_tum_with_repeats(path).map_err(|e| error_chain(&e))?;
        for r in &repeats {
            log::warn!(
                "tracker: {}:{}: timestamp {} repeats; line {}'s pose is used",
                path.display(),
                r.dropped_line,
                r.timestamp,
                r.kept_line
            );
        }
        Ok(PoseFile::new(t, max_dt))
    }

    pub fn new(trajectory: Trajectory, max_dt: f64) -> PoseFile {
        PoseFile { poses: trajectory.into_poses(), max_dt }
    }

    /// The pose associated with a frame at `t` seconds, with its timestamp.
    pub fn lookup(&self, t: f64) -> Option<(f64, Pose)> {
        let i = self.poses.partition_point(|(s, _)| *s < t);
        let before = i.checked_sub(1).and_then(|k| self.poses.get(k));
        let after = self.poses.get(i);
        let best = match (before, after) {
            (Some(b), Some(a)) => {
                if (t - b.0).abs() <= (a.0 - t).abs() {
                    b
                } else {
                    a
                }
            }
            (Some(b), None) => b,
            (None, Some(a)) => a,
            (None, None) => return None,
        };
        ((t - best.0).abs() <= self.max_dt).then_some(*best)
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// Kind `trajectory`: the file's poses through the same keyframer as the
/// ground truth's, with drift and loop search off.
pub(crate) struct FollowTrajectory {
    file: PoseFile,
    tracker: PoseKeyframer,
    /// Frames without a pose in the file.
    skipped: u64,
}

impl FollowTrajectory {
    pub(crate) fn new(cfg: &TrajectoryConfig) -> Self {
        FollowTrajectory {
            file: cfg.poses.clone(),
            tracker: PoseKeyframer::following(cfg.keyframing.clone()),
            skipped: 0,
        }
    }
}

impl FrameKind for FollowTrajectory {
    fn track(&mut self, frame: &FrameIn) -> Result<Option<Tracked>> {
        let t = frame.stamp_ns as f64 / 1e9;
        let Some((_, pose)) = self.file.lookup(t) else {
            if self.skipped == 0 {
                log::warn!(
                    "tracker: frame {} (t = {t:.6} s) has no pose in the trajectory file within max_dt; skipped for keyframing (later ones are counted, not logged)",
                    frame.frame.frame_index
                );
            }
            self.skipped += 1;
            return Ok(None);
        };
        Ok(Some(self.tracker.track_pose(pose, frame.gt, &frame.camera, &frame.depth())))
    }

    fn keyframes(&self) -> usize {
        self.tracker.keyframes()
    }

    fn loops(&self) -> u64 {
        self.tracker.loops()
    }

    fn untracked(&self) -> u64 {
        self.skipped
    }

    fn finish(&self, frames: u64) {
        if self.skipped > 0 {
            log::warn!(
                "tracker: {} of {} frames had no pose in the trajectory file and were skipped",
                self.skipped,
                self.skipped + frames
            );
        }
    }

    fn save(&self, saved: &mut SavedTracker, _blobs: Option<&dyn Blobs>) -> Result<()> {
        self.tracker.save_state(saved);
        saved.skipped = self.skipped;
        Ok(())
    }

    fn restore(&mut self, saved: SavedTracker, _blobs: Option<&dyn Blobs>) -> std::result::Result<(), String> {
        let skipped = saved.skipped;
        self.tracker.restore_state(saved)?;
        self.skipped = skipped;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DQuat, DVec3};

    #[test]
    fn nearest_within_tolerance() {
        let at = |x: f64| Pose::new(DQuat::IDENTITY, DVec3::new(x, 0.0, 0.0));
        let f = PoseFile::new(Trajectory::new(vec![(1.0, at(1.0)), (1.1, at(2.0)), (2.0, at(3.0))]).unwrap(), 0.02);
        assert_eq!(f.lookup(1.0).map(|p| p.0), Some(1.0));
        assert_eq!(f.lookup(1.015).map(|p| p.0), Some(1.0));
        assert_eq!(f.lookup(1.09).map(|p| p.0), Some(1.1));
        assert_eq!(f.lookup(1.05), None);
        assert_eq!(f.lookup(0.5), None);
        assert_eq!(f.lookup(2.019).map(|p| p.1), Some(at(3.0)));
        assert_eq!(f.lookup(2.03), None);
    }
}
