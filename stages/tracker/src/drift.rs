//! Simulated odometry drift for the `groundtruth` kind.
//!
//! Every random number is `newton_rng::gaussian(seed, Drift, [counter])`:
//! the tracker keeps only the counter, so a restored snapshot continues
//! with exactly the draws the uninterrupted run would have made.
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
use newton_rng::{gaussian, Purpose};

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
        let g = |k: u64| gaussian(seed, Purpose::Drift, [counter.wrapping_add(k)]);
        let t = DVec3::new(g(0), g(1), g(2)) * (self.translation * s);
        let r = DVec3::new(g(3), g(4), g(5)) * (self.rotation * s);
        Pose::new(DQuat::from_scaled_axis(r), t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perturbation_scales_with_sqrt_distance() {
        let m = DriftModel { translation: 0.02, rotation: 0.01 };
        assert_eq!(m.perturbation(1, 0, 0.0), Pose::new(DQuat::IDENTITY, DVec3::ZERO));
        let a = m.perturbation(1, 0, 1.0);
        let b = m.perturbation(1, 0, 4.0);
        assert!((b.translation - a.translation * 2.0).length() < 1e-15);
    }
}
