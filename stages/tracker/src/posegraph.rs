//! Loop-closure correction: a small SE(3) pose graph over one loop, solved
//! by Gauss-Newton.
//!
//! The graph is the keyframes `x_0 .. x_m` of a loop: `x_0` (the old
//! keyframe the camera came back to) is held fixed, `x_1 .. x_m` are free.
//! Edges:
//! - odometry `(i-1, i)` for every `i`, measured as the chain's relative
//!   pose before the correction (`x_{i-1}^-1 x_i`), with variances that
//!   grow with the distance travelled between the two keyframes;
//! - covisibility edges `(a, b)` between keyframes a few apart, measured by
//!   aligning them directly: where one odometry step went wrong, the edges
//!   that span it disagree with it and the correction goes there, instead
//!   of bending every step;
//! - the loop edge `(0, m)`, measured by the geometric verification, with
//!   a far smaller variance, so the loop closes almost exactly.
//!
//! Residual of an edge `(a, b)` with measurement `Z`:
//! `r_t = R_a^T (t_b - t_a) - t_Z` (in frame a) and
//! `r_R = Log(R_Z^T R_a^T R_b)`; poses are perturbed as `t += dt`,
//! `R = R Exp(phi)`. With `x_0` fixed, the loop edge adds to one diagonal
//! block only, and the other edges join keyframes at most `w` apart, so
//! the normal equations are banded and solved exactly by a banded Cholesky
//! factorisation in O(m w²): little even for long loops. Everything is
//! sequential: deterministic.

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

/// One measurement between keyframes `a` and `b` of the graph (indices
/// into its poses): `x_a^-1 x_b = measured`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    pub a: usize,
    pub b: usize,
    pub measured: Pose,
    pub var: EdgeVariance,
}

/// Weighted squared residuals of the graph at `x`.
fn cost(x: &[Pose], edges: &[Edge]) -> f64 {
    let term = |e: &Edge| {
        let (r, _, _) = linearize(&x[e.a], &x[e.b], &e.measured);
        r.component_mul(&r).dot(&e.var.weights())
    };
    edges.iter().map(term).sum()
}

/// Outcome of [`close_loop`] and [`optimize`].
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
/// the odometry edge `(i, i + 1)`. The chain alone: [`optimize`] with
/// [`chain_edges`] and the loop edge.
pub fn close_loop(
    chain: &[Pose],
    odo_var: &[EdgeVariance],
    loop_measured: Pose,
    loop_var: EdgeVariance,
) -> Result<Correction, PoseGraphError> {
    let m = chain.len().saturating_sub(1);
    let mut edges = chain_edges(chain, odo_var)?;
    edges.push(Edge { a: 0, b: m, measured: loop_measured, var: loop_var });
    optimize(chain, &edges)
}

/// The odometry edges `(i, i + 1)` of `chain`, measured as its relative
/// poses now, `odo_var[i]` their variances.
pub fn chain_edges(chain: &[Pose], odo_var: &[EdgeVariance]) -> Result<Vec<Edge>, PoseGraphError> {
    let m = chain.len().saturating_sub(1);
    if m == 0 {
        return Err(PoseGraphError::BadInput("a loop needs at least two keyframes".into()));
    }
    if odo_var.len() != m {
        return Err(PoseGraphError::BadInput(format!("{} odometry variances for {m} edges", odo_var.len())));
    }
    let edge =
        |(i, w): (usize, &[Pose])| Edge { a: i, b: i + 1, measured: w[0].inverse().compose(&w[1]), var: odo_var[i] };
    Ok(chain.windows(2).enumerate().map(edge).collect())
}

/// Moves the poses `x[1..]` (`x[0]` is held fixed) to the least weighted
/// squared residual of `edges`, by Gauss-Newton. The normal equations are
/// banded (a node's blocks reach as far as its farthest edge, the fixed
/// node adding to diagonal blocks only), so each iteration is one banded
/// Cholesky factorisation: O(n w²) for n nodes and edges spanning at most
/// w nodes, exact and sequential (deterministic).
pub fn optimize(x0: &[Pose], edges: &[Edge]) -> Result<Correction, PoseGraphError> {
    let m = x0.len().saturating_sub(1);
    if m == 0 {
        return Err(PoseGraphError::BadInput("a pose graph needs at least two keyframes".into()));
    }
    let positive = |v: &EdgeVariance| {
        v.translation.is_finite() && v.rotation.is_finite() && v.translation > 0.0 && v.rotation > 0.0
    };
    for e in edges {
        if e.a == e.b || e.a > m || e.b > m {
            return Err(PoseGraphError::BadInput(format!("edge ({}, {}) in a graph of {} poses", e.a, e.b, m + 1)));
        }
        if !positive(&e.var) {
            return Err(PoseGraphError::BadInput("variances must be positive and finite".into()));
        }
    }
    // Free node k (1..=m) is unknown k - 1; the band reaches the farthest
    // pair of free nodes an edge joins.
    let span = edges.iter().filter(|e| e.a > 0 && e.b > 0).map(|e| e.a.abs_diff(e.b)).max().unwrap_or(0);
    let mut x = x0.to_vec();
    let cost_before = cost(&x, edges);
    let mut iterations = 0;
    const MAX_ITERATIONS: usize = 10;
    while iterations < MAX_ITERATIONS {
        iterations += 1;
        let mut h = Band::new(6 * m, 6 * span + 5);
        let mut g = vec![0.0; 6 * m];
        for e in edges {
            let (r, ja, jb) = linearize(&x[e.a], &x[e.b], &e.measured);
            let w = Matrix6::from_diagonal(&e.var.weights());
            let blocks = [(e.a, ja), (e.b, jb)];
            for &(p, jp) in &blocks {
                if p == 0 {
                    continue;
                }
                let jpw = jp.transpose() * w;
                let gp = jpw * r;
                for i in 0..6 {
                    g[6 * (p - 1) + i] += gp[i];
                }
                for &(q, jq) in &blocks {
                    if q == 0 || q > p {
                        continue;
                    }
                    // The block (p, q) of the lower triangle.
                    let hpq = jpw * jq;
                    for i in 0..6 {
                        for j in 0..6 {
                            let (row, col) = (6 * (p - 1) + i, 6 * (q - 1) + j);
                            if col <= row {
                                h.add(row, col, hpq[(i, j)]);
                            }
                        }
                    }
                }
            }
        }
        g.iter_mut().for_each(|v| *v = -*v);
        let delta = h.cholesky_solve(g)?;
        let mut largest: f64 = 0.0;
        for (xi, d) in x.iter_mut().skip(1).zip(delta.chunks_exact(6)) {
            let (dt, phi) = (DVec3::new(d[0], d[1], d[2]), DVec3::new(d[3], d[4], d[5]));
            *xi = Pose::new(xi.rotation * DQuat::from_scaled_axis(phi), xi.translation + dt);
            largest = d.iter().fold(largest, |l, v| l.max(v.abs()));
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
    let cost_after = cost(&x, edges);
    Ok(Correction { poses: x, iterations, cost_before, cost_after })
}

/// A symmetric matrix by its lower band: `(row, col)` for
/// `row - width <= col <= row`.
struct Band {
    n: usize,
    width: usize,
    /// Row-major, `width + 1` entries a row, the diagonal last.
    values: Vec<f64>,
}

impl Band {
    fn new(n: usize, width: usize) -> Band {
        let width = width.min(n.saturating_sub(1));
        Band { n, width, values: vec![0.0; n * (width + 1)] }
    }

    fn at(&self, row: usize, col: usize) -> usize {
        row * (self.width + 1) + (self.width + col - row)
    }

    fn add(&mut self, row: usize, col: usize, v: f64) {
        let k = self.at(row, col);
        self.values[k] += v;
    }

    /// Solves `A x = b` by Cholesky in place (A = L L^T, L in the band).
    fn cholesky_solve(mut self, mut b: Vec<f64>) -> Result<Vec<f64>, PoseGraphError> {
        let (n, w) = (self.n, self.width);
        for i in 0..n {
            let lo = i.saturating_sub(w);
            for j in lo..=i {
                let mut s = self.values[self.at(i, j)];
                for k in lo.max(j.saturating_sub(w))..j {
                    s -= self.values[self.at(i, k)] * self.values[self.at(j, k)];
                }
                let k = self.at(i, j);
                if i == j {
                    if s.is_nan() || s <= 0.0 || s.is_infinite() {
                        return Err(PoseGraphError::Singular);
                    }
                    self.values[k] = s.sqrt();
                } else {
                    self.values[k] = s / self.values[self.at(j, j)];
                }
            }
        }
        // L y = b, then L^T x = y.
        for i in 0..n {
            let lo = i.saturating_sub(w);
            let s: f64 = (lo..i).map(|k| self.values[self.at(i, k)] * b[k]).sum();
            b[i] = (b[i] - s) / self.values[self.at(i, i)];
        }
        for i in (0..n).rev() {
            let hi = (i + w).min(n - 1);
            let s: f64 = (i + 1..=hi).map(|k| self.values[self.at(k, i)] * b[k]).sum();
            b[i] = (b[i] - s) / self.values[self.at(i, i)];
        }
        Ok(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A loop of `n` steps around a 2 m circle, facing along it.
    fn circle(n: usize) -> Vec<Pose> {
        (0..=n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU;
                Pose::new(DQuat::from_rotation_z(a), DVec3::new(2.0 * a.cos(), 2.0 * a.sin(), 0.0))
            })
            .collect()
    }

    /// A square loop of 40 keyframes with a drift that grows along it.
    #[test]
    fn closes_a_drifted_loop_and_spreads_the_error() {
        let n = 40;
        let truth = circle(n);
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

    /// One bad odometry step (a 0.3 m jump) in a loop of 40: the chain
    /// alone closes the loop by bending every step, and keeps most of the
    /// jump; edges that span the jump (as covisibility edges do) outvote
    /// it and give the shape back.
    #[test]
    fn covisibility_edges_correct_the_shape_where_the_chain_only_closes_the_gap() {
        let n = 40;
        let truth = circle(n);
        let jump = Pose::new(DQuat::IDENTITY, DVec3::new(0.0, 0.0, 0.3));
        let mut chain = vec![truth[0]];
        for i in 1..=n {
            let step = truth[i - 1].inverse().compose(&truth[i]);
            let step = if i == 12 { step.compose(&jump) } else { step };
            let next = chain[i - 1].compose(&step);
            chain.push(next);
        }
        let var = vec![EdgeVariance { translation: 1e-4, rotation: 1e-5 }; n];
        let loop_edge = Edge {
            a: 0,
            b: n,
            measured: truth[0].inverse().compose(&truth[n]),
            var: EdgeVariance { translation: 1e-10, rotation: 1e-11 },
        };
        let rms = |p: &[Pose]| {
            let s: f64 = p.iter().zip(&truth).map(|(a, b)| (a.translation - b.translation).length_squared()).sum();
            (s / p.len() as f64).sqrt()
        };
        let mut edges = chain_edges(&chain, &var).unwrap();
        edges.push(loop_edge);
        let chain_only = optimize(&chain, &edges).unwrap();
        // Edges of two and three steps from every keyframe, measured true.
        for i in 0..n {
            for k in [2, 3].into_iter().filter(|k| i + k <= n) {
                let measured = truth[i].inverse().compose(&truth[i + k]);
                edges.push(Edge { a: i, b: i + k, measured, var: var[i] });
            }
        }
        let with_edges = optimize(&chain, &edges).unwrap();
        let (before, after_chain, after_graph) = (rms(&chain), rms(&chain_only.poses), rms(&with_edges.poses));
        assert!(after_chain < before, "{after_chain} vs {before}");
        assert!(after_chain > 0.05, "the chain alone keeps the bent shape: {after_chain}");
        assert!(after_graph < 0.3 * after_chain, "{after_graph} vs {after_chain}");
        // The loop closes in both.
        let gap = |p: &[Pose]| p[0].inverse().compose(&p[n]).distance_to(&loop_edge.measured).0;
        assert!(gap(&chain_only.poses) < 1e-4 && gap(&with_edges.poses) < 1e-4);
    }

    /// The banded solve gives the dense solve's answer on a graph whose
    /// edges reach several nodes back.
    #[test]
    #[allow(clippy::needless_range_loop)] // a matrix filled by (row, column)
    fn the_band_solves_as_a_dense_cholesky() {
        let n = 23;
        let mut band = Band::new(n, 4);
        let mut dense = vec![vec![0.0; n]; n];
        for i in 0..n {
            for j in i.saturating_sub(4)..=i {
                let v = if i == j { 10.0 + i as f64 } else { ((i * 7 + j * 3) % 5) as f64 * 0.3 - 0.6 };
                band.add(i, j, v);
                dense[i][j] = v;
                dense[j][i] = v;
            }
        }
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let x = band.cholesky_solve(b.clone()).unwrap();
        for i in 0..n {
            let ax: f64 = (0..n).map(|j| dense[i][j] * x[j]).sum();
            assert!((ax - b[i]).abs() < 1e-12, "row {i}: {ax} vs {}", b[i]);
        }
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
