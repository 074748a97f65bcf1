//! Trajectory evaluation checked against evo 1.38.1 on real TUM RGB-D
//! trajectories (fr1_xyz ground truth vs RGBD-SLAM), through the geometry
//! API, the command module, and (once wired) `newton eval-trajectory`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

#[path = "../src/eval_trajectory.rs"]
#[allow(dead_code)]
mod eval_trajectory;

use common::{python, repo, stderr, stdout};
use newton_geom::trajectory::{self, Association, Trajectory};
use newton_geom::Pose;
use std::path::PathBuf;

fn tum_file(name: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/tum-trajectories").join(name);
    assert!(p.is_file(), "the shared TUM trajectory is missing: expected {}", p.display());
    p
}

/// evo's numbers, from its Python API (the calls `evo_ape` / `evo_rpe` make).
#[derive(Debug)]
struct Evo {
    ate_rmse: f64,
    pairs: usize,
    rpe1_trans: f64,
    rpe1_rot_deg: f64,
    rpe1_pairs: usize,
    rpe2_all_trans: f64,
    rpe2_all_rot_deg: f64,
    rpe2_all_pairs: usize,
    est_stamps: Vec<f64>,
}

const EVO_SNIPPET: &str = r#"
import json, sys, copy
try:
    import evo
    from evo.tools import file_interface
    from evo.core import sync, metrics
    from evo.core.metrics import PoseRelation, Unit
except ImportError as e:
    print("EVO-MISSING", e)
    sys.exit(3)
ref = file_interface.read_tum_trajectory_file(sys.argv[1])
est = file_interface.read_tum_trajectory_file(sys.argv[2])
ref, est = sync.associate_trajectories(ref, est, max_diff=0.02)
raw = copy.deepcopy(est)
est.align(ref, correct_scale=False)
ape = metrics.APE(PoseRelation.translation_part)
ape.process_data((ref, est))
out = {"version": evo.__version__, "ate_rmse": ape.get_statistic(metrics.StatisticsType.rmse),
       "pairs": ref.num_poses, "est_stamps": [float(t) for t in est.timestamps]}
for name, delta, all_pairs in [("rpe1", 1, False), ("rpe2_all", 2, True)]:
    for key, rel in [("trans", PoseRelation.translation_part), ("rot_deg", PoseRelation.rotation_angle_deg)]:
        rpe = metrics.RPE(rel, delta=delta, delta_unit=Unit.frames, all_pairs=all_pairs)
        rpe.process_data((ref, raw))
        out[name + "_" + key] = rpe.get_statistic(metrics.StatisticsType.rmse)
        out[name + "_pairs"] = len(rpe.error)
print(json.dumps(out))
"#;

fn evo(gt: &PathBuf, est: &PathBuf) -> Evo {
    let out = python()
        .arg("-c")
        .arg(EVO_SNIPPET)
        .arg(gt)
        .arg(est)
        .env("MPLBACKEND", "Agg")
        .output()
        .unwrap_or_else(|e| panic!("cannot run python3 ({e}): install Python 3 and `pip install evo==1.38.1`"));
    let text = stdout(&out);
    assert!(
        !text.contains("EVO-MISSING"),
        "evo is not installed for python3: `pip install evo==1.38.1` ({})",
        text.trim()
    );
    assert!(
        out.status.success(),
        "the evo snippet failed (`pip install evo==1.38.1`?):\nstdout: {text}\nstderr: {}",
        stderr(&out)
    );
    let v: serde_json::Value =
        serde_json::from_str(text.lines().last().unwrap_or_default()).expect("evo snippet prints JSON");
    if v["version"].as_str().map(|s| s.trim_start_matches('v')) != Some("1.38.1") {
        eprintln!("warning: evo {} found, these checks were made with evo==1.38.1", v["version"]);
    }
    let f = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("evo output lacks {k}: {v}"));
    Evo {
        ate_rmse: f("ate_rmse"),
        pairs: f("pairs") as usize,
        rpe1_trans: f("rpe1_trans"),
        rpe1_rot_deg: f("rpe1_rot_deg"),
        rpe1_pairs: f("rpe1_pairs") as usize,
        rpe2_all_trans: f("rpe2_all_trans"),
        rpe2_all_rot_deg: f("rpe2_all_rot_deg"),
        rpe2_all_pairs: f("rpe2_all_pairs") as usize,
        est_stamps: v["est_stamps"].as_array().expect("stamps").iter().map(|x| x.as_f64().expect("stamp")).collect(),
    }
}

fn assert_close(what: &str, ours: f64, theirs: f64, tol: f64) {
    eprintln!("{what}: ours {ours:.12} evo {theirs:.12} diff {:.3e}", (ours - theirs).abs());
    assert!((ours - theirs).abs() <= tol, "{what}: ours {ours} vs evo {theirs} (tolerance {tol})");
}

fn check_against_evo(est_name: &str) -> trajectory::AteResult {
    let (gt_path, est_path) = (tum_file("freiburg1_xyz-groundtruth.txt"), tum_file(est_name));
    let gt = trajectory::read_tum(&gt_path).unwrap();
    let est = trajectory::read_tum(&est_path).unwrap();
    let e = evo(&gt_path, &est_path);

    // Same association (TUM greedy vs evo nearest-neighbour agree here).
    let pairs = trajectory::associate(&gt, &est, 0.02, 0.0);
    let ours_stamps: Vec<f64> = pairs.iter().map(|&(_, j)| est.poses()[j].0).collect();
    assert_eq!(ours_stamps, e.est_stamps, "associated estimate stamps differ from evo's");

    let ate = trajectory::ate(&gt, &est, 0.02).unwrap();
    assert_eq!(ate.pairs, e.pairs, "pair count");
    assert_close(&format!("{est_name} ATE rmse (m)"), ate.rmse, e.ate_rmse, 1e-5);

    let r1 = trajectory::rpe(&gt, &est, 0.02, 1).unwrap();
    assert_eq!(r1.pairs, e.rpe1_pairs);
    assert_close(&format!("{est_name} RPE d=1 trans rmse (m)"), r1.trans_rmse, e.rpe1_trans, 1e-5);
    assert_close(&format!("{est_name} RPE d=1 rot rmse (deg)"), r1.rot_rmse_deg, e.rpe1_rot_deg, 1e-5);

    // For d > 1 ours is the paper's every-i definition = evo all_pairs=True.
    let r2 = trajectory::rpe(&gt, &est, 0.02, 2).unwrap();
    assert_eq!(r2.pairs, e.rpe2_all_pairs);
    assert_close(&format!("{est_name} RPE d=2 trans rmse (m)"), r2.trans_rmse, e.rpe2_all_trans, 1e-5);
    assert_close(&format!("{est_name} RPE d=2 rot rmse (deg)"), r2.rot_rmse_deg, e.rpe2_all_rot_deg, 1e-5);
    ate
}

#[test]
fn ate_and_rpe_match_evo_on_fr1_xyz_rgbdslam() {
    let ate = check_against_evo("freiburg1_xyz-rgbdslam.txt");
    // The value the TUM benchmark reports for RGBD-SLAM on fr1/xyz is ~1.3 cm.
    assert!(ate.rmse > 0.01 && ate.rmse < 0.02, "{ate:?}");
}

/// Unaligned position RMSE over the associated pairs.
fn unaligned_rmse(gt: &Trajectory, est: &Trajectory) -> f64 {
    let pairs = trajectory::associate(gt, est, 0.02, 0.0);
    let sse: f64 =
        pairs.iter().map(|&(i, j)| (gt.poses()[i].1.translation - est.poses()[j].1.translation).length_squared()).sum();
    (sse / pairs.len() as f64).sqrt()
}

/// The `_drift` file of evo's test data is not a drifting estimate: it is
/// the plain RGBD-SLAM trajectory with every pose premultiplied by one
/// constant transform (a 36 degree turn plus a shift of the world frame),
/// rounded to 6 decimals. Its ATE *before* alignment is far larger
/// (0.134 m vs 0.020 m); after Horn alignment, which is what ATE means,
/// the two agree to rounding (1.347350e-2 vs 1.347347e-2 m), and evo says so too.
#[test]
fn drift_file_is_a_world_frame_change_that_alignment_removes() {
    let gt = trajectory::read_tum(&tum_file("freiburg1_xyz-groundtruth.txt")).unwrap();
    let plain = trajectory::read_tum(&tum_file("freiburg1_xyz-rgbdslam.txt")).unwrap();
    let drift = trajectory::read_tum(&tum_file("freiburg1_xyz-rgbdslam_drift.txt")).unwrap();

    // The raw error of the drift file is much larger than the plain one's.
    let (raw_plain, raw_drift) = (unaligned_rmse(&gt, &plain), unaligned_rmse(&gt, &drift));
    eprintln!("unaligned position rmse: plain {raw_plain:.6} m, drift {raw_drift:.6} m");
    assert!(raw_drift > 5.0 * raw_plain, "drift {raw_drift} vs plain {raw_plain}");

    // drift_k = T plain_k for one T.
    let t0 = drift.poses()[0].1.compose(&plain.poses()[0].1.inverse());
    for ((ta, p), (tb, d)) in plain.poses().iter().zip(drift.poses()) {
        assert_eq!(ta, tb);
        let (dt, da) = t0.compose(p).distance_to(d);
        assert!(dt < 1e-4 && da < 1e-4, "pose at {ta} is not T * plain: {dt} m {da} rad");
    }
    assert!((t0.angle().to_degrees() - 36.0).abs() < 0.01, "{}", t0.angle().to_degrees());

    // After alignment: the same ATE and RPE, matching evo on the drift file.
    let a_plain = trajectory::ate(&gt, &plain, 0.02).unwrap();
    let a_drift = check_against_evo("freiburg1_xyz-rgbdslam_drift.txt");
    eprintln!("aligned ATE rmse: plain {:.9} m, drift {:.9} m", a_plain.rmse, a_drift.rmse);
    assert_eq!(a_plain.pairs, a_drift.pairs);
    assert!((a_plain.rmse - a_drift.rmse).abs() < 1e-6);
    // The alignment found for the drift file undoes T.
    let (dt, da) = a_drift.alignment.compose(&t0).distance_to(&a_plain.alignment);
    assert!(dt < 1e-4 && da < 1e-4, "{dt} {da}");
}

#[test]
fn command_module_summary_and_errors() {
    let gt = tum_file("freiburg1_xyz-groundtruth.txt");
    let est = tum_file("freiburg1_xyz-rgbdslam.txt");
    let e = eval_trajectory::evaluate(&gt, &est, 0.02, 1, Association::Tum).unwrap();
    let s = e.summary();
    let direct =
        trajectory::ate(&trajectory::read_tum(&gt).unwrap(), &trajectory::read_tum(&est).unwrap(), 0.02).unwrap();
    assert_eq!((s.ate_rmse, s.pairs), (direct.rmse, direct.pairs));
    assert!(s.rpe_trans_rmse.is_some() && s.rpe_rot_rmse_deg.is_some());
    let json = serde_json::to_value(&s).unwrap();
    assert_eq!(json.as_object().unwrap().keys().count(), 4);
    let table = eval_trajectory::table(&gt, &est, 0.02, 1, Association::Tum, &e);
    assert!(table.contains("786 pairs") && table.contains("rmse 0.0134"), "{table}");

    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.txt");
    let err = format!("{:#}", eval_trajectory::evaluate(&missing, &est, 0.02, 1, Association::Tum).unwrap_err());
    assert!(err.contains("nope.txt") && err.contains("ground truth"), "{err}");

    // The estimate 100 s late: nothing associates; the error says what to check.
    let shifted = dir.path().join("late.txt");
    let late = Trajectory::new(
        trajectory::read_tum(&est).unwrap().into_poses().into_iter().map(|(t, p)| (t + 100.0, p)).collect(),
    )
    .unwrap();
    trajectory::write_tum(&shifted, &late).unwrap();
    let err = format!("{:#}", eval_trajectory::evaluate(&gt, &shifted, 0.02, 1, Association::Tum).unwrap_err());
    assert!(
        err.contains("no associated pose pairs") && err.contains("timestamps") && err.contains("--max-dt"),
        "{err}"
    );

    // One associated pose: ATE is defined (0), RPE is not, reported as null.
    let one = dir.path().join("one.txt");
    trajectory::write_tum(&one, &Trajectory::new(vec![(1305031102.160407, Pose::IDENTITY)]).unwrap()).unwrap();
    let s = eval_trajectory::evaluate(&gt, &one, 0.02, 1, Association::Tum).unwrap().summary();
    assert_eq!((s.pairs, s.rpe_trans_rmse), (1, None));
    assert!(eval_trajectory::evaluate(&gt, &est, 0.0, 1, Association::Tum).is_err());
    assert!(eval_trajectory::evaluate(&gt, &est, 0.02, 0, Association::Tum).is_err());
}

#[test]
fn cli_json_line_matches_evo() {
    let main_rs = std::fs::read_to_string(repo().join("src/main.rs")).unwrap();
    if !main_rs.contains("EvalTrajectory") {
        eprintln!("note: `newton eval-trajectory` is not wired into src/main.rs yet; CLI check skipped");
        return;
    }
    let gt = tum_file("freiburg1_xyz-groundtruth.txt");
    let est = tum_file("freiburg1_xyz-rgbdslam.txt");
    let out = common::newton()
        .arg("eval-trajectory")
        .arg(&gt)
        .arg(&est)
        .args(["--json", "--max-dt", "0.02", "--delta", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "stdout: {}\nstderr: {}", stdout(&out), stderr(&out));
    let text = stdout(&out);
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let e = evo(&gt, &est);
    assert_eq!(v["pairs"].as_u64().unwrap() as usize, e.pairs);
    assert_close("CLI ATE rmse (m)", v["ate_rmse"].as_f64().unwrap(), e.ate_rmse, 1e-5);
    assert_close("CLI RPE trans rmse (m)", v["rpe_trans_rmse"].as_f64().unwrap(), e.rpe1_trans, 1e-5);
    assert_close("CLI RPE rot rmse (deg)", v["rpe_rot_rmse_deg"].as_f64().unwrap(), e.rpe1_rot_deg, 1e-5);

    let out =
        common::newton().arg("eval-trajectory").arg(&gt).arg(repo().join("no-such-trajectory.txt")).output().unwrap();
    assert!(!out.status.success());
    assert!(stderr(&out).contains("no-such-trajectory.txt"), "{}", stderr(&out));
}

/// A real ground truth with a repeated timestamp (fr2_desk): read as the TUM
/// tools and evo read it (the last line's pose), with a warning naming the
/// line; with `--association evo` the pairs, ATE and RPE are evo's.
#[test]
fn a_real_ground_truth_with_a_repeated_timestamp_gives_evos_ate_and_pairs() {
    let (gt, est) = (tum_file("fr2_desk_groundtruth.txt"), tum_file("fr2_desk_ORB.txt"));
    let e = evo(&gt, &est);
    let out = common::newton()
        .arg("eval-trajectory")
        .arg(&gt)
        .arg(&est)
        .args(["--json", "--association", "evo"])
        .output()
        .unwrap();
    assert!(out.status.success(), "stdout: {}\nstderr: {}", stdout(&out), stderr(&out));
    assert!(stderr(&out).contains("fr2_desk_groundtruth.txt:") && stderr(&out).contains("repeats"), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(stdout(&out).lines().last().unwrap()).unwrap();
    assert_eq!(v["pairs"].as_u64().unwrap() as usize, e.pairs, "pair count");
    assert_close("fr2_desk ATE rmse (m), evo association", v["ate_rmse"].as_f64().unwrap(), e.ate_rmse, 1e-6);
    assert_close("fr2_desk RPE trans rmse (m)", v["rpe_trans_rmse"].as_f64().unwrap(), e.rpe1_trans, 1e-6);
    assert_close("fr2_desk RPE rot rmse (deg)", v["rpe_rot_rmse_deg"].as_f64().unwrap(), e.rpe1_rot_deg, 1e-6);
    let (g, s) = (trajectory::read_tum(&gt).unwrap(), trajectory::read_tum(&est).unwrap());
    let ours: Vec<f64> = trajectory::associate_nearest(&g, &s, 0.02).iter().map(|&(_, j)| s.poses()[j].0).collect();
    assert_eq!(ours, e.est_stamps, "associated estimate stamps differ from evo's");

    // TUM's association pairs every pose at most once, so fewer pairs here.
    let tum = eval_trajectory::evaluate(&gt, &est, 0.02, 1, Association::Tum).unwrap();
    assert!(tum.ate.pairs < e.pairs, "{} TUM pairs vs evo's {}", tum.ate.pairs, e.pairs);
    assert_close("fr2_desk ATE rmse (m), TUM association", tum.ate.rmse, e.ate_rmse, 1e-5);
}
