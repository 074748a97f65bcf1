//! Per-ray losses and their gradients. The batch loss is
//! `L = L_rgb + λ_depth L_depth + λ_dist L_dist`, with
//! - `L_rgb`: mean over rays and channels of `(C - C_gt)^2` (nerfstudio's
//!   `MSELoss`);
//! - `L_depth`: mean over rays *with valid depth* of `|D - D_gt|`, `D_gt`
//!   the measured z-depth converted to distance along the ray;
//! - `L_dist`: mean over rays of the mip-NeRF 360 distortion loss in the
//!   normalised ray coordinate `s` in `[0, 1]` (the sampler's spacing
//!   coordinate).
//!
//! The proposal loss comes with the proposal network (not yet here).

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
    /// Colour behind the last sample (RGB in [0, 1]).
    pub background: [f64; 3],
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig { depth_weight: 0.5, distortion_weight: 0.002, background: [0.0; 3] }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::check::{derivative, rel_error, FLOOR, TOLERANCE};
    use crate::rng::{uniform, Stream};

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
        let mut s: Vec<f64> = (0..=n).map(|i| i as f64 / n as f64 + 0.03 * uniform(1, Stream::Init, i as u64, 0, 0)).collect();
        s.sort_by(f64::total_cmp);
        let w: Vec<f64> = (0..n).map(|i| uniform(2, Stream::Init, i as u64, 0, 0) * 0.2).collect();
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
}
