//! Image-quality metrics as plain functions: no bus, no messages.
//!
//! Colour images are row-major interleaved RGB8 (`width * height * 3`
//! bytes) and are compared as floating-point images in [0, 1]
//! (`value / 255`) with a data range of 1, as DESIGN.md section 7 asks and
//! as scikit-image computes them. Depth images are row-major f32 z-depth in
//! metres, 0 (or anything not finite and positive) meaning "no measurement".
//!
//! Inputs that cannot be compared (buffers of different lengths, empty
//! images) give `NaN` (or `None` for [`l1_depth`]) instead of panicking:
//! callers that receive images from the wire check sizes first and report
//! a proper error.

/// Gaussian window of [`ssim`]: sigma 1.5, truncated at 3.5 sigma.
const SIGMA: f64 = 1.5;
const TRUNCATE: f64 = 3.5;
/// `int(truncate * sigma + 0.5)`, the radius scipy.ndimage uses: 5.
const RADIUS: usize = (TRUNCATE * SIGMA + 0.5) as usize;
/// Taps of the window: 11.
const WIN_SIZE: usize = 2 * RADIUS + 1;
const K1: f64 = 0.01;
const K2: f64 = 0.03;
/// Data range of images scaled to [0, 1].
const DATA_RANGE: f64 = 1.0;

/// Peak signal-to-noise ratio of `test` against `gt`, in dB.
///
/// Both are RGB8 buffers of the same length (any layout: every byte is one
/// sample). Equal to `skimage.metrics.peak_signal_noise_ratio(gt / 255,
/// test / 255, data_range=1)`: `10 * log10(1 / MSE)`, the mean squared error
/// being taken over all pixels and channels of the images scaled to
/// [0, 1]. Identical images give `+inf`; buffers of different or zero
/// length give `NaN`.
///
/// The squared errors are summed exactly in integers (in units of
/// 1/255^2), so the result does not depend on summation order.
pub fn psnr(gt: &[u8], test: &[u8]) -> f64 {
    if gt.len() != test.len() || gt.is_empty() {
        return f64::NAN;
    }
    let sse: u64 = gt
        .iter()
        .zip(test)
        .map(|(&a, &b)| {
            let d = u64::from(a.abs_diff(b));
            d * d
        })
        .sum();
    if sse == 0 {
        return f64::INFINITY;
    }
    let mse = sse as f64 / (gt.len() as f64 * 255.0 * 255.0);
    10.0 * (DATA_RANGE * DATA_RANGE / mse).log10()
}

/// Mean structural similarity of `test` against `gt`, both `width` x
/// `height` RGB8 images.
///
/// Matches `skimage.metrics.structural_similarity(gt, test, data_range=1,
/// channel_axis=-1, gaussian_weights=True, sigma=1.5,
/// use_sample_covariance=False)` on the float64 images `gt / 255` and
/// `test / 255` (scikit-image 0.26), that is:
///
/// - constants K1 = 0.01, K2 = 0.03 with data range 1 (C1 = 0.01^2,
///   C2 = 0.03^2);
/// - local statistics from a Gaussian filter with sigma 1.5 and
///   truncate 3.5, i.e. radius `int(3.5 * 1.5 + 0.5) = 5`, 11 taps
///   `exp(-x^2 / (2 sigma^2))` normalised to sum 1, applied separably in
///   f64 (along rows of the image first, i.e. scipy's axis 0, then along
///   columns), with scipy.ndimage's boundary mode `'reflect'`
///   (half-sample symmetric: `d c b a | a b c d | d c b a`);
/// - population (not sample) covariances: `vx = G*(x^2) - (G*x)^2` and so
///   on;
/// - the SSIM map is cropped by `(11 - 1) / 2 = 5` pixels on every border
///   before taking its mean, one mean per channel, then the mean over the
///   three channels.
///
/// scikit-image refuses images smaller than the 11 x 11 window; here such
/// images (and buffers whose length is not `width * height * 3`) give
/// `NaN`.
pub fn ssim(gt: &[u8], test: &[u8], width: usize, height: usize) -> f64 {
    let pixels = width.saturating_mul(height);
    if width < WIN_SIZE || height < WIN_SIZE || gt.len() != pixels.saturating_mul(3) || test.len() != gt.len() {
        return f64::NAN;
    }
    let weights = gaussian_weights();
    let mut total = 0.0;
    for ch in 0..3 {
        let x: Vec<f64> = gt.iter().skip(ch).step_by(3).map(|&v| f64::from(v) / 255.0).collect();
        let y: Vec<f64> = test.iter().skip(ch).step_by(3).map(|&v| f64::from(v) / 255.0).collect();
        total += ssim_plane(&x, &y, width, height, &weights);
    }
    total / 3.0
}

/// Mean absolute depth error `|test - gt|` in metres over the pixels whose
/// ground truth is finite and positive. `None` when there is no such pixel
/// or when the buffers have different lengths. A non-finite `test` value on
/// a valid pixel makes the result non-finite (a renderer bug worth seeing).
pub fn l1_depth(gt: &[f32], test: &[f32]) -> Option<f64> {
    if gt.len() != test.len() {
        return None;
    }
    let mut sum = 0.0f64;
    let mut n = 0u64;
    for (&g, &t) in gt.iter().zip(test) {
        if g.is_finite() && g > 0.0 {
            sum += (f64::from(t) - f64::from(g)).abs();
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// scipy.ndimage's `_gaussian_kernel1d(1.5, 0, 5)`: normalised taps, index
/// 0 being offset -5.
fn gaussian_weights() -> [f64; WIN_SIZE] {
    let sigma2 = SIGMA * SIGMA;
    let mut w = [0.0; WIN_SIZE];
    for (i, wi) in w.iter_mut().enumerate() {
        let x = i as f64 - RADIUS as f64;
        *wi = (-0.5 / sigma2 * x * x).exp();
    }
    let sum: f64 = w.iter().sum();
    for wi in &mut w {
        *wi /= sum;
    }
    w
}

/// scipy.ndimage mode `'reflect'`: index `i` (possibly outside `0..n`) of a
/// line of length `n`, mirrored about the edges of the outer samples.
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    let period = 2 * n;
    let m = i.rem_euclid(period);
    (if m >= n { period - 1 - m } else { m }) as usize
}

/// The symmetric window correlated at sample `k` of a line of `len`
/// samples, `at(i)` being sample `i`. Follows scipy's symmetric-kernel
/// loop: `w[c] * x[k] + sum_j w[c + j] * (x[k + j] + x[k - j])`, with
/// samples outside the line reflected.
#[inline]
fn correlate_at(at: impl Fn(usize) -> f64, k: usize, len: usize, w: &[f64; WIN_SIZE]) -> f64 {
    let mut acc = at(k) * w[RADIUS];
    for j in 1..=RADIUS {
        let (after, before) = (reflect(k as isize + j as isize, len), reflect(k as isize - j as isize, len));
        acc += (at(after) + at(before)) * w[RADIUS + j];
    }
    acc
}

/// Mean SSIM of one channel (cropped by the window radius). The Gaussian
/// filter is separable (axis 0, vertical, first, then axis 1, as scipy's
/// `gaussian_filter` iterates the axes), and the SSIM map is only needed
/// inside the crop, so the five filtered planes are made one row at a time:
/// the same sums in the same order as filtering whole planes, in a few
/// rows of memory instead of eight planes (20 MB at 640x480).
fn ssim_plane(x: &[f64], y: &[f64], width: usize, height: usize, w: &[f64; WIN_SIZE]) -> f64 {
    let c1 = (K1 * DATA_RANGE).powi(2);
    let c2 = (K2 * DATA_RANGE).powi(2);
    let pad = (WIN_SIZE - 1) / 2;
    // x, y, x^2, y^2, xy at pixel i.
    let product = |p: usize, i: usize| match p {
        0 => x[i],
        1 => y[i],
        2 => x[i] * x[i],
        3 => y[i] * y[i],
        _ => x[i] * y[i],
    };
    // One row of the products filtered vertically, then both ways.
    let mut vertical = vec![[0.0; 5]; width];
    let mut filtered = vec![[0.0; 5]; width];
    let mut sum = 0.0;
    for row in pad..height.saturating_sub(pad) {
        for p in 0..5 {
            for (col, v) in vertical.iter_mut().enumerate() {
                v[p] = correlate_at(|r| product(p, r * width + col), row, height, w);
            }
            for (col, f) in filtered.iter_mut().enumerate() {
                f[p] = correlate_at(|c| vertical[c][p], col, width, w);
            }
        }
        for &[mx, my, sxx, syy, sxy] in &filtered[pad..width - pad] {
            let vx = sxx - mx * mx;
            let vy = syy - my * my;
            let vxy = sxy - mx * my;
            let a1 = 2.0 * mx * my + c1;
            let a2 = 2.0 * vxy + c2;
            let b1 = mx * mx + my * my + c1;
            let b2 = vx + vy + c2;
            sum += (a1 * a2) / (b1 * b2);
        }
    }
    let n = (height - 2 * pad) * (width - 2 * pad);
    sum / n as f64
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random bytes (xorshift64*).
    fn noise(n: usize, mut state: u64) -> Vec<u8> {
        (0..n)
            .map(|_| {
                state ^= state >> 12;
                state ^= state << 25;
                state ^= state >> 27;
                (state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 56) as u8
            })
            .collect()
    }

    /// Gaussian filter of a whole `width` x `height` plane, axis 0 then
    /// axis 1 (the reference the row-by-row SSIM must equal).
    fn gaussian_filter(plane: &[f64], width: usize, height: usize, w: &[f64; WIN_SIZE]) -> Vec<f64> {
        let mut tmp = vec![0.0; plane.len()];
        for col in 0..width {
            for row in 0..height {
                tmp[row * width + col] = correlate_at(|r| plane[r * width + col], row, height, w);
            }
        }
        let mut out = vec![0.0; plane.len()];
        for row in 0..height {
            for col in 0..width {
                out[row * width + col] = correlate_at(|c| tmp[row * width + c], col, width, w);
            }
        }
        out
    }

    /// SSIM of one channel from whole filtered planes.
    fn ssim_plane_whole(x: &[f64], y: &[f64], width: usize, height: usize, w: &[f64; WIN_SIZE]) -> f64 {
        let sq = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).collect::<Vec<f64>>();
        let f = |p: &[f64]| gaussian_filter(p, width, height, w);
        let (ux, uy, uxx, uyy, uxy) = (f(x), f(y), f(&sq(x, x)), f(&sq(y, y)), f(&sq(x, y)));
        let (c1, c2) = ((K1 * DATA_RANGE).powi(2), (K2 * DATA_RANGE).powi(2));
        let pad = (WIN_SIZE - 1) / 2;
        let mut sum = 0.0;
        for row in pad..height - pad {
            for col in pad..width - pad {
                let i = row * width + col;
                let (mx, my) = (ux[i], uy[i]);
                let (vx, vy, vxy) = (uxx[i] - mx * mx, uyy[i] - my * my, uxy[i] - mx * my);
                sum += ((2.0 * mx * my + c1) * (2.0 * vxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2));
            }
        }
        sum / ((height - 2 * pad) * (width - 2 * pad)) as f64
    }

    #[test]
    fn row_by_row_ssim_is_the_whole_plane_filter_bit_for_bit() {
        let w = gaussian_weights();
        for (width, height) in [(11, 11), (37, 23), (64, 48)] {
            let to_f = |b: Vec<u8>| b.into_iter().map(|v| f64::from(v) / 255.0).collect::<Vec<f64>>();
            let x = to_f(noise(width * height, 7));
            let y = to_f(noise(width * height, 9));
            let (rows, whole) = (ssim_plane(&x, &y, width, height, &w), ssim_plane_whole(&x, &y, width, height, &w));
            assert_eq!(rows.to_bits(), whole.to_bits(), "{width}x{height}: {rows} vs {whole}");
        }
    }

    #[test]
    fn window_is_scipys() {
        let w = gaussian_weights();
        assert_eq!(RADIUS, 5);
        assert_eq!(WIN_SIZE, 11);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        for j in 0..WIN_SIZE {
            assert_eq!(w[j], w[WIN_SIZE - 1 - j]);
        }
        // scipy.ndimage._gaussian_kernel1d(1.5, 0, 5)[5]
        assert!((w[5] - 0.266_011_724_861_794_36).abs() < 1e-15, "{}", w[5]);
    }

    #[test]
    fn reflect_is_half_sample_symmetric() {
        // d c b a | a b c d | d c b a
        let got: Vec<usize> = (-4..8).map(|i| reflect(i, 4)).collect();
        assert_eq!(got, vec![3, 2, 1, 0, 0, 1, 2, 3, 3, 2, 1, 0]);
        // Lines shorter than the radius reflect repeatedly.
        let got: Vec<usize> = (-3..5).map(|i| reflect(i, 2)).collect();
        assert_eq!(got, vec![1, 1, 0, 0, 1, 1, 0, 0]);
    }

    #[test]
    fn filter_preserves_constants() {
        let w = gaussian_weights();
        let plane = vec![0.25; 13 * 12];
        for v in gaussian_filter(&plane, 13, 12, &w) {
            assert!((v - 0.25).abs() < 1e-15);
        }
    }

    #[test]
    fn identical_images() {
        let img = noise(20 * 17 * 3, 7);
        assert_eq!(psnr(&img, &img), f64::INFINITY);
        assert!((ssim(&img, &img, 20, 17) - 1.0).abs() < 1e-12);
        // A constant image against itself too (zero variance).
        let flat = vec![128u8; 11 * 11 * 3];
        assert!((ssim(&flat, &flat, 11, 11) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn known_mse_gives_known_psnr() {
        // Every sample off by 5: MSE = (5/255)^2.
        let gt = noise(16 * 12 * 3, 3).iter().map(|v| v / 2).collect::<Vec<u8>>();
        let test: Vec<u8> = gt.iter().map(|v| v + 5).collect();
        let expected = 20.0 * (255.0f64 / 5.0).log10();
        assert!((psnr(&gt, &test) - expected).abs() < 1e-12);
        // Half the samples off by 255: MSE = 0.5, PSNR = 10 log10 2.
        let gt = vec![0u8; 6];
        let test = vec![255u8, 0, 255, 0, 255, 0];
        assert!((psnr(&gt, &test) - 10.0 * 2f64.log10()).abs() < 1e-12);
    }

    #[test]
    fn ssim_of_different_images_is_below_one_and_symmetric() {
        let (w, h) = (24, 19);
        let a = noise(w * h * 3, 11);
        let b = noise(w * h * 3, 12);
        let s = ssim(&a, &b, w, h);
        assert!(s < 0.2 && s > -1.0, "{s}");
        assert!((s - ssim(&b, &a, w, h)).abs() < 1e-15);
        let inverted: Vec<u8> = a.iter().map(|v| 255 - v).collect();
        assert!(ssim(&a, &inverted, w, h) < 0.0);
    }

    #[test]
    fn unusable_inputs_give_nan() {
        let img = vec![0u8; 10 * 10 * 3];
        assert!(ssim(&img, &img, 10, 10).is_nan());
        assert!(ssim(&img, &img, 11, 11).is_nan());
        assert!(psnr(&img, &img[1..]).is_nan());
        assert!(psnr(&[], &[]).is_nan());
    }

    #[test]
    fn l1_depth_skips_invalid_ground_truth() {
        let gt = [1.0, 0.0, f32::NAN, 2.0, f32::INFINITY, -1.0];
        let test = [1.5, 9.0, 9.0, 1.0, 9.0, 9.0];
        assert_eq!(l1_depth(&gt, &test), Some(0.75));
        assert_eq!(l1_depth(&[0.0, f32::NAN], &[1.0, 1.0]), None);
        assert_eq!(l1_depth(&[], &[]), None);
        assert_eq!(l1_depth(&[1.0], &[1.0, 2.0]), None);
        assert_eq!(l1_depth(&[1.0, 2.0], &[1.0, 2.0]), Some(0.0));
    }
}
