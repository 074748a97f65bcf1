#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The device's pipeline cache: twelve models on one device (a trainer's
//! or renderer's) compile each kernel once; the first model pays the
//! compilation, the other eleven reuse it, and all twelve train.

mod common;

use newton_field::conformance;
use newton_field::encoding::GridConfig;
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
            after_first = Some(gpu.pipeline_stats());
        }
        models.push(b);
    }
    let rest = t0.elapsed() - first;
    let (one, all) = (after_first.unwrap(), gpu.pipeline_stats());
    eprintln!(
        "first model: {} pipelines compiled, {first:?} (load, step, render); the other 11: {rest:?}, {} reuses",
        one.compiled,
        all.reused - one.reused
    );
    assert!(one.compiled >= 20, "a model with a proposal network uses at least 20 kernels, got {}", one.compiled);
    assert_eq!(all.compiled, one.compiled, "the other eleven models compiled no pipeline");
    assert!(
        all.reused - one.reused >= 11 * one.compiled,
        "each of the eleven reused every kernel: {all:?} after {one:?}"
    );
    let fields: Vec<_> = models.iter().map(|b| b.field().unwrap().table.clone()).collect();
    assert!(fields.windows(2).all(|w| w[0] != w[1]), "each model holds its own parameters");
}
