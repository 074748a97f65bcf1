//! The spherical parameterisation of the anchor camera's space.
//!
//! A point `x = (x, y, z)` in the anchor camera frame (OpenCV axes: x right,
//! y down, z forward) maps to `(θ, φ, u)`:
//! - `θ = atan2(z, x) / 2π`, wrapped into `[0, 1)`: the azimuth around the
//!   camera's vertical (y) axis, periodic. `θ = 0` is the +x direction,
//!   `0.25` straight ahead (+z), `0.5` is -x, `0.75` behind the camera.
//! - `φ = asin(y / r) / π + 1/2` in `[0, 1]`: the elevation, 0 straight up
//!   (-y), 1 straight down (+y).
//! - `u = 1 / (1 + r)` in `(0, 1]`, `r = |x|`: inverse distance, so equal
//!   steps in `u` are equal steps in disparity and the field covers all
//!   of space (`u → 0` at infinity).
//!
//! (The paper writes `θ = 2/π · arctan(z/x)`; we use the full azimuth so
//! the grid covers every direction, behind the camera too, with no seam.)
//! At the origin the map is undefined; it returns `(0, 1/2, 1)`.

use crate::real::Real;

/// `(θ, φ, u)` of point `p` in the anchor camera frame.
#[inline]
pub fn to_spherical<T: Real>(p: [T; 3]) -> [T; 3] {
    let [x, y, z] = p;
    let r2 = x * x + y * y + z * z;
    if r2 <= T::ZERO {
        return [T::ZERO, T::HALF, T::ONE];
    }
    let r = r2.sqrt();
    let two_pi = T::TWO * T::PI;
    let mut theta = z.atan2(x) / two_pi;
    if theta < T::ZERO {
        theta += T::ONE;
    }
    if theta >= T::ONE {
        // -tiny + 1 rounds to 1.
        theta = T::ZERO;
    }
    let s = (y / r).max(-T::ONE).min(T::ONE);
    let phi = s.asin() / T::PI + T::HALF;
    let u = T::ONE / (T::ONE + r);
    [theta, phi, u]
}

/// Inverse of [`to_spherical`]: the point at `(θ, φ, u)`, `u` in `(0, 1]`.
pub fn from_spherical<T: Real>(s: [T; 3]) -> [T; 3] {
    let [theta, phi, u] = s;
    let r = T::ONE / u - T::ONE;
    let az = theta * T::TWO * T::PI;
    let el = (phi - T::HALF) * T::PI;
    let (sin_el, cos_el) = (T::from_f64(el.to_f64().sin()), T::from_f64(el.to_f64().cos()));
    let (sin_az, cos_az) = (T::from_f64(az.to_f64().sin()), T::from_f64(az.to_f64().cos()));
    [r * cos_el * cos_az, r * sin_el, r * cos_el * sin_az]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_map_where_documented() {
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-12);
        // 1 m ahead: azimuth a quarter turn from +x, on the equator, u = 1/2.
        assert!(close(to_spherical([0.0, 0.0, 1.0]), [0.25, 0.5, 0.5]));
        assert!(close(to_spherical([2.0, 0.0, 0.0]), [0.0, 0.5, 1.0 / 3.0]));
        assert!(close(to_spherical([-1.0, 0.0, 0.0]), [0.5, 0.5, 0.5]));
        assert!(close(to_spherical([0.0, 0.0, -1.0]), [0.75, 0.5, 0.5]));
        assert!(close(to_spherical([0.0, -1.0, 0.0]), [0.0, 0.0, 0.5]));
        assert!(close(to_spherical([0.0, 1.0, 0.0]), [0.0, 1.0, 0.5]));
        assert!(close(to_spherical([0.0, 0.0, 0.0]), [0.0, 0.5, 1.0]));
        // θ stays in [0, 1) just below the +x axis, in f32 too.
        let t = to_spherical([1.0f32, 0.0, -1e-9])[0];
        assert!((0.0..1.0).contains(&t));
    }

    #[test]
    fn round_trip() {
        for &p in &[[0.3, -0.2, 1.7], [-4.0, 0.5, -0.1], [10.0, 30.0, -2.0]] {
            let q = from_spherical(to_spherical(p));
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() < 1e-9 * (1.0 + p[k].abs()), "{p:?} {q:?}");
            }
        }
    }
}
