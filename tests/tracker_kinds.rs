#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The other tracker kinds end to end on the default pipeline: `groundtruth` with
//! simulated drift and loop closure, and `trajectory` fed another system's
//! TUM file. Both are selected with `--set` alone, and both replay exactly.

mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use newton_geom::trajectory::{ate, write_tum, Trajectory};
use newton_geom::Pose;
use newton_ingest::{IngestConfig, IngestKind, Reader};
use newton_msgs::{pb, topics};
use std::collections::BTreeMap;
use std::path::Path;

/// `newton replay REC --stage tracker --check` succeeds with N/N identical.
fn replay_check_holds(rec: &Path) {
    let o = run_ok(&["replay", rec.to_str().unwrap(), "--stage", "tracker", "--check"]);
    let out = stdout(&o);
    let line =
        out.lines().find(|l| l.ends_with(" identical")).unwrap_or_else(|| panic!("no `N/N identical` line in:\n{out}"));
    let (a, b) = line.trim_end_matches(" identical").split_once('/').unwrap();
    assert_eq!(a, b, "{line}");
    assert!(a.parse::<u64>().unwrap() > 0, "{line}");
}

fn pose_of(p: Option<pb::Pose>) -> Pose {
    Pose::from_tum(p.unwrap().to_array()).unwrap()
}

/// The recorded keyframes: (id, stamp s, pose, ground truth of its frame).
fn keyframes(rec: &LoadedRecording) -> Vec<(u64, f64, Pose, Pose)> {
    let frames: BTreeMap<u64, Pose> = rec.topics[&topics::INGEST_FRAMES]
        .iter()
        .map(|e| {
            let f: pb::RgbdFrame = newton_msgs::decode(&e.topic.name(), &e.payload).unwrap();
            (e.seq, pose_of(f.gt_pose))
        })
        .collect();
    rec.topics[&topics::TRACKER_KEYFRAME]
        .iter()
        .map(|e| {
            let k: pb::Keyframe = newton_msgs::decode(&e.topic.name(), &e.payload).unwrap();
            (k.keyframe_id, e.stamp_ns as f64 / 1e9, pose_of(k.pose), frames[&k.frame_seq])
        })
        .collect()
}

fn ate_rmse(gt: &[(f64, Pose)], est: &[(f64, Pose)]) -> f64 {
    ate(&Trajectory::new(gt.to_vec()).unwrap(), &Trajectory::new(est.to_vec()).unwrap(), 0.01).unwrap().rmse
}

#[test]
fn groundtruth_with_drift_closes_the_room_loop_and_replays() {
    let tmp = tempfile::tempdir().unwrap();
    run_default(
        tmp.path(),
        &[
            "stages.tracker.kind=groundtruth",
            "stages.tracker.drift_translation=0.02",
            "stages.tracker.drift_rotation_deg=0.5",
            "stages.tracker.loop_closure=true",
        ],
    );
    let rec_path = tmp.path().join("run.mcap");
    let rec = LoadedRecording::load(&rec_path).unwrap();
    let snaps = &rec.topics[&topics::TRACKER_POSES];
    assert_eq!(snaps.len(), 1, "the room loop is closed once");
    let snap: pb::PoseSnapshot = newton_msgs::decode(&snaps[0].topic.name(), &snaps[0].payload).unwrap();
    assert_eq!(snap.cause, pb::PoseUpdateCause::LoopClosure as i32);
    let kfs = keyframes(&rec);
    assert_eq!(
        snap.poses.len(),
        kfs.iter().filter(|k| k.1 <= snaps[0].stamp_ns as f64 / 1e9).count(),
        "every keyframe so far"
    );

    // ATE of the keyframes the snapshot corrects: as published (drifted)
    // and after the correction.
    let n = snap.poses.len();
    let gt: Vec<(f64, Pose)> = kfs[..n].iter().map(|k| (k.1, k.3)).collect();
    let before: Vec<(f64, Pose)> = kfs[..n].iter().map(|k| (k.1, k.2)).collect();
    let after: Vec<(f64, Pose)> = snap.poses.iter().map(|p| (kfs[p.keyframe_id as usize].1, pose_of(p.pose))).collect();
    let (ate_before, ate_after) = (ate_rmse(&gt, &before), ate_rmse(&gt, &after));
    // The run's final keyframe trajectory (keyframes.tum): corrected poses,
    // then the keyframes tracked on from the corrected pose.
    let all_gt: Vec<(f64, Pose)> = kfs.iter().map(|k| (k.1, k.3)).collect();
    let mut last = after.clone();
    last.extend(kfs[n..].iter().map(|k| (k.1, k.2)));
    let ate_final = ate_rmse(&all_gt, &last);
    let drifted_all: Vec<(f64, Pose)> = kfs.iter().map(|k| (k.1, k.2)).collect();
    println!(
        "room.mcap, drift 0.02 m/m and 0.5 deg/m, seed 1: {} keyframes, loop closed at keyframe {}; keyframe ATE RMSE {ate_before:.4} m before the loop closure, {ate_after:.4} m after; whole run {:.4} m as published, {ate_final:.4} m final",
        kfs.len(),
        n - 1,
        ate_rmse(&all_gt, &drifted_all)
    );
    assert!(ate_before > 0.005, "drift is on: {ate_before}");
    assert!(ate_after < ate_before, "{ate_before} -> {ate_after}");

    // keyframes.tum holds the corrected trajectory: eval-trajectory agrees.
    let o = run_ok(&[
        "eval-trajectory",
        tmp.path().join("keyframes_groundtruth.tum").to_str().unwrap(),
        tmp.path().join("keyframes.tum").to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap();
    assert!((v["ate_rmse"].as_f64().unwrap() - ate_final).abs() < 1e-6, "{v} vs {ate_final}");

    replay_check_holds(&rec_path);
}

#[test]
fn trajectory_kind_reproduces_a_perturbed_file_and_replays() {
    let tmp = tempfile::tempdir().unwrap();
    // Another system's trajectory: the default recording's ground truth,
    // perturbed deterministically by a few centimetres and a degree or so.
    let reader = Reader::open(&IngestConfig::new(IngestKind::Mcap, repo().join("recordings/room.mcap"))).unwrap();
    let mut by_frame: BTreeMap<u64, Pose> = BTreeMap::new();
    let mut file = Vec::new();
    for e in reader.entries() {
        let g = e.gt_pose.clone().unwrap().unwrap();
        let i = e.index as f64;
        let dq =
            glam::DQuat::from_rotation_y(0.02 * (0.7 * i).sin()) * glam::DQuat::from_rotation_x(0.01 * (1.3 * i).cos());
        let dt = glam::DVec3::new(0.03 * (0.5 * i).sin(), 0.02 * (0.9 * i).cos(), -0.015 * (0.3 * i).sin());
        let p = Pose::new(g.rotation * dq, g.translation + dt);
        by_frame.insert(e.index, p);
        file.push((e.stamp_ns as f64 / 1e9, p));
    }
    assert_eq!(file.len(), 201);
    let path = tmp.path().join("CameraTrajectory.txt");
    write_tum(&path, &Trajectory::new(file).unwrap()).unwrap();

    let out = tmp.path().join("run");
    run_default(
        &out,
        &["stages.tracker.kind=trajectory", &format!("stages.tracker.trajectory_path={}", path.display())],
    );
    let rec_path = out.join("run.mcap");
    let rec = LoadedRecording::load(&rec_path).unwrap();
    assert!(!rec.topics.contains_key(&topics::TRACKER_POSES), "no loop closure of its own");
    let mut count = 0;
    for e in &rec.topics[&topics::TRACKER_KEYFRAME] {
        let k: pb::Keyframe = newton_msgs::decode(&e.topic.name(), &e.payload).unwrap();
        let got = k.pose.unwrap().to_array();
        let want = by_frame[&k.frame_index].to_tum();
        let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(err < 1e-9, "keyframe {} (frame {}): {got:?} vs {want:?}", k.keyframe_id, k.frame_index);
        count += 1;
    }
    assert!(count > 20, "{count} keyframes");
    let status = rec.topics[&topics::TRACKER_STATUS].last().unwrap();
    let status: pb::TrackerStatus = newton_msgs::decode(&status.topic.name(), &status.payload).unwrap();
    assert_eq!((status.frames_tracked, status.keyframes), (201, count), "every frame has a pose");

    replay_check_holds(&rec_path);
}
