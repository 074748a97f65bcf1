//! ROS 2 bags in: rosbag2 bags written by the Python `rosbags` library
//! (`tests/python/write_rosbag.py`, not our code) from a generated room are
//! read by ingest kind `mcap` exactly as the recording they came from:
//! same pixels, ground truth from /tf to 1e-6, the same `newton fit`
//! result, a `newton run` that completes; the compressed variants give the
//! same depth; bad messages are errors naming topic and message index.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_ingest::{Frame, IngestConfig, IngestKind, Reader};
use std::path::Path;

/// Writes a bag; returns its ground truth (TUM order, per frame).
fn bag(rec: &Path, out: &Path, extra: &[&str]) -> Vec<[f64; 7]> {
    let o = python()
        .arg(repo().join("tests/python/write_rosbag.py"))
        .arg(rec)
        .arg(out)
        .args(extra)
        .output()
        .expect("python3 runs (bash tools/test.sh installs rosbags)");
    assert!(o.status.success(), "write_rosbag.py {extra:?} failed: {}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    v["gt"].as_array().unwrap().iter().map(|p| std::array::from_fn(|i| p[i].as_f64().unwrap())).collect()
}

fn frames(path: &Path) -> Vec<Frame> {
    let reader = Reader::open(&IngestConfig::new(IngestKind::Mcap, path)).unwrap();
    reader.collect::<Result<Vec<_>, _>>().unwrap()
}

fn open_err(cfg: &IngestConfig) -> String {
    match Reader::open(cfg) {
        Ok(r) => match r.collect::<Result<Vec<_>, _>>() {
            Ok(_) => panic!("{:?} read without an error", cfg.path()),
            Err(e) => e.to_string(),
        },
        Err(e) => e.to_string(),
    }
}

fn fit_psnr(source: &Path, out: &Path) -> f64 {
    fit_json(source, out)["psnr"].as_f64().unwrap()
}

#[test]
fn a_rosbag2_bag_maps_like_its_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = small_room(tmp.path());
    let plain = tmp.path().join("bag");
    let gt = bag(&rec, &plain, &[]);
    let want = frames(&rec);
    let got = frames(&plain);
    assert_eq!(got.len(), want.len());
    assert_eq!(gt.len(), want.len());
    for ((g, w), truth) in got.iter().zip(&want).zip(&gt) {
        assert_eq!((g.camera, g.stamp_ns), (w.camera, w.stamp_ns), "{}", g.source);
        assert!(g.rgb == w.rgb && g.depth == w.depth, "{}: pixels differ from the recording's", g.source);
        // Chained map -> odom -> base_link -> camera from /tf and /tf_static.
        let p = g.gt_pose.expect("ground truth from /tf").to_tum();
        let err = p.iter().zip(truth).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let flipped = p[3..].iter().zip(&truth[3..]).map(|(a, b)| (a + b).abs()).fold(0.0, f64::max);
        let pos = p[..3].iter().zip(&truth[..3]).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(err < 1e-6 || (pos < 1e-6 && flipped < 1e-6), "{}: /tf pose {p:?} vs {truth:?}", g.source);
    }

    // bgr8 colour in two split files: the same frames.
    let split = tmp.path().join("split");
    bag(&rec, &split, &["--color-encoding", "bgr8", "--splits", "2"]);
    assert!(std::fs::read_to_string(split.join("metadata.yaml")).unwrap().contains("split_1.mcap"));
    assert_eq!(frames(&split), got, "bgr8 in two splits reads as the rgb8 bag");
    // A single split file read directly, without its folder.
    let file = plain.join("bag.mcap");
    assert_eq!(frames(&file), got);

    // Compressed: jpeg colour, compressedDepth png depth, equal depth.
    let packed = tmp.path().join("packed");
    bag(&rec, &packed, &["--compressed"]);
    let c = frames(&packed);
    assert_eq!(c.len(), got.len());
    for (a, b) in c.iter().zip(&got) {
        assert_eq!(a.depth, b.depth, "{}: compressedDepth differs from the raw depth", a.source);
        let mad = a.rgb.iter().zip(&b.rgb).map(|(x, y)| x.abs_diff(*y) as f64).sum::<f64>() / a.rgb.len() as f64;
        assert!(mad < 4.0, "{}: jpeg colour is {mad} levels off on average", a.source);
        assert!(a.gt_pose.is_some());
    }

    // Training on the bag is training on the recording.
    let from_bag = fit_psnr(&plain, &tmp.path().join("fit-bag"));
    let from_rec = fit_psnr(&rec, &tmp.path().join("fit-rec"));
    eprintln!("held-out PSNR: bag {from_bag:.2} dB, recording {from_rec:.2} dB");
    assert!(from_bag >= 25.0, "held-out PSNR {from_bag}");
    assert_eq!(from_bag, from_rec, "the bag's frames are the recording's");

    // The whole pipeline on the bag.
    let out = tmp.path().join("run");
    let path = format!("stages.ingest.path={}", plain.display());
    let summary = run_default(&out, &[&path]);
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(summary).unwrap()).unwrap();
    assert_eq!(s["complete"], true);
    assert_eq!(s["metrics"]["frames"], 12);
}

#[test]
fn bad_ros2_messages_name_their_topic_and_index() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = small_room(tmp.path());
    let cases = [
        ("truncate", "topic /camera/color/image_raw message 3: not a sensor_msgs/msg/Image: truncated"),
        ("step", "topic /camera/color/image_raw message 3: step 191 is shorter than a row"),
        ("encoding", "topic /camera/color/image_raw message 3: colour encoding \"yuv422\" is not supported"),
        ("no-info", "stages.ingest.intrinsics"),
    ];
    for (kind, want) in cases {
        let dir = tmp.path().join(kind);
        bag(&rec, &dir, &["--corrupt", kind, "--max-frames", "6"]);
        let e = open_err(&IngestConfig::new(IngestKind::Mcap, &dir));
        assert!(e.contains(want), "{kind}: {e}");
    }
    // A configured intrinsics replaces the missing camera_info.
    let mut cfg = IngestConfig::new(IngestKind::Mcap, tmp.path().join("no-info"));
    cfg.intrinsics = Some([50.0, 50.0, 32.0, 24.0]);
    assert_eq!(Reader::open(&cfg).unwrap().count(), 6);
    // A world frame that is not above the camera.
    let mut cfg = IngestConfig::new(IngestKind::Mcap, tmp.path().join("no-info"));
    cfg.mcap_mut().unwrap().world_frame = Some("earth".into());
    cfg.intrinsics = Some([50.0, 50.0, 32.0, 24.0]);
    let e = open_err(&cfg);
    assert!(e.contains("stages.ingest.world_frame") && e.contains("root is map"), "{e}");
    // A folder without metadata.yaml.
    let e = open_err(&IngestConfig::new(IngestKind::Mcap, tmp.path()));
    assert!(e.contains("metadata.yaml"), "{e}");
    // A live stream needs its topics named, before anything connects.
    let o = newton().args(["run", "--set", "stages.ingest.kind=ros2"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("stages.ingest.color_topic"), "{}", stderr(&o));
}

/// The Python ROS 2 camera (`tests/python/ros2_publisher.py`) sending
/// `rec`'s frames to `endpoint`, with `args`.
fn camera(rec: &Path, endpoint: &str, args: &[&str]) -> std::process::Child {
    python()
        .arg(repo().join("tests/python/ros2_publisher.py"))
        .arg(rec)
        .arg(endpoint)
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python3 runs")
}

/// A live run whose ingest takes `max_frames` of that camera's topics
/// through `endpoint`.
fn live_camera_sets(endpoint: &str, max_frames: usize) -> Vec<String> {
    vec![
        "run.mode=live".into(),
        "stages.ingest.kind=ros2".into(),
        format!("stages.ingest.connect=[\"{endpoint}\"]"),
        "stages.ingest.color_topic=/camera/color/image_raw".into(),
        "stages.ingest.depth_topic=/camera/aligned_depth_to_color/image_raw".into(),
        "stages.ingest.camera_info_topic=/camera/color/camera_info".into(),
        format!("stages.ingest.max_frames={max_frames}"),
        "stages.ingest.idle_timeout_s=30".into(),
        // Live frames carry no ground truth: the built-in tracker poses them.
        "stages.tracker.kind=rgbd".into(),
    ]
}

/// A Python process publishing CDR camera messages through zenohd, on
/// rmw_zenoh keys and on zenoh-bridge-ros2dds keys, drives a live `newton
/// run` (ingest kind `ros2`) to a finished recording holding every frame,
/// pixel for pixel.
#[test]
fn live_ros2_topics_through_zenohd_drive_a_run() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = small_room(tmp.path());
    let sent = frames(&rec);
    let (_router, endpoint) = start_router();
    for layout in ["rmw-zenoh", "bridge"] {
        let publisher = camera(&rec, &endpoint, &["--keys", layout, "--domain", "7", "--max-frames", "12"]);
        let out = tmp.path().join(layout);
        let mut sets = live_camera_sets(&endpoint, 12);
        sets.extend([format!("stages.ingest.ros2_keys={layout}"), "stages.ingest.domain_id=7".into()]);
        let summary = run_default(&out, &sets.iter().map(String::as_str).collect::<Vec<_>>());
        let o = publisher.wait_with_output().unwrap();
        assert!(o.status.success(), "{layout} publisher: {}", String::from_utf8_lossy(&o.stderr));
        let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(summary).unwrap()).unwrap();
        assert_eq!(s["complete"], true, "{layout}: {s}");
        let recorded = frames(&out.join("run.mcap"));
        assert_eq!(recorded.len(), sent.len(), "{layout}: every frame is recorded");
        for (r, w) in recorded.iter().zip(&sent) {
            assert_eq!((r.stamp_ns, r.camera), (w.stamp_ns, w.camera), "{layout}");
            assert!(r.rgb == w.rgb && r.depth == w.depth, "{layout} frame {}: pixels differ", r.index);
        }
    }
}

/// A live run's last evaluation is of its final map: the round the
/// trainer's final snapshots make due is rendered although the camera
/// stopped before the renderer saw a gap in the stream (it waited for one,
/// and the run ended with its first rounds' views only).
#[test]
fn a_live_runs_last_evaluation_renders_the_final_map() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = generated_room(tmp.path(), 40, &[]);
    let (_router, endpoint) = start_router();
    let publisher = camera(&rec, &endpoint, &["--rate", "30", "--max-frames", "40"]);
    let out = tmp.path().join("live");
    let mut sets = live_camera_sets(&endpoint, 40);
    sets.push("stages.allocator.test_every=2".into());
    run_default(&out, &sets.iter().map(String::as_str).collect::<Vec<_>>());
    let o = publisher.wait_with_output().unwrap();
    assert!(o.status.success(), "publisher: {}", String::from_utf8_lossy(&o.stderr));
    let loaded = newton_dataflow::replay::LoadedRecording::load(&out.join("run.mcap")).unwrap();
    let last = |t| loaded.messages_of(t).iter().map(|m| m.stamp_ns).max();
    let (rendered, snapshot) =
        (last(newton_msgs::topics::RENDERER_VIEW.topic()), last(newton_msgs::topics::TRAINER_SNAPSHOT.topic()));
    assert!(snapshot.is_some() && rendered >= snapshot, "last render {rendered:?}, last snapshot {snapshot:?}");
}
