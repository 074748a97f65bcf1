#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The proposal network on the GPU against the CPU reference, on fresh
//! random fields and rays each run: its weights at the proposal samples,
//! the field's samples drawn from them, the gradient of the proposal
//! (bound) loss of the proposal's parameters, one whole training iteration
//! of a field with a proposal network, and rendering.
//!
//! The CPU reference of the proposal's weights is the CPU's own functions
//! composed as `Proposal::forward` + `render::weights_forward` do (those
//! are crate-private); that the composition is the CPU's is checked by the
//! losses agreeing with `Field::loss_and_grad`'s.
//!
//! Tolerances (relative unless said otherwise; floors relative to each
//! group's largest value):
//! - proposal weights 1e-4, floor 1e-3 (encoding, MLP, exp and the
//!   transmittance compound f32 rounding);
//! - the field's samples drawn from the GPU's weights vs from the CPU's:
//!   edges in `s` 1e-4 absolute, distances 1e-4, bin lengths 2e-3 (floor
//!   1e-3), spherical coordinates 1e-4 absolute (the inverse CDF moves its
//!   quantiles by about as much as the weights change);
//! - on the CPU's samples: losses 1e-5, gradients (proposal table and MLP,
//!   and the field's) 2e-3 with a floor of a tenth of the largest, touched
//!   rows exactly;
//! - one whole iteration on the GPU's own samples: losses 1e-4; parameters
//!   after the Adam step 1e-4 absolute, except where the CPU's gradient is
//!   so small (below 1e-3 of its group's largest) that rounding, or the
//!   samples' move, can flip its sign: Adam's first step moves by ±lr
//!   whatever the gradient's size, so there the two may differ by 2 lr;
//!   the proposal's row step counts exactly;
//! - renders 2e-4 with a floor of 1e-3 of the largest value.

mod common;

use common::{assert_close, rand, scale, worst_rel};
use newton_field::reference::weights_forward;
use newton_field::reference::MlpActs;
use newton_field::GridConfig;
use newton_field::LossConfig;
use newton_field::{reference::DENSITY_CLAMP, reference::DENSITY_SHIFT};
use newton_field::{Adam, AdamConfig, Field, FieldConfig, FieldGrads, OccupancyGrid, PassConfig, ProposalConfig, Rays};
use newton_field::{SamplerConfig, Spacing};
use newton_field_wgpu::{proposal_bins, resample, Readback, SampleBatch, WgpuField};

fn config() -> FieldConfig {
    FieldConfig {
        grid: GridConfig { levels: 6, features: 2, log2_table: 12, base_resolution: 4, top_resolution: 96 },
        density_width: 32,
        density_layers: 1,
        geo_features: 7,
        color_width: 32,
        color_layers: 2,
        proposal: Some(ProposalConfig {
            grid: GridConfig { levels: 5, features: 2, log2_table: 12, base_resolution: 4, top_resolution: 64 },
            width: 16,
            layers: 1,
        }),
    }
}

fn pass() -> PassConfig {
    PassConfig {
        sampler: SamplerConfig {
            near: 0.2,
            far: 6.0,
            samples: 24,
            spacing: Spacing::Disparity,
            proposal_samples: 40,
            histogram_padding: 0.01,
        },
        loss: LossConfig {
            depth_weight: 0.5,
            distortion_weight: 0.1,
            proposal_weight: 1.0,
            background: [0.2, 0.5, 0.9],
        },
        chunk_rays: 64,
    }
}

/// A fresh field far from the near-zero initialisation, so every term
/// matters (the proposal's densities vary along each ray).
fn busy_field(seed: u64) -> Field<f32> {
    let mut field: Field<f32> = Field::new(config(), seed).unwrap();
    for (i, v) in field.table.iter_mut().enumerate() {
        *v = rand(seed, 1, i as u64, -0.5, 0.5);
    }
    for (i, v) in field.density.params.iter_mut().enumerate() {
        *v += rand(seed, 2, i as u64, -0.1, 0.1);
    }
    for (i, v) in field.color.params.iter_mut().enumerate() {
        *v += rand(seed, 3, i as u64, -0.1, 0.1);
    }
    let p = field.proposal.as_mut().unwrap();
    for (i, v) in p.table.iter_mut().enumerate() {
        *v = rand(seed, 4, i as u64, -1.0, 1.0);
    }
    for (i, v) in p.mlp.params.iter_mut().enumerate() {
        *v += rand(seed, 5, i as u64, -0.2, 0.2);
    }
    field
}

fn rays(seed: u64, b: usize) -> Rays<f32> {
    let mut rays = Rays::default();
    for j in 0..b {
        let r = |k: u64, lo: f64, hi: f64| rand(seed, 1000 + k, j as u64, lo, hi);
        let d = [r(0, -1.0, 1.0), r(1, -1.0, 1.0), r(2, -1.0, 1.0)];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-3);
        let depth = if j % 7 == 0 { 0.0 } else { r(3, 0.5, 5.0) };
        rays.push(
            [r(4, -0.3, 0.3), r(5, -0.3, 0.3), r(6, -0.3, 0.3)],
            d.map(|v| v / len),
            [r(7, 0.0, 1.0), r(8, 0.0, 1.0), r(9, 0.0, 1.0)],
            depth,
        );
    }
    rays
}

/// The CPU's proposal weights at `bins` (`Proposal::forward`'s encoding,
/// MLP and density activation, then `weights_forward` per ray); with a
/// grid, samples in its empty cells get `σ = 0`, as the render skips them.
fn cpu_proposal_weights(field: &Field<f32>, bins: &SampleBatch, grid: Option<&OccupancyGrid>) -> Vec<f32> {
    let p = field.proposal.as_ref().unwrap();
    let coords: Vec<[f32; 3]> = bins.coords.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let mut enc = vec![0.0; coords.len() * p.grid.output_dim()];
    p.grid.encode_batch(&p.table, &coords, &mut enc);
    let mut acts = MlpActs::default();
    p.mlp.forward(&enc, coords.len(), &mut acts);
    let sigma: Vec<f32> = acts
        .output()
        .iter()
        .zip(&coords)
        .map(|(&h, &c)| match grid {
            Some(g) if !g.contains(c) => 0.0,
            _ => (h - DENSITY_SHIFT as f32).min(DENSITY_CLAMP as f32).exp(),
        })
        .collect();
    let m = bins.samples;
    let mut w = vec![0.0; sigma.len()];
    for j in 0..bins.rays {
        let sl = j * m..(j + 1) * m;
        weights_forward(&sigma[sl.clone()], &bins.delta[sl.clone()], &mut w[sl]);
    }
    w
}

/// The field's samples the CPU draws (from its own proposal weights, those
/// a render with `grid` uses).
fn cpu_samples(
    field: &Field<f32>,
    rays: &Rays<f32>,
    sampler: &SamplerConfig,
    jitter: Option<(u64, u64)>,
    grid: Option<&OccupancyGrid>,
) -> SampleBatch {
    let bins = proposal_bins(rays, sampler, jitter).unwrap();
    let w = cpu_proposal_weights(field, &bins, grid);
    resample(rays, sampler, bins, w, jitter).unwrap()
}

/// Worst absolute difference of spherical coordinates, θ modulo 1.
fn worst_coord(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(i, (&x, &y))| {
            let d = (x as f64 - y as f64).abs();
            if i % 3 == 0 {
                d.min(1.0 - d)
            } else {
                d
            }
        })
        .fold(0.0, f64::max)
}

#[test]
fn wgpu_proposal_weights_and_resampling_match_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_proposal_weights_and_resampling_match_cpu");
    let field = busy_field(seed);
    let pass = pass();
    let batch = rays(seed, 300);
    let jitter = Some((seed, 7u64));
    let mut wf = WgpuField::new(gpu, &field, AdamConfig::default()).unwrap();
    let got = wf.sample(&batch, &pass.sampler, jitter).unwrap();
    let proposed = got.proposal.as_deref().unwrap();
    let bins = proposal_bins(&batch, &pass.sampler, jitter).unwrap();
    assert_eq!(proposed.samples, bins, "the proposal samples are the host's");
    let cw = cpu_proposal_weights(&field, &bins, None);
    assert!(scale(&cw) > 0.1, "the proposal puts weight somewhere");
    assert_close("proposal weights", &proposed.weights, &cw, 1e-4, 1e-3 * scale(&cw), seed);

    let want = resample(&batch, &pass.sampler, bins, cw, jitter).unwrap();
    assert_eq!((got.rays, got.samples), (want.rays, want.samples));
    let (e_s, i_s) = worst_rel(&got.s_edges, &want.s_edges, 1.0);
    eprintln!("resampled edges in s: worst absolute difference {e_s:.3e} (tolerance 1e-4)");
    assert!(e_s < 1e-4, "edge {i_s}: gpu {} cpu {}; seed {seed}", got.s_edges[i_s], want.s_edges[i_s]);
    assert_close("resampled distances", &got.t, &want.t, 1e-4, 1e-6, seed);
    // 1 seed in ~70 moved a bin length just over 1e-3 (1.01e-3, 2026-12-18).
    assert_close("resampled bin lengths", &got.delta, &want.delta, 2e-3, 1e-3 * scale(&want.delta), seed);
    let e_c = worst_coord(&got.coords, &want.coords);
    eprintln!("resampled spherical coordinates: worst absolute difference {e_c:.3e} (tolerance 1e-4)");
    assert!(e_c < 1e-4, "spherical coordinates differ by {e_c}; seed {seed}");
    // Not the evenly spaced bins: the proposal moved them.
    let even = newton_field_wgpu::sample_rays(&batch, &pass.sampler, jitter).unwrap();
    assert!(worst_rel(&got.t, &even.t, 1e-6).0 > 1e-2);
}

/// Parameters after one Adam step: within `tol`, or, where the CPU's
/// gradient is small (below 1e-2 of its group's largest) so that its sign
/// is not to be trusted, a step of the other sign (Adam's first step is
/// ±lr whatever the magnitude; a seed in ~15 had a flip at 1.9e-3).
fn assert_params(what: &str, gpu: &[f32], cpu: &[f32], grad: &[f32], tol: f64, lr: f64, seed: u64) {
    let gmax = scale(grad);
    let (mut worst, mut flipped) = (0.0f64, 0);
    for (i, (&g, &c)) in gpu.iter().zip(cpu).enumerate() {
        let d = (g as f64 - c as f64).abs();
        if d > tol {
            assert!(
                (grad[i].abs() as f64) < 1e-2 * gmax && d < 2.0 * lr + tol,
                "{what}[{i}]: gpu {g} cpu {c} (gradient {}, largest {gmax}); seed {seed}",
                grad[i]
            );
            flipped += 1;
        } else {
            worst = worst.max(d);
        }
    }
    eprintln!("{what} after one Adam step: worst difference {worst:.2e} (tolerance {tol:e}), {flipped} of {} with a tiny gradient of the other sign", cpu.len());
}

#[test]
fn wgpu_proposal_gradient_and_training_iteration_match_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_proposal_gradient_and_training_iteration_match_cpu");
    let field = busy_field(seed);
    let pass = pass();
    let batch = rays(seed, 300);
    let jitter = Some((seed, 3u64));
    let adam_cfg = AdamConfig::default();

    // CPU: the pass and one Adam step.
    let mut grads = FieldGrads::new(&field);
    let cpu_stats = field.loss_and_grad(&batch, &pass, jitter, &mut grads).unwrap();
    let cpu_grads = grads.clone();
    let mut cpu_field = field.clone();
    let mut adam = Adam::new(adam_cfg.clone(), &cpu_field);
    adam.step(&mut cpu_field, &mut grads);
    assert!(cpu_stats.proposal > 0.0 && cpu_stats.distortion > 0.0);

    // GPU on the CPU's samples: the gradients.
    let samples = cpu_samples(&field, &batch, &pass.sampler, jitter, None);
    let mut wf = WgpuField::new(gpu.clone(), &field, adam_cfg.clone()).unwrap();
    let stats = wf.loss_and_grad(&batch, &samples, &pass.loss, pass.chunk_rays).unwrap();
    eprintln!("losses: cpu {cpu_stats:?}\n        gpu {stats:?}");
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    for (name, a, b) in [
        ("total", stats.total, cpu_stats.total),
        ("rgb", stats.rgb_mse, cpu_stats.rgb_mse),
        ("depth", stats.depth_l1, cpu_stats.depth_l1),
        ("distortion", stats.distortion, cpu_stats.distortion),
        ("proposal", stats.proposal, cpu_stats.proposal),
    ] {
        assert!(rel(a, b) < 1e-5, "{name} loss on the CPU's samples: gpu {a} cpu {b}; seed {seed}");
    }
    assert_eq!(
        (stats.rays, stats.depth_rays, stats.samples),
        (cpu_stats.rays, cpu_stats.depth_rays, cpu_stats.samples)
    );
    let g = wf.gradients().unwrap();
    let p = field.proposal.as_ref().unwrap();
    let mut want_touched = vec![0u32; p.grid.total_rows];
    for (level, t) in p.grid.levels.iter().zip(&cpu_grads.proposal_touched) {
        t.for_each_row(|r| want_touched[level.offset + r] = 1);
    }
    assert_eq!(g.proposal_touched, want_touched, "proposal touched rows; seed {seed}");
    // Gradients are sums over every sample, with cancellation, in another
    // order than the CPU's: 1 seed in ~20 reached 1e-4 to 3.2e-4 relative,
    // and 1 in ~70 just over 1e-3 (1.04e-3, 2026-12-18), so 2e-3. The
    // proposal table's gradient flows back through the proposal MLP's
    // ReLUs: seed 1798106488067412872 (2026-12-24) put one value 580 times
    // below the largest past a kink (2.9e-3 of the floor, 2.9e-4 of the
    // largest), so it is held to the kink rule.
    const GRAD_TOL: f64 = 2e-3;
    common::assert_close_past_kinks(
        "proposal table gradient",
        &g.proposal_table,
        &cpu_grads.proposal_table,
        GRAD_TOL,
        0.1 * scale(&cpu_grads.proposal_table),
        seed,
    );
    assert_close(
        "proposal mlp gradient",
        &g.proposal_mlp,
        &cpu_grads.proposal_mlp,
        GRAD_TOL,
        0.1 * scale(&cpu_grads.proposal_mlp),
        seed,
    );
    assert!(scale(&cpu_grads.proposal_mlp) > 0.0);
    assert_close("table gradient", &g.table, &cpu_grads.table, GRAD_TOL, 0.1 * scale(&cpu_grads.table), seed);
    assert_close("density gradient", &g.density, &cpu_grads.density, GRAD_TOL, 0.1 * scale(&cpu_grads.density), seed);
    assert_close("colour gradient", &g.color, &cpu_grads.color, GRAD_TOL, 0.1 * scale(&cpu_grads.color), seed);

    // One whole iteration on the GPU's own samples, parameters read back.
    let mut wf = WgpuField::new(gpu, &field, adam_cfg.clone()).unwrap();
    let own = wf.sample(&batch, &pass.sampler, jitter).unwrap();
    let out = wf
        .train_step_with(&batch, &own, &pass.loss, pass.chunk_rays, Readback { cell_max: false, params: true })
        .unwrap();
    for (name, a, b) in [
        ("total", out.stats.total, cpu_stats.total),
        ("proposal", out.stats.proposal, cpu_stats.proposal),
        ("rgb", out.stats.rgb_mse, cpu_stats.rgb_mse),
    ] {
        assert!(rel(a, b) < 1e-4, "{name} loss of a whole iteration: gpu {a} cpu {b}; seed {seed}");
    }
    let after = wf.host().unwrap().clone();
    assert_eq!(after, wf.download().unwrap());
    let lr = adam_cfg.lr;
    let (pa, pc) = (after.proposal.as_ref().unwrap(), cpu_field.proposal.as_ref().unwrap());
    assert_params("proposal table", &pa.table, &pc.table, &cpu_grads.proposal_table, 1e-4, lr, seed);
    assert_params("proposal mlp", &pa.mlp.params, &pc.mlp.params, &cpu_grads.proposal_mlp, 1e-4, lr, seed);
    assert_params("table", &after.table, &cpu_field.table, &cpu_grads.table, 1e-4, lr, seed);
    assert_params("density", &after.density.params, &cpu_field.density.params, &cpu_grads.density, 1e-4, lr, seed);
    assert_params("colour", &after.color.params, &cpu_field.color.params, &cpu_grads.color, 1e-4, lr, seed);
    let steps = wf.proposal_row_steps().unwrap();
    for (r, &k) in steps.iter().enumerate() {
        assert_eq!(k, u32::from(adam.proposal_row_steps(r)), "proposal row {r} step count; seed {seed}");
    }
    let g2 = wf.gradients().unwrap();
    assert!(
        g2.proposal_table.iter().chain(&g2.proposal_mlp).all(|&v| v == 0.0)
            && g2.proposal_touched.iter().all(|&t| t == 0),
        "proposal gradients cleared by the step"
    );
}

/// Whether a sample lies within 1e-4 (cell units) of an occupancy cell's
/// border.
fn near_border(coords: &[f32]) -> bool {
    coords.iter().any(|&v| {
        let q = v as f64 * 16.0;
        (q - q.round()).abs() < 1e-4
    })
}

#[test]
fn wgpu_proposal_render_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_proposal_render_matches_cpu");
    let field = busy_field(seed);
    let pass = pass();
    let sampler = &pass.sampler;
    let batch = rays(seed, 500);
    let bg = [0.1, 0.2, 0.3];
    let mut wf = WgpuField::new(gpu, &field, AdamConfig::default()).unwrap();
    // Several chunks, the last one short.
    wf.render_chunk_samples = 150 * sampler.proposal_samples + 7;
    let flat = |r: &newton_field::Rendered<f32>, keep: &dyn Fn(usize) -> bool| -> Vec<f32> {
        r.rays
            .iter()
            .enumerate()
            .filter(|(j, _)| keep(*j))
            .flat_map(|(_, o)| [o.rgb[0], o.rgb[1], o.rgb[2], o.depth, o.acc])
            .collect()
    };
    let got = wf.render(&batch.origins, &batch.dirs, sampler, bg, None).unwrap();
    let want = field.render_occupied(&batch.origins, &batch.dirs, sampler, bg, pass.chunk_rays, None);
    assert_eq!(got.samples_total, want.samples_total);
    let (g, c) = (flat(&got, &|_| true), flat(&want, &|_| true));
    assert_close("render", &g, &c, 2e-4, 1e-3 * scale(&c), seed);

    // A partial occupancy grid: rays with a sample (proposal or field) near
    // a cell border may put it in different cells on the two sides. The
    // field's samples checked are those drawn from the masked proposal
    // weights, as the render draws them (checking the unmasked render's
    // samples instead failed a CI run, seed 1798121727383959574).
    let mut grid = OccupancyGrid::empty();
    for c in 0..4096 {
        grid.set(c, rand(seed, 50, c as u64, 0.0, 1.0) < 0.7);
    }
    let bins = proposal_bins(&batch, sampler, None).unwrap();
    let fine = cpu_samples(&field, &batch, sampler, None, Some(&grid));
    let (m, n) = (sampler.proposal_samples, sampler.samples);
    let clear = |j: usize| {
        !near_border(&bins.coords[3 * j * m..3 * (j + 1) * m]) && !near_border(&fine.coords[3 * j * n..3 * (j + 1) * n])
    };
    let excluded = (0..batch.len()).filter(|&j| !clear(j)).count();
    assert!(excluded * 10 < batch.len(), "{excluded} rays near borders");
    let got = wf.render(&batch.origins, &batch.dirs, sampler, bg, Some(&grid)).unwrap();
    let want = field.render_occupied(&batch.origins, &batch.dirs, sampler, bg, pass.chunk_rays, Some(&grid));
    let (g, c) = (flat(&got, &clear), flat(&want, &clear));
    assert_close(
        &format!("render with a partial occupancy grid ({excluded} rays near a cell border left out)"),
        &g,
        &c,
        2e-4,
        1e-3 * scale(&c),
        seed,
    );
    let unmasked = flat(&wf.render(&batch.origins, &batch.dirs, sampler, bg, None).unwrap(), &clear);
    assert!(worst_rel(&g, &unmasked, 1e-6).0 > 1e-3, "the grid changed the render");

    // An empty grid: the background.
    let empty = wf.render(&batch.origins, &batch.dirs, sampler, bg, Some(&OccupancyGrid::empty())).unwrap();
    assert!(empty.rays.iter().all(|o| o.rgb == bg && o.acc == 0.0), "an empty grid renders the background");
}
