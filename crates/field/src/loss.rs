//! Per-ray losses and their gradients. The batch loss is
//! `L = L_rgb + λ_depth L_depth + λ_dist L_dist`, with
//! - `L_rgb`: mean over rays and channels of `(C - C_gt)^2` (nerfstudio's
//!   `MSELoss`);
//! - `L_depth`: mean over rays *with valid depth* of `|D - D_gt|`, `D_gt`
//!   the measured z-depth converted to distance along the ray;
//! - `L_dist`: mean over rays of the mip-NeRF 360 distortion loss in the
//!   normalised ray coordinate `s` in `[0, 1]` (the sampler's spacing
//!   coordinate);
//! - `L_prop` (fields with a proposal network): mip-NeRF 360's proposal
//!   ("interlevel") bound loss, [`interlevel`], as nerfstudio computes it:
//!   mean over rays *and fine samples*, with the fine weights held
//!   constant, so only the proposal network learns from it.

use serde::{Deserialize, Serialize};

use crate::real::Real;

/// Loss weights and the background colour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// λ_depth (paper: 0.5).
    pub depth_weight: f64,
    /// λ_dist (paper: 0.002).
    pub distortion_weight: f64,
    /// λ_prop, the proposal loss (paper: 1.0; used by fields with a
    /// proposal network).
    pub proposal_weight: f64,
    /// Colour behind the last sample (RGB in [0, 1]).
    pub background: [f64; 3],
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig { depth_weight: 0.5, distortion_weight: 0.002, proposal_weight: 1.0, background: [0.0; 3] }
    }
}

/// `Σ_c (pred_c - gt_c)^2` and its gradient w.r.t. `pred`.
#[inline]
pub fn squared_error<T: Real>(pred: [T; 3], gt: [T; 3]) -> (T, [T; 3]) {
    let d = [pred[0] - gt[0], pred[1] - gt[1], pred[2] - gt[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2], [T::TWO * d[0], T::TWO * d[1], T::TWO * d[2]])
}

/// `|pred - gt|` and its (sub)gradient, 0 at the kink.
#[inline]
pub fn abs_error<T: Real>(pred: T, gt: T) -> (T, T) {
    let d = pred - gt;
    let g = if d > T::ZERO {
        T::ONE
    } else if d < T::ZERO {
        -T::ONE
    } else {
        T::ZERO
    };
    (d.abs(), g)
}

/// mip-NeRF 360 distortion of one ray:
/// `Σ_{i,j} w_i w_j |m_i - m_j| + 1/3 Σ_i w_i^2 (s_{i+1} - s_i)`, with
/// `m_i = (s_i + s_{i+1}) / 2` over the bins `s` (`n + 1` ascending edges).
/// O(n) with prefix sums. Adds `scale · ∂/∂w` to `d_weights` and returns
/// the (unscaled) value.
pub fn distortion<T: Real>(weights: &[T], s: &[T], scale: T, d_weights: &mut [T]) -> T {
    let n = weights.len();
    let third = T::ONE / T::from_f64(3.0);
    // Totals for the suffix sums.
    let mut w_total = T::ZERO;
    let mut wm_total = T::ZERO;
    for i in 0..n {
        let m = T::HALF * (s[i] + s[i + 1]);
        w_total += weights[i];
        wm_total += weights[i] * m;
    }
    let mut w_before = T::ZERO; // Σ_{j<i} w_j
    let mut wm_before = T::ZERO; // Σ_{j<i} w_j m_j
    let mut pair = T::ZERO;
    let mut uni = T::ZERO;
    for i in 0..n {
        let w = weights[i];
        let m = T::HALF * (s[i] + s[i + 1]);
        let width = s[i + 1] - s[i];
        let w_after = w_total - w_before - w;
        let wm_after = wm_total - wm_before - w * m;
        // Σ_j w_j |m_i - m_j| (sorted m).
        let spread = (m * w_before - wm_before) + (wm_after - m * w_after);
        pair += w * (m * w_before - wm_before);
        uni += w * w * width;
        d_weights[i] += scale * (T::TWO * spread + T::TWO * third * w * width);
        w_before += w;
        wm_before += w * m;
    }
    T::TWO * pair + third * uni
}

/// `ε` of the proposal loss's denominator (nerfstudio's `EPS`).
pub const INTERLEVEL_EPS: f64 = 1e-7;

/// mip-NeRF 360's proposal loss of one ray:
/// `Σ_i max(0, w_i - W_i)² / (w_i + ε)` over the fine bins `i` (edges
/// `fine_s`, `n + 1`; weights `fine_w`, constants), where `W_i` is the
/// proposal weight of every proposal bin (edges `prop_s`, `m + 1`; weights
/// `prop_w`) that overlaps fine bin `i` (nerfstudio's `outer`: from the
/// proposal bin holding the fine bin's start to the one holding its end).
/// The fine weights must not exceed the proposal's bound on them. Adds
/// `scale · ∂/∂prop_w` to `d_prop_w` and returns the (unscaled) value;
/// `scratch` holds `m + 1` values.
pub fn interlevel<T: Real>(
    fine_s: &[T],
    fine_w: &[T],
    prop_s: &[T],
    prop_w: &[T],
    scale: T,
    scratch: &mut Vec<T>,
    d_prop_w: &mut [T],
) -> T {
    let n = fine_w.len();
    let m = prop_w.len();
    if m == 0 {
        return T::ZERO;
    }
    // Prefix sums of the proposal weights: cum[j] = Σ_{k<j} w_k.
    scratch.clear();
    scratch.resize(2 * (m + 1), T::ZERO);
    let (cum, diff) = scratch.split_at_mut(m + 1);
    for j in 0..m {
        cum[j + 1] = cum[j] + prop_w[j];
    }
    let eps = T::from_f64(INTERLEVEL_EPS);
    let mut value = T::ZERO;
    // lo: last proposal start <= the fine start; hi: first proposal end >
    // the fine end (both searchsorted "right", clamped to 0..m-1). Fine
    // edges ascend, so both only move forward.
    let (mut lo, mut hi) = (0usize, 0usize);
    for i in 0..n {
        while lo + 1 < m && prop_s[lo + 1] <= fine_s[i] {
            lo += 1;
        }
        while hi < m - 1 && prop_s[hi + 1] <= fine_s[i + 1] {
            hi += 1;
        }
        let hi_c = hi.max(lo);
        let bound = cum[hi_c + 1] - cum[lo];
        let w = fine_w[i];
        let excess = (w - bound).max(T::ZERO);
        let denom = w + eps;
        value += excess * excess / denom;
        // ∂/∂bound = -2 excess / (w + ε), spread over proposal bins lo..=hi.
        let g = -T::TWO * excess / denom * scale;
        diff[lo] += g;
        diff[hi_c + 1] -= g;
    }
    let mut run = T::ZERO;
    for j in 0..m {
        run += diff[j];
        d_prop_w[j] += run;
    }
    value
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::check::{derivative, rel_error, FLOOR, TOLERANCE};
    use newton_rng::{uniform, Purpose};

    fn brute(w: &[f64], s: &[f64]) -> f64 {
        let n = w.len();
        let mut v = 0.0;
        for i in 0..n {
            for j in 0..n {
                v += w[i] * w[j] * ((s[i] + s[i + 1]) / 2.0 - (s[j] + s[j + 1]) / 2.0).abs();
            }
            v += w[i] * w[i] * (s[i + 1] - s[i]) / 3.0;
        }
        v
    }

    #[test]
    fn distortion_value_and_gradient() {
        let n = 10;
        let mut s: Vec<f64> =
            (0..=n).map(|i| i as f64 / n as f64 + 0.03 * uniform(1, Purpose::Init, [i as u64, 0, 0])).collect();
        s.sort_by(f64::total_cmp);
        let w: Vec<f64> = (0..n).map(|i| uniform(2, Purpose::Init, [i as u64, 0, 0]) * 0.2).collect();
        let mut g = vec![0.0; n];
        let v = distortion(&w, &s, 1.0, &mut g);
        assert!((v - brute(&w, &s)).abs() < 1e-12);
        let mut worst = 0.0f64;
        for i in 0..n {
            let mut wi = w.clone();
            let num = derivative(
                |v| {
                    wi[i] = v;
                    brute(&wi, &s)
                },
                w[i],
            );
            worst = worst.max(rel_error(num, g[i], FLOOR));
        }
        // The O(n) value's own derivative agrees too.
        for i in 0..n {
            let mut wi = w.clone();
            let mut scratch = vec![0.0; n];
            let num = derivative(
                |v| {
                    wi[i] = v;
                    distortion(&wi, &s, 0.0, &mut scratch)
                },
                w[i],
            );
            worst = worst.max(rel_error(num, g[i], FLOOR));
        }
        eprintln!("gradcheck distortion loss: worst relative error {worst:e}");
        assert!(worst < TOLERANCE, "worst relative error {worst:e}");
        // Scale applies to the gradient only, and adds.
        let mut g2 = vec![1.0; n];
        distortion(&w, &s, 0.5, &mut g2);
        for i in 0..n {
            assert!((g2[i] - 1.0 - 0.5 * g[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn pointwise_losses_and_gradients() {
        let (v, g) = squared_error([0.5, 0.2, 0.9], [0.1, 0.2, 1.0]);
        assert!((v - (0.16 + 0.0 + 0.01)).abs() < 1e-12);
        let p = [0.5, 0.2, 0.9];
        for k in 0..3 {
            let mut a = p;
            let num = derivative(
                |v| {
                    a[k] = v;
                    squared_error(a, [0.1, 0.2, 1.0]).0
                },
                p[k],
            );
            // g[1] is exactly 0 (pred = gt): absolute floor.
            assert!(rel_error(num, g[k], FLOOR) < TOLERANCE, "{k}: {num} {}", g[k]);
        }
        assert_eq!(abs_error(2.0, 3.0), (1.0, -1.0));
        assert_eq!(abs_error(3.5, 3.0), (0.5, 1.0));
        assert_eq!(abs_error(3.0, 3.0), (0.0, 0.0));
        let num = derivative(|v| abs_error(v, 3.0).0, 2.0);
        assert!(rel_error(num, -1.0, FLOOR) < TOLERANCE);
    }

    /// The proposal loss against a direct evaluation of nerfstudio's
    /// `outer` (searchsorted on starts and ends) and finite differences.
    #[test]
    fn interlevel_value_and_gradient() {
        let r = |a: u64, b: u64| uniform(21, Purpose::Init, [a, b, 0]);
        let m = 12;
        let mut ps: Vec<f64> = (0..=m)
            .map(|i| i as f64 / m as f64 + if i > 0 && i < m { 0.03 * (r(0, i as u64) - 0.5) } else { 0.0 })
            .collect();
        ps.sort_by(f64::total_cmp);
        let pw: Vec<f64> = (0..m).map(|i| 0.15 * r(1, i as u64)).collect();
        let n = 9;
        let mut fs: Vec<f64> = (0..=n).map(|i| 0.05 + 0.9 * r(2, i as u64)).collect();
        fs.sort_by(f64::total_cmp);
        // Fine weights large enough that several bins exceed their bound.
        let fw: Vec<f64> = (0..n).map(|i| 0.5 * r(3, i as u64)).collect();
        let reference = |pw: &[f64]| {
            let mut v = 0.0;
            for i in 0..n {
                let count_le = |a: &[f64], x: f64| a.iter().filter(|&&y| y <= x).count() as i64;
                let lo = (count_le(&ps[..m], fs[i]) - 1).clamp(0, m as i64 - 1) as usize;
                let hi = count_le(&ps[1..], fs[i + 1]).clamp(0, m as i64 - 1) as usize;
                let bound: f64 = if hi >= lo { pw[lo..=hi].iter().sum() } else { 0.0 };
                v += (fw[i] - bound).max(0.0).powi(2) / (fw[i] + INTERLEVEL_EPS);
            }
            v
        };
        let mut scratch = Vec::new();
        let mut g = vec![0.0; m];
        let v = interlevel(&fs, &fw, &ps, &pw, 1.0, &mut scratch, &mut g);
        assert!(v > 0.0 && (v - reference(&pw)).abs() < 1e-14, "{v} {}", reference(&pw));
        assert!(g.iter().any(|&x| x != 0.0));
        let mut worst = 0.0f64;
        for j in 0..m {
            let mut p = pw.clone();
            let num = derivative(
                |x| {
                    p[j] = x;
                    reference(&p)
                },
                pw[j],
            );
            worst = worst.max(rel_error(num, g[j], FLOOR));
        }
        eprintln!("gradcheck proposal loss: worst relative error {worst:e}");
        assert!(worst < TOLERANCE, "worst relative error {worst:e}");
        // A proposal that bounds the fine weights costs nothing.
        let mut g0 = vec![0.0; m];
        assert_eq!(interlevel(&fs, &fw, &ps, &[1.0; 12], 1.0, &mut scratch, &mut g0), 0.0);
        assert!(g0.iter().all(|&x| x == 0.0));
    }
}
