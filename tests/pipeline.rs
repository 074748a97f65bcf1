//! End to end: the default job, determinism, replay checks, and what a
//! recording looks like to the official Python MCAP reader.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_dataflow::replay::LoadedRecording;
use newton_dataflow::RunSummary;
use newton_msgs::topics;
use std::fs;

#[test]
fn default_run_is_readable_by_the_official_python_reader() {
    let tmp = tempfile::tempdir().unwrap();
    let summary_path = run_default(tmp.path(), &[]);
    assert_eq!(summary_path, tmp.path().join("summary.json"), "last line is the summary path");
    let summary = RunSummary::read(&summary_path).unwrap();
    assert!(summary.complete);
    assert_eq!(summary.topics["ingest/frames"].messages, 201, "the 201 frames of recordings/room.mcap");
    assert!(summary.topics["tracker/keyframe"].messages >= 2);
    assert!(summary.topics["allocator/assignment"].messages >= 2);
    assert_eq!(summary.topics["metrics/summary"].messages, 1);
    assert!(summary.seq_gaps.is_empty());

    let out = python()
        .arg(repo().join("tests/python/read_mcap.py"))
        .arg(tmp.path().join("run.mcap"))
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "the official reader failed (pip install mcap==1.6.0 mcap-protobuf-support==0.6.0):\n{}",
        stderr(&out)
    );
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut total = 0;
    for (topic, stats) in &summary.topics {
        let key = format!("newton/default/{topic}");
        assert_eq!(py["counts"][&key].as_u64(), Some(stats.messages), "{key}");
        total += stats.messages;
    }
    let py_total: u64 = py["counts"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(py_total, total, "python decoded every message");
    assert_eq!(py["schemas"]["newton/default/ingest/calibration"], "foxglove.CameraCalibration");
    assert_eq!(py["metadata"][0], "newton.run");
    // Ingest sends the frames Up-filtered; undone by numpy from the
    // proto's description, they are the source recording's pixels.
    let source = python()
        .arg(repo().join("tests/python/read_mcap.py"))
        .arg(repo().join("recordings/room.mcap"))
        .output()
        .unwrap();
    assert!(source.status.success(), "{}", stderr(&source));
    let source: serde_json::Value = serde_json::from_slice(&source.stdout).unwrap();
    assert_eq!(py["frames_sha256"], source["frames_sha256"], "the run's frames hold the source's pixels");
    // Each frame is stored once; a viewer's copy adds the frames as foxglove.RawImage.
    assert!(py["counts"].get("newton/default/ingest/image").is_none());
    let view = tmp.path().join("view.mcap");
    run_ok(&["export", tmp.path().join("run.mcap").to_str().unwrap(), "--foxglove", view.to_str().unwrap()]);
    let out = python().arg(repo().join("tests/python/read_mcap.py")).arg(&view).output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let pv: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for family in ["image", "depth"] {
        let key = format!("newton/default/ingest/{family}");
        assert_eq!(pv["schemas"][&key], "foxglove.RawImage");
        assert_eq!(pv["counts"][&key].as_u64(), Some(201), "{key}");
    }
    assert_eq!(pv["counts"]["newton/default/ingest/frames"], py["counts"]["newton/default/ingest/frames"]);

    // The keyframe trajectory and its ground truth, readable by TUM tools.
    let est = tmp.path().join("keyframes.tum");
    let gt = tmp.path().join("keyframes_groundtruth.tum");
    let o = run_ok(&["eval-trajectory", gt.to_str().unwrap(), est.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap();
    assert_eq!(v["pairs"].as_u64(), Some(summary.topics["tracker/keyframe"].messages));
    assert!(v["ate_rmse"].as_f64().unwrap() < 0.02, "the default rgbd tracker follows the room within 2 cm: {v}");

    // The report, with its pictures.
    let html = fs::read_to_string(tmp.path().join("report.html")).unwrap();
    for png in ["trajectory.png", "frames.png"] {
        assert!(html.contains(png) && image::open(tmp.path().join(png)).is_ok(), "{png}");
    }
    assert!(html.contains("ATE RMSE") && html.contains("absent"), "metrics without a renderer are absent, not numbers");
    // The report reads the snapshots without their parameters
    // (`LoadedRecording::load_with`): each model's training is still there.
    let rec = LoadedRecording::load(&tmp.path().join("run.mcap")).unwrap();
    let last = rec.topics[&newton_msgs::topics::TRAINER_SNAPSHOT].last().unwrap();
    let s: newton_msgs::pb::TrainerSnapshot = newton_msgs::decode("trainer/snapshot", &last.payload).unwrap();
    let row = format!("<tr><td>{}</td><td>{}</td><td>{}</td></tr>", s.model_id, s.iteration, s.training_views.len());
    assert!(html.contains("<h2>Models</h2>") && html.contains(&row), "{row}");
    let some = LoadedRecording::load_with(&tmp.path().join("run.mcap"), |t, d| t.ends_with("/keyframe").then_some(d));
    let some = some.unwrap();
    assert_eq!(some.topics.keys().map(|t| t.name()).collect::<Vec<_>>(), ["tracker/keyframe"]);
    assert!(some.topics[&newton_msgs::topics::TRACKER_KEYFRAME] == rec.topics[&newton_msgs::topics::TRACKER_KEYFRAME]);
    if cfg!(target_os = "linux") {
        assert!(html.contains("Peak resident memory") && html.contains(" MB."), "the report states peak memory");
    }
}

/// Also across thread counts: the second run has one thread (the models a
/// step trains then run one after another and share one set of gradient
/// buffers; with two threads they train at once on two or three).
#[test]
fn lockstep_runs_are_byte_identical_across_output_folders() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    run_default(a.path(), &[]);
    let mut one_thread = newton();
    one_thread.env("RAYON_NUM_THREADS", "1").arg("run").arg("--out").arg(b.path().join("elsewhere/deeper"));
    for s in FAST_MAPPING {
        one_thread.args(["--set", s]);
    }
    let o = one_thread.output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let x = fs::read(a.path().join("run.mcap")).unwrap();
    let y = fs::read(b.path().join("elsewhere/deeper/run.mcap")).unwrap();
    assert!(x.len() > 1_000_000);
    assert!(x == y, "two lockstep runs differ ({} vs {} bytes)", x.len(), y.len());
    assert_eq!(
        fs::read(a.path().join("summary.json")).unwrap(),
        fs::read(b.path().join("elsewhere/deeper/summary.json")).unwrap()
    );
    let host = std::env::var("HOSTNAME").unwrap_or_default();
    let text = String::from_utf8_lossy(&x);
    assert!(!text.contains(&a.path().display().to_string()), "the output path leaked into the file");
    if host.len() > 3 {
        assert!(!text.contains(&host), "the host name leaked into the file");
    }
}

fn check(rec: &std::path::Path, stage: &str, sets: &[&str]) -> (bool, String) {
    let mut args =
        vec!["replay".to_string(), rec.display().to_string(), "--stage".into(), stage.into(), "--check".into()];
    for s in sets {
        args.push("--set".into());
        args.push(s.to_string());
    }
    let o = newton().args(&args).output().unwrap();
    (o.status.success(), stdout(&o) + &stderr(&o))
}

#[test]
fn replay_check_holds_for_every_stage_in_both_modes_and_catches_changes() {
    for mode in ["lockstep", "live"] {
        let tmp = tempfile::tempdir().unwrap();
        run_default(tmp.path(), &[&format!("run.mode={mode}"), "run.live_speed=0"]);
        let rec = tmp.path().join("run.mcap");
        // The last evaluation is of the final map: a round renders the
        // trainer's last snapshots (in live mode too, where a due round
        // waits for a gap in the stream).
        let loaded = LoadedRecording::load(&rec).unwrap();
        let last = |t| loaded.messages_of(t).iter().map(|m| m.stamp_ns).max().unwrap();
        let (rendered, snapshot) = (last(topics::RENDERER_VIEW.topic()), last(topics::TRAINER_SNAPSHOT.topic()));
        assert!(rendered >= snapshot, "{mode}: last render at {rendered} ns, last snapshot at {snapshot} ns");
        for stage in ["ingest", "tracker", "allocator", "trainer", "renderer", "metrics"] {
            let (ok, text) = check(&rec, stage, &[]);
            assert!(ok, "{mode} {stage}: {text}");
            let line = text.lines().next().unwrap();
            let (n, m) = line.trim_end_matches(" identical").split_once('/').unwrap();
            assert_eq!(n, m, "{mode} {stage}: {line}");
            assert!(n.parse::<u32>().unwrap() > 0);
        }
        let (ok, text) = check(&rec, "tracker", &["stages.tracker.keyframe_translation=5.0"]);
        assert!(!ok, "{mode}: a changed threshold must be noticed: {text}");
        assert!(text.contains("first difference: tracker/"), "{text}");
    }
}

/// The metrics stage's summary of a run (the mapping quality it measured).
fn metrics_of(dir: &std::path::Path) -> serde_json::Value {
    let s: serde_json::Value = serde_json::from_slice(&fs::read(dir.join("summary.json")).unwrap()).unwrap();
    s["metrics"].clone()
}

#[test]
fn two_trainer_workers_map_exactly_like_one_and_replay_in_both_modes() {
    let one = tempfile::tempdir().unwrap();
    run_default(one.path(), &[]);
    for mode in ["lockstep", "live"] {
        let two = tempfile::tempdir().unwrap();
        run_default(two.path(), &["stages.trainer.workers=2", &format!("run.mode={mode}"), "run.live_speed=0"]);
        let rec = LoadedRecording::load(&two.path().join("run.mcap")).unwrap();
        let handoffs = rec.messages_of(newton_msgs::topics::TRAINER_HANDOFF.topic()).len();
        if mode == "lockstep" {
            // Models whose propagation source the other worker trains.
            assert!(handoffs >= 5, "{handoffs} hand-offs");
            let (m1, m2) = (metrics_of(one.path()), metrics_of(two.path()));
            assert!(m1["psnr"].as_f64().unwrap() > 15.0, "{m1}");
            assert_eq!(m1, m2, "the split trainer maps differently");
        }
        for stage in ["trainer.1", "trainer.2", "renderer"] {
            let (ok, text) = check(&two.path().join("run.mcap"), stage, &[]);
            assert!(ok, "{mode} {stage}: {text}");
        }
    }
}

#[test]
fn replay_from_a_stage_keeps_upstream_and_reruns_downstream() {
    let a = tempfile::tempdir().unwrap();
    run_default(a.path(), &[]);
    let b = tempfile::tempdir().unwrap();
    let rec = a.path().join("run.mcap");
    let o = run_ok(&[
        "replay",
        rec.to_str().unwrap(),
        "--from",
        "allocator",
        "--set",
        "stages.allocator.d_th=3.0",
        "--out",
        b.path().to_str().unwrap(),
    ]);
    assert!(stdout(&o).trim_end().ends_with("summary.json"));
    let sa = RunSummary::read(&a.path().join("summary.json")).unwrap();
    let sb = RunSummary::read(&b.path().join("summary.json")).unwrap();
    assert_eq!(sa.topics["ingest/frames"], sb.topics["ingest/frames"]);
    assert_eq!(sa.topics["tracker/keyframe"], sb.topics["tracker/keyframe"]);
    let (ma, mb) = (sa.topics["allocator/models"].messages, sb.topics["allocator/models"].messages);
    assert!(mb < ma, "a larger d_th makes fewer models ({ma} -> {mb})");
    let o = run_ok(&["compare", a.path().to_str().unwrap(), b.path().to_str().unwrap()]);
    assert!(stdout(&o).contains("allocator/models"));
    // Upstream payloads are the recorded ones, byte for byte.
    let ra = newton_dataflow::replay::LoadedRecording::load(&rec).unwrap();
    let rb = newton_dataflow::replay::LoadedRecording::load(&b.path().join("run.mcap")).unwrap();
    let t = newton_msgs::topics::TRACKER_KEYFRAME;
    assert_eq!(ra.topics[&t], rb.topics[&t]);
}

/// Outside the repository, with no pipeline.toml in the folder, `newton run`
/// runs the default pipeline built into it, on the recording beside the
/// build, and writes runs/ in the current folder.
#[test]
fn newton_run_works_outside_the_repository() {
    let tmp = tempfile::tempdir().unwrap();
    let mut args = vec!["run".to_string()];
    args.extend(fast_mapping_args());
    args.extend(["--set".into(), "stages.ingest.max_frames=12".into()]);
    let o = newton().current_dir(tmp.path()).args(&args).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let summary = tmp.path().join("runs/default/summary.json");
    let last = stdout(&o).lines().last().unwrap_or_default().to_string();
    assert!(last.ends_with("runs/default/summary.json"), "the summary's path is printed last: {last}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(s["complete"], true);
    assert_eq!(s["topics"]["ingest/frames"]["messages"], 12);
}
