//! A whole training iteration of `WgpuField` against the CPU's
//! `Field::loss_and_grad` + `Adam::step` (RGB + depth + distortion losses,
//! no proposal network), on the CPU's own samples, with the occupancy
//! statistic (`FieldGrads::cell_max`).
//!
//! Tolerances: losses 1e-5 relative; the largest weight per occupancy
//! cell 1e-4 relative (the same cells non-zero); gradients (table, density network,
//! colour network) 1e-4 relative with a floor of a tenth of each group's
//! largest value: the chain (encoding, two MLPs, rendering, and back)
//! compounds the per-kernel differences; touched rows exactly. After the
//! Adam step, parameters 1e-5 absolute — except where the CPU gradient is
//! so small (below 1e-4 of its group's largest) that rounding can flip its
//! sign: Adam's first step moves every parameter by ±lr whatever the
//! gradient's size, so there the two may differ by 2 lr.

mod common;

use common::{assert_close, rand, scale};
use newton_field::encoding::GridConfig;
use newton_field::loss::LossConfig;
use newton_field::sampler::{SamplerConfig, Spacing};
use newton_field::{Adam, AdamConfig, Field, FieldConfig, FieldGrads, PassConfig, Rays};
use newton_field_wgpu::{sample_rays, Readback, WgpuField};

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

fn rays(seed: u64, b: usize) -> Rays<f32> {
    let mut rays = Rays::default();
    for j in 0..b {
        let r = |k: u64, lo: f64, hi: f64| rand(seed, 1000 + k, j as u64, lo, hi);
        let d = [r(0, -1.0, 1.0), r(1, -1.0, 1.0), r(2, -1.0, 1.0)];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-3);
        let depth = match j % 7 {
            0 => 0.0,
            1 => f32::NAN,
            _ => r(3, 0.5, 5.0),
        };
        rays.push([r(4, -0.3, 0.3), r(5, -0.3, 0.3), r(6, -0.3, 0.3)], d.map(|v| v / len), [r(7, 0.0, 1.0), r(8, 0.0, 1.0), r(9, 0.0, 1.0)], depth);
    }
    rays
}

/// Parameters after the step: close, or the gradient too small for its sign to be trusted.
fn assert_params(what: &str, gpu: &[f32], cpu: &[f32], grad: &[f32], lr: f64, seed: u64) {
    let gmax = scale(grad);
    let mut flipped = 0;
    let mut worst = 0.0f64;
    for i in 0..cpu.len() {
        let d = (gpu[i] as f64 - cpu[i] as f64).abs();
        if d > 1e-5 {
            assert!(
                (grad[i].abs() as f64) < 1e-4 * gmax && d < 2.0 * lr + 1e-5,
                "{what}[{i}]: gpu {} cpu {} (gradient {}, largest {gmax}); seed {seed}",
                gpu[i],
                cpu[i],
                grad[i]
            );
            flipped += 1;
        } else {
            worst = worst.max(d);
        }
    }
    eprintln!("{what} after one Adam step: worst difference {worst:.3e} (tolerance 1e-5), {flipped} of {} with a near-zero gradient of another sign", cpu.len());
}

#[test]
fn wgpu_field_training_iteration_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_field_training_iteration_matches_cpu");
    let mut field: Field<f32> = Field::new(config(), seed).unwrap();
    // Far from the near-zero initialisation, so every term matters.
    for (i, v) in field.table.iter_mut().enumerate() {
        *v = rand(seed, 1, i as u64, -0.5, 0.5);
    }
    for (i, v) in field.density.params.iter_mut().enumerate() {
        *v += rand(seed, 2, i as u64, -0.1, 0.1);
    }
    for (i, v) in field.color.params.iter_mut().enumerate() {
        *v += rand(seed, 3, i as u64, -0.1, 0.1);
    }
    let pass = PassConfig {
        sampler: SamplerConfig { near: 0.2, far: 6.0, samples: 24, spacing: Spacing::Disparity, ..Default::default() },
        loss: LossConfig { depth_weight: 0.5, distortion_weight: 0.1, proposal_weight: 1.0, background: [0.2, 0.5, 0.9] },
        chunk_rays: 64,
    };
    let adam_cfg = AdamConfig::default();
    let batch = rays(seed, 300);
    let jitter = Some((seed, 3u64));

    // CPU.
    let mut grads = FieldGrads::new(&field);
    let t0 = std::time::Instant::now();
    let cpu_stats = field.loss_and_grad(&batch, &pass, jitter, &mut grads).unwrap();
    let cpu_time = t0.elapsed();
    let cpu_grads = grads.clone();
    let mut cpu_field = field.clone();
    let mut adam = Adam::new(adam_cfg.clone(), &cpu_field);
    adam.step(&mut cpu_field, &mut grads);

    // GPU, on the CPU's samples.
    let samples = sample_rays(&batch, &pass.sampler, jitter).unwrap();
    let mut wf = WgpuField::new(gpu, &field, adam_cfg.clone()).unwrap();
    let t0 = std::time::Instant::now();
    let stats = wf.loss_and_grad(&batch, &samples, &pass.loss, pass.chunk_rays).unwrap();
    eprintln!("{} rays × {} samples: CPU loss_and_grad {cpu_time:?}, wgpu ({}) {:?}", batch.len(), pass.sampler.samples, wf.gpu.describe(), t0.elapsed());
    let g = wf.gradients().unwrap();

    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    eprintln!("losses: cpu {cpu_stats:?}\n        gpu {stats:?}");
    assert!(rel(stats.rgb_mse, cpu_stats.rgb_mse) < 1e-5, "rgb loss; seed {seed}");
    assert!(rel(stats.depth_l1, cpu_stats.depth_l1) < 1e-5, "depth loss; seed {seed}");
    assert!(rel(stats.distortion, cpu_stats.distortion) < 1e-5, "distortion loss; seed {seed}");
    assert!(cpu_stats.distortion > 0.0);
    assert!(rel(stats.total, cpu_stats.total) < 1e-5, "total loss; seed {seed}");
    assert_eq!((stats.rays, stats.depth_rays, stats.samples), (cpu_stats.rays, cpu_stats.depth_rays, cpu_stats.samples));

    let mut want_touched = vec![0u32; field.grid.total_rows];
    for (level, t) in field.grid.levels.iter().zip(&cpu_grads.touched) {
        for &r in &t.rows {
            want_touched[level.offset + r as usize] = 1;
        }
    }
    assert_eq!(g.touched, want_touched, "touched rows; seed {seed}");
    assert_close("table gradient", &g.table, &cpu_grads.table, 1e-4, 0.1 * scale(&cpu_grads.table), seed);
    assert_close("density gradient", &g.density, &cpu_grads.density, 1e-4, 0.1 * scale(&cpu_grads.density), seed);
    assert_close("colour gradient", &g.color, &cpu_grads.color, 1e-4, 0.1 * scale(&cpu_grads.color), seed);

    // Deterministic: a second field on the same device gives the same bits.
    let mut twin = WgpuField::new(common::gpu(), &field, adam_cfg.clone()).unwrap();
    let t0 = std::time::Instant::now();
    twin.loss_and_grad(&batch, &samples, &pass.loss, pass.chunk_rays).unwrap();
    let t_first = t0.elapsed();
    assert!(twin.gradients().unwrap() == g, "two runs of the same iteration differ; seed {seed}");
    twin.step().unwrap();
    let t0 = std::time::Instant::now();
    twin.train_step(&batch, &samples, &pass.loss, pass.chunk_rays).unwrap();
    eprintln!("wgpu iteration: first {t_first:?}, warm train_step {:?}", t0.elapsed());

    // The occupancy statistic, on a third copy (one step from the start).
    let mut third = WgpuField::new(common::gpu(), &field, adam_cfg.clone()).unwrap();
    let out = third.train_step_with(&batch, &samples, &pass.loss, pass.chunk_rays, Readback { cell_max: true, params: true }).unwrap();
    assert_eq!(out.stats, stats, "train_step_with gives loss_and_grad's losses; seed {seed}");
    let cells = out.cell_max.unwrap();
    let hit = cpu_grads.cell_max.iter().filter(|&&v| v > 0.0).count();
    for (c, (&g, &w)) in cells.iter().zip(&cpu_grads.cell_max).enumerate() {
        assert_eq!(g > 0.0, w > 0.0, "cell {c}: gpu {g} cpu {w}; seed {seed}");
    }
    assert_close("largest weight per occupancy cell", &cells, &cpu_grads.cell_max, 1e-4, 1e-30, seed);
    eprintln!("{hit} occupancy cells hit");
    assert!(hit > 10);
    assert_eq!(third.host().unwrap(), &third.download().unwrap());

    wf.step().unwrap();
    let after = wf.download().unwrap();
    let lr = adam_cfg.lr;
    assert_params("table", &after.table, &cpu_field.table, &cpu_grads.table, lr, seed);
    assert_params("density", &after.density.params, &cpu_field.density.params, &cpu_grads.density, lr, seed);
    assert_params("colour", &after.color.params, &cpu_field.color.params, &cpu_grads.color, lr, seed);
    let steps = wf.row_steps().unwrap();
    for (r, &k) in steps.iter().enumerate() {
        assert_eq!(k, adam.row_steps(r), "row {r} step count; seed {seed}");
    }
    let g2 = wf.gradients().unwrap();
    assert!(g2.table.iter().chain(&g2.density).chain(&g2.color).all(|&v| v == 0.0) && g2.touched.iter().all(|&t| t == 0), "gradients cleared by the step");
}
