//! Simulated odometry drift for the `groundtruth` kind, and the
//! counter-based random numbers it draws from.
//!
//! Every random number is a pure function of (seed, the stream "tracker",
//! counter): the tracker keeps only the counter, so a restored snapshot
//! continues with exactly the draws the uninterrupted run would have made.
//!
//! The model: each frame's ground-truth motion `step = gt_prev^-1 gt_cur`
//! (camera frame) is measured as `step * noise`, where `noise` is a rigid
//! perturbation with independent zero-mean Gaussian components in the
//! camera frame, translation std `drift_translation * sqrt(d)` per axis and
//! rotation (axis-angle) std `drift_rotation_deg * sqrt(d)` per axis, with
//! `d` the distance (m) the camera moved in that step. The estimate is the
//! product of these noisy steps, so its error is a random walk in distance
//! travelled: after `L` metres, an error of std `drift_translation * sqrt(L)`
//! per axis from translation noise alone (the configured value is the error
//! after one metre), independent of the frame rate; rotation noise adds
//! position error that grows like `L^1.5`. A camera that turns on the spot
//! does not drift.

use glam::{DQuat, DVec3};
use newton_geom::Pose;

/// The splitmix64 finaliser: a bijective 64-bit mixer.
#[inline]
pub const fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// FNV-1a of a stream name (a compile-time constant for "tracker").
const fn fnv1a(name: &[u8]) -> u64 {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    let mut i = 0;
    while i < name.len() {
        h ^= name[i] as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
        i += 1;
    }
    h
}

/// The stream every tracker draw belongs to.
pub const TRACKER_STREAM: u64 = fnv1a(b"tracker");

/// Hash of the key (seed, stream, counter).
#[inline]
pub fn hash3(seed: u64, stream: u64, counter: u64) -> u64 {
    let h = splitmix64(seed ^ 0x6E65_7774_6F6E_5452); // "newtonTR"
    let h = splitmix64(h ^ stream);
    splitmix64(h ^ counter)
}

/// Standard normal sample for the key (seed, "tracker", counter)
/// (Box-Muller on two hashes derived from the key).
pub fn gaussian(seed: u64, counter: u64) -> f64 {
    let h = hash3(seed, TRACKER_STREAM, counter);
    let u1 = ((h >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64); // (0, 1]
    let u2 = (splitmix64(h ^ 0xA5A5_A5A5_5A5A_5A5A) >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Random draws one noisy step consumes.
pub const DRAWS_PER_STEP: u64 = 6;

/// Drift rates: std per axis after one metre of travel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftModel {
    /// Metres (per sqrt(metre) of travel).
    pub translation: f64,
    /// Radians (per sqrt(metre) of travel).
    pub rotation: f64,
}

impl DriftModel {
    pub fn is_on(&self) -> bool {
        self.translation > 0.0 || self.rotation > 0.0
    }

    /// The perturbation of a step of `distance` metres, drawn with counters
    /// `counter .. counter + DRAWS_PER_STEP`.
    pub fn perturbation(&self, seed: u64, counter: u64, distance: f64) -> Pose {
        let s = distance.max(0.0).sqrt();
        let g = |k: u64| gaussian(seed, counter.wrapping_add(k));
        let t = DVec3::new(g(0), g(1), g(2)) * (self.translation * s);
        let r = DVec3::new(g(3), g(4), g(5)) * (self.rotation * s);
        Pose::new(DQuat::from_scaled_axis(r), t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_is_keyed_and_standard() {
        assert_eq!(gaussian(1, 7), gaussian(1, 7));
        assert_ne!(gaussian(1, 7), gaussian(2, 7));
        assert_ne!(gaussian(1, 7), gaussian(1, 8));
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|i| gaussian(3, i)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "mean {mean} var {var}");
    }

    #[test]
    fn perturbation_scales_with_sqrt_distance() {
        let m = DriftModel { translation: 0.02, rotation: 0.01 };
        assert_eq!(m.perturbation(1, 0, 0.0), Pose::new(DQuat::IDENTITY, DVec3::ZERO));
        let a = m.perturbation(1, 0, 1.0);
        let b = m.perturbation(1, 0, 4.0);
        assert!((b.translation - a.translation * 2.0).length() < 1e-15);
    }
}
