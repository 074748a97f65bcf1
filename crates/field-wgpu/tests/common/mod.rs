//! Shared by the wgpu tests: opening the device (a missing adapter fails
//! the test with the install hint, it never skips), fresh seeds, random
//! data from the field's counter RNG, and error measures.
#![allow(dead_code)]

use std::time::{SystemTime, UNIX_EPOCH};

use newton_field_wgpu::Gpu;
use newton_rng::{uniform, Purpose};

/// Opens the device or fails the test with the reason and what to install.
pub fn gpu() -> Gpu {
    match Gpu::new() {
        Ok(g) => {
            eprintln!("wgpu adapter: {}", g.describe());
            g
        }
        Err(e) => panic!("the wgpu tests need an adapter (CI installs lavapipe: apt-get install mesa-vulkan-drivers libvulkan1): {e}"),
    }
}

/// A fresh seed each run (from the clock), printed so a failure can be
/// replayed with `NEWTON_TEST_SEED=<seed>`.
pub fn seed(test: &str) -> u64 {
    let s = match std::env::var("NEWTON_TEST_SEED").ok().and_then(|v| v.parse().ok()) {
        Some(s) => s,
        None => SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(1),
    };
    eprintln!("{test}: seed {s} (replay with NEWTON_TEST_SEED={s})");
    s
}

/// Uniform in [lo, hi), keyed by (seed, a, b).
pub fn rand(seed: u64, a: u64, b: u64, lo: f64, hi: f64) -> f32 {
    (lo + (hi - lo) * uniform(seed, Purpose::Init, [a, b, 0x5eed])) as f32
}

pub fn rand_vec(seed: u64, a: u64, n: usize, lo: f64, hi: f64) -> Vec<f32> {
    (0..n).map(|i| rand(seed, a, i as u64, lo, hi)).collect()
}

/// Worst `|a - b| / max(|a|, |b|, floor)` and where.
pub fn worst_rel(a: &[f32], b: &[f32], floor: f64) -> (f64, usize) {
    assert_eq!(a.len(), b.len(), "lengths differ");
    let mut worst = (0.0f64, 0usize);
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        let (x, y) = (x as f64, y as f64);
        let e = if x == y { 0.0 } else { (x - y).abs() / x.abs().max(y.abs()).max(floor) };
        // A NaN counts as the worst.
        if e.is_nan() || e > worst.0 {
            worst = (e, i);
        }
    }
    worst
}

/// Asserts `worst_rel(gpu, cpu, floor) < tol`, naming the seed.
pub fn assert_close(what: &str, gpu: &[f32], cpu: &[f32], tol: f64, floor: f64, seed: u64) {
    let (e, i) = worst_rel(gpu, cpu, floor);
    eprintln!("{what}: worst relative error {e:.3e} (tolerance {tol:e}, floor {floor:e}) over {} values", gpu.len());
    assert!(
        e < tol,
        "{what}: relative error {e:e} at {i} (gpu {} cpu {}), tolerance {tol:e}; seed {seed}",
        gpu[i],
        cpu[i]
    );
}

/// `assert_close` for gradients that flow back through ReLU layers. A
/// sample whose hidden pre-activation lies within rounding of zero can sit
/// on either side of the kink on the two devices (their sums run in other
/// orders), which moves the few values that sample feeds by up to its whole
/// contribution: a few in a hundred values may then miss `tol` relative to
/// `floor`, but every value stays within `tol` of the group's largest.
pub fn assert_close_past_kinks(what: &str, gpu: &[f32], cpu: &[f32], tol: f64, floor: f64, seed: u64) {
    let largest = scale(cpu).max(scale(gpu));
    let (e, i) = worst_rel(gpu, cpu, largest);
    let beyond = gpu
        .iter()
        .zip(cpu)
        .filter(|&(&x, &y)| {
            let (x, y) = (x as f64, y as f64);
            let e = (x - y).abs() / x.abs().max(y.abs()).max(floor);
            x != y && (e.is_nan() || e >= tol)
        })
        .count();
    let allowed = gpu.len().div_ceil(KINK_SHARE);
    eprintln!(
        "{what}: {beyond} of {} values beyond {tol:e} relative (floor {floor:e}, {allowed} allowed); worst {e:.3e} of the largest",
        gpu.len()
    );
    assert!(
        e < tol,
        "{what}: error {e:e} of the largest value at {i} (gpu {} cpu {}), tolerance {tol:e}; seed {seed}",
        gpu[i],
        cpu[i]
    );
    assert!(beyond <= allowed, "{what}: {beyond} values beyond {tol:e} relative, {allowed} allowed; seed {seed}");
}

/// One value in this many may sit past a ReLU kink (`assert_close_past_kinks`).
const KINK_SHARE: usize = 50;

/// Largest magnitude in `v`.
pub fn scale(v: &[f32]) -> f64 {
    v.iter().fold(0.0f64, |m, &x| m.max(x.abs() as f64))
}
