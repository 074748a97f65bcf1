#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `WgpuBackend` as a `newton_field::Backend` against `CpuBackend`: a few
//! training steps (losses, parameters, Adam's step count, the occupancy
//! tracker), an edit of the host field between steps, and rendering the
//! trained field and another one; what it refuses; and a short fit of a
//! field with a proposal network on both backends.
//!
//! Tolerances: per-step losses 1e-4 relative; parameters after 4 steps
//! 2e-4 absolute (each step's difference, ~1e-7 relative, feeds the next;
//! Adam's first steps move a parameter by ±lr whatever its gradient's
//! size, so a near-zero gradient of the other sign can differ by 2 lr: those
//! are counted and must be few); occupancy grids equal; renders 2e-4
//! relative with a floor of 1e-3 of the largest value.

mod common;

use common::{assert_close, rand, scale};
use newton_field::encoding::GridConfig;
use newton_field::loss::LossConfig;
use newton_field::sampler::{SamplerConfig, Spacing};
use newton_field::{
    Adam, AdamConfig, Backend, CpuBackend, Field, FieldConfig, OccupancyConfig, OccupancyTracker, PassConfig, Rays,
};
use newton_field_wgpu::WgpuBackend;

fn config() -> FieldConfig {
    FieldConfig {
        grid: GridConfig { levels: 6, features: 2, log2_table: 12, base_resolution: 4, top_resolution: 96 },
        density_width: 32,
        density_layers: 1,
        geo_features: 7,
        color_width: 32,
        color_layers: 2,
        proposal: None,
    }
}

fn pass() -> PassConfig {
    PassConfig {
        sampler: SamplerConfig { near: 0.2, far: 6.0, samples: 24, spacing: Spacing::Disparity, ..Default::default() },
        loss: LossConfig {
            depth_weight: 0.5,
            distortion_weight: 0.01,
            proposal_weight: 1.0,
            background: [0.2, 0.5, 0.9],
        },
        chunk_rays: 32,
    }
}

fn rays(seed: u64, it: u64, b: usize) -> Rays<f32> {
    let mut rays = Rays::default();
    for j in 0..b {
        let r = |k: u64, lo: f64, hi: f64| rand(seed, 1000 + 20 * it + k, j as u64, lo, hi);
        let d = [r(0, -1.0, 1.0), r(1, -1.0, 1.0), r(2, -1.0, 1.0)];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-3);
        let depth = if j % 5 == 0 { 0.0 } else { r(3, 0.5, 5.0) };
        rays.push(
            [r(4, -0.3, 0.3), r(5, -0.3, 0.3), r(6, -0.3, 0.3)],
            d.map(|v| v / len),
            [r(7, 0.0, 1.0), r(8, 0.0, 1.0), r(9, 0.0, 1.0)],
            depth,
        );
    }
    rays
}

/// Whether a sample of the ray lies within 1e-4 (cell units) of an
/// occupancy cell's border.
fn near_border(o: &[f32; 3], d: &[f32; 3], sampler: &SamplerConfig) -> bool {
    let n = sampler.samples;
    let (mut s_e, mut t_e) = (vec![0.0f32; n + 1], vec![0.0f32; n + 1]);
    sampler.bins(None, &mut s_e, &mut t_e);
    let (mut t, mut delta) = (vec![0.0f32; n], vec![0.0f32; n]);
    newton_field::sampler::midpoints(&t_e, &mut t, &mut delta);
    t.iter().any(|&ti| {
        let c = newton_field::sphere::to_spherical([o[0] + d[0] * ti, o[1] + d[1] * ti, o[2] + d[2] * ti]);
        c.iter().any(|&v| {
            let q = v as f64 * 16.0;
            (q - q.round()).abs() < 1e-4
        })
    })
}

fn assert_params(what: &str, gpu: &[f32], cpu: &[f32], lr: f64, seed: u64) {
    let (mut worst, mut flipped) = (0.0f64, 0);
    for (i, (&g, &c)) in gpu.iter().zip(cpu).enumerate() {
        let d = (g as f64 - c as f64).abs();
        if d > 2e-4 {
            assert!(d < 8.0 * lr, "{what}[{i}]: gpu {g} cpu {c}; seed {seed}");
            flipped += 1;
        } else {
            worst = worst.max(d);
        }
    }
    eprintln!("{what}: worst difference {worst:.2e} (tolerance 2e-4), {flipped} of {} further apart", cpu.len());
    assert!(flipped * 200 < cpu.len(), "{what}: {flipped} parameters apart; seed {seed}");
}

#[test]
fn wgpu_backend_matches_cpu_backend() {
    let seed = common::seed("wgpu_backend_matches_cpu_backend");
    let mut backend = WgpuBackend::with_gpu(common::gpu());
    let mut cpu = CpuBackend::new();
    let pass = pass();
    let field0: Field<f32> = Field::new(config(), seed).unwrap();
    let adam_cfg = AdamConfig { decay_steps: 20, ..AdamConfig::default() };
    let (mut fg, mut fc) = (field0.clone(), field0.clone());
    let (mut ag, mut ac) = (Adam::new(adam_cfg.clone(), &field0), Adam::new(adam_cfg.clone(), &field0));
    let occ = OccupancyConfig { weight_threshold: 0.02, decay: 0.1 };
    let (mut og, mut oc) = (OccupancyTracker::new(occ.clone()), OccupancyTracker::new(occ));
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    for it in 0..4u64 {
        if it == 2 {
            // An edit between steps reaches the device.
            for f in [&mut fg, &mut fc] {
                f.table[7] += 0.25;
                f.color.params[3] -= 0.1;
            }
        }
        let batch = rays(seed, it, 256);
        let sg = backend.train_step(&mut fg, &mut ag, &batch, &pass, Some((seed, it)), Some(&mut og)).unwrap();
        let sc = cpu.train_step(&mut fc, &mut ac, &batch, &pass, Some((seed, it)), Some(&mut oc)).unwrap();
        eprintln!("step {it}: wgpu loss {:.6} cpu {:.6}", sg.total, sc.total);
        for (name, a, b) in [
            ("total", sg.total, sc.total),
            ("rgb", sg.rgb_mse, sc.rgb_mse),
            ("depth", sg.depth_l1, sc.depth_l1),
            ("distortion", sg.distortion, sc.distortion),
        ] {
            assert!(rel(a, b) < 1e-4, "step {it} {name} loss: wgpu {a} cpu {b}; seed {seed}");
        }
        assert_eq!((sg.rays, sg.depth_rays, sg.samples), (sc.rays, sc.depth_rays, sc.samples));
        assert_eq!(ag.step, ac.step);
    }
    let lr = adam_cfg.lr;
    assert_params("table", &fg.table, &fc.table, lr, seed);
    assert_params("density", &fg.density.params, &fc.density.params, lr, seed);
    assert_params("colour", &fg.color.params, &fc.color.params, lr, seed);
    assert_eq!(og.grid(), oc.grid(), "occupancy grids; seed {seed}");
    assert!(og.grid().occupied() < 4096, "the tracker marked cells empty");

    // Rendering the trained field (the device copy), with its grid, and a
    // field the device has not seen.
    let batch = rays(seed, 9, 400);
    let bg = [0.1, 0.2, 0.3];
    for (name, f) in [("trained", &fg), ("fresh", &field0)] {
        let got = backend.render(f, &batch.origins, &batch.dirs, &pass, bg, Some(og.grid()));
        let want = cpu.render(f, &batch.origins, &batch.dirs, &pass, bg, Some(og.grid()));
        assert_eq!(got.samples_total, want.samples_total);
        // Rays with a sample near an occupancy cell's border may put it in
        // different cells on the two sides (see tests/wgpu_render.rs).
        let (mut g, mut c, mut excluded) = (Vec::new(), Vec::new(), 0);
        for j in 0..batch.len() {
            if near_border(&batch.origins[j], &batch.dirs[j], &pass.sampler) {
                excluded += 1;
                continue;
            }
            let (a, b) = (&got.rays[j], &want.rays[j]);
            g.extend([a.rgb[0], a.rgb[1], a.rgb[2], a.depth, a.acc]);
            c.extend([b.rgb[0], b.rgb[1], b.rgb[2], b.depth, b.acc]);
        }
        assert!(excluded * 20 < batch.len(), "{excluded} rays near borders");
        assert_close(
            &format!("render of the {name} field ({excluded} rays near a cell border left out)"),
            &g,
            &c,
            2e-4,
            1e-3 * scale(&c),
            seed,
        );
    }
    assert!(backend.take_errors().is_empty());
}

#[test]
fn wgpu_backend_refuses_what_it_lacks() {
    let mut backend = WgpuBackend::with_gpu(common::gpu());
    let pass = pass();
    let batch = rays(1, 0, 16);
    // An optimiser that stepped on the CPU cannot be taken over.
    let mut f: Field<f32> = Field::new(config(), 1).unwrap();
    let mut adam = Adam::new(AdamConfig::default(), &f);
    CpuBackend::new().train_step(&mut f, &mut adam, &batch, &pass, None, None).unwrap();
    let e = backend.train_step(&mut f, &mut adam, &batch, &pass, None, None).unwrap_err().to_string();
    assert!(e.contains("fresh Adam"), "{e}");
    // A fresh one can, and a second fresh one restarts the device's state.
    let mut adam = Adam::new(AdamConfig::default(), &f);
    backend.train_step(&mut f, &mut adam, &batch, &pass, None, None).unwrap();
    backend.train_step(&mut f, &mut adam, &batch, &pass, None, None).unwrap();
    assert_eq!(adam.step, 2);
    let mut adam = Adam::new(AdamConfig::default(), &f);
    backend.train_step(&mut f, &mut adam, &batch, &pass, None, None).unwrap();
    assert_eq!(adam.step, 1);
}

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
    let mut cfg = config();
    cfg.proposal = Some(newton_field::ProposalConfig {
        grid: GridConfig { levels: 4, features: 2, log2_table: 12, base_resolution: 4, top_resolution: 64 },
        width: 16,
        layers: 1,
    });
    let mut pass = pass();
    pass.sampler.proposal_samples = 32;
    pass.loss.distortion_weight = 0.002;
    let field0: Field<f32> = Field::new(cfg, seed).unwrap();
    let adam_cfg = AdamConfig { decay_steps: 0, ..AdamConfig::default() };
    let (mut fg, mut fc, mut ff) = (field0.clone(), field0.clone(), field0.clone());
    let (mut ag, mut ac, mut af) = (
        Adam::new(adam_cfg.clone(), &field0),
        Adam::new(adam_cfg.clone(), &field0),
        Adam::new(adam_cfg.clone(), &field0),
    );
    let held = sphere_rays(seed, 999, 512);
    let targets: Vec<f32> = held.rgb.concat();
    let psnr = |backend: &dyn Backend, f: &Field<f32>| {
        let r = backend.render(f, &held.origins, &held.dirs, &pass, [0.0; 3], None);
        newton_field::psnr(&r.rays.iter().flat_map(|o| o.rgb).collect::<Vec<f32>>(), &targets)
    };
    let start = psnr(&cpu, &field0);
    let iterations = 60;
    let t0 = std::time::Instant::now();
    for it in 0..iterations {
        let batch = sphere_rays(seed, it, 256);
        backend.train_step(&mut fg, &mut ag, &batch, &pass, Some((seed, it)), None).unwrap();
    }
    let t_gpu = t0.elapsed();
    let t0 = std::time::Instant::now();
    for it in 0..iterations {
        let batch = sphere_rays(seed, it, 256);
        fast.train_step(&mut ff, &mut af, &batch, &pass, Some((seed, it)), None).unwrap();
    }
    let t_fast = t0.elapsed();
    let t0 = std::time::Instant::now();
    for it in 0..iterations {
        let batch = sphere_rays(seed, it, 256);
        cpu.train_step(&mut fc, &mut ac, &batch, &pass, Some((seed, it)), None).unwrap();
    }
    let t_cpu = t0.elapsed();
    let (pg, pc, pf) = (psnr(&backend, &fg), psnr(&cpu, &fc), psnr(&fast, &ff));
    eprintln!("{iterations} iterations of 256 rays: PSNR from {start:.2} dB to wgpu {pg:.2} dB ({t_gpu:?}), wgpu fast {pf:.2} dB ({t_fast:?}), cpu {pc:.2} dB ({t_cpu:?})");
    assert!(backend.take_errors().is_empty() && fast.take_errors().is_empty());
    assert!((pg - pc).abs() < 0.5, "wgpu {pg:.2} dB, cpu {pc:.2} dB; seed {seed}");
    assert!((pf - pc).abs() < 0.5, "wgpu fast {pf:.2} dB, cpu {pc:.2} dB; seed {seed}");
    assert!(pf > start + 3.0, "no fit on the fast path: from {start:.2} to {pf:.2}; seed {seed}");
    assert!(pc > start + 3.0 && pg > start + 3.0, "no fit: from {start:.2} to wgpu {pg:.2}, cpu {pc:.2}; seed {seed}");
    assert_ne!(fg.proposal, field0.proposal, "the proposal network trained");
}
