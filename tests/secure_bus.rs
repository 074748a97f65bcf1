//! A secured multi-process run (issue 16): zenohd with user/password
//! authentication and access rules made by `tools/secure-bus.sh` (and the
//! same over TLS, checked without a whole run). While
//! the stages map, a session without a user is refused, and a stranger (a
//! user the router knows but no access rule names) and a viewer (allowed to
//! subscribe only) try to read, publish garbage into the run and query the
//! renderer. The stranger sees nothing, the viewer sees the run but changes
//! nothing, neither gets an answer to a query, and the recording equals the
//! plain embedded run's, message for message.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use newton_dataflow::Bus;
use newton_dataflow::{Ask, BusConfig, BusMode, Envelope};
use newton_dataflow::{AuthConfig, TlsConfig};
use newton_msgs::topics;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Reads one participant's `--set` flags as `secure-bus.sh` wrote them.
fn args_of(dir: &Path, who: &str) -> Vec<String> {
    std::fs::read_to_string(dir.join(format!("{who}.args"))).unwrap().lines().map(String::from).collect()
}

/// A bus session as an outsider would open one over `transport` (`tcp`,
/// or `tls` with the router's CA when `ca`), optionally as a user. `None`
/// when the router refuses the connection.
fn outsider(dir: &Path, transport: &str, port: u16, ca: bool, user: Option<(&str, &Path)>) -> Option<Bus> {
    let auth = user.map(|(u, pw)| AuthConfig {
        user: Some(u.to_string()),
        password_file: Some(pw.to_path_buf()),
        users_file: None,
    });
    let host = if transport == "tcp" { "127.0.0.1" } else { "localhost" };
    let cfg = BusConfig {
        mode: BusMode::Client,
        connect: vec![format!("{transport}/{host}:{port}")],
        join_timeout_s: 2.0,
        tls: ca.then(|| TlsConfig { root_ca: dir.join("ca.pem"), certificate: None, private_key: None, mutual: false }),
        auth,
        ..BusConfig::default()
    };
    Bus::open(&cfg, "default").ok()
}

/// Counts what a session receives on `topic`.
fn count(bus: &Bus, topic: newton_msgs::Topic) -> (Arc<AtomicU64>, newton_dataflow::Subscription) {
    let n = Arc::new(AtomicU64::new(0));
    let m = n.clone();
    let sub = bus
        .subscribe_callback(topic, move |_| {
            m.fetch_add(1, Ordering::SeqCst);
        })
        .unwrap();
    (n, sub)
}

/// `tools/secure-bus.sh` over `transport` into `tmp/secure`, plus a user `guest` that no
/// access rule names, and zenohd serving that configuration.
fn secured_router(tmp: &Path, transport: &str) -> (PathBuf, u16, Killed) {
    let dir = tmp.join("secure");
    let port = free_port();
    let o = Command::new("bash")
        .arg(repo().join("tools/secure-bus.sh"))
        .arg(&dir)
        .arg(port.to_string())
        .env("NEWTON", env!("CARGO_BIN_EXE_newton"))
        .env("TRANSPORT", transport)
        .output()
        .unwrap();
    assert!(o.status.success(), "secure-bus.sh: {}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(dir.join("guest.password"), "guest-password\n").unwrap();
    let users = std::fs::read_to_string(dir.join("users.txt")).unwrap();
    std::fs::write(dir.join("users.txt"), format!("{users}guest:guest-password\n")).unwrap();
    let router = serve_secured(&dir, port);
    (dir, port, router)
}

/// zenohd with the secured configuration in `dir`, listening on `port`.
fn serve_secured(dir: &Path, port: u16) -> Killed {
    let router = Command::new("zenohd")
        .arg("-c")
        .arg(dir.join("router.json5"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("zenohd on PATH");
    let router = Killed(router);
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "zenohd did not listen on {port}");
        std::thread::sleep(Duration::from_millis(100));
    }
    router
}

/// The secured router restarted mid-run: its access rules let each
/// publisher's resend cache answer, so nothing is lost and the recording
/// equals the plain embedded run's.
#[test]
fn a_restarted_secured_router_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, port, router) = secured_router(tmp.path(), "tcp");
    let out = tmp.path().join("run");
    let mut sets = args_of(&dir, "mapper");
    sets.extend(fast_mapping_args());
    // Generous deadlines: a loaded machine can take seconds to reconnect.
    for s in ["bus.stall_timeout_s=30", "bus.presence_timeout_s=30"] {
        sets.extend(["--set".to_string(), s.to_string()]);
    }
    sets.extend(["--set".to_string(), "stages.trainer.workers=2".to_string()]);
    let procs = spawn_two_worker_stages(&sets, &out);
    // Mid-run: a few seconds after the recorder opened its file.
    let deadline = Instant::now() + Duration::from_secs(120);
    while !out.join("run.mcap").exists() {
        assert!(Instant::now() < deadline, "the recorder never opened its file");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs(3));
    drop(router);
    std::thread::sleep(Duration::from_secs(1));
    let _router = serve_secured(&dir, port);
    wait_all_ok(procs);
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &["stages.trainer.workers=2"]);
    let plain = LoadedRecording::load(&emb.path().join("run.mcap")).unwrap();
    let secured = LoadedRecording::load(&out.join("run.mcap")).unwrap();
    assert!(secured.damage.is_empty());
    assert_eq!(plain.topics.keys().collect::<Vec<_>>(), secured.topics.keys().collect::<Vec<_>>());
    for (t, msgs) in &plain.topics {
        assert!(msgs == &secured.topics[t], "{} differs from the plain run", t.name());
    }
}

#[test]
fn strangers_and_viewers_can_neither_change_nor_query_a_secured_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, port, _router) = secured_router(tmp.path(), "tcp");

    // Outsiders connect first and stay through the run.
    assert!(outsider(&dir, "tcp", port, false, None).is_none(), "a session without a user is refused at the handshake");
    // A user the router knows but no rule names: denied everything.
    let stranger = outsider(&dir, "tcp", port, false, Some(("guest", &dir.join("guest.password"))));
    assert!(stranger.is_some(), "a known user connects");
    let viewer = outsider(&dir, "tcp", port, false, Some(("viewer", &dir.join("viewer.password"))))
        .expect("the viewer connects");
    let (viewer_saw, _vs) = count(&viewer, topics::INGEST_FRAMES.topic());
    let stranger_sub = stranger.as_ref().map(|b| count(b, topics::INGEST_FRAMES.topic()));

    let out = tmp.path().join("run");
    // Two trainer workers, as in tests/multiprocess.rs: a lockstep run of
    // split workers records the same bytes in one process or many.
    let mut sets = args_of(&dir, "mapper");
    sets.extend(fast_mapping_args());
    sets.extend(["--set".to_string(), "stages.trainer.workers=2".to_string()]);
    let procs = spawn_two_worker_stages(&sets, &out);

    // While the run goes on: garbage with plausible seqs on a run topic
    // from both outsiders, and queries to the renderer.
    let running = Arc::new(AtomicBool::new(true));
    let forgers: Vec<_> = [Some(viewer.clone()), stranger.clone()]
        .into_iter()
        .flatten()
        .map(|bus| {
            let running = running.clone();
            std::thread::spawn(move || {
                let p = bus.publisher(topics::ALLOCATOR_ASSIGNMENT.topic()).unwrap();
                let mut seq = 0;
                while running.load(Ordering::SeqCst) {
                    let forged = Envelope {
                        topic: topics::ALLOCATOR_ASSIGNMENT.topic(),
                        seq,
                        stamp_ns: seq,
                        payload: vec![0xff; 64].into(),
                    };
                    let _ = p.put(&forged);
                    seq += 1;
                    std::thread::sleep(Duration::from_millis(50));
                }
            })
        })
        .collect();
    std::thread::sleep(Duration::from_secs(3));
    let mapper_pw = dir.join("mapper.password");
    let mapper =
        outsider(&dir, "tcp", port, false, Some(("mapper", &mapper_pw))).expect("the mapper's credentials connect");
    // The three ask at once, while the renderer serves queries: a refusal
    // of the bad request is an answer too.
    let ask = |bus: Bus| {
        std::thread::spawn(move || match bus.ask("renderer", b"not a request") {
            Ok(r) => r.len(),
            Err(e) if e.to_string().contains("answered with an error") => 1,
            Err(_) => 0,
        })
    };
    let asks: Vec<_> = [Some(mapper), Some(viewer.clone()), stranger.clone()].into_iter().map(|b| b.map(ask)).collect();
    let mut answers = asks.into_iter().map(|h| h.map_or(0, |h| h.join().unwrap()));
    let (mapper_answers, viewer_answers, stranger_answers) =
        (answers.next().unwrap(), answers.next().unwrap(), answers.next().unwrap());

    wait_all_ok(procs);
    running.store(false, Ordering::SeqCst);
    for f in forgers {
        f.join().unwrap();
    }

    assert!(mapper_answers >= 1, "the policy lets the stages' user query the renderer");
    assert_eq!(viewer_answers, 0, "a viewer may not query");
    assert_eq!(stranger_answers, 0, "a stranger may not query");
    assert_eq!(viewer_saw.load(Ordering::SeqCst), 201, "the viewer sees every frame");
    let (stranger_saw, _ss) = stranger_sub.unwrap();
    assert_eq!(stranger_saw.load(Ordering::SeqCst), 0, "a stranger reads nothing");

    let secured = LoadedRecording::load(&out.join("run.mcap")).unwrap();
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &["stages.trainer.workers=2"]);
    let plain = LoadedRecording::load(&emb.path().join("run.mcap")).unwrap();
    assert!(secured.damage.is_empty());
    assert_eq!(plain.topics.keys().collect::<Vec<_>>(), secured.topics.keys().collect::<Vec<_>>());
    for (t, msgs) in &plain.topics {
        assert!(msgs == &secured.topics[t], "{} differs from the plain run", t.name());
    }
}

/// Each stage authenticates as itself (`tools/secure-bus.sh` gives every
/// participant a user whose rule lets it publish only as that participant):
/// the run maps as with the shared user, and a session holding the
/// tracker's credentials cannot publish the allocator's messages: what it
/// puts on `allocator/assignment` reaches no one (a viewer counts exactly
/// the allocator's), and the recording equals the plain run's.
#[test]
fn each_stage_publishes_only_as_itself() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, port, _router) = secured_router(tmp.path(), "tcp");
    let viewer = outsider(&dir, "tcp", port, false, Some(("viewer", &dir.join("viewer.password"))))
        .expect("the viewer connects");
    let (viewer_saw, _vs) = count(&viewer, topics::ALLOCATOR_ASSIGNMENT.topic());
    let forger = outsider(&dir, "tcp", port, false, Some(("tracker", &dir.join("tracker.password"))))
        .expect("the tracker's credentials connect");

    let out = tmp.path().join("run");
    let sets_of = |participant: &str| {
        let mut sets = args_of(&dir, participant);
        sets.extend(fast_mapping_args());
        sets.extend(["--set".to_string(), "stages.trainer.workers=2".to_string()]);
        sets
    };
    let procs = spawn_two_worker_stages_with(sets_of, &out);
    // As the tracker, the allocator's topic, seqs a real assignment could have.
    let running = Arc::new(AtomicBool::new(true));
    let forging = {
        let running = running.clone();
        std::thread::spawn(move || {
            let p = forger.publisher(topics::ALLOCATOR_ASSIGNMENT.topic()).unwrap();
            let mut seq = 0;
            while running.load(Ordering::SeqCst) {
                let forged = Envelope {
                    topic: topics::ALLOCATOR_ASSIGNMENT.topic(),
                    seq,
                    stamp_ns: seq,
                    payload: vec![0xff; 64].into(),
                };
                let _ = p.put(&forged);
                seq += 1;
                std::thread::sleep(Duration::from_millis(50));
            }
            seq
        })
    };
    wait_all_ok(procs);
    running.store(false, Ordering::SeqCst);
    let forged = forging.join().unwrap();
    assert!(forged > 20, "the forger kept trying through the run ({forged} puts)");

    let secured = LoadedRecording::load(&out.join("run.mcap")).unwrap();
    assert!(secured.damage.is_empty());
    let assignments = secured.topics[&topics::ALLOCATOR_ASSIGNMENT].len() as u64;
    assert_eq!(viewer_saw.load(Ordering::SeqCst), assignments, "the viewer saw the allocator's assignments only");
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &["stages.trainer.workers=2"]);
    let plain = LoadedRecording::load(&emb.path().join("run.mcap")).unwrap();
    assert_eq!(plain.topics.keys().collect::<Vec<_>>(), secured.topics.keys().collect::<Vec<_>>());
    for (t, msgs) in &plain.topics {
        assert!(msgs == &secured.topics[t], "{} differs from the plain run", t.name());
    }
}

/// Over TLS: the router's certificate is checked against the CA (a session
/// that does not trust it is refused), so are passwords, and the rules hold:
/// what the stages' user publishes reaches the viewer, what the viewer
/// publishes reaches nobody. (A whole run over TLS is not tested: zenoh
/// 1.10.2's TLS link loses messages under traffic both ways,
/// eclipse-zenoh/zenoh#2557; see tools/secure-bus.sh.)
#[test]
fn over_tls_certificates_passwords_and_rules_are_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, port, _router) = secured_router(tmp.path(), "tls");
    let mapper_pw = dir.join("mapper.password");
    let wrong = tmp.path().join("wrong.password");
    std::fs::write(&wrong, "not-the-password\n").unwrap();
    assert!(outsider(&dir, "tls", port, true, Some(("mapper", &wrong))).is_none(), "a wrong password connects");
    assert!(
        outsider(&dir, "tls", port, false, Some(("mapper", &mapper_pw))).is_none(),
        "the router's certificate was not checked"
    );
    assert!(
        outsider(&dir, "tcp", port, false, Some(("mapper", &mapper_pw))).is_none(),
        "plain TCP reaches a TLS router"
    );
    let mapper = outsider(&dir, "tls", port, true, Some(("mapper", &mapper_pw))).expect("the stages' user connects");
    let viewer =
        outsider(&dir, "tls", port, true, Some(("viewer", &dir.join("viewer.password")))).expect("the viewer connects");

    let (viewer_saw, _vs) = count(&viewer, topics::INGEST_WATERMARK.topic());
    let (mapper_saw, _ms) = count(&mapper, topics::ALLOCATOR_ASSIGNMENT.topic());
    std::thread::sleep(Duration::from_millis(1000));
    let from_mapper = mapper.publisher(topics::INGEST_WATERMARK.topic()).unwrap();
    let from_viewer = viewer.publisher(topics::ALLOCATOR_ASSIGNMENT.topic()).unwrap();
    for seq in 0..20 {
        let m = |topic| Envelope { topic, seq, stamp_ns: seq, payload: vec![1; 32].into() };
        from_mapper.put(&m(topics::INGEST_WATERMARK.topic())).unwrap();
        let _ = from_viewer.put(&m(topics::ALLOCATOR_ASSIGNMENT.topic()));
        std::thread::sleep(Duration::from_millis(20));
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while viewer_saw.load(Ordering::SeqCst) < 20 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(viewer_saw.load(Ordering::SeqCst), 20, "the viewer receives over TLS");
    assert_eq!(mapper_saw.load(Ordering::SeqCst), 0, "the viewer published into the run");
}

/// On the secured bus, a trainer process killed after its checkpoint at 8 s
/// of stream and started again rejoins: its access rule lets it ask the
/// recorder what it missed (no resend caches, so only the recorder has it),
/// and the recording equals the plain embedded run's.
#[test]
fn a_killed_trainer_started_again_rejoins_a_secured_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _port, _router) = secured_router(tmp.path(), "tcp");
    let out = tmp.path().join("run");
    let mut sets = args_of(&dir, "mapper");
    sets.extend(fast_mapping_args());
    for s in
        ["bus.presence_timeout_s=60", "bus.stall_timeout_s=60", "record.checkpoint_every_s=4", "bus.resend_depth=0"]
    {
        sets.extend(["--set".to_string(), s.to_string()]);
    }
    let start = |name: &str| {
        newton()
            .args(["stage", name])
            .args(&sets)
            .arg("--out")
            .arg(&out)
            .env("RUST_LOG", "warn,newton_dataflow=info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let names = ["recorder", "metrics", "renderer", "trainer", "allocator", "tracker", "ingest"];
    let mut procs: Vec<(&str, std::process::Child)> = names.iter().map(|&n| (n, start(n))).collect();
    wait_for_checkpoints(&out, "trainer", 2);
    let i = procs.iter().position(|(n, _)| *n == "trainer").unwrap();
    let (_, mut killed) = procs.remove(i);
    killed.kill().unwrap();
    killed.wait().unwrap();
    std::thread::sleep(Duration::from_secs(1));
    procs.push(("trainer", start("trainer")));
    let mut trainer_log = String::new();
    for (name, p) in procs {
        let o = p.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(o.status.success(), "{name} failed: {err}");
        if name == "trainer" {
            trainer_log = err;
        }
    }
    assert!(trainer_log.contains("rejoining after the step at 8.000 s"), "{trainer_log}");
    let emb = tempfile::tempdir().unwrap();
    run_default(emb.path(), &[]);
    let plain = LoadedRecording::load(&emb.path().join("run.mcap")).unwrap();
    let secured = LoadedRecording::load(&out.join("run.mcap")).unwrap();
    assert_eq!(plain.topics.keys().collect::<Vec<_>>(), secured.topics.keys().collect::<Vec<_>>());
    for (t, msgs) in &plain.topics {
        assert!(msgs == &secured.topics[t], "{} differs from the plain run", t.name());
    }
}
