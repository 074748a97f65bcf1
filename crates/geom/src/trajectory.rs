//! Stamped trajectories in the TUM RGB-D format and their evaluation: ATE
//! after Horn alignment and RPE, as the TUM RGB-D benchmark defines them
//! (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems",
//! IROS 2012, section VI; tools `associate.py`, `evaluate_ate.py`,
//! `evaluate_rpe.py`), checked against evo 1.38.1.
//!
//! Poses are `world_from_camera`; the ground truth is `Q`, the estimate `P`.
//!
//! Where TUM and evo disagree, this module follows TUM by default and says so:
//! - association ([`Association`]): TUM's `associate.py` (greedy on the
//!   smallest time difference, every stamp used at most once, strict
//!   `< max_dt`). evo's `sync.associate_trajectories` instead takes, for
//!   every stamp of the shorter trajectory, the nearest stamp of the longer
//!   one with `<= max_diff`, and may use a stamp of the longer one twice.
//!   Both give the same pairs whenever the denser trajectory's nearest
//!   neighbours are unique (786 identical pairs on fr1_xyz rgbdslam); on
//!   fr2_desk ORB evo pairs two ground-truth poses twice (2225 pairs
//!   against TUM's 2223). [`Association::Evo`] reproduces evo's.
//! - RPE over a frame delta `d > 1`: the paper's m = n - d errors for every
//!   i (evo `all_pairs=True`); evo's default `all_pairs=False` only takes
//!   i = 0, d, 2d, ... . For `d = 1` the two are the same.

use crate::Pose;
use glam::{DMat3, DQuat, DVec3};
use nalgebra::{Matrix3, Vector3};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// Errors of reading, writing and evaluating trajectories.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("cannot read trajectory {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write trajectory {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}:{line}: {message}", path.display())]
    Parse { path: PathBuf, line: usize, message: String },
    #[error("{}: no poses (expected lines `timestamp tx ty tz qx qy qz qw`)", path.display())]
    Empty { path: PathBuf },
    #[error("timestamp of pose {index} is not finite")]
    NonFiniteTimestamp { index: usize },
    #[error("no associated pose pairs with |t_gt - t_est| < {max_dt} s: check that both trajectories use the same clock (timestamps) or raise the maximum time difference (--max-dt)")]
    NoPairs { max_dt: f64 },
    #[error("RPE with a delta of {delta} frames needs more than {delta} associated poses, found {pairs}")]
    TooFewPairs { pairs: usize, delta: usize },
    #[error("RPE frame delta must be at least 1")]
    InvalidDelta,
    #[error("alignment needs point sets of equal, non-zero length (got {gt} and {est})")]
    BadPointSets { gt: usize, est: usize },
    #[error("alignment failed: the cross-covariance is not finite or its SVD did not converge")]
    Alignment,
}

/// A trajectory: `(timestamp in seconds, world_from_camera)` sorted by time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    poses: Vec<(f64, Pose)>,
}

impl Trajectory {
    /// Sorts the poses by timestamp (stable). Timestamps must be finite.
    pub fn new(mut poses: Vec<(f64, Pose)>) -> Result<Trajectory, TrajectoryError> {
        if let Some(index) = poses.iter().position(|(t, _)| !t.is_finite()) {
            return Err(TrajectoryError::NonFiniteTimestamp { index });
        }
        poses.sort_by(|a, b| a.0.total_cmp(&b.0));
        Ok(Trajectory { poses })
    }

    pub fn poses(&self) -> &[(f64, Pose)] {
        &self.poses
    }

    pub fn into_poses(self) -> Vec<(f64, Pose)> {
        self.poses
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    pub fn timestamps(&self) -> impl Iterator<Item = f64> + '_ {
        self.poses.iter().map(|(t, _)| *t)
    }

    /// First and last timestamp, None if empty.
    pub fn time_range(&self) -> Option<(f64, f64)> {
        Some((self.poses.first()?.0, self.poses.last()?.0))
    }
}

/// Reads a TUM trajectory: one pose per line, `timestamp tx ty tz qx qy qz qw`
/// (separated by spaces, tabs or commas, as TUM's readers accept), lines
/// starting with `#` and blank lines ignored. Quaternions are normalised.
///
/// Stricter than TUM's `read_file_list` (which keeps malformed lines): a
/// line without exactly 8 numbers, a non-finite value, a zero quaternion
/// and a file without poses are errors naming the file and line. Lines out
/// of time order are sorted, and a repeated timestamp keeps the pose of its
/// last line, as TUM's tools do (real ground-truth files have repeats);
/// [`read_tum_with_repeats`] also says which lines were dropped.
pub fn read_tum(path: &Path) -> Result<Trajectory, TrajectoryError> {
    read_tum_with_repeats(path).map(|(t, _)| t)
}

/// A timestamp on more than one line of a TUM file: the pose of
/// `kept_line` (the last) is used, that of `dropped_line` is not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RepeatedStamp {
    pub timestamp: f64,
    pub kept_line: usize,
    pub dropped_line: usize,
}

/// [`read_tum`], with every line a repeated timestamp dropped.
pub fn read_tum_with_repeats(path: &Path) -> Result<(Trajectory, Vec<RepeatedStamp>), TrajectoryError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| TrajectoryError::Read { path: path.to_path_buf(), source })?;
    let parse_err = |line: usize, message: String| TrajectoryError::Parse { path: path.to_path_buf(), line, message };
    const FIELDS: [&str; 8] = ["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"];
    let mut rows: Vec<(f64, Pose, usize)> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).collect();
        if fields.len() != 8 {
            return Err(parse_err(
                line_no,
                format!("expected 8 values `timestamp tx ty tz qx qy qz qw`, found {}", fields.len()),
            ));
        }
        let mut v = [0.0f64; 8];
        for (k, f) in fields.iter().enumerate() {
            let x: f64 = f.parse().map_err(|_| parse_err(line_no, format!("{} `{f}` is not a number", FIELDS[k])))?;
            if !x.is_finite() {
                return Err(parse_err(line_no, format!("{} `{f}` is not finite", FIELDS[k])));
            }
            v[k] = x;
        }
        let pose = Pose::from_tum([v[1], v[2], v[3], v[4], v[5], v[6], v[7]])
            .ok_or_else(|| parse_err(line_no, "the quaternion is zero or degenerate".into()))?;
        rows.push((v[0], pose, line_no));
    }
    if rows.is_empty() {
        return Err(TrajectoryError::Empty { path: path.to_path_buf() });
    }
    // Stable: equal timestamps stay in file order, so the last line of each
    // run is the one TUM's dictionary keeps.
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut repeats = Vec::new();
    let mut poses: Vec<(f64, Pose)> = Vec::with_capacity(rows.len());
    let mut last_line = 0;
    for (t, pose, line) in rows {
        match poses.last_mut() {
            Some(prev) if prev.0 == t => {
                for r in repeats.iter_mut().rev().take_while(|r: &&mut RepeatedStamp| r.timestamp == t) {
                    r.kept_line = line;
                }
                repeats.push(RepeatedStamp { timestamp: t, kept_line: line, dropped_line: last_line });
                *prev = (t, pose);
            }
            _ => poses.push((t, pose)),
        }
        last_line = line;
    }
    Ok((Trajectory { poses }, repeats))
}

/// Writes a TUM trajectory with a `#` header line; every number is written
/// with the shortest representation that reads back to the same f64.
pub fn write_tum(path: &Path, trajectory: &Trajectory) -> Result<(), TrajectoryError> {
    let mut text = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for (t, pose) in trajectory.poses() {
        let v = pose.to_tum();
        // Writing into a String cannot fail.
        let _ = writeln!(text, "{t} {} {} {} {} {} {} {}", v[0], v[1], v[2], v[3], v[4], v[5], v[6]);
    }
    let write_err = |source| TrajectoryError::Write { path: path.to_path_buf(), source };
    let mut f = std::fs::File::create(path).map_err(write_err)?;
    f.write_all(text.as_bytes()).map_err(write_err)?;
    f.flush().map_err(write_err)
}

/// Associates two trajectories by timestamp exactly as TUM's `associate.py`
/// `associate(first_list, second_list, offset, max_difference)`: every
/// candidate pair with `|t_a - (t_b + offset)| < max_dt` is sorted by that
/// difference (ties by `t_a`, then `t_b`, as Python sorts the tuples), then
/// taken greedily, each stamp at most once; the result is sorted by time.
/// Returns index pairs `(index in a, index in b)`.
pub fn associate(a: &Trajectory, b: &Trajectory, max_dt: f64, offset: f64) -> Vec<(usize, usize)> {
    let tb: Vec<f64> = b.timestamps().map(|t| t + offset).collect();
    let mut candidates: Vec<(f64, f64, f64, usize, usize)> = Vec::new();
    for (i, &(ta, _)) in a.poses().iter().enumerate() {
        // A window wider than the exact test, which then decides.
        let w = 2.0 * max_dt + 1e-12 * (1.0 + ta.abs() + offset.abs());
        let lo = tb.partition_point(|&t| t < ta - w);
        let hi = tb.partition_point(|&t| t <= ta + w);
        for (j, &t) in tb.iter().enumerate().take(hi).skip(lo) {
            let diff = (ta - t).abs();
            if diff < max_dt {
                candidates.push((diff, ta, b.poses[j].0, i, j));
            }
        }
    }
    candidates.sort_by(|x, y| {
        x.0.total_cmp(&y.0).then(x.1.total_cmp(&y.1)).then(x.2.total_cmp(&y.2)).then(x.3.cmp(&y.3)).then(x.4.cmp(&y.4))
    });
    let mut used_a = vec![false; a.len()];
    let mut used_b = vec![false; b.len()];
    let mut matches = Vec::new();
    for &(_, _, _, i, j) in &candidates {
        if !used_a[i] && !used_b[j] {
            used_a[i] = true;
            used_b[j] = true;
            matches.push((i, j));
        }
    }
    matches.sort_unstable();
    matches
}

/// How the poses of two trajectories are paired by timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Association {
    /// TUM's `associate.py`: [`associate`].
    #[default]
    Tum,
    /// evo 1.38.1's `sync.associate_trajectories` (nearest time):
    /// [`associate_nearest`].
    Evo,
}

impl Association {
    /// The `(gt, est)` index pairs, in time order.
    pub fn pairs(self, gt: &Trajectory, est: &Trajectory, max_dt: f64) -> Vec<(usize, usize)> {
        match self {
            Association::Tum => associate(gt, est, max_dt, 0.0),
            Association::Evo => associate_nearest(gt, est, max_dt),
        }
    }
}

/// Associates as evo's `sync.associate_trajectories(gt, est, max_diff)`
/// with `matching_time_indices`: for every stamp of the trajectory with
/// fewer poses (the estimate when both have as many), the nearest stamp of
/// the other within `<= max_dt` (the later one on a tie), skipping stamps
/// outside the other's span widened by `max_dt`. A pose of the longer
/// trajectory may be paired twice. Returns `(gt, est)` index pairs in the
/// shorter trajectory's order.
pub fn associate_nearest(gt: &Trajectory, est: &Trajectory, max_dt: f64) -> Vec<(usize, usize)> {
    let est_longer = est.len() > gt.len();
    let (short, long) = if est_longer { (gt, est) } else { (est, gt) };
    let ts: Vec<f64> = long.timestamps().collect();
    let (Some(&first), Some(&last)) = (ts.first(), ts.last()) else { return Vec::new() };
    let mut pairs = Vec::new();
    for (i, s) in short.timestamps().enumerate() {
        if s < first - max_dt || s > last + max_dt {
            continue;
        }
        // numpy's searchsorted(side="right"), clamped to the last index.
        let up = ts.partition_point(|&t| t <= s).min(ts.len() - 1);
        let diff_up = ts[up] - s;
        let diff_low = if up > 0 { s - ts[up - 1] } else { f64::INFINITY };
        let j = if diff_up <= max_dt && diff_up < diff_low {
            up
        } else if diff_low <= max_dt && diff_low <= diff_up {
            up - 1
        } else {
            continue;
        };
        pairs.push(if est_longer { (i, j) } else { (j, i) });
    }
    pairs
}

/// Horn's closed-form absolute orientation without scale, as TUM's
/// `evaluate_ate.py` `align(model, data)` computes it: the rigid transform
/// `gt_from_est` minimising `sum |gt_k - (R est_k + t)|^2`. With centred
/// points, `W = sum gt_c est_c^T = U S V^T`, `R = U diag(1, 1, s) V^T` with
/// `s = sign(det U det V)` (the reflection fix, on the smallest singular
/// value) and `t = mean(gt) - R mean(est)`. Computed in f64 with nalgebra.
pub fn horn_align(gt: &[DVec3], est: &[DVec3]) -> Result<Pose, TrajectoryError> {
    let (r, t) = horn_matrix(gt, est)?;
    let m = DMat3::from_cols(
        DVec3::new(r[(0, 0)], r[(1, 0)], r[(2, 0)]),
        DVec3::new(r[(0, 1)], r[(1, 1)], r[(2, 1)]),
        DVec3::new(r[(0, 2)], r[(1, 2)], r[(2, 2)]),
    );
    Ok(Pose::new(DQuat::from_mat3(&m), DVec3::new(t.x, t.y, t.z)))
}

/// [`horn_align`] as a rotation matrix and translation.
fn horn_matrix(gt: &[DVec3], est: &[DVec3]) -> Result<(Matrix3<f64>, Vector3<f64>), TrajectoryError> {
    if gt.len() != est.len() || gt.is_empty() {
        return Err(TrajectoryError::BadPointSets { gt: gt.len(), est: est.len() });
    }
    let n = gt.len() as f64;
    let v = |p: &DVec3| Vector3::new(p.x, p.y, p.z);
    let mean_gt = gt.iter().map(v).sum::<Vector3<f64>>() / n;
    let mean_est = est.iter().map(v).sum::<Vector3<f64>>() / n;
    let mut w = Matrix3::<f64>::zeros();
    for (g, e) in gt.iter().zip(est) {
        w += (v(g) - mean_gt) * (v(e) - mean_est).transpose();
    }
    if w.iter().any(|x| !x.is_finite()) {
        return Err(TrajectoryError::Alignment);
    }
    let svd = w.try_svd(true, true, f64::EPSILON, 10_000).ok_or(TrajectoryError::Alignment)?;
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(TrajectoryError::Alignment),
    };
    let mut s = Matrix3::<f64>::identity();
    if u.determinant() * v_t.determinant() < 0.0 {
        let smallest = svd.singular_values.imin();
        s[(smallest, smallest)] = -1.0;
    }
    let r = u * s * v_t;
    Ok((r, mean_gt - r * mean_est))
}

/// Absolute trajectory error statistics (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AteResult {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    /// Population standard deviation (numpy's default, as TUM and evo print).
    pub std: f64,
    pub min: f64,
    pub max: f64,
    /// Number of associated pose pairs.
    pub pairs: usize,
    /// The alignment applied to the estimate: `gt_from_est`.
    pub alignment: Pose,
}

/// ATE as TUM's `evaluate_ate.py` computes it (and evo's
/// `APE(PoseRelation.translation_part)` after `est.align(ref,
/// correct_scale=False)`): associate with [`associate`]`(gt, est, max_dt, 0)`,
/// align the estimated positions to the ground truth with [`horn_align`],
/// then statistics of the per-pair position distances
/// `|gt_k - (R est_k + t)|`. The median is numpy's (mean of the middle two
/// for an even count).
pub fn ate(gt: &Trajectory, est: &Trajectory, max_dt: f64) -> Result<AteResult, TrajectoryError> {
    ate_with(gt, est, max_dt, Association::Tum)
}

/// [`ate`] on the pairs of `association`.
pub fn ate_with(
    gt: &Trajectory,
    est: &Trajectory,
    max_dt: f64,
    association: Association,
) -> Result<AteResult, TrajectoryError> {
    let pairs = association.pairs(gt, est, max_dt);
    if pairs.is_empty() {
        return Err(TrajectoryError::NoPairs { max_dt });
    }
    let g: Vec<DVec3> = pairs.iter().map(|&(i, _)| gt.poses[i].1.translation).collect();
    let e: Vec<DVec3> = pairs.iter().map(|&(_, j)| est.poses[j].1.translation).collect();
    let alignment = horn_align(&g, &e)?;
    let errors: Vec<f64> = g.iter().zip(&e).map(|(g, e)| (*g - alignment.transform_point(*e)).length()).collect();
    let s = Stats::of(&errors);
    Ok(AteResult {
        rmse: s.rmse,
        mean: s.mean,
        median: s.median,
        std: s.std,
        min: s.min,
        max: s.max,
        pairs: pairs.len(),
        alignment,
    })
}

/// Relative pose error RMSEs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RpeResult {
    /// RMSE of `|t(E_i)|`, metres.
    pub trans_rmse: f64,
    /// RMSE of the rotation angle of `R(E_i)`, degrees.
    pub rot_rmse_deg: f64,
    /// Number of relative pose pairs (associated poses minus delta).
    pub pairs: usize,
}

/// RPE over a fixed frame delta, as the TUM RGB-D paper defines it (eq. 1:
/// `E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d})`, for every i, m = n - d
/// errors) on the poses associated by [`associate`]`(gt, est, max_dt, 0)`,
/// reporting the RMSE of `|t(E_i)|` and of the angle of `R(E_i)` in degrees.
/// This is evo's `RPE(translation_part | rotation_angle_deg, delta=d,
/// delta_unit=frames)` on the synchronised trajectories, with the default
/// `all_pairs=False` for d = 1 and with `all_pairs=True` for any d (evo's
/// default takes only i = 0, d, 2d, ... when d > 1).
///
/// TUM's script `evaluate_rpe.py --fixed_delta --delta_unit f` differs in
/// ways that are artefacts of the script, not the definition: it pairs
/// every estimated pose with its nearest ground truth (within twice the
/// median ground-truth interval) instead of the associated pairs, drops
/// the pair ending at the last pose, subsamples to 10000 random pairs, and
/// composes the error as `(P_i^-1 P_{i+d}) (Q_i^-1 Q_{i+d})^-1` (same
/// angle, translation differing at second order in the rotation error).
pub fn rpe(gt: &Trajectory, est: &Trajectory, max_dt: f64, delta: usize) -> Result<RpeResult, TrajectoryError> {
    rpe_with(gt, est, max_dt, delta, Association::Tum)
}

/// [`rpe`] on the pairs of `association`.
pub fn rpe_with(
    gt: &Trajectory,
    est: &Trajectory,
    max_dt: f64,
    delta: usize,
    association: Association,
) -> Result<RpeResult, TrajectoryError> {
    if delta == 0 {
        return Err(TrajectoryError::InvalidDelta);
    }
    let pairs = association.pairs(gt, est, max_dt);
    if pairs.is_empty() {
        return Err(TrajectoryError::NoPairs { max_dt });
    }
    if pairs.len() <= delta {
        return Err(TrajectoryError::TooFewPairs { pairs: pairs.len(), delta });
    }
    let m = pairs.len() - delta;
    let (mut sum_t, mut sum_r) = (0.0, 0.0);
    for k in 0..m {
        let ((gi, ei), (gj, ej)) = (pairs[k], pairs[k + delta]);
        let q_rel = gt.poses[gi].1.inverse().compose(&gt.poses[gj].1);
        let p_rel = est.poses[ei].1.inverse().compose(&est.poses[ej].1);
        let err = q_rel.inverse().compose(&p_rel);
        sum_t += err.translation.length_squared();
        sum_r += rotation_angle(err.rotation).to_degrees().powi(2);
    }
    Ok(RpeResult { trans_rmse: (sum_t / m as f64).sqrt(), rot_rmse_deg: (sum_r / m as f64).sqrt(), pairs: m })
}

/// Rotation angle in [0, pi] of a unit quaternion, accurate near zero.
fn rotation_angle(q: DQuat) -> f64 {
    2.0 * DVec3::new(q.x, q.y, q.z).length().atan2(q.w.abs())
}

struct Stats {
    rmse: f64,
    mean: f64,
    median: f64,
    std: f64,
    min: f64,
    max: f64,
}

impl Stats {
    /// `errors` must not be empty.
    fn of(errors: &[f64]) -> Stats {
        let n = errors.len() as f64;
        let mean = errors.iter().sum::<f64>() / n;
        let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
        let std = (errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n).sqrt();
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let k = sorted.len();
        let median = if k % 2 == 1 { sorted[k / 2] } else { 0.5 * (sorted[k / 2 - 1] + sorted[k / 2]) };
        let min = sorted.first().copied().unwrap_or(f64::NAN);
        let max = sorted.last().copied().unwrap_or(f64::NAN);
        Stats { rmse, mean, median, std, min, max }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(t: [f64; 7]) -> Pose {
        Pose::from_tum(t).unwrap()
    }

    /// A wiggly 3D path with changing orientation, `n` poses at 30 Hz.
    fn path(n: usize) -> Trajectory {
        let poses = (0..n)
            .map(|k| {
                let s = k as f64 * 0.1;
                let rot = DQuat::from_euler(glam::EulerRot::ZYX, 0.3 * s.sin(), 0.2 * (1.3 * s).cos(), 0.1 * s);
                (100.0 + k as f64 / 30.0, Pose::new(rot, DVec3::new(s.cos(), (2.0 * s).sin(), 0.3 * s)))
            })
            .collect();
        Trajectory::new(poses).unwrap()
    }

    fn map(t: &Trajectory, f: impl Fn(usize, f64, &Pose) -> (f64, Pose)) -> Trajectory {
        Trajectory::new(t.poses().iter().enumerate().map(|(k, (s, p))| f(k, *s, p)).collect()).unwrap()
    }

    #[test]
    fn identical_trajectories_have_zero_error() {
        let gt = path(200);
        let a = ate(&gt, &gt, 0.02).unwrap();
        assert_eq!(a.pairs, 200);
        assert!(a.rmse < 1e-12 && a.max < 1e-12, "{a:?}");
        let r = rpe(&gt, &gt, 0.02, 1).unwrap();
        assert_eq!(r.pairs, 199);
        assert!(r.trans_rmse < 1e-12 && r.rot_rmse_deg < 1e-6, "{r:?}");
    }

    #[test]
    fn rigidly_moved_estimate_aligns_to_zero() {
        let gt = path(300);
        let world = Pose::new(DQuat::from_euler(glam::EulerRot::XYZ, 2.5, -0.7, 1.9), DVec3::new(-3.0, 7.5, 0.25));
        // A small clock jitter well inside max_dt must not change the pairs.
        let est = map(&gt, |k, t, p| (t + if k % 2 == 0 { 0.004 } else { -0.003 }, world.compose(p)));
        let a = ate(&gt, &est, 0.02).unwrap();
        assert_eq!(a.pairs, 300);
        assert!(a.rmse < 1e-9, "{a:?}");
        // The recovered alignment is the inverse of the applied one.
        let (dt, da) = a.alignment.distance_to(&world.inverse());
        assert!(dt < 1e-9 && da < 1e-7, "{dt} {da}");
        // RPE does not see a global frame change.
        let r = rpe(&gt, &est, 0.02, 3).unwrap();
        assert!(r.trans_rmse < 1e-9 && r.rot_rmse_deg < 1e-6, "{r:?}");
    }

    #[test]
    fn horn_fixes_reflections_and_recovers_rotation() {
        let pts = [
            DVec3::new(1.0, 0.0, 0.0),
            DVec3::new(0.0, 2.0, 0.0),
            DVec3::new(0.0, 0.0, 3.0),
            DVec3::new(1.0, 1.0, 1.0),
            DVec3::ZERO,
        ];
        let truth =
            Pose::new(DQuat::from_axis_angle(DVec3::new(1.0, 2.0, -1.0).normalize(), 2.9), DVec3::new(0.5, -1.0, 2.0));
        let gt: Vec<DVec3> = pts.iter().map(|p| truth.transform_point(*p)).collect();
        let found = horn_align(&gt, &pts).unwrap();
        assert!(truth.distance_to(&found).0 < 1e-12 && truth.distance_to(&found).1 < 1e-7);
        // Planar points mirrored in x: the reflection diag(-1, 1, 1) fits
        // exactly, but the fix must pick the proper rotation (half a turn
        // about y), which fits exactly too.
        let plane: Vec<DVec3> = pts.iter().map(|p| DVec3::new(p.x, p.y, 0.0)).collect();
        let mirrored: Vec<DVec3> = plane.iter().map(|p| DVec3::new(-p.x, p.y, 0.0)).collect();
        let (r, _) = horn_matrix(&plane, &mirrored).unwrap();
        assert!((r.determinant() - 1.0).abs() < 1e-12 && (r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
        let a = horn_align(&plane, &mirrored).unwrap();
        for (g, e) in plane.iter().zip(&mirrored) {
            assert!((*g - a.transform_point(*e)).length() < 1e-12);
        }
        // Non-planar mirrored points: still a proper rotation, with a residual.
        let mirrored: Vec<DVec3> = pts.iter().map(|p| DVec3::new(-p.x, p.y, p.z)).collect();
        let (r, t) = horn_matrix(&pts, &mirrored).unwrap();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let residual: f64 = pts
            .iter()
            .zip(&mirrored)
            .map(|(g, e)| (Vector3::new(g.x, g.y, g.z) - (r * Vector3::new(e.x, e.y, e.z) + t)).norm())
            .sum();
        assert!(residual > 0.1);
        assert!(matches!(horn_align(&gt, &pts[..2]), Err(TrajectoryError::BadPointSets { .. })));
        assert!(matches!(horn_align(&[], &[]), Err(TrajectoryError::BadPointSets { .. })));
    }

    #[test]
    fn constant_offset_on_half_the_points_gives_known_rmse() {
        // Positions on a non-degenerate 3D grid; half of them shifted by
        // d along z. Horn spreads the shift: the optimal translation is d/2
        // along z (the rotation stays the identity since the shifted and
        // unshifted halves are interleaved symmetrically), so every error
        // is d/2 and the RMSE is d/2.
        let d = 0.1;
        let mut gt = Vec::new();
        let mut est = Vec::new();
        let mut k = 0;
        for x in [-1.0, 1.0] {
            for y in [-1.0, 1.0] {
                for z in [-1.0, 1.0] {
                    let t = k as f64 * 0.1;
                    gt.push((t, pose([x, y, z, 0.0, 0.0, 0.0, 1.0])));
                    // Shift the four points with x*y*z > 0: a set symmetric under 180-degree turns about z.
                    let dz = if x * y * z > 0.0 { d } else { 0.0 };
                    est.push((t, pose([x, y, z + dz, 0.0, 0.0, 0.0, 1.0])));
                    k += 1;
                }
            }
        }
        let a = ate(&Trajectory::new(gt).unwrap(), &Trajectory::new(est).unwrap(), 0.02).unwrap();
        assert_eq!(a.pairs, 8);
        assert!((a.rmse - d / 2.0).abs() < 1e-9, "{a:?}");
        assert!((a.min - d / 2.0).abs() < 1e-9 && (a.max - d / 2.0).abs() < 1e-9 && a.std < 1e-9);
        assert!((a.alignment.translation - DVec3::new(0.0, 0.0, -d / 2.0)).length() < 1e-9);
    }

    #[test]
    fn statistics_match_numpy() {
        let s = Stats::of(&[3.0, 1.0, 4.0, 1.5]);
        assert!((s.median - 2.25).abs() < 1e-15);
        assert!((s.mean - 2.375).abs() < 1e-15);
        assert!((s.rmse - (28.25f64 / 4.0).sqrt()).abs() < 1e-15);
        assert!(
            (s.std - (((0.625f64).powi(2) + 1.375f64.powi(2) + 1.625f64.powi(2) + 0.875f64.powi(2)) / 4.0).sqrt())
                .abs()
                < 1e-15
        );
        assert_eq!((s.min, s.max), (1.0, 4.0));
        assert_eq!(Stats::of(&[2.0, 9.0, 1.0]).median, 2.0);
    }

    #[test]
    fn nearest_association_follows_evo() {
        let t = |stamps: &[f64]| Trajectory::new(stamps.iter().map(|&s| (s, Pose::IDENTITY)).collect()).unwrap();
        // The estimate is shorter: each of its stamps takes its nearest
        // ground truth, 1.0 and 1.015 both 1.01 (TUM would pair 1.0 with
        // 0.985); 5.0 has none within max_dt.
        let gt = t(&[0.985, 1.01, 3.0, 6.0, 8.0]);
        let est = t(&[1.0, 1.015, 3.015, 5.0]);
        let m = associate_nearest(&gt, &est, 0.02);
        let stamps: Vec<(f64, f64)> = m.iter().map(|&(i, j)| (gt.poses()[i].0, est.poses()[j].0)).collect();
        assert_eq!(stamps, vec![(1.01, 1.0), (1.01, 1.015), (3.0, 3.015)]);
        // An exact tie takes the earlier stamp, and `<=` holds at max_dt.
        assert_eq!(associate_nearest(&t(&[1.75, 2.25, 5.0]), &t(&[2.0]), 0.25), vec![(0, 0)]);
        // The ground truth shorter: pairs come in its order.
        assert_eq!(associate_nearest(&t(&[1.0, 2.0]), &t(&[0.995, 1.5, 2.004, 9.0]), 0.01), vec![(0, 0), (1, 2)]);
        assert!(associate_nearest(&t(&[1.0]), &t(&[2.0]), 0.5).is_empty());
    }

    #[test]
    fn associate_follows_tum_greedy_matching() {
        let t = |stamps: &[f64]| Trajectory::new(stamps.iter().map(|&s| (s, Pose::IDENTITY)).collect()).unwrap();
        // 1.0 and 1.015 both want 1.01; 1.015 is closer and takes it, 1.0
        // then falls back to 0.99. 5.0 has no partner. 3.0 vs 3.02 is not
        // strictly below max_dt. Unsorted input is sorted first.
        let a = t(&[1.015, 1.0, 3.0, 5.0, 7.0]);
        let b = t(&[0.99, 1.01, 3.02, 6.99, 7.005]);
        let m = associate(&a, &b, 0.02, 0.0);
        let stamps: Vec<(f64, f64)> = m.iter().map(|&(i, j)| (a.poses()[i].0, b.poses()[j].0)).collect();
        assert_eq!(stamps, vec![(1.0, 0.99), (1.015, 1.01), (7.0, 7.005)]);
        // Offset is added to b's stamps.
        let m = associate(&t(&[10.0, 11.0]), &t(&[0.0, 1.0, 2.0]), 0.02, 10.0);
        assert_eq!(m, vec![(0, 0), (1, 1)]);
        // Nothing within max_dt.
        assert!(associate(&t(&[1.0]), &t(&[2.0]), 0.5, 0.0).is_empty());
        let err = ate(&t(&[1.0]), &t(&[2.0]), 0.5).unwrap_err();
        assert!(err.to_string().contains("--max-dt"), "{err}");
        assert!(matches!(
            rpe(&t(&[1.0, 2.0]), &t(&[1.0, 2.0]), 0.1, 2),
            Err(TrajectoryError::TooFewPairs { pairs: 2, delta: 2 })
        ));
        assert!(matches!(rpe(&t(&[1.0, 2.0]), &t(&[1.0, 2.0]), 0.1, 0), Err(TrajectoryError::InvalidDelta)));
    }

    #[test]
    fn rpe_of_a_known_step_error() {
        // The estimate overshoots every step by 1 cm along the camera's x
        // and adds 1 degree about z: E_i is exactly that error.
        let n = 50;
        let gt =
            Trajectory::new((0..n).map(|k| (k as f64, pose([k as f64 * 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))).collect())
                .unwrap();
        let step_err = Pose::new(DQuat::from_rotation_z(1f64.to_radians()), DVec3::new(0.01, 0.0, 0.0));
        let mut p = Pose::IDENTITY;
        let mut est = vec![(0.0, p)];
        let step = pose([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        for k in 1..n {
            p = p.compose(&step).compose(&step_err);
            est.push((k as f64, p));
        }
        let r = rpe(&gt, &Trajectory::new(est).unwrap(), 0.02, 1).unwrap();
        assert_eq!(r.pairs, n - 1);
        assert!((r.trans_rmse - 0.01).abs() < 1e-12, "{r:?}");
        assert!((r.rot_rmse_deg - 1.0).abs() < 1e-9, "{r:?}");
    }

    #[test]
    fn repeated_timestamps_keep_the_last_line_as_tum_does() {
        let dir = std::env::temp_dir().join(format!("newton-tum-repeat-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("gt.txt");
        std::fs::write(
            &p,
            "# t x y z qx qy qz qw\n1 1 0 0 0 0 0 1\n2 2 0 0 0 0 0 1\n1 3 0 0 0 0 0 1\n1 4 0 0 0 0 0 1\n",
        )
        .unwrap();
        let (t, repeats) = read_tum_with_repeats(&p).unwrap();
        let poses = t.into_poses();
        assert_eq!(poses.len(), 2);
        assert_eq!((poses[0].0, poses[0].1.translation.x), (1.0, 4.0), "line 5's pose, the last at t = 1");
        assert_eq!(
            repeats,
            [
                RepeatedStamp { timestamp: 1.0, kept_line: 5, dropped_line: 2 },
                RepeatedStamp { timestamp: 1.0, kept_line: 5, dropped_line: 4 }
            ]
        );
        assert_eq!(read_tum(&p).unwrap().len(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn tum_files_round_trip_and_bad_lines_are_named() {
        let dir = std::env::temp_dir().join(format!("newton-geom-traj-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("good.txt");
        std::fs::write(&good, "# header\n\n2.5 1 2 3 0 0 0 2\n1.25,0.1,0.2,0.3,0.1,0.2,0.3,0.9\r\n  # indented comment\n0.123456789012345678\t1e-3 -2 3 0 0 1 0\n").unwrap();
        let t = read_tum(&good).unwrap();
        assert_eq!(t.timestamps().collect::<Vec<_>>(), vec!["0.123456789012345678".parse::<f64>().unwrap(), 1.25, 2.5]);
        assert_eq!(t.poses()[2].1.rotation, DQuat::IDENTITY);
        let out = dir.join("out.txt");
        write_tum(&out, &t).unwrap();
        // The writer is lossless: every number reads back bit for bit
        // (read_tum re-normalises quaternions, which may move a last bit).
        let text = std::fs::read_to_string(&out).unwrap();
        let rows: Vec<Vec<f64>> =
            text.lines().skip(1).map(|l| l.split(' ').map(|x| x.parse().unwrap()).collect()).collect();
        for (row, (s, p)) in rows.iter().zip(t.poses()) {
            assert_eq!(row[0], *s);
            assert_eq!(row[1..], p.to_tum());
        }
        let back = read_tum(&out).unwrap();
        assert_eq!(back.len(), 3);
        for ((s1, p1), (s2, p2)) in back.poses().iter().zip(t.poses()) {
            assert_eq!(s1, s2);
            assert!(p1.distance_to(p2).0 < 1e-15 && (p1.rotation - p2.rotation).length() < 1e-15);
        }

        let bad = |name: &str, text: &str, want: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            let e = read_tum(&p).unwrap_err().to_string();
            assert!(e.contains(name) && e.contains(want), "{e}");
        };
        bad("short.txt", "# c\n1 2 3 4 5 6 7 8\n1.5 2 3\n", ":3: expected 8 values");
        bad("word.txt", "1 2 3 x 5 6 7 8\n", ":1: tz `x` is not a number");
        bad("nan.txt", "1 2 3 4 0 0 0 1\n2 nan 3 4 0 0 0 1\n", ":2: tx `nan` is not finite");
        bad("inf.txt", "inf 2 3 4 0 0 0 1\n", ":1: timestamp `inf` is not finite");
        bad("zeroq.txt", "1 2 3 4 0 0 0 0\n", ":1: the quaternion");
        bad("empty.txt", "# nothing\n\n", "no poses");
        let missing = dir.join("missing.txt");
        assert!(matches!(read_tum(&missing), Err(TrajectoryError::Read { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
