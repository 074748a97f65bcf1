#![allow(clippy::unwrap_used, clippy::expect_used)]
//! What a device creates: twelve models on one device (a trainer's or
//! renderer's) compile each kernel once (the first model pays the
//! compilation, the other eleven reuse it, and all twelve train); a warm
//! training step and a warm render create no buffer and no bind group.

mod common;

use newton_field::conformance;
use newton_field::GridConfig;
use newton_field::{Adam, AdamConfig, Backend, Field, FieldConfig, ProposalConfig, Rays};
use newton_field_wgpu::WgpuBackend;

/// The conformance suite's field with a proposal network.
fn config() -> FieldConfig {
    FieldConfig {
        proposal: Some(ProposalConfig {
            grid: GridConfig { levels: 4, features: 2, log2_table: 10, base_resolution: 4, top_resolution: 64 },
            width: 16,
            layers: 1,
        }),
        ..conformance::field_config()
    }
}

#[test]
fn twelve_models_on_one_device_compile_each_pipeline_once() {
    let gpu = common::gpu();
    let mut pass = conformance::pass();
    pass.sampler.proposal_samples = 32;
    let mut rays = Rays::default();
    for j in 0..32 {
        let a = j as f32 * 0.2;
        rays.push([0.0; 3], [a.sin() * 0.6, 0.3, a.cos() * 0.6 + 0.5].map(|v| v / 0.9), [0.4, 0.5, 0.6], 2.0);
    }
    let mut models = Vec::new();
    let mut after_first = None;
    let t0 = std::time::Instant::now();
    let mut first = std::time::Duration::ZERO;
    for m in 0..12u64 {
        let field = Field::new(config(), m + 1).unwrap();
        let adam = Adam::new(AdamConfig::default(), &field);
        let mut b = WgpuBackend::with_gpu(gpu.clone());
        b.load(field, Some(adam)).unwrap();
        b.train_step(&rays, &pass, Some((m, 0)), None).unwrap();
        b.render(&rays.origins, &rays.dirs, &pass, [0.0; 3], None).unwrap();
        if m == 0 {
            first = t0.elapsed();
            after_first = Some(gpu.stats());
        }
        models.push(b);
    }
    let rest = t0.elapsed() - first;
    let (one, all) = (after_first.unwrap(), gpu.stats());
    eprintln!(
        "first model: {} pipelines compiled, {first:?} (load, step, render); the other 11: {rest:?}, {} reuses",
        one.pipelines_compiled,
        all.pipelines_reused - one.pipelines_reused
    );
    let compiled = one.pipelines_compiled;
    assert!(compiled >= 20, "a model with a proposal network uses at least 20 kernels, got {compiled}");
    assert_eq!(all.pipelines_compiled, compiled, "the other eleven models compiled no pipeline");
    let reused = all.pipelines_reused - one.pipelines_reused;
    assert!(reused >= 11 * compiled, "each of the eleven reused every kernel: {all:?} after {one:?}");
    let fields: Vec<_> = models.iter().map(|b| b.field().unwrap().table.clone()).collect();
    assert!(fields.windows(2).all(|w| w[0] != w[1]), "each model holds its own parameters");
}

/// Once warm (two steps and renders of the same shapes), a training step
/// and a render create no buffer and no bind group: parameters go into
/// kept slots, read-backs through a kept staging buffer.
#[test]
fn a_warm_step_and_render_create_no_buffers_or_bind_groups() {
    let gpu = common::gpu();
    let mut pass = conformance::pass();
    pass.sampler.proposal_samples = 32;
    let mut rays = Rays::default();
    for j in 0..64 {
        let a = j as f32 * 0.1;
        rays.push([0.0; 3], [a.sin() * 0.6, 0.3, a.cos() * 0.6 + 0.5].map(|v| v / 0.9), [0.4, 0.5, 0.6], 2.0);
    }
    let field = Field::new(config(), 7).unwrap();
    let adam = Adam::new(AdamConfig::default(), &field);
    let mut b = WgpuBackend::with_gpu(gpu.clone());
    b.load(field, Some(adam)).unwrap();
    let mut occupancy = newton_field::OccupancyTracker::new(newton_field::OccupancyConfig::default());
    let mut step = |b: &mut WgpuBackend, it: u64| {
        b.train_step(&rays, &pass, Some((3, it)), Some(&mut occupancy)).unwrap();
        b.render(&rays.origins, &rays.dirs, &pass, [0.0; 3], None).unwrap();
    };
    for it in 0..2 {
        step(&mut b, it);
    }
    let warm = gpu.stats();
    for it in 2..5 {
        step(&mut b, it);
    }
    let after = gpu.stats();
    eprintln!("after two warm-up steps: {warm:?}; three more: {after:?}");
    assert_eq!(after.buffers_created, warm.buffers_created, "buffers created by warm steps");
    assert_eq!(after.bind_groups_created, warm.bind_groups_created, "bind groups created by warm steps");
    assert_eq!(after.pipelines_compiled, warm.pipelines_compiled);
}
