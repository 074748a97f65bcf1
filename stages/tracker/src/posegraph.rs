//! Loop-closure correction: a small SE(3) pose graph over one loop, solved
//! by Gauss-Newton.
//!
//! The graph is the keyframe chain `x_0 .. x_m` of a loop: `x_0` (the old
//! keyframe the camera came back to) is held fixed, `x_1 .. x_m` are free.
//! Edges:
//! - odometry `(i-1, i)` for every `i`, measured as the chain's relative
//!   pose before the correction (`x_{i-1}^-1 x_i`), with variances that
//!   grow with the distance travelled between the two keyframes (the drift
//!   model's random walk);
//! - the loop edge `(0, m)`, measured by the place recognition / geometric
//!   verification (here: the true relative pose), with a far smaller
//!   variance, so the loop closes almost exactly.
//!
//! Residual of an edge `(a, b)` with measurement `Z`:
//! `r_t = R_a^T (t_b - t_a) - t_Z` (in frame a) and
//! `r_R = Log(R_Z^T R_a^T R_b)`; poses are perturbed as `t += dt`,
//! `R = R Exp(phi)`. With `x_0` fixed and only chain edges plus the loop
//! edge into the fixed node, the normal equations are block-tridiagonal
//! (6x6 blocks) and are solved exactly in O(m) by block elimination (the
//! Thomas algorithm with Cholesky-factored pivots), so the correction costs
//! little even for long loops. Everything is sequential: deterministic.

use glam::{DMat3, DQuat, DVec3};
use nalgebra::{Matrix3, Matrix6, Vector6};
use newton_geom::Pose;

/// Variances (translation m^2 per axis, rotation rad^2 per axis) of an edge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeVariance {
    pub translation: f64,
    pub rotation: f64,
}

impl EdgeVariance {
    fn weights(&self) -> Vector6<f64> {
        let (wt, wr) = (1.0 / self.translation, 1.0 / self.rotation);
        Vector6::new(wt, wt, wt, wr, wr, wr)
    }
}

/// Why a correction could not be computed.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseGraphError {
    /// The chain has fewer than two poses or the variances do not match it.
    BadInput(String),
    /// The normal equations were not positive definite (non-finite input).
    Singular,
}

impl std::fmt::Display for PoseGraphError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PoseGraphError::BadInput(why) => write!(f, "bad pose graph: {why}"),
            PoseGraphError::Singular => write!(f, "the pose graph's normal equations are singular"),
        }
    }
}

fn mat3(m: DMat3) -> Matrix3<f64> {
    Matrix3::from_column_slice(&m.to_cols_array())
}

fn skew(v: DVec3) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// SO(3) log as a rotation vector (shortest rotation).
fn log_rotation(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    q.to_scaled_axis()
}

/// Residual and Jacobians (w.r.t. a's and b's `[dt, phi]`) of edge (a, b).
fn linearize(a: &Pose, b: &Pose, z: &Pose) -> (Vector6<f64>, Matrix6<f64>, Matrix6<f64>) {
    let ra = DMat3::from_quat(a.rotation);
    let rb = DMat3::from_quat(b.rotation);
    let rat = ra.transpose();
    let v = rat * (b.translation - a.translation);
    let rt = v - z.translation;
    let rr = log_rotation(z.rotation.inverse() * a.rotation.inverse() * b.rotation);
    let r = Vector6::new(rt.x, rt.y, rt.z, rr.x, rr.y, rr.z);
    let rat_n = mat3(rat);
    let mut ja = Matrix6::zeros();
    ja.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rat_n));
    ja.fixed_view_mut::<3, 3>(0, 3).copy_from(&skew(v));
    ja.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-mat3(rb.transpose() * ra)));
    let mut jb = Matrix6::zeros();
    jb.fixed_view_mut::<3, 3>(0, 0).copy_from(&rat_n);
    jb.fixed_view_mut::<3, 3>(3, 3).copy_from(&Matrix3::identity());
    (r, ja, jb)
}

/// Weighted squared residuals of the graph at `x`.
fn cost(x: &[Pose], odometry: &[Pose], odo_var: &[EdgeVariance], loop_measured: &Pose, loop_var: EdgeVariance) -> f64 {
    let term = |a: &Pose, b: &Pose, z: &Pose, v: &EdgeVariance| {
        let (r, _, _) = linearize(a, b, z);
        r.component_mul(&r).dot(&v.weights())
    };
    let chain: f64 = (1..x.len()).map(|i| term(&x[i - 1], &x[i], &odometry[i - 1], &odo_var[i - 1])).sum();
    chain + x.last().map_or(0.0, |last| term(&x[0], last, loop_measured, &loop_var))
}

/// Outcome of [`close_loop`].
#[derive(Debug, Clone, PartialEq)]
pub struct Correction {
    /// The corrected chain; `poses[0]` is the fixed anchor, unchanged.
    pub poses: Vec<Pose>,
    pub iterations: usize,
    pub cost_before: f64,
    pub cost_after: f64,
}

/// Closes the loop `chain[0] .. chain[m]` with the loop measurement
/// `chain[0]^-1 chain[m] = loop_measured`; `odo_var[i]` is the variance of
/// the odometry edge `(i, i + 1)`.
pub fn close_loop(
    chain: &[Pose],
    odo_var: &[EdgeVariance],
    loop_measured: Pose,
    loop_var: EdgeVariance,
) -> Result<Correction, PoseGraphError> {
    let m = chain.len().saturating_sub(1);
    if m == 0 {
        return Err(PoseGraphError::BadInput("a loop needs at least two keyframes".into()));
    }
    if odo_var.len() != m {
        return Err(PoseGraphError::BadInput(format!("{} odometry variances for {m} edges", odo_var.len())));
    }
    let positive = |v: &EdgeVariance| {
        v.translation.is_finite() && v.rotation.is_finite() && v.translation > 0.0 && v.rotation > 0.0
    };
    if !odo_var.iter().all(positive) || !positive(&loop_var) {
        return Err(PoseGraphError::BadInput("variances must be positive and finite".into()));
    }
    let odometry: Vec<Pose> = chain.windows(2).map(|w| w[0].inverse().compose(&w[1])).collect();
    let mut x = chain.to_vec();
    let cost_before = cost(&x, &odometry, odo_var, &loop_measured, loop_var);
    let mut iterations = 0;
    const MAX_ITERATIONS: usize = 10;
    while iterations < MAX_ITERATIONS {
        iterations += 1;
        // Blocks of the free nodes 1..=m (index 0 unused); off[i] = H(i, i+1).
        let mut diag = vec![Matrix6::<f64>::zeros(); m + 1];
        let mut off = vec![Matrix6::<f64>::zeros(); m + 1];
        let mut grad = vec![Vector6::<f64>::zeros(); m + 1];
        let mut add_edge = |a: usize, b: usize, z: &Pose, var: &EdgeVariance, x: &[Pose]| {
            let (r, ja, jb) = linearize(&x[a], &x[b], z);
            let w = Matrix6::from_diagonal(&var.weights());
            let (jaw, jbw) = (ja.transpose() * w, jb.transpose() * w);
            if a > 0 {
                diag[a] += jaw * ja;
                grad[a] += jaw * r;
                if b == a + 1 {
                    off[a] += jaw * jb;
                }
            }
            diag[b] += jbw * jb;
            grad[b] += jbw * r;
        };
        for i in 1..=m {
            add_edge(i - 1, i, &odometry[i - 1], &odo_var[i - 1], &x);
        }
        add_edge(0, m, &loop_measured, &loop_var, &x);
        let delta = solve_block_tridiagonal(&diag, &off, &grad)?;
        let mut largest: f64 = 0.0;
        for (xi, d) in x.iter_mut().zip(&delta).skip(1) {
            let (dt, phi) = (DVec3::new(d[0], d[1], d[2]), DVec3::new(d[3], d[4], d[5]));
            *xi = Pose::new(xi.rotation * DQuat::from_scaled_axis(phi), xi.translation + dt);
            largest = largest.max(d.amax());
        }
        if !largest.is_finite() {
            return Err(PoseGraphError::Singular);
        }
        // Converged to well under a micrometre / microradian (the loop
        // edge's weight keeps round-off from going much lower).
        if largest < 1e-7 {
            break;
        }
    }
    let cost_after = cost(&x, &odometry, odo_var, &loop_measured, loop_var);
    Ok(Correction { poses: x, iterations, cost_before, cost_after })
}

/// Solves `H delta = -grad` for the free nodes `1..=m` of a
/// block-tridiagonal `H` (diagonal blocks `diag[i]`, `off[i] = H(i, i+1)`).
#[allow(clippy::needless_range_loop)] // the recurrences read neighbours by index
fn solve_block_tridiagonal(
    diag: &[Matrix6<f64>],
    off: &[Matrix6<f64>],
    grad: &[Vector6<f64>],
) -> Result<Vec<Vector6<f64>>, PoseGraphError> {
    let m = diag.len().saturating_sub(1);
    let mut pivots = Vec::with_capacity(m + 1);
    let mut y = vec![Vector6::<f64>::zeros(); m + 1];
    pivots.push(None);
    for i in 1..=m {
        let (mut d, mut rhs) = (diag[i], -grad[i]);
        if i > 1 {
            let prev: &nalgebra::Cholesky<f64, nalgebra::Const<6>> =
                pivots[i - 1].as_ref().ok_or(PoseGraphError::Singular)?;
            let s = prev.solve(&off[i - 1]); // D'^-1 U
            d -= off[i - 1].transpose() * s;
            rhs -= s.transpose() * y[i - 1];
        }
        y[i] = rhs;
        pivots.push(Some(d.cholesky().ok_or(PoseGraphError::Singular)?));
    }
    let mut x = vec![Vector6::<f64>::zeros(); m + 1];
    for i in (1..=m).rev() {
        let rhs = if i < m { y[i] - off[i] * x[i + 1] } else { y[i] };
        x[i] = pivots[i].as_ref().ok_or(PoseGraphError::Singular)?.solve(&rhs);
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A square loop of 40 keyframes with a drift that grows along it.
    #[test]
    fn closes_a_drifted_loop_and_spreads_the_error() {
        let n = 40;
        let truth: Vec<Pose> = (0..=n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU;
                Pose::new(DQuat::from_rotation_z(a), DVec3::new(2.0 * a.cos(), 2.0 * a.sin(), 0.0))
            })
            .collect();
        // Drifted chain: a small extra rotation and stretch per step.
        let mut drifted = vec![truth[0]];
        let bias =
            Pose::new(DQuat::from_rotation_z(0.004) * DQuat::from_rotation_x(0.002), DVec3::new(0.003, -0.002, 0.001));
        for i in 1..=n {
            let step = truth[i - 1].inverse().compose(&truth[i]).compose(&bias);
            let next = drifted[i - 1].compose(&step);
            drifted.push(next);
        }
        let end_error_before = (drifted[n].translation - truth[n].translation).length();
        assert!(end_error_before > 0.05, "{end_error_before}");
        let var = vec![EdgeVariance { translation: 1e-4, rotation: 1e-5 }; n];
        let loop_measured = truth[0].inverse().compose(&truth[n]);
        let c =
            close_loop(&drifted, &var, loop_measured, EdgeVariance { translation: 1e-10, rotation: 1e-11 }).unwrap();
        assert_eq!(c.poses[0], drifted[0]);
        assert!(c.cost_after < c.cost_before * 1e-3, "{} -> {}", c.cost_before, c.cost_after);
        // The loop closes...
        let (dt, dr) = c.poses[0].inverse().compose(&c.poses[n]).distance_to(&loop_measured);
        assert!(dt < 1e-4 && dr < 1e-4, "{dt} {dr}");
        // ...and every keyframe is closer to the truth than before.
        let err = |p: &[Pose]| {
            p.iter().zip(&truth).map(|(a, b)| (a.translation - b.translation).length_squared()).sum::<f64>()
        };
        assert!(err(&c.poses) < 0.2 * err(&drifted), "{} vs {}", err(&c.poses), err(&drifted));
        assert!(c.iterations < 10, "{}", c.iterations);
    }

    #[test]
    fn a_consistent_loop_stays_put() {
        let chain: Vec<Pose> =
            (0..5).map(|i| Pose::new(DQuat::from_rotation_y(0.1 * i as f64), DVec3::new(i as f64, 0.0, 0.0))).collect();
        let var = vec![EdgeVariance { translation: 1e-4, rotation: 1e-5 }; 4];
        let c = close_loop(
            &chain,
            &var,
            chain[0].inverse().compose(&chain[4]),
            EdgeVariance { translation: 1e-10, rotation: 1e-11 },
        )
        .unwrap();
        for (a, b) in c.poses.iter().zip(&chain) {
            let (dt, dr) = a.distance_to(b);
            assert!(dt < 1e-9 && dr < 1e-9);
        }
        assert!(close_loop(&chain[..1], &[], Pose::IDENTITY, EdgeVariance { translation: 1.0, rotation: 1.0 }).is_err());
    }
}
