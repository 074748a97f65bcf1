//! Bad input gets a clear message, a non-zero exit where it cannot go on,
//! and never a panic.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use std::fs;

fn pipeline_with(replace: &str, with: &str) -> tempfile::NamedTempFile {
    let text = fs::read_to_string(repo().join("pipeline.toml")).unwrap();
    assert!(text.contains(replace), "{replace}");
    let f = tempfile::NamedTempFile::new().unwrap();
    fs::write(f.path(), text.replacen(replace, with, 1)).unwrap();
    f
}

fn line_of(file: &std::path::Path, needle: &str) -> usize {
    fs::read_to_string(file).unwrap().lines().position(|l| l.contains(needle)).unwrap() + 1
}

fn expect_config_error(p: &std::path::Path, needles: &[&str]) {
    let o =
        newton().args(["run", p.to_str().unwrap(), "--out"]).arg(tempfile::tempdir().unwrap().path()).output().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "`{n}` not in: {err}");
    }
}

#[test]
fn pipeline_errors_name_the_key_and_line() {
    let f = pipeline_with("kind = \"rgbd\"", "kind = \"rgbd\"\nkeyframe_speed = 3");
    let line = line_of(f.path(), "keyframe_speed");
    expect_config_error(f.path(), &["keyframe_speed", &format!("line {line}")]);

    // A key that only another tracker kind reads, and a tracker value out
    // of range, each at its own line.
    let f = pipeline_with("# drift_translation = 0.0", "drift_translation = 0.02");
    let line = line_of(f.path(), "drift_translation = 0.02");
    expect_config_error(
        f.path(),
        &["stages.tracker.drift_translation", "kind rgbd does not read", "groundtruth", &format!("line {line}")],
    );
    let f = pipeline_with("# loop_radius = 0.5", "loop_radius = -1.0");
    let line = line_of(f.path(), "loop_radius = -1.0");
    expect_config_error(f.path(), &["stages.tracker.loop_radius", "positive", &format!("line {line}")]);

    let f = pipeline_with("d_th = 0.5", "d_th = \"far\"");
    let line = line_of(f.path(), "d_th =");
    expect_config_error(f.path(), &["stages.allocator.d_th", &format!("line {line}")]);

    let f = pipeline_with("kind = \"rgbd\"", "kind = \"orb-slam9\"");
    let line = line_of(f.path(), "orb-slam9");
    expect_config_error(f.path(), &["orb-slam9", "groundtruth", &format!("line {line}")]);

    let f = pipeline_with("d_th = 0.5", "d_th = -1.0");
    let line = line_of(f.path(), "d_th =");
    expect_config_error(f.path(), &["stages.allocator.d_th", &format!("line {line}")]);

    let f = pipeline_with("workers = 1 ", "workers = 0 ");
    let line = line_of(f.path(), "workers = 0");
    expect_config_error(f.path(), &["stages.trainer.workers", &format!("line {line}")]);

    let f = pipeline_with("stall_timeout_s = 60.0", "stall_timeout_s = -5.0");
    let line = line_of(f.path(), "stall_timeout_s");
    expect_config_error(f.path(), &["bus.stall_timeout_s", "0 (never) or positive", &format!("line {line}")]);

    let f = pipeline_with("queue_mb = 256.0", "queue_mb = 0.0");
    let line = line_of(f.path(), "queue_mb");
    expect_config_error(f.path(), &["bus.queue_mb", "positive size in megabytes", &format!("line {line}")]);

    let f = pipeline_with("lease_s = 30.0", "lease_s = 0.0");
    let line = line_of(f.path(), "lease_s");
    expect_config_error(f.path(), &["bus.lease_s", "seconds, positive", &format!("line {line}")]);

    let f = pipeline_with("checkpoint_every_s = 60.0", "checkpoint_every_s = -1.0");
    let line = line_of(f.path(), "checkpoint_every_s");
    expect_config_error(f.path(), &["record.checkpoint_every_s", "0 (never) or positive", &format!("line {line}")]);

    // Ingest's keys are located like every other section's.
    let f = pipeline_with("stride = 1 ", "stride = 0 ");
    let line = line_of(f.path(), "stride = 0");
    expect_config_error(f.path(), &["stages.ingest.stride", "at least 1", &format!("line {line}")]);
    // A key only other ingest kinds read (the default reads an MCAP file, whose frames carry stamps).
    let f = pipeline_with("# rate_hz = 20.0", "rate_hz = 20.0");
    let line = line_of(f.path(), "rate_hz = 20.0");
    expect_config_error(
        f.path(),
        &["stages.ingest.rate_hz", "kind \"mcap\" does not read", "folder", &format!("line {line}")],
    );

    // The GPU's fast path gives other bits each run: refused in lockstep.
    let f = pipeline_with("backend = \"cpu\"         # or wgpu: any Vulkan/Metal/DX12 GPU (lavapipe without one)\ngpu_path = \"deterministic\"", "backend = \"wgpu\"\ngpu_path = \"fast\"");
    let line = line_of(f.path(), "gpu_path");
    expect_config_error(f.path(), &["stages.trainer.gpu_path", "live", &format!("line {line}")]);

    let o = newton().args(["run", "--set", "stages.ingest.path=/nonexistent/data"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent/data"), "{}", stderr(&o));
}

fn inspect_json(path: &std::path::Path) -> serde_json::Value {
    let o = newton().args(["inspect", "--json"]).arg(path).output().unwrap();
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    serde_json::from_str(stdout(&o).lines().last().unwrap_or("null")).unwrap()
}

#[test]
fn damaged_recordings_are_reported_and_intact_messages_kept() {
    let tmp = tempfile::tempdir().unwrap();
    run_default(tmp.path(), &[]);
    let good = fs::read(tmp.path().join("run.mcap")).unwrap();
    let full = inspect_json(&tmp.path().join("run.mcap"));
    let total = full["messages"].as_u64().unwrap();
    assert_eq!(full["damage"].as_array().unwrap().len(), 0);
    assert_eq!(full["run_status"]["complete"].as_bool(), Some(true), "{}", full["run_status"]);
    let o = newton().args(["inspect"]).arg(tmp.path().join("run.mcap")).output().unwrap();
    assert_eq!(o.status.code(), Some(0));
    assert!(stdout(&o).contains("run: complete"), "{}", stdout(&o));
    assert!(full["chunks"].as_u64().unwrap() > 4);
    // Bytes by family: every channel's bytes in one family, at a rate per minute of stream.
    let fam = full["families"].as_array().unwrap();
    let by_family: u64 = fam.iter().map(|f| f["bytes"].as_u64().unwrap()).sum();
    let by_channel: u64 = full["channels"].as_array().unwrap().iter().map(|c| c["bytes"].as_u64().unwrap()).sum();
    assert_eq!(by_family, by_channel);
    let span_min = (full["end_time"].as_u64().unwrap() - full["start_time"].as_u64().unwrap()) as f64 * 1e-9 / 60.0;
    for name in ["frames", "trainer snapshots", "viewer mirrors (foxglove.*)", "watermarks"] {
        let f = fam.iter().find(|f| f["family"] == name).unwrap_or_else(|| panic!("no {name} in {fam:?}"));
        let per_min = f["bytes_per_minute"].as_f64().unwrap();
        assert!((per_min * span_min - f["bytes"].as_f64().unwrap()).abs() < 1.0, "{f}");
    }

    // Truncated in the middle: every message of the chunks before the cut survives.
    let cut = tmp.path().join("cut.mcap");
    fs::write(&cut, &good[..good.len() / 2]).unwrap();
    let r = inspect_json(&cut);
    let kept = r["messages"].as_u64().unwrap();
    assert!(kept > 0 && kept < total, "kept {kept} of {total}");
    let damage = r["damage"].as_array().unwrap();
    assert!(damage.iter().any(|d| d["reason"].as_str().unwrap().contains("truncated")), "{damage:?}");
    assert!(damage.iter().all(|d| d["offset"].as_u64().is_some()));
    // Cut before the status record: not closed by its recorder.
    assert_eq!(r["run_status"]["closed"].as_bool(), Some(false), "{}", r["run_status"]);
    let o = newton().args(["inspect"]).arg(&cut).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(stdout(&o).contains("did not close this file"), "{}", stdout(&o));
    // Replay from the cut file ends at its last complete steps, and says so (it used to hang).
    let again = tmp.path().join("again");
    let mut child = newton()
        .args(["replay"])
        .arg(&cut)
        .args(["--from", "allocator", "--out"])
        .arg(&again)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(180);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            child.kill().unwrap();
            panic!("replay --from on a cut recording hung");
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("ends before it finished"), "{}", stderr(&o));
    let replayed = inspect_json(&again.join("run.mcap"));
    assert_eq!(replayed["run_status"]["complete"].as_bool(), Some(true), "{}", replayed["run_status"]);

    // Flipped bytes in the middle: that chunk is reported with its topics, the rest read.
    let flip = tmp.path().join("flip.mcap");
    let mut bad = good.clone();
    let mid = bad.len() / 2;
    for b in &mut bad[mid..mid + 16] {
        *b ^= 0x5a;
    }
    fs::write(&flip, &bad).unwrap();
    let r = inspect_json(&flip);
    let kept = r["messages"].as_u64().unwrap();
    assert!(kept > total / 2 && kept < total, "kept {kept} of {total}");
    let damage = r["damage"].as_array().unwrap();
    assert!(!damage.is_empty());
    assert!(damage.iter().any(|d| !d["topics"].as_array().unwrap().is_empty()), "damage names topics: {damage:?}");

    // Replay warns about the damage and checks the intact part.
    let o = newton().args(["replay"]).arg(&cut).args(["--stage", "tracker", "--check"]).output().unwrap();
    let text = stdout(&o) + &stderr(&o);
    assert!(!text.contains("panicked"), "{text}");
    assert!(text.contains("damaged at byte"), "{text}");
    assert!(o.status.success() && text.contains(" identical"), "{text}");
    // The trainer is checked up to its last complete step before the cut.
    let o = newton().args(["replay"]).arg(&cut).args(["--stage", "trainer", "--check"]).output().unwrap();
    let text = stdout(&o) + &stderr(&o);
    assert!(o.status.success(), "{text}");
    assert!(text.contains("ends before trainer finished"), "{text}");

    // Not an MCAP at all.
    let junk = tmp.path().join("junk.mcap");
    fs::write(&junk, b"hello").unwrap();
    let o = newton().args(["inspect"]).arg(&junk).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stdout(&o).contains("not an MCAP file"), "{}", stdout(&o));
}

#[test]
fn foreign_mcap_is_listed_and_refused_for_replay() {
    let f = shared_data().join("foreign-mcap/nav2_turtlebot.mcap");
    let r = inspect_json(&f);
    assert!(r["messages"].as_u64().unwrap() > 0);
    let channels = r["channels"].as_array().unwrap();
    assert!(channels.iter().any(|c| c["message_encoding"] == "cdr"), "{channels:?}");
    assert_eq!(r["damage"].as_array().unwrap().len(), 0, "{:?}", r["damage"]);
    let o = newton().args(["replay"]).arg(&f).args(["--stage", "tracker", "--check"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("not a NEWTON recording"), "{}", stderr(&o));
    // `compare` reads summaries: a lone recording is named, with what to use.
    let o = newton().args(["compare"]).arg(&f).arg(&f).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("is a recording; compare reads run folders"), "{}", stderr(&o));
}

#[test]
fn a_stage_that_dies_leaves_a_readable_recording() {
    // A copy of the real slambook frames whose third depth image is cut short.
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("slambook");
    let src = shared_data().join("slambook-joinmap");
    for sub in ["color", "depth"] {
        fs::create_dir_all(data.join(sub)).unwrap();
        for e in fs::read_dir(src.join(sub)).unwrap() {
            let e = e.unwrap();
            fs::copy(e.path(), data.join(sub).join(e.file_name())).unwrap();
        }
    }
    fs::copy(src.join("pose.txt"), data.join("pose.txt")).unwrap();
    let bad = data.join("depth/3.pgm");
    let bytes = fs::read(&bad).unwrap();
    fs::write(&bad, &bytes[..bytes.len() / 3]).unwrap();
    let out = tmp.path().join("run");
    let o = newton()
        .args(["run", "--out"])
        .arg(&out)
        .args(fast_mapping_args())
        .args([
            "--set",
            "stages.ingest.kind=folder",
            "--set",
            "stages.ingest.intrinsics=[518.0, 519.0, 325.5, 253.5]",
            "--set",
        ])
        .arg(format!("stages.ingest.path={}", data.display()))
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("3.pgm") && !err.contains("panicked"), "{err}");
    let summary = newton_dataflow::RunSummary::read(&out.join("summary.json")).unwrap();
    assert!(!summary.complete);
    assert_eq!(summary.topics["ingest/frames"].messages, 2, "the two frames before the bad one");
    let r = inspect_json(&out.join("run.mcap"));
    assert_eq!(r["damage"].as_array().unwrap().len(), 0, "the file itself is intact: {:?}", r["damage"]);
    // Everything ingest published before it died is in the file (2 frames
    // with their calibration, ground truth, status and watermark); how far
    // the stages downstream got before the run stopped depends on timing
    // (on a loaded machine, nowhere: 10 messages in all).
    for topic in ["ingest/calibration", "ingest/gt_pose", "ingest/status", "ingest/watermark"] {
        assert_eq!(summary.topics[topic].messages, 2, "{topic}");
    }
    let counted: u64 = summary.topics.values().map(|t| t.messages).sum();
    assert_eq!(r["messages"].as_u64().unwrap(), counted, "the file holds every message the recorder counted");
    assert!(counted >= 10);
    // The file alone says how the run ended, and inspect exits non-zero.
    let status = &r["run_status"];
    assert_eq!((status["closed"].as_bool(), status["complete"].as_bool()), (Some(true), Some(false)), "{status}");
    let reason = status["reason"].as_str().unwrap();
    assert!(reason.contains("ingest failed") && reason.contains("3.pgm"), "the cause, in the file: {status}");
    assert!(status["finished"].as_array().unwrap().is_empty() || !status["unfinished"].as_array().unwrap().is_empty());
    let o = newton().args(["inspect"]).arg(out.join("run.mcap")).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert!(stdout(&o).contains("run: INCOMPLETE"), "{}", stdout(&o));
}

#[test]
fn a_killed_run_leaves_every_completed_chunk_readable() {
    let tmp = tempfile::tempdir().unwrap();
    // Live at the stream rate: the 201 frames take 20 s, so the kill lands mid-run.
    let mut child = newton()
        .args(["run", "--out"])
        .arg(tmp.path())
        .args(["--set", "run.mode=live", "--set", "run.live_speed=1.0", "--set", "record.chunk_size=65536"])
        .args(fast_mapping_args())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(4));
    child.kill().unwrap();
    child.wait().unwrap();
    let r = inspect_json(&tmp.path().join("run.mcap"));
    let kept = r["messages"].as_u64().unwrap();
    assert!(kept > 20, "only {kept} messages survived");
    let damage = r["damage"].as_array().unwrap();
    assert!(damage.iter().any(|d| d["reason"].as_str().unwrap().contains("no footer")), "{damage:?}");
    // What was read back decodes as NEWTON messages, with the run's metadata.
    let rec = newton_dataflow::replay::LoadedRecording::load(&tmp.path().join("run.mcap")).unwrap();
    assert_eq!(rec.run, "default");
    assert!(rec.topics[&newton_msgs::topics::INGEST_FRAMES].len() > 5);
}
