//! `newton run --resume`: a lockstep run killed with SIGKILL half way
//! goes on from its last checkpoint (even after a first try at resuming
//! was killed too), and its finished recording is the uninterrupted run's,
//! byte for byte.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

const CHECKPOINTS: &str = "record.checkpoint_every_s=4";

/// Whether every stage of the default pipeline wrote its checkpoint after
/// the step at `stamp_s`.
fn checkpoint_complete(dir: &Path, stamp_s: u64) -> bool {
    let at = dir.join("checkpoints").join((stamp_s * 1_000_000_000).to_string());
    ["ingest", "tracker", "allocator", "trainer", "renderer", "metrics"]
        .iter()
        .all(|s| at.join(format!("{s}.state")).exists())
}

#[test]
fn a_killed_run_resumed_records_what_an_uninterrupted_run_records() {
    let tmp = tempfile::tempdir().unwrap();
    let whole = tmp.path().join("whole");
    run_default(&whole, &[CHECKPOINTS]);

    // The same run, killed once every stage has saved its state at 8 s of
    // the 20 s stream.
    let killed = tmp.path().join("killed");
    let mut args = vec!["run".to_string(), "--out".into(), killed.display().to_string()];
    args.extend(fast_mapping_args());
    args.extend(["--set".to_string(), CHECKPOINTS.to_string()]);
    let mut child = newton().args(&args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    while !checkpoint_complete(&killed, 8) {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it could be killed");
        assert!(Instant::now() < deadline, "no checkpoint at 8 s after 300 s");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(!status.success(), "the run was killed, not finished");
    assert!(!killed.join("summary.json").exists(), "a killed run writes no summary");

    // The first try at resuming is killed too, once it has moved the
    // recording aside and started the new one.
    let mut first_try = newton()
        .args(["run", "--resume", killed.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    while !(killed.join("run.interrupted.mcap").exists() && killed.join("run.mcap").exists()) {
        assert!(first_try.try_wait().unwrap().is_none(), "the first try ended before it could be killed");
        assert!(Instant::now() < deadline, "the first try did not start within 300 s");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    first_try.kill().unwrap();
    first_try.wait().unwrap();

    let o = run_ok(&["run", "--resume", killed.to_str().unwrap()]);
    let said = stderr(&o);
    assert!(said.contains("resuming run `default` after the step at"), "{said}");
    let interrupted = newton_dataflow::mcap_read::read(&killed.join("run.interrupted.mcap"), |_, _| {}).unwrap();
    let closed = interrupted.metadata.iter().any(|(name, _)| name == newton_dataflow::STATUS_METADATA);
    assert!(!closed, "the interrupted recording stays beside, as the kill left it");

    // Topic by topic, the same messages; and the same bytes.
    let a = LoadedRecording::load(&whole.join("run.mcap")).unwrap();
    let b = LoadedRecording::load(&killed.join("run.mcap")).unwrap();
    assert_eq!(a.topics.keys().collect::<Vec<_>>(), b.topics.keys().collect::<Vec<_>>());
    for (t, msgs) in &a.topics {
        assert_eq!(msgs.len(), b.topics[t].len(), "{} counts", t.name());
        assert!(msgs == &b.topics[t], "{} payloads differ", t.name());
    }
    let bytes = |p: &Path| std::fs::read(p).unwrap();
    assert!(bytes(&whole.join("run.mcap")) == bytes(&killed.join("run.mcap")), "the recordings differ in bytes");
    assert_eq!(bytes(&whole.join("summary.json")), bytes(&killed.join("summary.json")));

    // A complete run has nothing to resume.
    let o = run_ok(&["run", "--resume", killed.to_str().unwrap()]);
    assert!(stderr(&o).contains("nothing to resume"), "{}", stderr(&o));
}

#[test]
fn a_run_without_checkpoints_cannot_be_resumed_and_says_why() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    run_default(&dir, &["stages.ingest.max_frames=20"]);
    let resume = || newton().args(["run", "--resume", dir.to_str().unwrap()]).output().unwrap();
    let o = resume();
    assert!(o.status.success() && stderr(&o).contains("nothing to resume"), "{}", stderr(&o));
    // Cut short (a kill before the first checkpoint, at 60 s of stream).
    let recording = dir.join("run.mcap");
    let len = std::fs::metadata(&recording).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&recording).unwrap().set_len(len / 2).unwrap();
    let o = resume();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no checkpoint that every stage wrote"), "{}", stderr(&o));
    assert!(stderr(&o).contains("record.checkpoint_every_s = 60"), "{}", stderr(&o));
    assert!(recording.exists(), "a refused resume leaves the recording where it was");
    let o = newton().args(["run", "--resume", tmp.path().to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success() && stderr(&o).contains("a run folder?"), "{}", stderr(&o));

    // A live run cannot be resumed, and says so.
    let live = tmp.path().join("live");
    run_default(&live, &["run.mode=live", "run.live_speed=0", "stages.ingest.max_frames=10"]);
    let recording = live.join("run.mcap");
    let len = std::fs::metadata(&recording).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&recording).unwrap().set_len(len / 2).unwrap();
    let o = newton().args(["run", "--resume", live.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success() && stderr(&o).contains("live run"), "{}", stderr(&o));
    assert!(!live.join("checkpoints").exists(), "a live run writes no checkpoints");
}
