//! The live view (`--view`), seen by a Foxglove WebSocket client we did not
//! derive from the server: tests/python/foxglove_view_client.py, written
//! from the protocol's description, with Python's `websockets` and
//! `protobuf` packages.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use std::io::{BufRead, BufReader};
use std::process::Stdio;

/// Starts `newton` with `args` (which ask for `--view 127.0.0.1:0`) and
/// returns it with the view's URL, read from its stderr (kept draining).
fn start_with_view(args: &[String]) -> (std::process::Child, String, std::thread::JoinHandle<String>) {
    let mut child = newton().args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = String::new();
    let url = loop {
        let Some(Ok(line)) = lines.next() else { panic!("newton ended before serving the view:\n{seen}") };
        seen.push_str(&line);
        seen.push('\n');
        if let Some(url) = line.strip_prefix("live view: ") {
            break url.trim().to_string();
        }
    };
    let rest = std::thread::spawn(move || lines.map_while(Result::ok).collect::<Vec<_>>().join("\n"));
    (child, url, rest)
}

#[test]
fn a_foxglove_client_sees_images_transforms_renders_models_and_metrics_of_a_live_run() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut args: Vec<String> =
        ["run", "--out", out.to_str().unwrap(), "--view", "127.0.0.1:0"].map(String::from).to_vec();
    // Live mode: the stream plays at its own rate (20 s), as a camera would.
    args.extend(fast_mapping_args());
    args.extend(["--set".into(), "run.mode=live".into()]);
    let (mut run, url, stderr) = start_with_view(&args);
    let client = python()
        .arg(repo().join("tests/python/foxglove_view_client.py"))
        .args([url.as_str(), "120"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = run.wait().unwrap();
    let log = stderr.join().unwrap();
    assert!(status.success(), "the run failed:\n{log}");
    let client = client.wait_with_output().unwrap();
    assert!(client.status.success(), "the client failed:\n{}", String::from_utf8_lossy(&client.stderr));
    let seen: serde_json::Value = serde_json::from_slice(&client.stdout).unwrap();
    let topic = |name: &str| {
        let t = &seen["topics"][name];
        assert!(t["messages"].as_u64().unwrap_or(0) > 0, "nothing received on {name}: {seen:#}");
        t.clone()
    };
    let images = topic("ingest/image");
    assert_eq!(images["schema"], "foxglove.RawImage");
    assert_eq!(images["sizes"], serde_json::json!(["128x96 rgb8"]));
    assert_eq!(topic("ingest/depth")["sizes"], serde_json::json!(["128x96 32FC1"]));
    // The recording has ground truth, which places `camera`; the estimate is beside it.
    assert_eq!(topic("tracker/camera_frame")["children"], serde_json::json!(["tracked"]));
    assert_eq!(topic("ingest/gt_pose")["children"], serde_json::json!(["camera"]));
    assert_eq!(topic("tracker/keyframes")["children"], serde_json::json!(["keyframe"]));
    assert_eq!(topic("renderer/image")["sizes"], serde_json::json!(["128x96 rgb8"]));
    assert_eq!(topic("renderer/truth")["sizes"], serde_json::json!(["128x96 rgb8"]));
    assert_eq!(topic("renderer/depth")["schema"], "foxglove.RawImage");
    let metrics = topic("metrics/view");
    assert_eq!(metrics["schema"], "newton.ViewMetrics");
    assert!(metrics["max_psnr"].as_f64().unwrap() > 10.0, "{metrics}");
    let scene = topic("allocator/scene");
    assert_eq!(scene["frames"], serde_json::json!(["keyframe"]), "models are locked to their anchor keyframes");
    assert!(scene["max_entities"].as_u64().unwrap() >= 2, "{scene}");
    // Our own messages come in our schemas; the snapshots stay out.
    assert_eq!(topic("tracker/keyframe")["schema"], "newton.Keyframe");
    let advertised: Vec<&str> = seen["advertised"].as_array().unwrap().iter().map(|t| t.as_str().unwrap()).collect();
    assert!(!advertised.iter().any(|t| t.ends_with("/snapshot")), "{advertised:?}");
    // Every topic the Foxglove layout in the repository shows is served.
    for t in layout_topics() {
        assert!(
            advertised.contains(&t.as_str()),
            "tools/foxglove-layout.json shows {t}, which the view does not serve"
        );
    }
}

/// The topics tools/foxglove-layout.json names: image panels' topics, the
/// 3D panel's topic settings, and the "quoted" topics of message paths.
fn layout_topics() -> Vec<String> {
    let text = std::fs::read_to_string(repo().join("tools/foxglove-layout.json")).unwrap();
    let layout: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut topics = Vec::new();
    for (panel, config) in layout["configById"].as_object().unwrap() {
        for key in ["imageTopic", "calibrationTopic"] {
            topics.extend(config["imageMode"][key].as_str().map(String::from));
        }
        if panel.starts_with("3D!") {
            topics.extend(config["topics"].as_object().unwrap().keys().cloned());
        }
        let paths = config["paths"].as_array().into_iter().flatten().filter_map(|p| p["value"].as_str());
        for path in paths.chain(config["topicPath"].as_str()) {
            topics.extend(path.split('"').nth(1).map(String::from));
        }
    }
    assert!(topics.len() >= 8, "{topics:?}");
    topics
}

#[test]
fn a_view_address_in_use_stops_the_run_before_it_starts() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let dir = tempfile::tempdir().unwrap();
    let o = newton().args(["run", "--out", dir.path().to_str().unwrap(), "--view", &addr]).output().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("--view {addr}: cannot serve the live view")), "{err}");
    let o = newton().args(["run", "--view", "8765"]).output().unwrap();
    assert!(stderr(&o).contains("give ADDR:PORT"), "{}", stderr(&o));
}
