//! Volume rendering of one ray, forward and backward.
//!
//! With densities `σ_i` over intervals of length `δ_i`, `τ_i = σ_i δ_i`,
//! transmittance `T_i = exp(-Σ_{j<i} τ_j)`, opacity `α_i = 1 - exp(-τ_i)`,
//! the weights are `w_i = T_i α_i` and
//! - colour `C = Σ w_i c_i + (1 - Σ w_i) · background`,
//! - expected depth `D = Σ w_i t_i` (distance along the ray, not z-depth:
//!   compare with a depth image's `z · |d|`, `d` the pixel's unit-z ray),
//! - accumulation `A = Σ w_i`.
//!
//! Backward: with `g_i = ∂L/∂w_i` (through `C`, `D` and any direct use of
//! the weights, e.g. the distortion loss),
//! `∂w_i/∂τ_k` is `T_{k+1}` for `i = k`, `-w_i` for `i > k` and 0 before, so
//! `∂L/∂τ_k = g_k T_{k+1} - Σ_{i>k} g_i w_i`, accumulated from the back.

use crate::real::Real;

/// The rendered values of one ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayOutput<T> {
    pub rgb: [T; 3],
    /// Expected distance along the ray.
    pub depth: T,
    /// Accumulated opacity Σ w.
    pub acc: T,
}

/// Forward: fills `weights` (one per sample) and returns colour, depth and
/// accumulation. `rgb` holds 3 values per sample.
#[inline]
pub fn render_forward<T: Real>(
    sigma: &[T],
    rgb: &[T],
    t: &[T],
    delta: &[T],
    background: [T; 3],
    weights: &mut [T],
) -> RayOutput<T> {
    let n = sigma.len();
    let mut cum = T::ZERO;
    let mut c = [T::ZERO; 3];
    let mut depth = T::ZERO;
    let mut acc = T::ZERO;
    for i in 0..n {
        let tau = sigma[i] * delta[i];
        let trans = (-cum).exp();
        let alpha = -(-tau).exp_m1();
        let w = trans * alpha;
        weights[i] = w;
        for k in 0..3 {
            c[k] += w * rgb[3 * i + k];
        }
        depth += w * t[i];
        acc += w;
        cum += tau;
    }
    let rest = T::ONE - acc;
    for k in 0..3 {
        c[k] += rest * background[k];
    }
    RayOutput { rgb: c, depth, acc }
}

/// Weights only (no colour), as [`render_forward`] computes them: the
/// proposal network's rendering.
#[inline]
pub fn weights_forward<T: Real>(sigma: &[T], delta: &[T], weights: &mut [T]) {
    let mut cum = T::ZERO;
    for i in 0..sigma.len() {
        let tau = sigma[i] * delta[i];
        weights[i] = (-cum).exp() * -(-tau).exp_m1();
        cum += tau;
    }
}

/// Backward of [`weights_forward`]: `∂L/∂σ` from `d_weights = ∂L/∂w`.
#[inline]
pub fn weights_backward<T: Real>(sigma: &[T], delta: &[T], weights: &[T], d_weights: &[T], d_sigma: &mut [T]) {
    let n = sigma.len();
    let mut cum = T::ZERO;
    for i in 0..n {
        cum += sigma[i] * delta[i];
        d_sigma[i] = (-cum).exp(); // T_{i+1}
    }
    let mut suffix = T::ZERO;
    for k in (0..n).rev() {
        let g = d_weights[k];
        d_sigma[k] = (g * d_sigma[k] - suffix) * delta[k];
        suffix += g * weights[k];
    }
}

/// Upstream gradients of one ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayGrad<T> {
    pub rgb: [T; 3],
    pub depth: T,
}

/// Backward of [`render_forward`]. `weights` are the forward's;
/// `d_weights` (optional) is a direct `∂L/∂w`. Writes `∂L/∂σ` and
/// `∂L/∂c` (3 per sample).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn render_backward<T: Real>(
    sigma: &[T],
    rgb: &[T],
    t: &[T],
    delta: &[T],
    background: [T; 3],
    weights: &[T],
    grad: RayGrad<T>,
    d_weights: Option<&[T]>,
    d_sigma: &mut [T],
    d_rgb: &mut [T],
) {
    let n = sigma.len();
    // T_{k+1} = exp(-Σ_{j<=k} τ_j), computed front to back as the forward.
    let mut cum = T::ZERO;
    for i in 0..n {
        cum += sigma[i] * delta[i];
        d_sigma[i] = (-cum).exp(); // T_{i+1}, overwritten below
    }
    let mut suffix = T::ZERO; // Σ_{i>k} g_i w_i
    for k in (0..n).rev() {
        let mut g = grad.depth * t[k];
        for c in 0..3 {
            g += grad.rgb[c] * (rgb[3 * k + c] - background[c]);
            d_rgb[3 * k + c] = weights[k] * grad.rgb[c];
        }
        if let Some(dw) = d_weights {
            g += dw[k];
        }
        let t_next = d_sigma[k];
        d_sigma[k] = (g * t_next - suffix) * delta[k];
        suffix += g * weights[k];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::check::{derivative, rel_error, FLOOR, TOLERANCE};
    use newton_rng::{uniform, Purpose};

    #[test]
    fn opaque_surface_and_empty_space() {
        let n = 8;
        let t: Vec<f64> = (0..n).map(|i| 1.0 + i as f64).collect();
        let delta = vec![1.0; n];
        let rgb: Vec<f64> = (0..n).flat_map(|i| [i as f64 / 10.0, 0.5, 1.0]).collect();
        let mut sigma = vec![0.0; n];
        sigma[3] = 1e4;
        let mut w = vec![0.0; n];
        let out = render_forward(&sigma, &rgb, &t, &delta, [1.0, 1.0, 1.0], &mut w);
        assert!((out.acc - 1.0).abs() < 1e-12 && (out.depth - 4.0).abs() < 1e-9);
        assert!((out.rgb[0] - 0.3).abs() < 1e-9);
        let empty = render_forward(&[0.0; 8], &rgb, &t, &delta, [0.2, 0.3, 0.4], &mut w);
        assert_eq!(empty.rgb, [0.2, 0.3, 0.4]);
        assert_eq!(empty.acc, 0.0);
    }

    /// Gradient check (f64): L = gc · C + gd · D + Σ gw · w, w.r.t. σ and c.
    #[test]
    fn gradient_matches_finite_differences() {
        let n = 12;
        let r = |a: u64, b: u64| uniform(11, Purpose::Init, [a, b, 0]);
        let t: Vec<f64> = (0..n).map(|i| 0.5 + 0.3 * i as f64).collect();
        let delta = vec![0.3; n];
        let sigma0: Vec<f64> = (0..n).map(|i| 3.0 * r(0, i as u64)).collect();
        let rgb0: Vec<f64> = (0..3 * n).map(|i| r(1, i as u64)).collect();
        let gw: Vec<f64> = (0..n).map(|i| r(2, i as u64) - 0.5).collect();
        let grad = RayGrad { rgb: [0.3, -0.7, 0.2], depth: 0.4 };
        let bg = [0.1, 0.9, 0.5];
        let loss = |s: &[f64], c: &[f64]| {
            let mut w = vec![0.0; n];
            let o = render_forward(s, c, &t, &delta, bg, &mut w);
            (0..3).map(|k| grad.rgb[k] * o.rgb[k]).sum::<f64>()
                + grad.depth * o.depth
                + w.iter().zip(&gw).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut w = vec![0.0; n];
        render_forward(&sigma0, &rgb0, &t, &delta, bg, &mut w);
        let mut ds = vec![0.0; n];
        let mut dc = vec![0.0; 3 * n];
        render_backward(&sigma0, &rgb0, &t, &delta, bg, &w, grad, Some(&gw), &mut ds, &mut dc);
        let mut worst = 0.0f64;
        for i in 0..n {
            let mut s = sigma0.clone();
            let num = derivative(
                |v| {
                    s[i] = v;
                    loss(&s, &rgb0)
                },
                sigma0[i],
            );
            worst = worst.max(rel_error(num, ds[i], FLOOR));
        }
        for i in 0..3 * n {
            let mut c = rgb0.clone();
            let num = derivative(
                |v| {
                    c[i] = v;
                    loss(&sigma0, &c)
                },
                rgb0[i],
            );
            worst = worst.max(rel_error(num, dc[i], FLOOR));
        }
        eprintln!("gradcheck volume rendering: worst relative error {worst:e}");
        assert!(worst < TOLERANCE, "worst relative error {worst:e}");
    }

    /// The weights-only pair agrees with the full one, and its gradient
    /// with finite differences.
    #[test]
    fn weights_only_forward_and_backward() {
        let n = 9;
        let r = |a: u64, b: u64| uniform(12, Purpose::Init, [a, b, 0]);
        let delta: Vec<f64> = (0..n).map(|i| 0.1 + 0.3 * r(0, i as u64)).collect();
        let sigma: Vec<f64> = (0..n).map(|i| 4.0 * r(1, i as u64)).collect();
        let gw: Vec<f64> = (0..n).map(|i| r(2, i as u64) - 0.5).collect();
        let t: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let rgb = vec![0.0; 3 * n];
        let (mut wa, mut wb) = (vec![0.0; n], vec![0.0; n]);
        weights_forward(&sigma, &delta, &mut wa);
        render_forward(&sigma, &rgb, &t, &delta, [0.0; 3], &mut wb);
        assert_eq!(wa, wb);
        let mut ds = vec![0.0; n];
        weights_backward(&sigma, &delta, &wa, &gw, &mut ds);
        let mut ds_full = vec![0.0; n];
        let mut dc = vec![0.0; 3 * n];
        render_backward(
            &sigma,
            &rgb,
            &t,
            &delta,
            [0.0; 3],
            &wa,
            RayGrad { rgb: [0.0; 3], depth: 0.0 },
            Some(&gw),
            &mut ds_full,
            &mut dc,
        );
        let mut worst = 0.0f64;
        for i in 0..n {
            assert!((ds[i] - ds_full[i]).abs() < 1e-15);
            let mut s = sigma.clone();
            let num = derivative(
                |v| {
                    s[i] = v;
                    let mut w = vec![0.0; n];
                    weights_forward(&s, &delta, &mut w);
                    w.iter().zip(&gw).map(|(a, b)| a * b).sum::<f64>()
                },
                sigma[i],
            );
            worst = worst.max(rel_error(num, ds[i], FLOOR));
        }
        eprintln!("gradcheck proposal weights: worst relative error {worst:e}");
        assert!(worst < TOLERANCE, "worst relative error {worst:e}");
    }
}
