//! The built-in RGB-D tracker, the default pipeline's, on the generated
//! room loop: it tracks from images alone, detects and verifies the loop,
//! the loop closure lowers the trajectory error, and the report says by
//! how much.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use newton_geom::trajectory::{ate, read_tum, Trajectory};
use newton_geom::Pose;
use newton_msgs::{pb, topics};

#[test]
fn the_default_rgbd_tracker_closes_the_room_loop_and_lowers_the_error() {
    let tmp = tempfile::tempdir().unwrap();
    run_default(tmp.path(), &[]);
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
    let before = ate(&gt, &Trajectory::new(published.clone()).unwrap(), 0.02).unwrap();
    let after = ate(&gt, &read_tum(&tmp.path().join("keyframes.tum")).unwrap(), 0.02).unwrap();
    eprintln!(
        "rgbd tracker on the room loop: ATE {:.4} m before loop closure, {:.4} m after ({} keyframes)",
        before.rmse, after.rmse, after.pairs
    );
    assert!(after.rmse < before.rmse, "loop closure did not lower the error: {} -> {}", before.rmse, after.rmse);
    assert!(after.rmse < 0.02, "ATE {} m on the room loop", after.rmse);

    // The report's row for the closure: the keyframes published by then,
    // before and after it.
    let n = snap.poses.len();
    let corrected: Vec<(f64, Pose)> = snap
        .poses
        .iter()
        .zip(&published)
        .map(|(kp, (t, _))| (*t, Pose::from_tum(kp.pose.unwrap().to_array()).unwrap()))
        .collect();
    let at_closure = (
        ate(&gt, &Trajectory::new(published[..n].to_vec()).unwrap(), 0.02).unwrap().rmse,
        ate(&gt, &Trajectory::new(corrected).unwrap(), 0.02).unwrap().rmse,
    );
    let html = std::fs::read_to_string(tmp.path().join("report.html")).unwrap();
    let section = html.split("<h2>Loop closures</h2>").nth(1).expect("the report has a loop closures section");
    let row = section.split("<tr><td>").nth(1).and_then(|r| r.split("</td></tr>").next()).expect("a row per closure");
    let cells: Vec<&str> = row.split("</td><td>").collect();
    let mm = |i: usize| cells[i].parse::<f64>().unwrap_or_else(|_| panic!("cell {i} of {row}"));
    assert_eq!(cells[1], n.to_string(), "{row}");
    assert!(
        (mm(4) - at_closure.0 * 1e3).abs() < 0.11 && (mm(5) - at_closure.1 * 1e3).abs() < 0.11,
        "{row} {at_closure:?}"
    );
    assert!(mm(5) < mm(4), "the report shows the error falling: {row}");
    let db = |i: usize| cells[i].split_once(" (").and_then(|(db, _)| db.parse::<f64>().ok()).unwrap();
    // The round at the closure renders the fields of the round before at
    // the moved anchors: the map is not broken by the closure.
    let closed_at = format!("({:.1} s)", rec.topics[&topics::TRACKER_POSES][0].stamp_ns as f64 * 1e-9);
    assert!(cells[7].ends_with(&closed_at), "the renderer evaluates at the closure: {row}");
    assert!((db(7) - db(6)).abs() < 0.2, "the closure changed the same views' PSNR by more than 0.2 dB: {row}");

    let o = run_ok(&["replay", tmp.path().join("run.mcap").to_str().unwrap(), "--stage", "tracker", "--check"]);
    let line = stdout(&o);
    let (n, m) = line.trim().trim_end_matches(" identical").split_once('/').unwrap();
    assert_eq!(n, m);
}
