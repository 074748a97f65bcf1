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

use serde::{Deserialize, Serialize};

use crate::real::Real;
use crate::rng::{uniform, Stream};
use crate::FieldError;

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
    /// Samples (bins) per ray.
    pub samples: usize,
    pub spacing: Spacing,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig { near: 0.05, far: 1e3, samples: 48, spacing: Spacing::Disparity }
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
        let n = self.samples;
        for k in 0..=n {
            let mut s = k as f64 / n as f64;
            if let Some((seed, iteration, ray)) = jitter {
                let lo = if k == 0 { 0.0 } else { (k as f64 - 0.5) / n as f64 };
                let hi = if k == n { 1.0 } else { (k as f64 + 0.5) / n as f64 };
                let xi = uniform(seed, Stream::Jitter, iteration, ray, k as u64);
                s = lo + (hi - lo) * xi;
            }
            s_edges[k] = T::from_f64(s);
            t_edges[k] = T::from_f64(self.distance(s));
        }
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
        let cfg = SamplerConfig { near: 0.5, far: 8.0, samples: 16, spacing: Spacing::Disparity };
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
}
