#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `WgpuBackend` fitting a field with a proposal network like the CPU
//! (the step-by-step comparisons are the conformance suite's,
//! tests/wgpu_conformance.rs).

mod common;

use common::rand;
use newton_field::conformance;
use newton_field::GridConfig;
use newton_field::{Adam, AdamConfig, Backend, CpuBackend, Field, Rays};
use newton_field_wgpu::WgpuBackend;

/// Rays from near the origin into a sphere of radius 2 whose colour varies
/// with direction: targets (colour, distance to the sphere) for a fit.
fn sphere_rays(seed: u64, it: u64, b: usize) -> Rays<f32> {
    let mut rays = Rays::default();
    for j in 0..b {
        let r = |k: u64, lo: f64, hi: f64| rand(seed, 5000 + 20 * it + k, j as u64, lo, hi);
        let d = [r(0, -1.0, 1.0), r(1, -1.0, 1.0), r(2, -1.0, 1.0)];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-3);
        let d = d.map(|v| v / len);
        let o = [r(3, -0.2, 0.2), r(4, -0.2, 0.2), r(5, -0.2, 0.2)];
        // |o + t d| = 2.
        let od = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];
        let oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2];
        let t = -od + (od * od - oo + 4.0).sqrt();
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        let rgb =
            [0.5 + 0.4 * (2.0 * p[0]).sin(), 0.5 + 0.4 * (3.0 * p[1]).cos(), 0.5 + 0.4 * (1.5 * p[2] + p[0]).sin()];
        rays.push(o, d, rgb, t);
    }
    rays
}

/// A short fit of a small field with a proposal network: the wgpu backend,
/// deterministic and fast (`set_deterministic(false)`: the table
/// gradients with atomics), reaches the CPU backend's PSNR within 0.5 dB
/// (same seed, rays and iterations), and all learn (at least 3 dB over the
/// start).
#[test]
fn wgpu_backend_fits_a_proposal_field_like_cpu() {
    let seed = common::seed("wgpu_backend_fits_a_proposal_field_like_cpu");
    let mut backend = WgpuBackend::with_gpu(common::gpu());
    let mut fast = WgpuBackend::with_gpu(backend.gpu().clone());
    assert!(fast.deterministic());
    fast.set_deterministic(false);
    let mut cpu = CpuBackend::new();
    let mut cfg = conformance::field_config();
    cfg.proposal = Some(newton_field::ProposalConfig {
        grid: GridConfig { levels: 4, features: 2, log2_table: 12, base_resolution: 4, top_resolution: 64 },
        width: 16,
        layers: 1,
    });
    let mut pass = conformance::pass();
    pass.sampler.proposal_samples = 32;
    pass.loss.distortion_weight = 0.002;
    let field0: Field<f32> = Field::new(cfg, seed).unwrap();
    let adam_cfg = AdamConfig { decay_steps: 0, ..AdamConfig::default() };
    for b in [&mut backend as &mut dyn Backend, &mut fast, &mut cpu] {
        b.load(field0.clone(), Some(Adam::new(adam_cfg.clone(), &field0))).unwrap();
    }
    let held = sphere_rays(seed, 999, 512);
    let targets: Vec<f32> = held.rgb.concat();
    let psnr = |backend: &mut dyn Backend| {
        let r = backend.render(&held.origins, &held.dirs, &pass, [0.0; 3], None).unwrap();
        newton_field::psnr(&r.rays.iter().flat_map(|o| o.rgb).collect::<Vec<f32>>(), &targets)
    };
    let start = psnr(&mut CpuBackend::with(field0.clone(), None).unwrap());
    let iterations = 60;
    let t0 = std::time::Instant::now();
    for it in 0..iterations {
        let batch = sphere_rays(seed, it, 256);
        backend.train_step(&batch, &pass, Some((seed, it)), None).unwrap();
    }
    let t_gpu = t0.elapsed();
    let t0 = std::time::Instant::now();
    for it in 0..iterations {
        let batch = sphere_rays(seed, it, 256);
        fast.train_step(&batch, &pass, Some((seed, it)), None).unwrap();
    }
    let t_fast = t0.elapsed();
    let t0 = std::time::Instant::now();
    for it in 0..iterations {
        let batch = sphere_rays(seed, it, 256);
        cpu.train_step(&batch, &pass, Some((seed, it)), None).unwrap();
    }
    let t_cpu = t0.elapsed();
    let (pg, pc, pf) = (psnr(&mut backend), psnr(&mut cpu), psnr(&mut fast));
    eprintln!("{iterations} iterations of 256 rays: PSNR from {start:.2} dB to wgpu {pg:.2} dB ({t_gpu:?}), wgpu fast {pf:.2} dB ({t_fast:?}), cpu {pc:.2} dB ({t_cpu:?})");
    assert!((pg - pc).abs() < 0.5, "wgpu {pg:.2} dB, cpu {pc:.2} dB; seed {seed}");
    assert!((pf - pc).abs() < 0.5, "wgpu fast {pf:.2} dB, cpu {pc:.2} dB; seed {seed}");
    assert!(pf > start + 3.0, "no fit on the fast path: from {start:.2} to {pf:.2}; seed {seed}");
    assert!(pc > start + 3.0 && pg > start + 3.0, "no fit: from {start:.2} to wgpu {pg:.2}, cpu {pc:.2}; seed {seed}");
    assert_ne!(backend.field().unwrap().proposal, field0.proposal, "the proposal network trained");
}
