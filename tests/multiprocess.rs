//! Every stage in its own `newton stage` process, joined through a real
//! zenohd router on loopback, records the same messages as the embedded run
//! (the trainer split into two worker processes).

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use std::process::Stdio;

/// The metrics stage's summary of a run (the mapping quality it measured).
fn metrics_of(dir: &std::path::Path) -> serde_json::Value {
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    s["metrics"].clone()
}

/// Every stage in its own process, the trainer as two worker processes:
/// the recording is the embedded two-worker run's, message for message, and
/// the metrics are those of the embedded run with one unsplit trainer.
#[test]
fn stages_and_two_trainer_workers_in_separate_processes_match_the_embedded_runs() {
    let (_router, endpoint) = start_router();

    let dist = tempfile::tempdir().unwrap();
    let mut bus = vec![
        "--set".to_string(),
        "bus.mode=client".to_string(),
        "--set".to_string(),
        format!("bus.connect=[\"{endpoint}\"]"),
        "--set".to_string(),
        "stages.trainer.workers=2".to_string(),
    ];
    bus.extend(fast_mapping_args());
    wait_all_ok(spawn_two_worker_stages(&bus, dist.path()));

    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &["stages.trainer.workers=2"]);
    assert_same_messages(&emb.path().join("run.mcap"), &dist.path().join("run.mcap"));
    let a = LoadedRecording::load(&emb.path().join("run.mcap")).unwrap();
    assert!(a.topics.keys().any(|t| t.name() == "trainer.2/handoff"), "the workers handed models over");

    let unsplit = tempfile::tempdir().unwrap();
    run_default(unsplit.path(), &[]);
    assert_eq!(
        metrics_of(unsplit.path()),
        metrics_of(dist.path()),
        "two worker processes map differently from one trainer"
    );

    // A worker that disagrees with the pipeline about the split is refused.
    let o = newton().args(["stage", "trainer", "--worker", "1/3"]).args(&bus).output().unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("stages.trainer.workers"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = newton().args(["stage", "trainer"]).args(&bus).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("--worker K/2"), "{}", String::from_utf8_lossy(&o.stderr));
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
        .stdin(Stdio::piped())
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
    // The publisher is done: the subscriber stops once nothing more comes.
    drop(py.stdin.take().map(|mut i| std::io::Write::write_all(&mut i, b"done\n")));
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
    let mut sets = vec![
        "--set".to_string(),
        "bus.mode=client".into(),
        "--set".into(),
        format!("bus.connect=[\"{endpoint}\"]"),
        "--set".into(),
        "stages.tracker.kind=external".into(),
    ];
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
    wait_all_ok(procs);
    let rec = LoadedRecording::load(&out.join("run.mcap")).unwrap();
    assert!(rec.damage.is_empty());
    let kfs = &rec.topics[&newton_msgs::topics::TRACKER_KEYFRAME];
    assert_eq!(kfs.len(), 67, "every third of the 201 frames");
    assert_eq!(rec.topics[&newton_msgs::topics::EXTERNAL_KEYFRAME].len(), 67, "the peer's messages are recorded too");
    // Forwarded keyframes carry the frames' ground-truth poses.
    let frames = &rec.topics[&newton_msgs::topics::INGEST_FRAMES];
    for m in kfs {
        let k: newton_msgs::pb::Keyframe = newton_msgs::decode("tracker/keyframe", &m.payload).unwrap();
        let f: newton_msgs::pb::RgbdFrame =
            newton_msgs::decode("ingest/frames", &frames[k.frame_seq as usize].payload).unwrap();
        assert_eq!(k.pose, f.gt_pose);
        assert_eq!(k.header.unwrap().stage, "tracker");
    }
    assert!(rec.topics[&newton_msgs::topics::ALLOCATOR_ASSIGNMENT].len() >= 60);
    let o = run_ok(&["replay", out.join("run.mcap").to_str().unwrap(), "--stage", "tracker", "--check"]);
    let line = stdout(&o);
    let (n, m) = line.trim().trim_end_matches(" identical").split_once('/').unwrap();
    assert_eq!(n, m, "{line}");
}

/// The renderer's query API from Python: a render of any pose while the
/// run goes on, and a clear refusal of a bad request.
#[test]
fn a_python_caller_renders_a_pose_through_the_query_api() {
    use std::io::{BufRead, BufReader};
    let (_router, endpoint) = start_router();
    let tmp = tempfile::tempdir().unwrap();
    let schemas = tmp.path().join("newton.fds");
    run_ok(&["schemas", "--out", schemas.to_str().unwrap()]);
    let mut py = python()
        .arg(repo().join("tests/python/render_query.py"))
        .args([endpoint.as_str(), schemas.to_str().unwrap(), "default", "20"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 runs");
    let mut lines = BufReader::new(py.stdout.take().unwrap()).lines();
    assert_eq!(
        lines.next().and_then(|l| l.ok()).unwrap_or_default(),
        "ready",
        "the python caller did not start (pip install eclipse-zenoh==1.10.2 protobuf)"
    );
    let mut run = newton();
    run.args(["run", "--out", tmp.path().join("run").to_str().unwrap()])
        .args(["--set", "bus.mode=client", "--set", &format!("bus.connect=[\"{endpoint}\"]")])
        .args([
            "--set",
            "run.mode=live",
            "--set",
            "run.live_speed=1",
            "--set",
            "stages.trainer.snapshot_every_keyframes=5",
        ])
        .args(fast_mapping_args())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let run = Killed(run.spawn().unwrap());
    let answer: serde_json::Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
    assert!(py.wait().unwrap().success(), "{answer}");
    let (w, h) = (answer["width"].as_u64().unwrap(), answer["height"].as_u64().unwrap());
    assert_eq!((w, h), (128, 96), "{answer}");
    assert_eq!(answer["rgb_bytes"].as_u64(), Some(w * h * 3));
    assert_eq!(answer["depth_bytes"].as_u64(), Some(w * h * 4));
    assert!(!answer["models"].as_array().unwrap().is_empty(), "{answer}");
    let mean = answer["mean_rgb"].as_f64().unwrap();
    assert!(mean > 5.0 && mean < 250.0, "a render, not a blank image: {answer}");
    assert!(answer["refused"].as_str().unwrap_or_default().contains("0x96"), "{answer}");
    assert!(
        !answer["snapshot_models"].as_array().unwrap().is_empty(),
        "the trainer answers with its snapshots: {answer}"
    );
    assert!(answer["fresh_models"].as_array().is_some_and(|m| !m.is_empty()), "a fresh render: {answer}");
    let mut run = run;
    let status = run.0.wait().unwrap();
    assert!(status.success(), "the run failed");

    // A live run at stream rate (with the trainer's idle steps, as many as
    // the machine's load left room for; newton-dataflow's runtime tests
    // show they happen) replays exactly.
    let rec_path = tmp.path().join("run/run.mcap");
    let o = run_ok(&["replay", rec_path.to_str().unwrap(), "--stage", "trainer", "--check"]);
    let line = stdout(&o);
    let (n, m) = line.lines().next().unwrap().trim_end_matches(" identical").split_once('/').unwrap();
    assert_eq!(n, m, "{line}");
}

/// Waits for `child` up to `deadline`; kills it and fails if it hangs.
fn wait_within(name: &str, mut child: std::process::Child, deadline: std::time::Instant) -> std::process::Output {
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("{name} hung after the fault: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    child.wait_with_output().unwrap()
}

/// Every stage of a run as its own process; the trainer's log (RUST_LOG
/// info for the runtime) is read by a thread that says when data flows.
struct Processes {
    procs: Vec<(&'static str, std::process::Child)>,
    trainer_log: Option<std::thread::JoinHandle<String>>,
}

impl Processes {
    fn start(bus: &[String], out: &std::path::Path) -> Processes {
        use std::io::BufRead;
        let mut procs = Vec::new();
        for name in ["recorder", "metrics", "renderer", "trainer", "allocator", "tracker", "ingest"] {
            let mut c = newton();
            // The recorder's recording, the stages' checkpoints.
            c.args(["stage", name]).args(bus).arg("--out").arg(out).stdout(Stdio::piped()).stderr(Stdio::piped());
            if name == "trainer" {
                c.env("RUST_LOG", "warn,newton_dataflow=info");
            }
            procs.push((name, c.spawn().unwrap()));
        }
        let trainer = &mut procs.iter_mut().find(|(n, _)| *n == "trainer").unwrap().1;
        let lines = std::io::BufReader::new(trainer.stderr.take().unwrap()).lines();
        let (tx, rx) = std::sync::mpsc::channel();
        let trainer_log = std::thread::spawn(move || {
            let mut all = String::new();
            for line in lines.map_while(Result::ok) {
                if line.contains("trainer: running") {
                    let _ = tx.send(());
                }
                all += &line;
                all.push('\n');
            }
            all
        });
        rx.recv_timeout(std::time::Duration::from_secs(120)).expect("the trainer never started running");
        Processes { procs, trainer_log: Some(trainer_log) }
    }

    /// Waits for every process up to `deadline` (failing the test on a
    /// hang): each one's exit status and stderr.
    fn wait(mut self, deadline: std::time::Instant) -> Ends {
        let mut ends = Vec::new();
        for (name, child) in std::mem::take(&mut self.procs) {
            let out = wait_within(name, child, deadline);
            let mut err = String::from_utf8_lossy(&out.stderr).into_owned();
            if name == "trainer" {
                err += &self.trainer_log.take().unwrap().join().unwrap();
            }
            ends.push((name, out.status.success(), err));
        }
        ends
    }
}

/// zenohd killed and started again on its port a second later, mid-run:
/// the participants reconnect, each subscriber asks the publishers' resend
/// caches (`bus.resend_depth`) for what was lost in flight, and the
/// lockstep recording is the embedded run's, message for message.
#[test]
fn a_restarted_router_loses_nothing() {
    // Generous deadlines: on a loaded machine (CI runs these tests at once
    // on 2 cores) a client took over 5 s to reconnect and announce itself.
    let mut sets = vec!["bus.stall_timeout_s=30".to_string(), "bus.presence_timeout_s=30".to_string()];
    sets.extend(FAST_MAPPING.iter().map(|s| s.to_string()));
    let (dir, ends) = across_a_router_restart(&sets, 2, 120);
    for (name, ok, err) in &ends {
        assert!(*ok, "{name} failed after the router restarted: {err}");
    }
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &[]);
    assert_same_messages(&emb.path().join("run.mcap"), &dir.path().join("run.mcap"));
}

/// Without resend caches (`bus.resend_depth = 0`) a restarted router loses
/// what was in flight and the lockstep run stalls: every process must then
/// end by the stall deadline with an error that says so, never hang (a run
/// that happens to lose nothing and finishes passes too).
#[test]
fn a_restarted_router_without_resend_caches_never_leaves_the_run_hanging() {
    let sets = ["bus.stall_timeout_s=10".to_string(), "bus.resend_depth=0".to_string()];
    let (dir, ends) = across_a_router_restart(&sets, 3, 90);
    let all_ok = ends.iter().all(|(_, ok, _)| *ok);
    for (name, ok, err) in &ends {
        let named = err.contains("made no progress") || err.contains("before finishing");
        assert!(all_ok || (!ok && named), "{name} (exit ok: {ok}): {err}");
    }
    let o = newton().args(["inspect"]).arg(dir.path().join("run.mcap")).output().unwrap();
    assert_eq!(o.status.code(), Some(if all_ok { 0 } else { 1 }), "{}", stdout(&o));
}

/// The router in its own network namespace behind a faulty link (5% of
/// packets lost each way, 20 ms delay each way, and a 5 s outage mid-run,
/// `tests/python/link_emulator.py`; the stages stay in this namespace): the
/// lockstep recording is the embedded run's, message for message. The
/// outage leaves TCP backing off, so links stay silent for several seconds
/// more: with zenoh's default 10 s lease at both ends (`bus.lease_s`, and
/// `lease` in `tools/zenohd.json5`) 3 of 8 runs lost a link and failed. Needs root (CAP_NET_ADMIN) for `ip netns` and
/// TUN devices, as CI has.
#[test]
fn a_lossy_slow_link_with_an_outage_changes_nothing_in_the_recording() {
    use std::io::{BufRead, Write};
    let namespace = format!("newton-faults-{}", std::process::id());
    // Addresses of this test process's own (another test run may hold others).
    let subnet = format!("10.77.{}", std::process::id() % 250);
    let (here, there) = (format!("{subnet}.2"), format!("{subnet}.1"));
    let mut link = python()
        .arg(repo().join("tests/python/link_emulator.py"))
        .args([&namespace, &here, &there, "0.05", "20", "1"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut said = std::io::BufReader::new(link.stdout.take().unwrap()).lines();
    let first = said.next().and_then(Result::ok).unwrap_or_default();
    if first != "ready" {
        let o = link.wait_with_output().unwrap();
        panic!("the link emulator did not start (it needs root for ip netns and /dev/net/tun): {}", stderr(&o));
    }
    let mut link = Link { commands: link.stdin.take(), child: link };

    let port = free_port();
    let endpoint = format!("tcp/{there}:{port}");
    let router = std::process::Command::new("ip")
        .args(["netns", "exec", &namespace, "zenohd", "-c"])
        .arg(repo().join("tools/zenohd.json5"))
        .args(["--listen", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let router = Killed(router);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while std::net::TcpStream::connect((there.as_str(), port)).is_err() {
        assert!(std::time::Instant::now() < deadline, "zenohd did not listen on {endpoint} in {namespace}");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }

    let mut sets = vec!["bus.stall_timeout_s=60".to_string(), "bus.presence_timeout_s=30".to_string()];
    sets.extend(FAST_MAPPING.iter().map(|s| s.to_string()));
    let dir = tempfile::tempdir().unwrap();
    let procs = Processes::start(&client_of(&endpoint, &sets), dir.path());
    std::thread::sleep(std::time::Duration::from_secs(3));
    writeln!(link.commands.as_mut().unwrap(), "outage 5").unwrap();
    assert_eq!(said.next().and_then(Result::ok).as_deref(), Some("outage over"));
    let ends = procs.wait(std::time::Instant::now() + std::time::Duration::from_secs(400));
    drop(router);
    drop(link.commands.take()); // EOF: the emulator prints its counts
    let counts: serde_json::Value =
        serde_json::from_str(&said.next().and_then(Result::ok).unwrap_or_default()).unwrap_or_default();
    drop(link);
    eprintln!("link: {counts}");
    let failed: Vec<String> = ends.iter().filter(|e| !e.1).map(|(name, _, err)| format!("{name}: {err}")).collect();
    assert!(failed.is_empty(), "failed across the faulty link:\n{}", failed.join("\n"));
    // The faults happened: packets were lost, and dropped during the outage.
    assert!(counts["lost"].as_u64().unwrap_or(0) > 0, "{counts}");
    assert!(counts["outage_dropped"].as_u64().unwrap_or(0) > 0, "{counts}");
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &[]);
    assert_same_messages(&emb.path().join("run.mcap"), &dir.path().join("run.mcap"));
}

/// The link emulator: closing its stdin ends it, and it then deletes its
/// namespace (a kill would leave the namespace behind).
struct Link {
    child: std::process::Child,
    commands: Option<std::process::ChildStdin>,
}

impl Drop for Link {
    fn drop(&mut self) {
        drop(self.commands.take());
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while matches!(self.child.try_wait(), Ok(None)) && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A multi-process run with `sets` whose zenohd is killed `after_s`
/// seconds into mapping and started again on its port a second later; the
/// run's folder and each process's end, waited for up to `wait_s`.
fn across_a_router_restart(sets: &[String], after_s: u64, wait_s: u64) -> (tempfile::TempDir, Ends) {
    let port = free_port();
    let (router, endpoint) = start_router_on(port);
    let dir = tempfile::tempdir().unwrap();
    let procs = Processes::start(&client_of(&endpoint, sets), dir.path());
    std::thread::sleep(std::time::Duration::from_secs(after_s));
    drop(router);
    std::thread::sleep(std::time::Duration::from_secs(1));
    let (_router, _) = start_router_on(port);
    let ends = procs.wait(std::time::Instant::now() + std::time::Duration::from_secs(wait_s));
    (dir, ends)
}

/// Each process's name, whether it exited 0, and its stderr.
type Ends = Vec<(&'static str, bool, String)>;

/// Two recordings hold the same topics and, topic by topic, the same payloads.
fn assert_same_messages(a: &std::path::Path, b: &std::path::Path) {
    let a = LoadedRecording::load(a).unwrap();
    let b = LoadedRecording::load(b).unwrap();
    assert!(a.damage.is_empty() && b.damage.is_empty());
    assert_eq!(a.topics.keys().collect::<Vec<_>>(), b.topics.keys().collect::<Vec<_>>());
    for (t, msgs) in &a.topics {
        assert_eq!(msgs.len(), b.topics[t].len(), "{} counts", t.name());
        assert!(msgs == &b.topics[t], "{} payloads differ", t.name());
    }
}

/// `--set` arguments of a process connecting to the router at `endpoint`,
/// with `extra` settings.
fn client_of(endpoint: &str, extra: &[String]) -> Vec<String> {
    let sets = ["bus.mode=client".to_string(), format!("bus.connect=[\"{endpoint}\"]")];
    sets.iter().chain(extra).flat_map(|s| ["--set".to_string(), s.clone()]).collect()
}

/// One process of a multi-process run killed with SIGKILL in the middle of
/// the run: every other process stops within seconds with a non-zero exit
/// and an error naming it, and the recording is readable (`newton inspect`
/// exits 1: the run is incomplete, or the file was never closed).
fn kill_one_process(victim: &str, mode: &str) -> (tempfile::TempDir, String) {
    let (_router, endpoint) = start_router();
    let dir = tempfile::tempdir().unwrap();
    let bus = client_of(&endpoint, &["bus.presence_timeout_s=2".to_string(), format!("run.mode={mode}")]);
    // Kill it a few seconds after data starts flowing (the whole run takes about a minute).
    let mut procs = Processes::start(&bus, dir.path());
    std::thread::sleep(std::time::Duration::from_secs(4));
    // The recorder writes a chunk only once it is full and compressed, so
    // wait for the first one (the file grows past its header) before a
    // kill: what it then holds must be readable.
    let recording = dir.path().join("run.mcap");
    let wait_from = std::time::Instant::now();
    while std::fs::metadata(&recording).map_or(0, |m| m.len()) < 64 << 10 && wait_from.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let i = procs.procs.iter().position(|(n, _)| *n == victim).unwrap();
    let (_, mut killed_child) = procs.procs.remove(i);
    killed_child.kill().unwrap();
    killed_child.wait().unwrap();
    let killed = std::time::Instant::now();

    for (name, ok, err) in procs.wait(killed + std::time::Duration::from_secs(60)) {
        assert!(!ok, "{name} exited 0 after {victim} died: {err}");
        // Who left, as this process saw it: the victim, and on a loaded
        // machine maybe others that stopped before this one looked.
        let left = err.lines().find_map(|l| l.split_once(" left run ")).map_or("", |(who, _)| who);
        let named = left.rsplit(": ").next().unwrap_or("").split(", ").any(|n| n == victim);
        assert!(named && err.contains("before finishing"), "{name}: {err}");
    }
    assert!(killed.elapsed().as_secs_f64() < 30.0, "stopping took {:?}", killed.elapsed());

    let rec = LoadedRecording::load(&dir.path().join("run.mcap")).unwrap();
    let frames = rec.topics.iter().find(|(t, _)| t.name() == "ingest/frames").map_or(0, |(_, m)| m.len());
    assert!(frames > 0, "the recording holds the frames before the fault");
    let o = newton().args(["inspect"]).arg(dir.path().join("run.mcap")).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    (dir, stdout(&o))
}

/// `victim`'s process killed with SIGKILL part way (after its second
/// checkpoint, at 8 s of the 20 s stream) and started again a second later
/// with the same command: it restores its checkpoint, fetches what it
/// missed from the recorder and catches up while the others wait, and the
/// recording holds, topic by topic, the embedded run's messages. No resend
/// caches, so what it missed can only come from the recorder. Returns the
/// restarted process's log.
fn kill_and_start_again(victim: &'static str) -> String {
    let (_router, endpoint) = start_router();
    let bus = client_of(&endpoint, &rejoin_sets());
    let dir = tempfile::tempdir().unwrap();
    let mut procs = Processes::start(&bus, dir.path());
    wait_for_checkpoints(dir.path(), victim, 2);
    let i = procs.procs.iter().position(|(n, _)| *n == victim).unwrap();
    let (_, mut killed) = procs.procs.remove(i);
    killed.kill().unwrap();
    killed.wait().unwrap();
    std::thread::sleep(std::time::Duration::from_secs(1));
    let again = newton()
        .args(["stage", victim])
        .args(&bus)
        .arg("--out")
        .arg(dir.path())
        .env("RUST_LOG", "warn,newton_dataflow=info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let again = wait_within(victim, again, std::time::Instant::now() + std::time::Duration::from_secs(300));
    let log = stderr(&again);
    assert!(again.status.success(), "{victim} started again: {log}");
    let ends = procs.wait(std::time::Instant::now() + std::time::Duration::from_secs(60));
    let failed: Vec<String> = ends.iter().filter(|e| !e.1).map(|(name, _, err)| format!("{name}: {err}")).collect();
    assert!(failed.is_empty(), "failed after {victim}'s restart:\n{}", failed.join("\n"));
    assert!(log.contains("rejoining after the step at 8.000 s"), "{log}");
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &[]);
    assert_same_messages(&emb.path().join("run.mcap"), &dir.path().join("run.mcap"));
    log
}

/// Every process of a multi-process run killed with SIGKILL after the
/// trainer's second checkpoint (a power cut), then all started again, the
/// recorder with `--resume`: it keeps the killed recording's steps, every
/// stage rejoins from its newest checkpoint that recording covers, and the
/// recording equals the embedded run's, topic by topic.
#[test]
fn a_killed_multiprocess_run_goes_on_with_the_recorder_resumed() {
    let (_router, endpoint) = start_router();
    let bus = client_of(&endpoint, &rejoin_sets());
    let dir = tempfile::tempdir().unwrap();
    let procs = Processes::start(&bus, dir.path());
    wait_for_checkpoints(dir.path(), "trainer", 2);
    for (_, mut p) in procs.procs {
        p.kill().unwrap();
        p.wait().unwrap();
    }
    std::thread::sleep(std::time::Duration::from_secs(1));
    // A fresh recorder would overwrite what the checkpoints go on from.
    let o = newton().args(["stage", "recorder"]).args(&bus).arg("--out").arg(dir.path()).output().unwrap();
    assert!(!o.status.success() && stderr(&o).contains("--resume"), "{}", stderr(&o));
    let mut again = Vec::new();
    for name in ["recorder", "metrics", "renderer", "trainer", "allocator", "tracker", "ingest"] {
        let mut c = newton();
        c.args(["stage", name]).args(&bus).arg("--out").arg(dir.path());
        if name == "recorder" {
            c.arg("--resume");
        }
        c.env("RUST_LOG", "warn,newton_dataflow=info").stdout(Stdio::piped()).stderr(Stdio::piped());
        again.push((name, c.spawn().unwrap()));
    }
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    for (name, child) in again {
        let o = wait_within(name, child, deadline);
        let log = stderr(&o);
        assert!(o.status.success(), "{name} started again: {log}");
        let said =
            if name == "recorder" { "going on with run `default` after the step" } else { "rejoining after the step" };
        assert!(log.contains(said), "{name}: {log}");
    }
    assert!(dir.path().join("run.interrupted.mcap").exists());
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &[]);
    assert_same_messages(&emb.path().join("run.mcap"), &dir.path().join("run.mcap"));
}

/// Settings of the restart tests: time to restart, a checkpoint every 4 s
/// of stream, and no resend caches, so what a restarted stage missed can
/// only come from the recorder.
fn rejoin_sets() -> Vec<String> {
    let mut sets: Vec<String> =
        ["bus.presence_timeout_s=60", "bus.stall_timeout_s=60", "record.checkpoint_every_s=4", "bus.resend_depth=0"]
            .map(String::from)
            .into();
    sets.extend(FAST_MAPPING.iter().map(|s| s.to_string()));
    sets
}

#[test]
fn a_killed_trainer_started_again_rejoins_and_the_recording_is_the_embedded_runs() {
    let log = kill_and_start_again("trainer");
    assert!(log.contains("caught up with"), "{log}");
}

/// The source, restarted, takes the steps after its checkpoint again
/// without waiting on its consumers for them (they took them once).
#[test]
fn a_killed_ingest_started_again_rejoins_and_the_recording_is_the_embedded_runs() {
    kill_and_start_again("ingest");
}

#[test]
fn a_killed_trainer_stops_every_other_process_with_an_error_naming_it() {
    let (dir, inspected) = kill_one_process("trainer", "lockstep");
    assert!(inspected.contains("INCOMPLETE: trainer left run"), "{inspected}");
    // The killed run replays from the renderer: up to the trainer's last step, then the end.
    let o = newton()
        .args(["replay"])
        .arg(dir.path().join("run.mcap"))
        .args(["--from", "renderer", "--out"])
        .arg(dir.path().join("again"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("trainer: the recording ends before it finished"), "{}", stderr(&o));
}

#[test]
fn a_killed_recorder_stops_every_stage_with_an_error_naming_it() {
    let (_dir, inspected) = kill_one_process("recorder", "lockstep");
    assert!(inspected.contains("did not close this file"), "{inspected}");
    assert!(inspected.contains("the file was not closed"), "{inspected}");
    // The writer writes a chunk only once it is compressed, so every chunk
    // in the file is whole (the unit tests of mcap_read cover a chunk cut
    // short, as other writers leave them).
    assert!(!inspected.contains("never closed"), "{inspected}");
}

#[test]
fn a_killed_trainer_in_live_mode_stops_every_other_process_too() {
    let (_dir, inspected) = kill_one_process("trainer", "live");
    assert!(inspected.contains("trainer left run"), "{inspected}");
}

/// `newton stage recorder` learns the topics from the pipeline alone: it
/// starts, and waits for the stages, even where building them would fail
/// (a data set that does not exist, a GPU backend with no adapter).
#[test]
fn the_recorder_starts_without_opening_any_data_set_or_device() {
    let (_router, endpoint) = start_router();
    let tmp = tempfile::tempdir().unwrap();
    let o = newton()
        .args(["stage", "recorder", "--out", tmp.path().join("run").to_str().unwrap()])
        .args(["--set", "bus.mode=client", "--set", &format!("bus.connect=[\"{endpoint}\"]")])
        .args(["--set", "bus.join_timeout_s=2", "--set", "stages.ingest.path=/nonexistent/room.mcap"])
        .args(["--set", "stages.trainer.backend=wgpu", "--set", "stages.renderer.backend=wgpu"])
        .env("NEWTON_WGPU_ADAPTER", "no-such-adapter")
        .output()
        .unwrap();
    let err = stderr(&o);
    assert!(!o.status.success(), "nobody joined, so the recorder fails: {err}");
    assert!(err.contains("recorder: waited 2 s for ingest, tracker"), "it waited for the stages: {err}");
    assert!(!err.contains("nonexistent") && !err.contains("adapter"), "it opened nothing: {err}");
}

/// A stranger on an open bus injects messages into a multi-process run
/// (issue 16): every 50 ms, with the sequence number after the last one it
/// saw on the topic, so that each forgery races the real message that the
/// consumers expect next (whichever arrives second conflicts with the
/// first). The run stops with an error naming the topic and seq, and the
/// recording says it is incomplete: it never ends complete with a map the
/// stranger changed.
fn injected_into_a_run(topic: newton_msgs::Topic, forge: fn(u64) -> Vec<u8>) {
    use newton_dataflow::{BusConfig, BusMode, Envelope};
    use std::sync::atomic::{AtomicBool, Ordering};
    let (_router, endpoint) = start_router();
    let dir = tempfile::tempdir().unwrap();
    let mut extra = vec!["bus.presence_timeout_s=2".to_string()];
    extra.extend(FAST_MAPPING.iter().map(|s| s.to_string()));
    let procs = Processes::start(&client_of(&endpoint, &extra), dir.path());
    let cfg = BusConfig { mode: BusMode::Client, connect: vec![endpoint.clone()], ..BusConfig::default() };
    let stranger = newton_dataflow::Bus::open(&cfg, "default").unwrap();
    // The next seq on the topic: one after the last real message seen (the
    // stranger's session also delivers its own forgeries to itself).
    let next = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let _watching = {
        let next = next.clone();
        stranger.subscribe_callback(topic, move |m| {
            if m.payload[..] != forge(m.seq)[..] {
                next.fetch_max(m.seq + 1, Ordering::SeqCst);
            }
        })
    }
    .unwrap();
    let running = std::sync::Arc::new(AtomicBool::new(true));
    let forging = {
        let (running, stranger) = (running.clone(), stranger.clone());
        std::thread::spawn(move || {
            let p = stranger.publisher(topic).unwrap();
            while running.load(Ordering::SeqCst) {
                let seq = next.load(Ordering::SeqCst);
                let _ = p.put(&Envelope { topic, seq, stamp_ns: seq * 100_000_000, payload: forge(seq).into() });
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        })
    };
    let ends = procs.wait(std::time::Instant::now() + std::time::Duration::from_secs(90));
    running.store(false, Ordering::SeqCst);
    forging.join().unwrap();
    let names_it = |err: &str| err.lines().any(|l| l.contains(&topic.name()) && l.contains(" seq "));
    let named: Vec<_> = ends.iter().filter(|(_, ok, err)| !ok && names_it(err)).collect();
    assert!(!named.is_empty(), "no process stopped naming {} and a seq: {ends:?}", topic.name());
    for (name, _, err) in &named {
        eprintln!("{name}: {}", err.lines().rev().find(|l| l.contains(&topic.name())).unwrap_or_default());
    }
    let o = newton().args(["inspect"]).arg(dir.path().join("run.mcap")).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "the recording says the run is incomplete: {}", stdout(&o));
}

fn forged_header(stage: &str, seq: u64) -> Option<newton_msgs::pb::Header> {
    let stamp_ns = seq * 100_000_000;
    Some(newton_msgs::pb::Header {
        schema_version: newton_msgs::SCHEMA_VERSION,
        stage: stage.into(),
        seq,
        stamp_ns,
        consumed: vec![],
    })
}

#[test]
fn an_injected_keyframe_with_a_nan_pose_stops_the_run_naming_its_topic() {
    injected_into_a_run(newton_msgs::topics::TRACKER_KEYFRAME.topic(), |seq| {
        let pose = newton_msgs::pb::Pose { tx: 1e30, ty: f64::NAN, qw: 1.0, ..Default::default() };
        newton_msgs::encode(&newton_msgs::pb::Keyframe {
            header: forged_header("tracker", seq),
            keyframe_id: seq,
            frame_seq: seq,
            pose: Some(pose),
            ..Default::default()
        })
    });
}

#[test]
fn an_injected_finished_watermark_stops_the_run_naming_its_topic() {
    // Forged without counting the stream: taken before the real watermarks
    // (the stranger forges from the start), it used to end every consumer's
    // input at once, and the run "completed" with no frame mapped.
    injected_into_a_run(newton_msgs::topics::INGEST_WATERMARK.topic(), |seq| {
        newton_msgs::encode(&newton_msgs::pb::Watermark {
            header: forged_header("ingest", seq),
            through_stamp_ns: seq * 100_000_000,
            finished: true,
            produced: vec![],
            partial: false,
        })
    });
}

#[test]
fn injected_garbage_stops_the_run_naming_its_topic() {
    injected_into_a_run(newton_msgs::topics::ALLOCATOR_ASSIGNMENT.topic(), |_| vec![0xff; 64]);
}
