//! PSNR and SSIM agree with scikit-image itself (DESIGN.md section 7).
//!
//! Writes deterministic image pairs as raw RGB8 files, runs
//! `tests/skimage_metrics.py` on them with `python3` (or `$PYTHON`) and
//! compares. Needs numpy and scikit-image: without them the test fails
//! (`pip install scikit-image==0.26.0`), it never passes silently.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use newton_metrics::{psnr, ssim};
use std::path::Path;
use std::process::Command;

const TOLERANCE: f64 = 1e-6;
const INSTALL: &str = "pip install scikit-image==0.26.0";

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

/// A smooth colour pattern with some texture.
fn pattern(w: usize, h: usize) -> Vec<u8> {
    let mut img = Vec::with_capacity(w * h * 3);
    let tex = noise(w * h, 99);
    for y in 0..h {
        for x in 0..w {
            let t = f64::from(tex[y * w + x]) / 255.0;
            let r = 128.0 + 100.0 * ((x as f64) * 0.3).sin() * ((y as f64) * 0.2).cos() + 20.0 * t;
            let g = 255.0 * (x + y) as f64 / (w + h) as f64;
            let b = if (x / 8 + y / 8) % 2 == 0 { 40.0 + 30.0 * t } else { 210.0 - 30.0 * t };
            for v in [r, g, b] {
                img.push(v.round().clamp(0.0, 255.0) as u8);
            }
        }
    }
    img
}

/// A 3x3 box blur (edges clamped) plus uniform noise in [-amp, amp].
fn degrade(img: &[u8], w: usize, h: usize, amp: i32, seed: u64) -> Vec<u8> {
    let n = noise(img.len(), seed);
    let mut out = vec![0u8; img.len()];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut sum = 0i32;
                for dy in -1i32..=1 {
                    for dx in -1i32..=1 {
                        let yy = (y as i32 + dy).clamp(0, h as i32 - 1) as usize;
                        let xx = (x as i32 + dx).clamp(0, w as i32 - 1) as usize;
                        sum += i32::from(img[(yy * w + xx) * 3 + c]);
                    }
                }
                let i = (y * w + x) * 3 + c;
                let jitter = i32::from(n[i]) * (2 * amp + 1) / 256 - amp;
                out[i] = ((sum + 4) / 9 + jitter).clamp(0, 255) as u8;
            }
        }
    }
    out
}

struct Pair {
    name: &'static str,
    width: usize,
    height: usize,
    gt: Vec<u8>,
    test: Vec<u8>,
}

fn pairs() -> Vec<Pair> {
    let (w1, h1) = (37, 29);
    let a = noise(w1 * h1 * 3, 1);
    let (w2, h2) = (64, 48);
    let p = pattern(w2, h2);
    let (w3, h3) = (11, 13);
    let c = noise(w3 * h3 * 3, 5);
    vec![
        Pair {
            name: "37x29 noise vs blurred+noisy",
            width: w1,
            height: h1,
            test: degrade(&a, w1, h1, 20, 2),
            gt: a.clone(),
        },
        Pair { name: "37x29 independent noise", width: w1, height: h1, gt: a, test: noise(w1 * h1 * 3, 3) },
        Pair {
            name: "64x48 pattern vs blurred+noisy",
            width: w2,
            height: h2,
            test: degrade(&p, w2, h2, 12, 4),
            gt: p.clone(),
        },
        Pair { name: "64x48 pattern vs itself", width: w2, height: h2, gt: p.clone(), test: p },
        Pair { name: "11x13 smallest window", width: w3, height: h3, test: degrade(&c, w3, h3, 30, 6), gt: c },
    ]
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
}

#[test]
fn psnr_and_ssim_match_scikit_image() {
    let dir = tempfile::tempdir().unwrap();
    let pairs = pairs();
    let mut args = Vec::new();
    for (i, p) in pairs.iter().enumerate() {
        let gt = dir.path().join(format!("gt{i}.rgb"));
        let test = dir.path().join(format!("test{i}.rgb"));
        write(&gt, &p.gt);
        write(&test, &p.test);
        args.extend([p.width.to_string(), p.height.to_string()]);
        args.extend([gt.display().to_string(), test.display().to_string()]);
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/skimage_metrics.py");
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".to_string());
    let output =
        Command::new(&python).arg(&script).args(&args).output().unwrap_or_else(|e| {
            panic!("cannot run {python} ({e}): this test needs Python 3 with scikit-image: {INSTALL}")
        });
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "{python} {} failed ({}): {stderr}\nthis test needs Python 3 with scikit-image: {INSTALL}",
        script.display(),
        output.status
    );
    eprintln!("reference: {}", stderr.trim());
    let stdout = String::from_utf8_lossy(&output.stdout);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), pairs.len(), "unexpected output from {}: {stdout}", script.display());

    let (mut max_psnr, mut max_ssim) = (0.0f64, 0.0f64);
    for (p, line) in pairs.iter().zip(&lines) {
        let vals: Vec<f64> = line
            .split_whitespace()
            .map(|s| s.parse().unwrap_or_else(|e| panic!("bad number {s:?} in {line:?}: {e}")))
            .collect();
        assert_eq!(vals.len(), 2, "{line:?}");
        let (ref_psnr, ref_ssim) = (vals[0], vals[1]);
        let our_psnr = psnr(&p.gt, &p.test);
        let our_ssim = ssim(&p.gt, &p.test, p.width, p.height);
        eprintln!(
            "{}: psnr {our_psnr} (skimage {ref_psnr}), ssim {our_ssim} (skimage {ref_ssim}), |dpsnr| {:e}, |dssim| {:e}",
            p.name,
            if our_psnr == ref_psnr { 0.0 } else { (our_psnr - ref_psnr).abs() },
            (our_ssim - ref_ssim).abs()
        );
        if ref_psnr.is_infinite() {
            assert_eq!(our_psnr, ref_psnr, "{}: psnr", p.name);
        } else {
            assert!((our_psnr - ref_psnr).abs() <= TOLERANCE, "{}: psnr {our_psnr} vs skimage {ref_psnr}", p.name);
            max_psnr = max_psnr.max((our_psnr - ref_psnr).abs());
        }
        assert!((our_ssim - ref_ssim).abs() <= TOLERANCE, "{}: ssim {our_ssim} vs skimage {ref_ssim}", p.name);
        max_ssim = max_ssim.max((our_ssim - ref_ssim).abs());
    }
    eprintln!("max |dpsnr| {max_psnr:e}, max |dssim| {max_ssim:e}");
}
