use super::*;
use glam::{DQuat, DVec3};
use newton_geom::trajectory::{ate, write_tum, Trajectory};

fn gt_cfg() -> GroundtruthConfig {
    GroundtruthConfig {
        keyframing: Keyframing { covisibility_stride: 4, ..Keyframing::default() },
        ..Default::default()
    }
}

fn cfg() -> TrackerConfig {
    TrackerConfig::Groundtruth(gt_cfg())
}

fn drifting(seed: u64) -> GroundtruthConfig {
    GroundtruthConfig {
        seed,
        drift_translation: 0.02,
        drift_rotation_deg: 0.5,
        loops: Some(LoopSearch::default()),
        ..gt_cfg()
    }
}

fn drift_cfg(seed: u64) -> TrackerConfig {
    TrackerConfig::Groundtruth(drifting(seed))
}

/// `[stages.tracker]` written as JSON (the pipeline reads TOML the same way).
fn parse(json: &str) -> std::result::Result<TrackerConfig, String> {
    serde_json::from_str(json).map_err(|e| e.to_string())
}

fn wall_depth(cam: &Camera, z: f32) -> Vec<f32> {
    vec![z; (cam.width * cam.height) as usize]
}

const CAM: Camera = Camera { width: 32, height: 24, fx: 25.0, fy: 25.0, cx: 15.5, cy: 11.5 };

/// Frame `i` of `n` round a circle of radius 1.5 m, looking outwards.
fn circle_pose(i: usize, n: usize) -> Pose {
    let a = i as f64 / n as f64 * std::f64::consts::TAU;
    // Camera z (forward) along the outward radius, y down.
    let look = DQuat::from_rotation_z(a)
        * DQuat::from_rotation_y(std::f64::consts::FRAC_PI_2)
        * DQuat::from_rotation_z(-std::f64::consts::FRAC_PI_2);
    Pose::new(look, DVec3::new(1.5 * a.cos(), 1.5 * a.sin(), 1.2))
}

fn frame_msg(i: u64, stamp_ns: u64, pose: Option<Pose>, cam: &Camera, depth: &[f32]) -> Envelope {
    let msg = pb::RgbdFrame {
        header: Some(pb::Header {
            schema_version: newton_msgs::SCHEMA_VERSION,
            seq: i,
            stamp_ns,
            ..Default::default()
        }),
        frame_index: i,
        camera: Some(pb::Camera {
            width: cam.width,
            height: cam.height,
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
        }),
        rgb: vec![0; (cam.width * cam.height * 3) as usize],
        depth: newton_msgs::codec::depth_to_bytes(depth),
        gt_pose: pose.map(|p| pb::Pose::from_array(p.to_tum())),
        ..Default::default()
    };
    Envelope { topic: topics::INGEST_FRAMES.topic(), seq: i, stamp_ns, payload: newton_msgs::encode(&msg).into() }
}

/// `frames` frames round the circle (more than `n` go round again), 10 Hz.
fn circle_frames(frames: usize, n: usize) -> Vec<Envelope> {
    let depth = wall_depth(&CAM, 2.0);
    (0..frames).map(|i| frame_msg(i as u64, i as u64 * 100_000_000, Some(circle_pose(i, n)), &CAM, &depth)).collect()
}

fn run(stage: &mut TrackerStage, msgs: &[Envelope], out: &mut Outbox) {
    for m in msgs {
        out.consume(m);
        stage.on_message(m, out).unwrap();
    }
}

fn run_all(cfg: &TrackerConfig, msgs: &[Envelope]) -> Vec<Envelope> {
    let mut stage = TrackerStage::new(cfg);
    let mut out = Outbox::new("tracker", stage.outputs());
    run(&mut stage, msgs, &mut out);
    out.take()
}

/// Keyframe id -> (stamp s, frame index, pose) from `tracker/keyframe`.
fn keyframes_of(outputs: &[Envelope]) -> Vec<(u64, u64, Pose)> {
    outputs
        .iter()
        .filter(|e| e.topic == topics::TRACKER_KEYFRAME)
        .map(|e| {
            let k: pb::Keyframe = newton_msgs::decode(&e.topic.name(), &e.payload).unwrap();
            (k.keyframe_id, k.frame_index, Pose::from_tum(k.pose.unwrap().to_array()).unwrap())
        })
        .collect()
}

fn snapshots_of(outputs: &[Envelope]) -> Vec<pb::PoseSnapshot> {
    outputs
        .iter()
        .filter(|e| e.topic == topics::TRACKER_POSES)
        .map(|e| newton_msgs::decode(&e.topic.name(), &e.payload).unwrap())
        .collect()
}

/// ATE RMSE of keyframe poses against the ground truth of their frames.
fn ate_of(poses: &[(u64, Pose)], gt_of: impl Fn(u64) -> Pose) -> f64 {
    let est = Trajectory::new(poses.iter().map(|(id, p)| (*id as f64, *p)).collect()).unwrap();
    let gt = Trajectory::new(poses.iter().map(|(id, _)| (*id as f64, gt_of(*id))).collect()).unwrap();
    ate(&gt, &est, 0.5).unwrap().rmse
}

#[test]
fn keyframes_follow_motion_thresholds_and_overlap_falls_with_distance() {
    let cam = Camera { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
    let depth = wall_depth(&cam, 2.0);
    let mut t = PoseKeyframer::groundtruth(&gt_cfg());
    let at = |x: f64| Pose::new(DQuat::IDENTITY, DVec3::new(x, 0.0, 0.0));
    let mut track = |p: Pose| t.track_groundtruth(p, &cam, &depth).keyframe;
    assert_eq!(track(at(0.0)).map(|k| k.id), Some(0));
    assert!(track(at(0.05)).is_none(), "5 cm is under the threshold");
    let k1 = track(at(0.5)).unwrap();
    assert_eq!(k1.covisible.len(), 1);
    // Camera moved 0.5 m sideways in front of a wall 2 m away with a
    // 2*2*31.5/50 = 2.52 m wide view: about 80% overlap.
    let w = k1.covisible[0].1;
    assert!((w - 0.8).abs() < 0.05, "overlap {w}");
    let k2 = track(at(5.0)).unwrap();
    assert!(k2.covisible.is_empty(), "5 m away sees nothing in common");
    let turned = Pose::new(DQuat::from_rotation_y(15f64.to_radians()), DVec3::new(5.0, 0.0, 0.0));
    assert!(track(turned).is_some(), "15 degrees of rotation make a keyframe");
}

#[test]
fn snapshot_and_restore_continue_identically() {
    let frame = |i: u64| {
        let pose = Pose::new(DQuat::IDENTITY, DVec3::new(i as f64 * 0.15, 0.0, 0.0));
        frame_msg(i, i, Some(pose), &CAM, &vec![2.0; 32 * 24])
    };
    let inputs: Vec<Envelope> = (0..8).map(frame).collect();
    let expected: Vec<_> = run_all(&cfg(), &inputs).into_iter().map(|e| e.payload).collect();
    let mut first = TrackerStage::new(&cfg());
    let mut out = Outbox::new("tracker", first.outputs());
    run(&mut first, &inputs[..3], &mut out);
    let mut second = TrackerStage::new(&cfg());
    second.restore(&first.snapshot_bytes().unwrap()).unwrap();
    run(&mut second, &inputs[3..], &mut out);
    let got: Vec<_> = out.take().into_iter().map(|e| e.payload).collect();
    assert_eq!(got, expected);
    assert!(second.restore(b"not json").is_err());
}

/// With drift and loop closure: a snapshot taken mid-loop holds the drift
/// accumulator, the random-draw counter and both poses of every keyframe,
/// so the restored stage drifts the same way and closes the same loop.
#[test]
fn snapshot_and_restore_with_drift_and_loop_closure() {
    let inputs = circle_frames(126, 120);
    let c = drift_cfg(7);
    let whole = run_all(&c, &inputs);
    assert_eq!(snapshots_of(&whole).len(), 1, "the circle closes once");
    let expected: Vec<_> = whole.into_iter().map(|e| (e.topic, e.seq, e.payload)).collect();
    for split in [1, 50, 119] {
        let mut first = TrackerStage::new(&c);
        let mut out = Outbox::new("tracker", first.outputs());
        run(&mut first, &inputs[..split], &mut out);
        let mut second = TrackerStage::new(&c);
        second.restore(&first.snapshot_bytes().unwrap()).unwrap();
        run(&mut second, &inputs[split..], &mut out);
        let got: Vec<_> = out.take().into_iter().map(|e| (e.topic, e.seq, e.payload)).collect();
        assert!(got == expected, "restored at frame {split}: outputs differ");
    }
}

#[test]
fn config_errors_name_the_key() {
    let key_of = |json: &str| {
        let e = parse(json).unwrap_err();
        e.split('`').nth(1).unwrap_or_default().to_string()
    };
    for (json, key) in [
        (r#"{"kind": "groundtruth", "covisibility_min": 2.0}"#, "covisibility_min"),
        (r#"{"kind": "groundtruth", "drift_translation": -1.0}"#, "drift_translation"),
        (r#"{"kind": "groundtruth", "loop_closure": true, "loop_min_gap": 0}"#, "loop_min_gap"),
        (r#"{"kind": "rgbd", "loop_radius_per_metre": -0.1}"#, "loop_radius_per_metre"),
        (r#"{"kind": "rgbd", "pose_graph_edges": 17}"#, "pose_graph_edges"),
        (r#"{"kind": "rgbd", "pose_graph_min_inliers": 1.5}"#, "pose_graph_min_inliers"),
        (r#"{"kind": "rgbd", "pyramid_levels": 0}"#, "pyramid_levels"),
        (r#"{"kind": "trajectory"}"#, "trajectory_path"),
        (r#"{"kind": "trajectory", "trajectory_path": "/nonexistent/traj.txt"}"#, "trajectory_path"),
    ] {
        assert_eq!(key_of(json), format!("stages.tracker.{key}"), "{json}");
    }
    let e = parse(r#"{"kind": "trajectory", "trajectory_path": "/nonexistent/traj.txt"}"#).unwrap_err();
    assert!(e.contains("/nonexistent/traj.txt"), "{e}");
    // A key another kind reads is refused, naming the kinds that read it.
    let e = parse(r#"{"kind": "rgbd", "drift_translation": 0.02}"#).unwrap_err();
    assert!(e.contains("stages.tracker.drift_translation") && e.contains("kind groundtruth does"), "{e}");
    let e = parse(r#"{"kind": "trajectory", "trajectory_path": "a.txt", "loop_closure": true}"#).unwrap_err();
    assert!(e.contains("stages.tracker.loop_closure") && e.contains("groundtruth and rgbd"), "{e}");
    assert!(parse(r#"{"kind": "external", "keyframe_translation": 0.2}"#).is_err());
    // A key no kind reads, and a missing kind.
    assert!(parse(r#"{"kind": "groundtruth", "drift": 1.0}"#).unwrap_err().contains("unknown field `drift`"));
    assert!(parse(r#"{"keyframe_translation": 0.2}"#).unwrap_err().contains("kind"));
    // Defaults.
    let TrackerConfig::Groundtruth(g) = parse(r#"{"kind": "groundtruth"}"#).unwrap() else { panic!() };
    assert_eq!(g, GroundtruthConfig::default());
    assert_eq!((g.seed, g.drift_translation, g.loops), (1, 0.0, None));
    let TrackerConfig::Groundtruth(g) = parse(r#"{"kind": "groundtruth", "loop_closure": true}"#).unwrap() else {
        panic!()
    };
    assert_eq!(g.loops, Some(LoopSearch { radius: 0.5, min_gap: 30 }));
    let rgbd = parse(r#"{"kind": "rgbd"}"#).unwrap();
    assert!(rgbd.closes_loops());
    let TrackerConfig::Rgbd(r) = rgbd else { panic!() };
    assert_eq!(
        (r.loop_radius_per_metre, r.odometry_max_depth, r.pose_graph_edges, r.pose_graph_min_inliers),
        (0.02, 4.0, 3, 0.4)
    );
    assert!(!parse(r#"{"kind": "rgbd", "loop_closure": false}"#).unwrap().closes_loops());
    assert_eq!(parse(r#"{"kind": "external"}"#).unwrap().kind(), TrackerKind::External);
}

/// A straight line, a meandering path and a circle: with drift the ATE of
/// the keyframes grows with the distance travelled (averaged over seeds);
/// without it the keyframes are the ground truth exactly.
#[test]
fn drift_accumulates_with_distance_and_is_zero_when_off() {
    let n = 400; // 400 frames of 5 cm: 20 m
    let pose = |i: usize| {
        let s = i as f64 * 0.05;
        Pose::new(DQuat::from_rotation_z(0.3 * (s / 3.0).sin()), DVec3::new(s, 0.5 * (s / 4.0).sin(), 0.0))
    };
    let depth = wall_depth(&CAM, 2.0);
    let ate_over = |c: &GroundtruthConfig, frames: usize| {
        let mut t = PoseKeyframer::groundtruth(c);
        let mut kfs = Vec::new();
        let mut gts = Vec::new();
        for i in 0..frames {
            let tr = t.track_groundtruth(pose(i), &CAM, &depth);
            if let Some(k) = tr.keyframe {
                kfs.push((k.id, k.pose));
                gts.push(pose(i));
            }
        }
        ate_of(&kfs, |id| gts[id as usize])
    };
    let off = gt_cfg();
    assert!(ate_over(&off, n) < 1e-12, "no drift, no error");
    let mut means = Vec::new();
    for frames in [40, 100, 400] {
        let seeds = 1..=12;
        let mean =
            seeds.clone().map(|s| ate_over(&GroundtruthConfig { loops: None, ..drifting(s) }, frames)).sum::<f64>()
                / seeds.count() as f64;
        means.push(mean);
    }
    println!("mean keyframe ATE RMSE after 2 m, 5 m, 20 m with 0.02 m/m and 0.5 deg/m drift: {means:?}");
    assert!(means[0] > 1e-4, "drift is on: {means:?}");
    assert!(means[0] < means[1] && means[1] < means[2], "ATE grows with distance: {means:?}");
    assert!(means[2] > 3.0 * means[0], "{means:?}");
}

#[test]
fn same_seed_same_drift_other_seed_other_drift() {
    let inputs = circle_frames(60, 120);
    let a = run_all(&drift_cfg(3), &inputs);
    let b = run_all(&drift_cfg(3), &inputs);
    let c = run_all(&drift_cfg(4), &inputs);
    let payloads = |v: &[Envelope]| v.iter().map(|e| e.payload.clone()).collect::<Vec<_>>();
    assert_eq!(payloads(&a), payloads(&b));
    let (ka, kc) = (keyframes_of(&a), keyframes_of(&c));
    assert!(ka.len() > 10);
    let last = |k: &[(u64, u64, Pose)]| k.last().unwrap().2;
    assert!(last(&ka).distance_to(&last(&kc)).0 > 1e-4, "another seed drifts differently");
    // Without drift every keyframe has exactly its ground-truth pose.
    let plain = run_all(&cfg(), &inputs);
    for (_, frame, p) in keyframes_of(&plain) {
        assert_eq!(p, circle_pose(frame as usize, 120));
    }
}

/// The synthetic circle: the loop is found once, a loop-closure snapshot
/// holds every keyframe, and the correction lowers the ATE (for every one
/// of several seeds, and by a clear margin on average).
#[test]
fn circle_loop_closes_once_and_lowers_the_ate() {
    let n = 120;
    let inputs = circle_frames(n + 1, n);
    let (mut sum_before, mut sum_after) = (0.0, 0.0);
    for seed in 1..=8 {
        let out = run_all(&drift_cfg(seed), &inputs);
        let kfs = keyframes_of(&out);
        let snaps = snapshots_of(&out);
        assert_eq!(snaps.len(), 1, "seed {seed}");
        let snap = &snaps[0];
        assert_eq!(snap.cause, pb::PoseUpdateCause::LoopClosure as i32);
        let frame_of = |id: u64| kfs[id as usize].1 as usize;
        let before: Vec<(u64, Pose)> = kfs.iter().take(snap.poses.len()).map(|k| (k.0, k.2)).collect();
        let after: Vec<(u64, Pose)> =
            snap.poses.iter().map(|p| (p.keyframe_id, Pose::from_tum(p.pose.unwrap().to_array()).unwrap())).collect();
        assert_eq!(
            after.iter().map(|p| p.0).collect::<Vec<_>>(),
            (0..before.len() as u64).collect::<Vec<_>>(),
            "every keyframe, in id order"
        );
        let gt = |id: u64| circle_pose(frame_of(id), n);
        // The loop edge holds: the closing keyframe sits where it truly is
        // relative to the old one.
        let (k, p_k) = *after.last().unwrap();
        let dist = |j: u64| (gt(j).translation - gt(k).translation).length();
        let j = (0..=k - 30).min_by(|&a, &b| dist(a).total_cmp(&dist(b))).unwrap();
        assert!(dist(j) <= 0.5);
        let rel = after[j as usize].1.inverse().compose(&p_k).distance_to(&gt(j).inverse().compose(&gt(k)));
        assert!(rel.0 < 1e-3 && rel.1 < 1e-3, "seed {seed}: loop edge off by {rel:?}");
        let (ate_before, ate_after) = (ate_of(&before, gt), ate_of(&after, gt));
        println!("circle, seed {seed}: ATE {ate_before:.4} m before the loop closure, {ate_after:.4} m after");
        assert!(ate_after < ate_before, "seed {seed}: {ate_before} -> {ate_after}");
        sum_before += ate_before;
        sum_after += ate_after;
    }
    assert!(sum_after < 0.8 * sum_before, "mean ATE {} -> {}", sum_before / 8.0, sum_after / 8.0);
}

/// The loop of `newton_scene`'s room (the default recording's scene) at
/// 64x48: drift, one loop closure, lower ATE; tracking goes on from the
/// corrected pose.
#[test]
fn room_loop_closes_once_and_lowers_the_ate() {
    let generator = room_64x48();
    let cam = generator.camera();
    let frames: Vec<_> = (0..generator.frame_count()).map(|i| generator.render(i).unwrap()).collect();
    let inputs: Vec<Envelope> =
        frames.iter().map(|f| frame_msg(f.index as u64, f.stamp_ns, Some(f.pose), &cam, &f.depth)).collect();
    let mut stage = TrackerStage::new(&drift_cfg(1));
    let mut out = Outbox::new("tracker", stage.outputs());
    run(&mut stage, &inputs, &mut out);
    let out = out.take();
    let kfs = keyframes_of(&out);
    let snaps = snapshots_of(&out);
    assert_eq!(snaps.len(), 1, "one loop");
    assert_eq!(stage.loops(), 1);
    let gt = |id: u64| frames[kfs[id as usize].1 as usize].pose;
    let before: Vec<(u64, Pose)> = kfs.iter().take(snaps[0].poses.len()).map(|k| (k.0, k.2)).collect();
    let after: Vec<(u64, Pose)> =
        snaps[0].poses.iter().map(|p| (p.keyframe_id, Pose::from_tum(p.pose.unwrap().to_array()).unwrap())).collect();
    let (ate_before, ate_after) = (ate_of(&before, gt), ate_of(&after, gt));
    // Final trajectory: the snapshot's poses, then the keyframes made after it.
    let mut last = after.clone();
    last.extend(kfs.iter().skip(after.len()).map(|k| (k.0, k.2)));
    let ate_final = ate_of(&last, gt);
    println!(
        "room loop: {} frames, {} keyframes, loop closed at keyframe {}; ATE {ate_before:.4} m before, {ate_after:.4} m after, {ate_final:.4} m over all keyframes at the end",
        frames.len(),
        kfs.len(),
        after.len() - 1
    );
    assert!(ate_after < ate_before, "{ate_before} -> {ate_after}");
    // Status: one per frame, all tracked.
    let statuses: Vec<pb::TrackerStatus> = out
        .iter()
        .filter(|e| e.topic == topics::TRACKER_STATUS)
        .map(|e| newton_msgs::decode(&e.topic.name(), &e.payload).unwrap())
        .collect();
    assert_eq!(statuses.len(), frames.len());
    assert_eq!(statuses.last().unwrap().frames_tracked, frames.len() as u64);
    assert_eq!(statuses.last().unwrap().keyframes, kfs.len() as u64);
}

#[test]
fn trajectory_kind_takes_the_files_poses_by_timestamp() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("CameraTrajectory.txt");
    // Poses for frames 0..40 except 10..15, 20 ms late, perturbed from the
    // frames' ground truth by a few centimetres.
    let n = 120;
    let file_pose = |i: usize| {
        let g = circle_pose(i, n);
        Pose::new(
            g.rotation * DQuat::from_rotation_x(0.01 * (i as f64).sin()),
            g.translation + DVec3::new(0.03 * (i as f64).cos(), 0.02, -0.01),
        )
    };
    let listed: Vec<usize> = (0..40).filter(|i| !(10..15).contains(i)).collect();
    let poses: Vec<(f64, Pose)> = listed.iter().map(|&i| (i as f64 * 0.1 + 0.015, file_pose(i))).collect();
    write_tum(&path, &Trajectory::new(poses).unwrap()).unwrap();
    let following = |max_dt: f64| {
        TrackerConfig::Trajectory(TrajectoryConfig::load(Keyframing::default(), path.clone(), max_dt).unwrap())
    };
    let c = following(0.02);
    let inputs = circle_frames(40, n);
    let mut stage = TrackerStage::new(&c);
    let mut out = Outbox::new("tracker", stage.outputs());
    run(&mut stage, &inputs, &mut out);
    stage.finish(&mut out).unwrap();
    let out = out.take();
    assert_eq!(stage.counts(), (35, 5));
    let kfs = keyframes_of(&out);
    assert!(kfs.len() > 10);
    for (_, frame, pose) in &kfs {
        assert!(!(10..15).contains(frame), "frame {frame} has no pose");
        let want = newton_geom::trajectory::read_tum(&path)
            .unwrap()
            .poses()
            .iter()
            .find(|(t, _)| ((t - 0.015) * 10.0).round() as u64 == *frame)
            .unwrap()
            .1;
        let (a, b) = (pose.to_tum(), want.to_tum());
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-9), "frame {frame}: {a:?} vs {b:?}");
    }
    assert!(snapshots_of(&out).is_empty());
    let statuses: Vec<pb::TrackerStatus> = out
        .iter()
        .filter(|e| e.topic == topics::TRACKER_STATUS)
        .map(|e| newton_msgs::decode(&e.topic.name(), &e.payload).unwrap())
        .collect();
    assert_eq!(statuses.len(), 40, "a status for every frame, tracked or not");
    assert_eq!(statuses.last().unwrap().frames_tracked, 35);
    assert!(!statuses[12].is_keyframe);
    // A tolerance under the 15 ms offset leaves every frame without a pose.
    let mut stage = TrackerStage::new(&following(0.01));
    let mut out = Outbox::new("tracker", stage.outputs());
    run(&mut stage, &inputs, &mut out);
    assert_eq!(stage.counts(), (0, 40));
    assert!(keyframes_of(&out.take()).is_empty());
    // Snapshot and restore hold the skipped count too.
    let mut first = TrackerStage::new(&c);
    let mut out = Outbox::new("tracker", first.outputs());
    run(&mut first, &inputs[..12], &mut out);
    let mut second = TrackerStage::new(&c);
    second.restore(&first.snapshot_bytes().unwrap()).unwrap();
    run(&mut second, &inputs[12..], &mut out);
    let got: Vec<_> = out.take().into_iter().map(|e| e.payload).collect();
    let want: Vec<_> = run_all(&c, &inputs).into_iter().map(|e| e.payload).collect();
    assert_eq!(got, want);
    assert_eq!(second.counts(), (35, 5));
}

#[test]
fn external_keyframes_are_validated_and_forwarded() {
    let mut stage = TrackerStage::new(&TrackerConfig::External);
    assert_eq!(stage.inputs(), vec![topics::EXTERNAL_KEYFRAME.topic(), topics::EXTERNAL_POSES.topic()]);
    let mut out = Outbox::new("tracker", stage.outputs());
    let header = |seq: u64| {
        Some(pb::Header {
            schema_version: newton_msgs::SCHEMA_VERSION,
            stage: "external".into(),
            seq,
            stamp_ns: seq,
            consumed: vec![],
        })
    };
    let kf = |seq: u64, id: u64, qw: f64, cov: Vec<(u64, f64)>| {
        let k = pb::Keyframe {
            header: header(seq),
            keyframe_id: id,
            pose: Some(pb::Pose { tx: 1.0, qw, ..Default::default() }),
            covisible: cov.into_iter().map(|(keyframe_id, weight)| pb::Covisibility { keyframe_id, weight }).collect(),
            ..Default::default()
        };
        Envelope {
            topic: topics::EXTERNAL_KEYFRAME.topic(),
            seq,
            stamp_ns: seq,
            payload: newton_msgs::encode(&k).into(),
        }
    };
    let mut feed = |stage: &mut TrackerStage, m: Envelope| {
        out.consume(&m);
        stage.on_message(&m, &mut out)
    };
    feed(&mut stage, kf(0, 0, 1.0, vec![])).unwrap();
    feed(&mut stage, kf(1, 1, 1.0, vec![(0, 0.7)])).unwrap();
    let e = feed(&mut stage, kf(2, 3, 1.0, vec![])).unwrap_err().to_string();
    assert!(e.contains("external/keyframe seq 2") && e.contains("expected 2"), "{e}");
    let e = feed(&mut stage, kf(3, 2, 0.5, vec![])).unwrap_err().to_string();
    assert!(e.contains("unit length"), "{e}");
    let e = feed(&mut stage, kf(4, 2, 1.0, vec![(5, 0.5)])).unwrap_err().to_string();
    assert!(e.contains("covisible keyframe 5"), "{e}");
    let snap = pb::PoseSnapshot {
        header: header(0),
        cause: pb::PoseUpdateCause::LoopClosure as i32,
        poses: vec![pb::KeyframePose { keyframe_id: 7, pose: Some(pb::Pose { qw: 1.0, ..Default::default() }) }],
    };
    let m = Envelope {
        topic: topics::EXTERNAL_POSES.topic(),
        seq: 0,
        stamp_ns: 5,
        payload: newton_msgs::encode(&snap).into(),
    };
    let e = feed(&mut stage, m).unwrap_err().to_string();
    assert!(e.contains("never published"), "{e}");
    let published: Vec<_> = out.take().into_iter().filter(|e| e.topic == topics::TRACKER_KEYFRAME).collect();
    assert_eq!(published.len(), 2);
    let k: pb::Keyframe = newton_msgs::decode("tracker/keyframe", &published[1].payload).unwrap();
    assert_eq!((k.keyframe_id, k.header.unwrap().stage.as_str()), (1, "tracker"));
}

/// The rgbd tracker saved after any frame of the room loop and restored
/// into a fresh stage publishes exactly what the saved one would have:
/// keyframes, covisibility, status and the loop closure's pose graph.
#[test]
fn the_rgbd_tracker_restored_continues_exactly() {
    let generator = room_64x48();
    let cam = generator.camera();
    let inputs: Vec<Envelope> = (0..generator.frame_count())
        .map(|i| {
            let f = generator.render(i).unwrap();
            let mut msg = frame_msg(f.index as u64, f.stamp_ns, Some(f.pose), &cam, &f.depth);
            let mut frame: pb::RgbdFrame = newton_msgs::decode("ingest/frames", &msg.payload).unwrap();
            frame.rgb = f.rgb;
            msg.payload = newton_msgs::encode(&frame).into();
            msg
        })
        .collect();
    let c = TrackerConfig::Rgbd(RgbdConfig::default());
    let want = run_all(&c, &inputs);
    let closed_at = want.iter().find(|e| e.topic == topics::TRACKER_POSES).map(|e| e.stamp_ns);
    let closed_at = closed_at.expect("the rgbd tracker closes the room loop at 64x48");
    let cut_after = inputs.iter().position(|m| m.stamp_ns >= closed_at).unwrap();
    for cut in [1, inputs.len() / 3, cut_after + 1] {
        let mut first = TrackerStage::new(&c);
        let mut out = Outbox::new("tracker", first.outputs());
        run(&mut first, &inputs[..cut], &mut out);
        let saved = first.snapshot_bytes().unwrap();
        let mut second = TrackerStage::new(&c);
        second.restore(&saved).unwrap();
        run(&mut second, &inputs[cut..], &mut out);
        let got = out.take();
        assert_eq!(got.len(), want.len(), "restored after frame {cut}");
        let differs = got.iter().zip(&want).position(|(g, w)| (g.topic, &g.payload[..]) != (w.topic, &w.payload[..]));
        assert_eq!(differs, None, "restored after frame {cut}");
    }
    // Through blobs, as checkpoints save: each pyramid is stored once.
    let blobs = newton_dataflow::checkpoint::MemoryBlobs::default();
    let mut first = TrackerStage::new(&c);
    let mut out = Outbox::new("tracker", first.outputs());
    let cut = inputs.len() / 2;
    run(&mut first, &inputs[..cut], &mut out);
    let (mut early, mut saved) = (Vec::new(), Vec::new());
    first.snapshot_with(&mut early, &blobs).unwrap();
    first.snapshot_with(&mut saved, &blobs).unwrap();
    let (pyramids, bytes) = blobs.sizes();
    assert_eq!(pyramids, first_kind_keyframes(&first), "one blob per keyframe");
    let inline = first.snapshot_bytes().unwrap();
    assert!(
        saved.len() + bytes / 2 < inline.len(),
        "the pyramids left the state: {} + {bytes} vs {}",
        saved.len(),
        inline.len()
    );
    let mut second = TrackerStage::new(&c);
    second.restore_with(&mut saved.as_slice(), &blobs).unwrap();
    run(&mut second, &inputs[cut..], &mut out);
    let got = out.take();
    let differs = got.iter().zip(&want).position(|(g, w)| (g.topic, &g.payload[..]) != (w.topic, &w.payload[..]));
    assert_eq!((got.len(), differs), (want.len(), None), "restored through blobs");
    assert!(TrackerStage::new(&c).restore(&saved).is_err(), "without its blobs");

    // A state saved by another kind is refused.
    let mut gt = TrackerStage::new(&cfg());
    let mut out = Outbox::new("tracker", gt.outputs());
    run(&mut gt, &inputs[..3], &mut out);
    let err = TrackerStage::new(&c).restore(&gt.snapshot_bytes().unwrap()).unwrap_err().to_string();
    assert!(err.contains("another kind"), "{err}");
}

/// Keyframes an rgbd tracker stage holds.
fn first_kind_keyframes(stage: &TrackerStage) -> usize {
    match &stage.source {
        Source::Frames(k) => k.keyframes(),
        Source::External(_) => 0,
    }
}

/// `newton_scene`'s room (the default recording's scene) at 64x48, 10 Hz.
fn room_64x48() -> newton_scene::Generator {
    use newton_scene::{Generator, SceneConfig, SceneKind};
    let cfg = SceneConfig {
        scene: SceneKind::Room,
        width: 64,
        height: 48,
        frames: None,
        rate_hz: 10.0,
        ..Default::default()
    };
    Generator::new(cfg).unwrap()
}

/// Round the room loop three times: the first lap closes the loop; on the
/// next two the rgbd tracker goes back to the keyframes it made, so the
/// map stops growing, and the camera's poses on the last lap are as good
/// as without reuse. With `reuse_keyframes = false` every lap adds
/// keyframes.
#[test]
fn going_round_a_closed_loop_again_adds_no_keyframes() {
    let generator = room_64x48();
    let cam = generator.camera();
    let frames: Vec<_> = (0..generator.frame_count()).map(|i| generator.render(i).unwrap()).collect();
    let laps = 3;
    let go_round = |reuse: bool| {
        let mut t = RgbdTracker::new(RgbdConfig { reuse_keyframes: reuse, ..RgbdConfig::default() });
        let (mut per_lap, mut last_lap) = (Vec::new(), Vec::new());
        for lap in 0..laps {
            for (i, f) in frames.iter().enumerate() {
                let tracked = t.track_rgbd(&cam, &f.rgb, &f.depth);
                if lap == laps - 1 {
                    last_lap.push((i as u64, tracked.pose));
                }
            }
            per_lap.push(t.keyframes());
        }
        (per_lap, t.loops_closed(), t.keyframes_reused(), last_lap)
    };
    let (reusing, loops, reused, poses) = go_round(true);
    let (adding, _, _, poses_adding) = go_round(false);
    let gt = |i: u64| frames[i as usize].pose;
    let (ate, ate_adding) = (ate_of(&poses, gt), ate_of(&poses_adding, gt));
    println!(
        "keyframes after each lap: {reusing:?} reusing ({reused} times back on an old one), {adding:?} without; \
         last lap's camera ATE {ate:.4} m reusing, {ate_adding:.4} m without"
    );
    assert_eq!(loops, 1, "one loop closed, on the first lap");
    assert_eq!(reusing[2], reusing[0], "laps 2 and 3 add no keyframe");
    assert!(adding[2] - adding[1] > 20, "without reuse every lap adds keyframes: {adding:?}");
    assert!(ate < 0.02 && ate < 1.5 * ate_adding, "last lap's ATE {ate} reusing, {ate_adding} without");
}
