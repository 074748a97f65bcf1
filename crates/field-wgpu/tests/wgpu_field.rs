#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A whole training iteration of `WgpuField` against the CPU's
//! `Field::loss_and_grad` + `Adam::step` (RGB + depth + distortion losses,
//! no proposal network), on the CPU's own samples, with the occupancy
//! statistic (`FieldGrads::cell_max`).
//!
//! Tolerances: losses 1e-5 relative; the largest weight per occupancy
//! cell 1e-4 relative (the same cells non-zero); gradients (table, density network,
//! colour network) 1e-4 relative with a floor of a tenth of each group's
//! largest value: the chain (encoding, two MLPs, rendering, and back)
//! compounds the per-kernel differences; one value in 50 may miss that when
//! a sample sits on a ReLU kink (seed 1797611188203502175: 13 colour
//! weights), but stays within 1e-4 of its group's largest; touched rows exactly. After the
//! Adam step, parameters 1e-5 absolute — except where the CPU gradient is
//! so small (below 1e-4 of its group's largest) that rounding can flip its
//! sign: Adam's first step moves every parameter by ±lr whatever the
//! gradient's size, so there the two may differ by 2 lr.
//!
//! The fast path (`set_deterministic(false)`: the table gradient scattered
//! with atomics, in any order): the table gradient 1e-5 relative to its
//! largest value, the touched rows exactly, the parameters after the step
//! as above; and the step times of both paths, side by side.

mod common;

use common::{assert_close, assert_close_past_kinks, rand, scale};
use newton_field::GridConfig;
use newton_field::LossConfig;
use newton_field::{Adam, AdamConfig, Field, FieldConfig, FieldGrads, LossStats, PassConfig, Rays};
use newton_field::{SamplerConfig, Spacing};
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
        rays.push(
            [r(4, -0.3, 0.3), r(5, -0.3, 0.3), r(6, -0.3, 0.3)],
            d.map(|v| v / len),
            [r(7, 0.0, 1.0), r(8, 0.0, 1.0), r(9, 0.0, 1.0)],
            depth,
        );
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

/// The test's field, far from its near-zero initialisation so every term
/// matters, its pass and a batch of rays.
fn setup(seed: u64) -> (Field<f32>, PassConfig, Rays<f32>) {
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
        loss: LossConfig {
            depth_weight: 0.5,
            distortion_weight: 0.1,
            proposal_weight: 1.0,
            background: [0.2, 0.5, 0.9],
        },
        chunk_rays: 64,
    };
    (field, pass, rays(seed, 300))
}

/// The CPU's iteration: the losses, the gradient, the field after one Adam
/// step, the optimiser, and the time of `loss_and_grad`.
fn cpu_iteration(
    field: &Field<f32>,
    pass: &PassConfig,
    batch: &Rays<f32>,
    jitter: Option<(u64, u64)>,
    adam_cfg: &AdamConfig,
) -> (LossStats, FieldGrads<f32>, Field<f32>, Adam<f32>, std::time::Duration) {
    let mut grads = FieldGrads::new(field);
    let t0 = std::time::Instant::now();
    let stats = field.loss_and_grad(batch, pass, jitter, &mut grads).unwrap();
    let time = t0.elapsed();
    let cpu_grads = grads.clone();
    let mut cpu_field = field.clone();
    let mut adam = Adam::new(adam_cfg.clone(), &cpu_field);
    adam.step(&mut cpu_field, &mut grads);
    (stats, cpu_grads, cpu_field, adam, time)
}

/// One flag per table row where the CPU's gradient touched it.
fn touched_rows(field: &Field<f32>, grads: &FieldGrads<f32>) -> Vec<u32> {
    let mut touched = vec![0u32; field.grid.total_rows];
    for (level, t) in field.grid.levels.iter().zip(&grads.touched) {
        t.for_each_row(|r| touched[level.offset + r] = 1);
    }
    touched
}

#[test]
fn wgpu_field_training_iteration_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_field_training_iteration_matches_cpu");
    let (field, pass, batch) = setup(seed);
    let adam_cfg = AdamConfig::default();
    let jitter = Some((seed, 3u64));
    let (cpu_stats, cpu_grads, cpu_field, adam, cpu_time) = cpu_iteration(&field, &pass, &batch, jitter, &adam_cfg);

    // GPU, on the CPU's samples.
    let samples = sample_rays(&batch, &pass.sampler, jitter).unwrap();
    let mut wf = WgpuField::new(gpu, &field, adam_cfg.clone()).unwrap();
    let t0 = std::time::Instant::now();
    let stats = wf.loss_and_grad(&batch, &samples, &pass.loss, pass.chunk_rays).unwrap();
    eprintln!(
        "{} rays × {} samples: CPU loss_and_grad {cpu_time:?}, wgpu ({}) {:?}",
        batch.len(),
        pass.sampler.samples,
        wf.gpu.describe(),
        t0.elapsed()
    );
    let g = wf.gradients().unwrap();

    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    eprintln!("losses: cpu {cpu_stats:?}\n        gpu {stats:?}");
    assert!(rel(stats.rgb_mse, cpu_stats.rgb_mse) < 1e-5, "rgb loss; seed {seed}");
    assert!(rel(stats.depth_l1, cpu_stats.depth_l1) < 1e-5, "depth loss; seed {seed}");
    assert!(rel(stats.distortion, cpu_stats.distortion) < 1e-5, "distortion loss; seed {seed}");
    assert!(cpu_stats.distortion > 0.0);
    assert!(rel(stats.total, cpu_stats.total) < 1e-5, "total loss; seed {seed}");
    assert_eq!(
        (stats.rays, stats.depth_rays, stats.samples),
        (cpu_stats.rays, cpu_stats.depth_rays, cpu_stats.samples)
    );

    assert_eq!(g.touched, touched_rows(&field, &cpu_grads), "touched rows; seed {seed}");
    assert_close_past_kinks("table gradient", &g.table, &cpu_grads.table, 1e-4, 0.1 * scale(&cpu_grads.table), seed);
    assert_close_past_kinks(
        "density gradient",
        &g.density,
        &cpu_grads.density,
        1e-4,
        0.1 * scale(&cpu_grads.density),
        seed,
    );
    assert_close_past_kinks("colour gradient", &g.color, &cpu_grads.color, 1e-4, 0.1 * scale(&cpu_grads.color), seed);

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
    let out = third
        .train_step_with(&batch, &samples, &pass.loss, pass.chunk_rays, Readback { cell_max: true, params: true })
        .unwrap();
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
        assert_eq!(k, u32::from(adam.row_steps(r)), "row {r} step count; seed {seed}");
    }
    let g2 = wf.gradients().unwrap();
    assert!(
        g2.table.iter().chain(&g2.density).chain(&g2.color).all(|&v| v == 0.0) && g2.touched.iter().all(|&t| t == 0),
        "gradients cleared by the step"
    );
}

/// The shortest wall time of `reps` warm `train_step`s of each path,
/// alternating (deterministic, fast); the losses are read back, so the
/// device has finished. The shortest, since other work shares the CPU
/// that lavapipe runs on.
fn step_times(
    wf: &mut WgpuField,
    batch: &Rays<f32>,
    samples: &newton_field_wgpu::SampleBatch,
    pass: &PassConfig,
    reps: u32,
) -> [std::time::Duration; 2] {
    let mut best = [std::time::Duration::MAX; 2];
    for _ in 0..reps {
        for (i, deterministic) in [true, false].into_iter().enumerate() {
            wf.set_deterministic(deterministic);
            let t0 = std::time::Instant::now();
            wf.train_step(batch, samples, &pass.loss, pass.chunk_rays).unwrap();
            best[i] = best[i].min(t0.elapsed());
        }
    }
    best
}

#[test]
fn wgpu_field_fast_training_iteration_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_field_fast_training_iteration_matches_cpu");
    let (field, pass, batch) = setup(seed);
    let adam_cfg = AdamConfig::default();
    let jitter = Some((seed, 5u64));
    let (cpu_stats, cpu_grads, cpu_field, _, _) = cpu_iteration(&field, &pass, &batch, jitter, &adam_cfg);
    let samples = sample_rays(&batch, &pass.sampler, jitter).unwrap();
    let mut wf = WgpuField::new(gpu, &field, adam_cfg.clone()).unwrap();
    assert!(wf.deterministic(), "deterministic by default");
    wf.set_deterministic(false);
    let stats = wf.loss_and_grad(&batch, &samples, &pass.loss, pass.chunk_rays).unwrap();
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    assert!(rel(stats.total, cpu_stats.total) < 1e-5, "total loss; seed {seed}");
    let g = wf.gradients().unwrap();
    assert_eq!(g.touched, touched_rows(&field, &cpu_grads), "touched rows; seed {seed}");
    assert_close("table gradient (atomic)", &g.table, &cpu_grads.table, 1e-5, scale(&cpu_grads.table), seed);
    wf.step().unwrap();
    let after = wf.download().unwrap();
    let lr = adam_cfg.lr;
    assert_params("table (atomic gradient)", &after.table, &cpu_field.table, &cpu_grads.table, lr, seed);
    assert_params(
        "density (atomic table gradient)",
        &after.density.params,
        &cpu_field.density.params,
        &cpu_grads.density,
        lr,
        seed,
    );
    assert_params(
        "colour (atomic table gradient)",
        &after.color.params,
        &cpu_field.color.params,
        &cpu_grads.color,
        lr,
        seed,
    );

    let [sorted, fast] = step_times(&mut wf, &batch, &samples, &pass, 6);
    eprintln!(
        "train_step of {} rays × {} samples on {} (lavapipe is Mesa's CPU driver, not a GPU): deterministic {sorted:?}, fast {fast:?} ({:.2}× faster)",
        batch.len(),
        pass.sampler.samples,
        wf.gpu.describe(),
        sorted.as_secs_f64() / fast.as_secs_f64()
    );
}
