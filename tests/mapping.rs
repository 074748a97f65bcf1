//! Mapping end to end: trainer, renderer and metrics on real frames and on
//! the default recording, with both allocators.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use newton_dataflow::replay::LoadedRecording;
use newton_dataflow::RunSummary;
use newton_msgs::{pb, topics};

fn decoded<M: newton_msgs::Message + Default>(rec: &LoadedRecording, t: newton_msgs::Topic) -> Vec<M> {
    rec.topics
        .get(&t)
        .map(Vec::as_slice)
        .unwrap_or(&[])
        .iter()
        .map(|m| newton_msgs::decode(&t.name(), &m.payload).unwrap())
        .collect()
}

/// Maps the 5 real slambook frames (every frame a keyframe, the third held
/// out) with `iterations` per step, at the data set's own poses: its views
/// are 0.3 to 0.7 m and up to 25 degrees apart, beyond what
/// frame-to-keyframe odometry bridges, so the tracker is `groundtruth`. Returns the run folder.
fn map_slambook(iterations: u32) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    let path = shared_data().join("slambook-joinmap");
    run_default(
        tmp.path(),
        &[
            "stages.ingest.kind=folder",
            &format!("stages.ingest.path={}", path.display()),
            "stages.ingest.intrinsics=[518.0, 519.0, 325.5, 253.5]",
            "stages.tracker.kind=groundtruth",
            "stages.tracker.keyframe_translation=0.001",
            "stages.tracker.keyframe_rotation_deg=0.01",
            "stages.allocator.test_every=3",
            &format!("stages.trainer.iterations_per_step={iterations}"),
            "stages.trainer.rays_per_batch=1024",
            "stages.trainer.near=0.3",
            "stages.trainer.far=8.0",
        ],
    );
    tmp
}

#[test]
fn real_slambook_frames_are_mapped_and_the_held_out_frame_is_evaluated() {
    let trained = map_slambook(40);
    let summary = RunSummary::read(&trained.path().join("summary.json")).unwrap();
    let m = summary.metrics.clone().unwrap();
    assert_eq!((m.frames, m.keyframes, m.test_views, m.views_evaluated), (5, 5, 1, 1), "{m:?}");
    let rec = LoadedRecording::load(&trained.path().join("run.mcap")).unwrap();
    let views: Vec<pb::ViewMetrics> = decoded(&rec, topics::METRICS_VIEW.topic());
    assert!(views.iter().all(|v| v.keyframe_id == 2 && v.frame_index == 2), "{views:?}");
    let snaps: Vec<pb::TrainerSnapshot> = decoded(&rec, topics::TRAINER_SNAPSHOT.topic());
    assert!(
        snaps.iter().all(|s| s.training_views.iter().all(|v| v.keyframe_id != 2)),
        "the test view is never trained on"
    );

    // 200 iterations of a small field on 4 real 640x480 views are far from
    // converged (measured: 10.5 dB, 0.57 m), but the held-out view must be
    // clearly better than the untrained fields' (9.1 dB, 1.67 m).
    let untrained = map_slambook(0);
    let u = RunSummary::read(&untrained.path().join("summary.json")).unwrap().metrics.unwrap();
    let (tp, up) = (m.psnr.unwrap(), u.psnr.unwrap());
    let (td, ud) = (m.l1_depth.unwrap(), u.l1_depth.unwrap());
    assert!(tp > up + 1.0 && td < 0.5 * ud, "trained {tp:.2} dB / {td:.3} m vs untrained {up:.2} dB / {ud:.3} m");

    // Without intrinsics the folder layout cannot be read, and says so.
    let path = shared_data().join("slambook-joinmap");
    let o = newton()
        .args(["run", "--out"])
        .arg(trained.path().join("x"))
        .args(["--set", "stages.ingest.kind=folder", "--set"])
        .arg(format!("stages.ingest.path={}", path.display()))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("stages.ingest.intrinsics"), "{}", stderr(&o));
}

#[test]
fn world_centric_replay_keeps_the_tracker_output_and_trains_one_model() {
    let a = tempfile::tempdir().unwrap();
    run_default(a.path(), &[]);
    let b = tempfile::tempdir().unwrap();
    run_ok(&[
        "replay",
        a.path().join("run.mcap").to_str().unwrap(),
        "--from",
        "allocator",
        "--set",
        "stages.allocator.kind=world-centric",
        "--out",
        b.path().to_str().unwrap(),
    ]);
    let ra = LoadedRecording::load(&a.path().join("run.mcap")).unwrap();
    let rb = LoadedRecording::load(&b.path().join("run.mcap")).unwrap();
    assert_eq!(ra.topics[&topics::TRACKER_KEYFRAME], rb.topics[&topics::TRACKER_KEYFRAME]);
    assert!(decoded::<pb::ModelCreated>(&ra, topics::ALLOCATOR_MODELS.topic()).len() > 1);
    assert_eq!(decoded::<pb::ModelCreated>(&rb, topics::ALLOCATOR_MODELS.topic()).len(), 1);
    let views: Vec<pb::RenderedView> = decoded(&rb, topics::RENDERER_VIEW.topic());
    assert!(!views.is_empty() && views.iter().all(|v| v.models.len() == 1 && v.models[0].model_id == 0));
    let sb = RunSummary::read(&b.path().join("summary.json")).unwrap();
    assert!(sb.metrics.unwrap().views_evaluated > 0);
}

/// Incremental snapshots (issue 19): a run whose snapshots are deltas and
/// the same run with every snapshot full publish the same models at the
/// same iterations; rebuilt in order, as the renderer does, every delta
/// gives the full snapshot's parameters bit for bit, the renders are the
/// same bytes, and `replay --from renderer` rebuilds them from the deltas.
#[test]
fn incremental_snapshots_rebuild_the_trainers_parameters_bit_for_bit() {
    use newton_field::{delta_base, Field};
    // The cpu profile (with its proposal network), briefly, snapshotting often.
    let sets = [
        "stages.ingest.max_frames=60",
        "stages.trainer.profile=cpu",
        "stages.trainer.rays_per_batch=64",
        "stages.trainer.samples=8",
        "stages.trainer.proposal_samples=16",
        "stages.trainer.snapshot_every_keyframes=3",
    ];
    let delta = tempfile::tempdir().unwrap();
    run_default(delta.path(), &sets);
    let full = tempfile::tempdir().unwrap();
    run_default(full.path(), &[&sets[..], &["stages.trainer.snapshot_max_deltas=0"]].concat());
    let rd = LoadedRecording::load(&delta.path().join("run.mcap")).unwrap();
    let rf = LoadedRecording::load(&full.path().join("run.mcap")).unwrap();
    let sd: Vec<pb::TrainerSnapshot> = decoded(&rd, topics::TRAINER_SNAPSHOT.topic());
    let sf: Vec<pb::TrainerSnapshot> = decoded(&rf, topics::TRAINER_SNAPSHOT.topic());
    let at = |s: &[pb::TrainerSnapshot]| s.iter().map(|s| (s.model_id, s.iteration)).collect::<Vec<_>>();
    assert_eq!(at(&sd), at(&sf));
    let mut held: std::collections::BTreeMap<u64, (u64, Field<f32>)> = Default::default();
    let mut deltas = 0;
    for (d, f) in sd.iter().zip(&sf) {
        assert_eq!(delta_base(&f.parameters).unwrap(), None);
        let base = delta_base(&d.parameters).unwrap();
        if let Some(it) = base {
            deltas += 1;
            assert_eq!(held[&d.model_id].0, it, "a delta builds on its model's previous snapshot");
        }
        let rebuilt = Field::from_snapshot(&d.parameters, base.map(|_| &held[&d.model_id].1)).unwrap();
        assert!(rebuilt == Field::from_bytes(&f.parameters).unwrap(), "model {} iteration {}", d.model_id, d.iteration);
        held.insert(d.model_id, (d.iteration, rebuilt));
    }
    let bytes = |s: &[pb::TrainerSnapshot]| s.iter().map(|s| s.parameters.len()).sum::<usize>();
    assert!(deltas >= sd.len() / 3, "{deltas} deltas of {} snapshots", sd.len());
    assert!(bytes(&sd) < bytes(&sf), "{} vs {} bytes", bytes(&sd), bytes(&sf));
    let views = |r: &LoadedRecording| -> Vec<Vec<u8>> {
        r.topics[&topics::RENDERER_VIEW].iter().map(|m| m.payload.to_vec()).collect()
    };
    assert!(!views(&rd).is_empty());
    assert_eq!(views(&rd), views(&rf), "the same renders from deltas as from full snapshots");

    // f16 snapshots: about half the bytes; every rebuilt value is within
    // half an f16 step of the trainer's.
    let half = tempfile::tempdir().unwrap();
    run_default(half.path(), &[&sets[..], &["stages.trainer.snapshot_precision=f16"]].concat());
    let rh = LoadedRecording::load(&half.path().join("run.mcap")).unwrap();
    let sh: Vec<pb::TrainerSnapshot> = decoded(&rh, topics::TRAINER_SNAPSHOT.topic());
    assert_eq!(at(&sh), at(&sf));
    assert!(bytes(&sh) * 10 < bytes(&sd) * 6, "{} vs {} bytes", bytes(&sh), bytes(&sd));
    let mut held: std::collections::BTreeMap<u64, Field<f32>> = Default::default();
    for (h, f) in sh.iter().zip(&sf) {
        let rebuilt = Field::from_snapshot(&h.parameters, held.get(&h.model_id)).unwrap();
        let exact = Field::from_bytes(&f.parameters).unwrap();
        for (a, b) in
            rebuilt.table.iter().zip(&exact.table).chain(rebuilt.density.params.iter().zip(&exact.density.params))
        {
            assert!((a - b).abs() <= b.abs() / 2048.0 + 6e-8, "{a} vs {b}");
        }
        held.insert(h.model_id, rebuilt);
    }

    let again = tempfile::tempdir().unwrap();
    run_ok(&[
        "replay",
        delta.path().join("run.mcap").to_str().unwrap(),
        "--from",
        "renderer",
        "--out",
        again.path().to_str().unwrap(),
    ]);
    let ra = LoadedRecording::load(&again.path().join("run.mcap")).unwrap();
    assert_eq!(views(&ra), views(&rd));
}

#[test]
fn a_keyframe_cache_of_nothing_maps_exactly_like_one_that_holds_everything() {
    // 0 MB: every keyframe an iteration does not use goes to the temporary
    // file, and comes back for the next iteration that does.
    let (small, large) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut args = vec!["run".to_string(), "--out".into(), small.path().display().to_string()];
    args.extend(fast_mapping_args());
    args.extend(["--set".into(), "stages.trainer.keyframe_cache_mb=0".into()]);
    let o = newton().env("RUST_LOG", "newton_trainer=info").args(&args).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let log = stderr(&o);
    let line = log.lines().find(|l| l.contains("keyframe cache:")).expect("the trainer logs its keyframe cache");
    let written: u64 =
        line.split(" keyframes written out").next().unwrap().rsplit(' ').next().unwrap().parse().unwrap();
    assert!(written > 0, "the cache wrote keyframes out: {line}");
    run_default(large.path(), &[]);
    let small = LoadedRecording::load(&small.path().join("run.mcap")).unwrap();
    let large = LoadedRecording::load(&large.path().join("run.mcap")).unwrap();
    assert!(small.topics[&topics::TRAINER_SNAPSHOT].len() >= 2, "the run published snapshots");
    assert_eq!(small.topics.keys().collect::<Vec<_>>(), large.topics.keys().collect::<Vec<_>>());
    for (topic, msgs) in &large.topics {
        let other = &small.topics[topic];
        assert_eq!(other.len(), msgs.len(), "{}", topic.name());
        for (a, b) in msgs.iter().zip(other) {
            assert!(
                a.seq == b.seq && a.stamp_ns == b.stamp_ns && a.payload[..] == b.payload[..],
                "{} seq {}",
                topic.name(),
                a.seq
            );
        }
    }
}
