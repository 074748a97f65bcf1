//! Sample bins along a ray.
//!
//! A ray from `near` to `far` is cut into `n` bins in a normalised
//! coordinate `s` in `[0, 1]`. With [`Spacing::Disparity`] (the default;
//! the spacing the paper's proposal sampling starts from) `s` is uniform in
//! disparity:
//! `1/t = (1 - s)/near + s/far`, so bins are short near the camera and long
//! far away, as the spherical grid's `u = 1/(1+r)` axis. `far` may be
//! `f64::INFINITY` (`1/far = 0`): the last edge is then at infinity and its
//! bin is clamped to end at [`MAX_DISTANCE`].
//! [`Spacing::Linear`] is uniform in distance.
//!
//! Training jitters the edges (stratified sampling, as nerfstudio's
//! `train_stratified`): each edge moves uniformly within the half-bins on
//! either side of it, the first and last edges only inwards, so edges stay
//! sorted. The jitter is drawn from the counter RNG keyed by
//! `(seed, iteration, ray, edge)`, so it does not depend on threads.
//! Sample `i` sits at the bin's midpoint `t_i = (e_i + e_{i+1}) / 2` with
//! length `δ_i = e_{i+1} - e_i`.
//!
//! With a proposal network these evenly spaced (jittered) bins are the
//! *proposal* samples (`proposal_samples` of them), and the field's own
//! `samples` bins are drawn from the proposal's weights by [`pdf_edges`]:
//! nerfstudio's `PDFSampler` (`histogram_padding` added to every weight,
//! `n + 1` edges placed at the quantiles `(k + ξ_k) / (n + 1)` of the
//! piecewise-linear CDF over `s`; `ξ_k` from the counter RNG while
//! training, `1/2` when rendering). The new edges are sorted but do not
//! span `[0, 1]`: what lies outside them is taken as empty.

use serde::{Deserialize, Serialize};

use crate::real::Real;
use crate::FieldError;
use newton_rng::{uniform, Purpose};

/// Where an infinite far plane is clamped to (m).
pub const MAX_DISTANCE: f64 = 1e4;

/// How bins are spaced between near and far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Spacing {
    /// Uniform in 1/t.
    #[default]
    Disparity,
    /// Uniform in t.
    Linear,
}

/// Sampling along rays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplerConfig {
    /// Distance of the first edge (m).
    pub near: f64,
    /// Distance of the last edge (m); may be infinite with disparity spacing.
    pub far: f64,
    /// Samples (bins) per ray: the field's samples.
    pub samples: usize,
    pub spacing: Spacing,
    /// Evenly spaced samples per ray of the proposal network (used only by
    /// fields that have one).
    pub proposal_samples: usize,
    /// Added to each proposal weight before it is made a PDF (nerfstudio:
    /// 0.01), so every part of the ray keeps some chance of a sample.
    pub histogram_padding: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            near: 0.05,
            far: 1e3,
            samples: 48,
            spacing: Spacing::Disparity,
            proposal_samples: 64,
            histogram_padding: 0.01,
        }
    }
}

impl SamplerConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        let bad = |m: String| Err(FieldError::InvalidConfig(format!("sampler: {m}")));
        if !(self.near.is_finite() && self.near > 0.0) {
            return bad(format!("near must be finite and > 0, got {}", self.near));
        }
        if self.far.is_nan() || self.far <= self.near {
            return bad(format!("far must be > near, got {}", self.far));
        }
        if self.far.is_infinite() && self.spacing == Spacing::Linear {
            return bad("linear spacing needs a finite far".into());
        }
        if self.samples == 0 || self.samples > 4096 {
            return bad(format!("samples must be in 1..=4096, got {}", self.samples));
        }
        if self.proposal_samples == 0 || self.proposal_samples > 4096 {
            return bad(format!("proposal_samples must be in 1..=4096, got {}", self.proposal_samples));
        }
        if !(self.histogram_padding.is_finite() && self.histogram_padding >= 0.0) {
            return bad(format!("histogram_padding must be finite and >= 0, got {}", self.histogram_padding));
        }
        Ok(())
    }

    /// Distance of normalised coordinate `s`.
    #[inline]
    pub fn distance(&self, s: f64) -> f64 {
        match self.spacing {
            Spacing::Disparity => {
                let inv = (1.0 - s) / self.near + s / self.far;
                if inv > 0.0 {
                    (1.0 / inv).min(MAX_DISTANCE)
                } else {
                    MAX_DISTANCE
                }
            }
            Spacing::Linear => self.near + s * (self.far - self.near),
        }
    }

    /// The `n + 1` bin edges of a ray, in `s` and in distance. `jitter`:
    /// `Some((seed, iteration, ray))` for stratified training samples,
    /// `None` for the evenly spaced edges.
    pub fn bins<T: Real>(&self, jitter: Option<(u64, u64, u64)>, s_edges: &mut [T], t_edges: &mut [T]) {
        self.bins_n(self.samples, jitter, s_edges, t_edges)
    }

    /// [`SamplerConfig::bins`] with `n` bins.
    pub fn bins_n<T: Real>(&self, n: usize, jitter: Option<(u64, u64, u64)>, s_edges: &mut [T], t_edges: &mut [T]) {
        for k in 0..=n {
            let mut s = k as f64 / n as f64;
            if let Some((seed, iteration, ray)) = jitter {
                let lo = if k == 0 { 0.0 } else { (k as f64 - 0.5) / n as f64 };
                let hi = if k == n { 1.0 } else { (k as f64 + 0.5) / n as f64 };
                let xi = uniform(seed, Purpose::Jitter, [iteration, ray, k as u64]);
                s = lo + (hi - lo) * xi;
            }
            s_edges[k] = T::from_f64(s);
            t_edges[k] = T::from_f64(self.distance(s));
        }
    }
}

/// Inverse-CDF resampling (see the module notes): from bins with edges
/// `s_edges` (`m + 1`, ascending) and weights `weights` (`m`), writes
/// `out.len()` ascending edges. `jitter`: `Some((seed, iteration, ray))`
/// for stratified draws, `None` for the midpoints of the strata.
pub fn pdf_edges<T: Real>(
    s_edges: &[T],
    weights: &[T],
    padding: T,
    jitter: Option<(u64, u64, u64)>,
    cdf: &mut Vec<T>,
    out: &mut [T],
) {
    let m = weights.len();
    let k_out = out.len();
    if m == 0 || k_out == 0 {
        return;
    }
    // Padded PDF; an all-zero ray gets a uniform one (nerfstudio's eps).
    let eps = T::from_f64(1e-5);
    let mut total = T::ZERO;
    for &w in weights {
        total += w + padding;
    }
    let extra = if total < eps { (eps - total) / T::from_usize(m) } else { T::ZERO };
    let total = total.max(eps);
    cdf.clear();
    cdf.push(T::ZERO);
    let mut acc = T::ZERO;
    for &w in weights {
        acc += (w + padding + extra) / total;
        cdf.push(acc.min(T::ONE));
    }
    let bins = T::from_usize(k_out);
    // `j`: the number of CDF entries <= u (u ascending, so it only grows).
    let mut j = 0;
    for (k, o) in out.iter_mut().enumerate() {
        let xi = match jitter {
            Some((seed, iteration, ray)) => uniform(seed, Purpose::Resample, [iteration, ray, k as u64]),
            None => 0.5,
        };
        let u = (T::from_usize(k) + T::from_f64(xi)) / bins;
        while j < cdf.len() && cdf[j] <= u {
            j += 1;
        }
        let below = j.saturating_sub(1).min(m);
        let above = j.min(m);
        let span = cdf[above] - cdf[below];
        let f = if span > T::ZERO { ((u - cdf[below]) / span).max(T::ZERO).min(T::ONE) } else { T::ZERO };
        *o = s_edges[below] + f * (s_edges[above] - s_edges[below]);
    }
}

/// Midpoints and lengths of the bins with edges `t_edges`.
#[inline]
pub fn midpoints<T: Real>(t_edges: &[T], t_mid: &mut [T], delta: &mut [T]) {
    for i in 0..t_mid.len() {
        t_mid[i] = T::HALF * (t_edges[i] + t_edges[i + 1]);
        delta[i] = t_edges[i + 1] - t_edges[i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disparity_edges_and_jitter() {
        let cfg = SamplerConfig { near: 0.5, far: 8.0, samples: 16, spacing: Spacing::Disparity, ..Default::default() };
        cfg.validate().unwrap();
        let (mut s, mut t) = (vec![0.0f64; 17], vec![0.0f64; 17]);
        cfg.bins(None, &mut s, &mut t);
        assert!((t[0] - 0.5).abs() < 1e-12 && (t[16] - 8.0).abs() < 1e-9);
        // Even steps in disparity.
        for k in 0..16 {
            let step = 1.0 / t[k] - 1.0 / t[k + 1];
            assert!((step - (2.0 - 0.125) / 16.0).abs() < 1e-9);
        }
        let (mut sj, mut tj) = (vec![0.0f64; 17], vec![0.0f64; 17]);
        cfg.bins(Some((1, 2, 3)), &mut sj, &mut tj);
        let (mut sj2, mut tj2) = (vec![0.0f64; 17], vec![0.0f64; 17]);
        cfg.bins(Some((1, 2, 3)), &mut sj2, &mut tj2);
        assert_eq!(sj, sj2);
        cfg.bins(Some((1, 2, 4)), &mut sj2, &mut tj2);
        assert_ne!(sj, sj2);
        for k in 0..16 {
            assert!(sj[k] <= sj[k + 1] && tj[k] <= tj[k + 1]);
            assert!((sj[k] - s[k]).abs() <= 0.5 / 16.0 + 1e-12);
        }
        // Infinite far: last edge clamped, disparity still even before it.
        let inf = SamplerConfig { far: f64::INFINITY, ..cfg };
        inf.validate().unwrap();
        inf.bins(None, &mut s, &mut t);
        assert_eq!(t[16], MAX_DISTANCE);
        assert!((1.0 / t[8] - 1.0).abs() < 1e-12);
        assert!(SamplerConfig { spacing: Spacing::Linear, ..inf }.validate().is_err());
    }

    #[test]
    fn pdf_edges_follow_the_weights() {
        let m = 10;
        let s: Vec<f64> = (0..=m).map(|i| i as f64 / m as f64).collect();
        let mut cdf = Vec::new();
        // Uniform weights: the stratum midpoints, evenly spaced.
        let mut out = vec![0.0; 5];
        pdf_edges(&s, &[0.1; 10], 0.0, None, &mut cdf, &mut out);
        for (k, &o) in out.iter().enumerate() {
            assert!((o - (k as f64 + 0.5) / 5.0).abs() < 1e-12, "{out:?}");
        }
        // All weight in bin 6 (no padding): every edge inside it.
        let mut w = vec![0.0; 10];
        w[6] = 0.8;
        let mut out = vec![0.0; 9];
        pdf_edges(&s, &w, 0.0, Some((1, 2, 3)), &mut cdf, &mut out);
        assert!(out.iter().all(|&o| (0.6..=0.7).contains(&o)), "{out:?}");
        assert!(out.windows(2).all(|p| p[0] <= p[1]));
        // With padding (10% of the mass outside bin 6), the first stratum's
        // midpoint lands before it.
        pdf_edges(&s, &w, 0.01, None, &mut cdf, &mut out);
        assert!(out[0] < 0.6 && out[1..].iter().all(|&o| (0.6..=0.7).contains(&o)), "{out:?}");
        // Jittered: sorted, keyed.
        pdf_edges(&s, &w, 0.01, Some((1, 2, 3)), &mut cdf, &mut out);
        assert!(out.windows(2).all(|p| p[0] <= p[1]));
        let mut again = vec![0.0; 9];
        pdf_edges(&s, &w, 0.01, Some((1, 2, 3)), &mut cdf, &mut again);
        assert_eq!(out, again);
        pdf_edges(&s, &w, 0.01, Some((1, 2, 4)), &mut cdf, &mut again);
        assert_ne!(out, again);
        // Zero weights and no padding: uniform, no NaN.
        pdf_edges(&s, &[0.0; 10], 0.0, None, &mut cdf, &mut out);
        assert!(out.iter().all(|o| o.is_finite()) && (out[4] - 0.5).abs() < 1e-9, "{out:?}");
    }
}
