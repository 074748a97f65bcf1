//! Every stage in its own `newton stage` process, joined through a real
//! zenohd router on loopback, records the same messages as the embedded run.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A zenohd router on a free loopback port, killed on drop; returns it and its endpoint.
fn start_router() -> (Killed, String) {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let router = Command::new("zenohd")
        .args(["--listen", &endpoint, "--no-multicast-scouting"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("zenohd is needed on PATH (cargo install zenohd --locked --version 1.10.2): {e}"));
    let router = Killed(router);
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "zenohd did not listen on {endpoint}");
        std::thread::sleep(Duration::from_millis(100));
    }
    (router, endpoint)
}

#[test]
fn stages_in_separate_processes_through_zenohd_match_the_embedded_run() {
    let (_router, endpoint) = start_router();

    let dist = tempfile::tempdir().unwrap();
    let mut bus = vec![
        "--set".to_string(),
        "bus.mode=client".to_string(),
        "--set".to_string(),
        format!("bus.connect=[\"{endpoint}\"]"),
    ];
    bus.extend(fast_mapping_args());
    let mut procs = Vec::new();
    for name in ["recorder", "metrics", "renderer", "trainer", "allocator", "tracker", "ingest"] {
        let mut c = newton();
        c.args(["stage", name]).args(&bus).stdout(Stdio::piped()).stderr(Stdio::piped());
        if name == "recorder" {
            c.arg("--out").arg(dist.path());
        }
        procs.push((name, c.spawn().unwrap()));
    }
    for (name, p) in procs {
        let out = p.wait_with_output().unwrap();
        assert!(out.status.success(), "{name} failed: {}", String::from_utf8_lossy(&out.stderr));
    }

    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &[]);
    let a = LoadedRecording::load(&emb.path().join("run.mcap")).unwrap();
    let b = LoadedRecording::load(&dist.path().join("run.mcap")).unwrap();
    assert!(a.damage.is_empty() && b.damage.is_empty());
    assert_eq!(a.topics.keys().collect::<Vec<_>>(), b.topics.keys().collect::<Vec<_>>());
    for (t, msgs) in &a.topics {
        assert_eq!(msgs.len(), b.topics[t].len(), "{} counts", t.name());
        assert!(msgs == &b.topics[t], "{} payloads differ", t.name());
    }
    // Lockstep: even the files agree, but for the recorded pipeline text.
    assert_ne!(a.pipeline_toml, b.pipeline_toml);
}

#[test]
fn replay_publish_reaches_a_python_zenoh_subscriber() {
    use std::io::{BufRead, BufReader};
    let rec_dir = tempfile::tempdir().unwrap();
    run_default(rec_dir.path(), &[]);
    let rec = LoadedRecording::load(&rec_dir.path().join("run.mcap")).unwrap();
    let total: usize = rec.topics.values().map(Vec::len).sum();

    let (_router, endpoint) = start_router();
    let mut py = python()
        .arg(repo().join("tests/python/zenoh_count.py"))
        .args([&endpoint, "newton/default/**", &total.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 runs");
    let mut lines = BufReader::new(py.stdout.take().unwrap()).lines();
    let first = lines.next().and_then(|l| l.ok()).unwrap_or_default();
    assert_eq!(first, "ready", "the python subscriber did not start (pip install eclipse-zenoh==1.10.2)");
    run_ok(&[
        "replay",
        rec_dir.path().join("run.mcap").to_str().unwrap(),
        "--publish",
        "--speed",
        "0",
        "--set",
        "bus.mode=client",
        "--set",
        &format!("bus.connect=[\"{endpoint}\"]"),
    ]);
    let counts: serde_json::Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
    assert!(py.wait().unwrap().success());
    for (topic, msgs) in &rec.topics {
        assert_eq!(counts[topic.key("default")].as_u64(), Some(msgs.len() as u64), "{}", topic.name());
    }
}

#[test]
fn an_external_tracker_in_python_drives_the_pipeline() {
    let (_router, endpoint) = start_router();
    let tmp = tempfile::tempdir().unwrap();
    let schemas = tmp.path().join("newton.fds");
    run_ok(&["schemas", "--out", schemas.to_str().unwrap()]);
    let mut sets = vec!["--set".to_string(), "bus.mode=client".into(), "--set".into(), format!("bus.connect=[\"{endpoint}\"]"), "--set".into(), "stages.tracker.kind=external".into()];
    sets.extend(fast_mapping_args());
    let out = tmp.path().join("run");
    let mut procs = Vec::new();
    for name in ["recorder", "metrics", "renderer", "trainer", "allocator", "tracker", "ingest"] {
        let mut c = newton();
        c.args(["stage", name]).args(&sets).stdout(Stdio::piped()).stderr(Stdio::piped());
        if name == "recorder" {
            c.arg("--out").arg(&out);
        }
        procs.push((name, c.spawn().unwrap()));
    }
    let peer = python()
        .arg(repo().join("tests/python/external_tracker.py"))
        .args([endpoint.as_str(), schemas.to_str().unwrap(), "default", "3"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs");
    procs.push(("external (python)", peer));
    for (name, p) in procs {
        let o = p.wait_with_output().unwrap();
        assert!(o.status.success(), "{name} failed: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    }
    let rec = LoadedRecording::load(&out.join("run.mcap")).unwrap();
    assert!(rec.damage.is_empty());
    let kfs = &rec.topics[&newton_msgs::topics::TRACKER_KEYFRAME];
    assert_eq!(kfs.len(), 67, "every third of the 201 frames");
    assert_eq!(rec.topics[&newton_msgs::topics::EXTERNAL_KEYFRAME].len(), 67, "the peer's messages are recorded too");
    // Forwarded keyframes carry the frames' ground-truth poses.
    let frames = &rec.topics[&newton_msgs::topics::INGEST_FRAMES];
    for m in kfs {
        let k: newton_msgs::pb::Keyframe = newton_msgs::decode("tracker/keyframe", &m.payload).unwrap();
        let f: newton_msgs::pb::RgbdFrame = newton_msgs::decode("ingest/frames", &frames[k.frame_seq as usize].payload).unwrap();
        assert_eq!(k.pose, f.gt_pose);
        assert_eq!(k.header.unwrap().stage, "tracker");
    }
    assert!(rec.topics[&newton_msgs::topics::ALLOCATOR_ASSIGNMENT].len() >= 60);
    let o = run_ok(&["replay", out.join("run.mcap").to_str().unwrap(), "--stage", "tracker", "--check"]);
    let line = stdout(&o);
    let (n, m) = line.trim().trim_end_matches(" identical").split_once('/').unwrap();
    assert_eq!(n, m, "{line}");
}
