//! `newton eval-trajectory GT EST`: ATE RMSE after Horn alignment and RPE
//! of an estimated TUM trajectory against ground truth, as the TUM RGB-D
//! benchmark defines them (see `newton_geom::trajectory` for the exact
//! definitions and where evo differs).

use anyhow::{Context, Result};
use newton_geom::trajectory::{self, Association, AteResult, RpeResult, Trajectory, TrajectoryError};
use serde::Serialize;
use std::path::Path;

/// The JSON line printed last with `--json`. RPE fields are null when there
/// are too few associated poses for the frame delta.
#[derive(Serialize, Debug, Clone, PartialEq)]
pub struct EvalSummary {
    /// Metres.
    pub ate_rmse: f64,
    /// Associated pose pairs.
    pub pairs: usize,
    /// Metres.
    pub rpe_trans_rmse: Option<f64>,
    /// Degrees.
    pub rpe_rot_rmse_deg: Option<f64>,
}

/// Everything the command computes, for callers that want more than the line.
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub gt_poses: usize,
    pub est_poses: usize,
    pub ate: AteResult,
    pub rpe: Option<RpeResult>,
}

impl Evaluation {
    pub fn summary(&self) -> EvalSummary {
        EvalSummary {
            ate_rmse: self.ate.rmse,
            pairs: self.ate.pairs,
            rpe_trans_rmse: self.rpe.map(|r| r.trans_rmse),
            rpe_rot_rmse_deg: self.rpe.map(|r| r.rot_rmse_deg),
        }
    }
}

fn span(t: &Trajectory) -> String {
    match t.time_range() {
        Some((a, b)) => format!("{} poses, t = {a:.6} .. {b:.6} s", t.len()),
        None => "no poses".into(),
    }
}

/// Reads a TUM file, warning about each repeated timestamp (the last
/// line's pose is used, as the TUM tools use it).
fn read_noting_repeats(path: &Path) -> std::result::Result<Trajectory, TrajectoryError> {
    let (t, repeats) = trajectory::read_tum_with_repeats(path)?;
    for r in &repeats {
        eprintln!(
            "warning: {}:{}: timestamp {} repeats; line {}'s pose is used (as the TUM tools do)",
            path.display(),
            r.dropped_line,
            r.timestamp,
            r.kept_line
        );
    }
    Ok(t)
}

/// Reads both files and computes ATE and RPE on the pairs of `association`.
pub fn evaluate(gt: &Path, est: &Path, max_dt: f64, delta: usize, association: Association) -> Result<Evaluation> {
    if !(max_dt.is_finite() && max_dt > 0.0) {
        anyhow::bail!("--max-dt must be a positive number of seconds, got {max_dt}");
    }
    if delta == 0 {
        anyhow::bail!("--delta must be at least 1 frame");
    }
    let gt_traj = read_noting_repeats(gt).context("ground truth")?;
    let est_traj = read_noting_repeats(est).context("estimate")?;
    let ate = trajectory::ate_with(&gt_traj, &est_traj, max_dt, association).with_context(|| {
        format!("cannot associate {} ({}) with {} ({})", gt.display(), span(&gt_traj), est.display(), span(&est_traj))
    })?;
    let rpe = match trajectory::rpe_with(&gt_traj, &est_traj, max_dt, delta, association) {
        Ok(r) => Some(r),
        Err(TrajectoryError::TooFewPairs { .. }) => None,
        Err(e) => return Err(e).context("RPE"),
    };
    Ok(Evaluation { gt_poses: gt_traj.len(), est_poses: est_traj.len(), ate, rpe })
}

/// The short human table.
pub fn table(gt: &Path, est: &Path, max_dt: f64, delta: usize, association: Association, e: &Evaluation) -> String {
    let a = &e.ate;
    let mut s = String::new();
    s += &format!("ground truth  {} ({} poses)\n", gt.display(), e.gt_poses);
    s += &format!("estimate      {} ({} poses)\n", est.display(), e.est_poses);
    s += &match association {
        Association::Tum => format!("associated    {} pairs (|dt| < {max_dt} s, as TUM's associate.py)\n", a.pairs),
        Association::Evo => format!("associated    {} pairs (nearest |dt| <= {max_dt} s, as evo)\n", a.pairs),
    };
    s += "ATE (m, after Horn alignment, no scale)\n";
    s += &format!(
        "  rmse {:.6}  mean {:.6}  median {:.6}  std {:.6}  min {:.6}  max {:.6}\n",
        a.rmse, a.mean, a.median, a.std, a.min, a.max
    );
    match &e.rpe {
        Some(r) => {
            s += &format!("RPE (delta {delta} frame{}, {} pairs)\n", if delta == 1 { "" } else { "s" }, r.pairs);
            s += &format!("  translation rmse {:.6} m  rotation rmse {:.6} deg\n", r.trans_rmse, r.rot_rmse_deg);
        }
        None => s += &format!("RPE           n/a: {} associated poses, delta {delta} needs more\n", a.pairs),
    }
    s
}

/// `newton eval-trajectory GT EST [--json] [--max-dt S] [--delta N]
/// [--association tum|evo]`: prints the table, then with `json` the
/// [`EvalSummary`] as the last line.
pub fn eval_trajectory(
    gt: &Path,
    est: &Path,
    json: bool,
    max_dt: f64,
    delta: usize,
    association: Association,
) -> Result<i32> {
    let e = evaluate(gt, est, max_dt, delta, association)?;
    print!("{}", table(gt, est, max_dt, delta, association, &e));
    if json {
        println!("{}", serde_json::to_string(&e.summary())?);
    }
    Ok(0)
}
