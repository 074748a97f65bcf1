//! The built-in RGB-D tracker on the generated room loop: it tracks from
//! images alone, detects and verifies the loop, and the loop closure lowers
//! the trajectory error.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use newton_geom::trajectory::{ate, read_tum, Trajectory};
use newton_geom::Pose;
use newton_msgs::{pb, topics};

#[test]
fn rgbd_tracker_closes_the_room_loop_and_lowers_the_error() {
    let tmp = tempfile::tempdir().unwrap();
    run_default(tmp.path(), &["stages.tracker.kind=rgbd", "stages.tracker.loop_closure=true"]);
    let rec = LoadedRecording::load(&tmp.path().join("run.mcap")).unwrap();
    let snapshots = &rec.topics[&topics::TRACKER_POSES];
    assert!(!snapshots.is_empty(), "no loop closure");
    let snap: pb::PoseSnapshot = newton_msgs::decode("tracker/poses", &snapshots[0].payload).unwrap();
    assert_eq!(snap.cause, pb::PoseUpdateCause::LoopClosure as i32);

    // The keyframe poses as published (before any correction) and as finally corrected.
    let published: Vec<(f64, Pose)> = rec.topics[&topics::TRACKER_KEYFRAME]
        .iter()
        .map(|m| {
            let k: pb::Keyframe = newton_msgs::decode("tracker/keyframe", &m.payload).unwrap();
            (m.stamp_ns as f64 * 1e-9, Pose::from_tum(k.pose.unwrap().to_array()).unwrap())
        })
        .collect();
    let gt = read_tum(&tmp.path().join("keyframes_groundtruth.tum")).unwrap();
    let before = ate(&gt, &Trajectory::new(published).unwrap(), 0.02).unwrap();
    let after = ate(&gt, &read_tum(&tmp.path().join("keyframes.tum")).unwrap(), 0.02).unwrap();
    eprintln!(
        "rgbd tracker on the room loop: ATE {:.4} m before loop closure, {:.4} m after ({} keyframes)",
        before.rmse, after.rmse, after.pairs
    );
    assert!(after.rmse < before.rmse, "loop closure did not lower the error: {} -> {}", before.rmse, after.rmse);
    assert!(after.rmse < 0.02, "ATE {} m on the room loop", after.rmse);

    let o = run_ok(&["replay", tmp.path().join("run.mcap").to_str().unwrap(), "--stage", "tracker", "--check"]);
    let line = stdout(&o);
    let (n, m) = line.trim().trim_end_matches(" identical").split_once('/').unwrap();
    assert_eq!(n, m);
}
