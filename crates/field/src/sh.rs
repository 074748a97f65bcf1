//! Real spherical harmonics of degree 4 (bands 0..=3, 16 coefficients) of a
//! unit direction, with tiny-cuda-nn's `SphericalHarmonics` constants and
//! order. The direction is a constant input (no gradient flows to it).

use crate::real::Real;

/// Number of coefficients.
pub const SH_DIM: usize = 16;

/// Writes the 16 coefficients of unit direction `d` to `out`.
#[inline]
pub fn sh4<T: Real>(d: [T; 3], out: &mut [T]) {
    let c = |v: f64| T::from_f64(v);
    let [x, y, z] = d;
    let (xy, xz, yz) = (x * y, x * z, y * z);
    let (x2, y2, z2) = (x * x, y * y, z * z);
    let three = c(3.0);
    let five = c(5.0);
    out[0] = c(0.282_094_791_773_878_14);
    out[1] = c(-0.488_602_511_902_919_87) * y;
    out[2] = c(0.488_602_511_902_919_87) * z;
    out[3] = c(-0.488_602_511_902_919_87) * x;
    out[4] = c(1.092_548_430_592_079_2) * xy;
    out[5] = c(-1.092_548_430_592_079_2) * yz;
    out[6] = c(0.946_174_695_757_56) * z2 - c(0.315_391_565_252_52);
    out[7] = c(-1.092_548_430_592_079_2) * xz;
    out[8] = c(0.546_274_215_296_039_6) * (x2 - y2);
    out[9] = c(0.590_043_589_926_643_5) * y * (-three * x2 + y2);
    out[10] = c(2.890_611_442_640_554) * xy * z;
    out[11] = c(0.457_045_799_464_465_7) * y * (T::ONE - five * z2);
    out[12] = c(0.373_176_332_590_115_4) * z * (five * z2 - three);
    out[13] = c(0.457_045_799_464_465_7) * x * (T::ONE - five * z2);
    out[14] = c(1.445_305_721_320_277) * z * (x2 - y2);
    out[15] = c(0.590_043_589_926_643_5) * x * (-x2 + three * y2);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 16 functions are orthonormal on the sphere (checked by a
    /// Fibonacci-lattice quadrature).
    #[test]
    #[allow(clippy::needless_range_loop)] // a Gram matrix reads best by index
    fn orthonormal() {
        let n = 20_000;
        let mut gram = [[0.0f64; SH_DIM]; SH_DIM];
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let mut y = [0.0; SH_DIM];
        for i in 0..n {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            let a = golden * i as f64;
            sh4([r * a.cos(), r * a.sin(), z], &mut y);
            for p in 0..SH_DIM {
                for q in 0..SH_DIM {
                    gram[p][q] += y[p] * y[q] * 4.0 * std::f64::consts::PI / n as f64;
                }
            }
        }
        for p in 0..SH_DIM {
            for q in 0..SH_DIM {
                let want = if p == q { 1.0 } else { 0.0 };
                assert!((gram[p][q] - want).abs() < 2e-3, "({p},{q}) {}", gram[p][q]);
            }
        }
    }
}
