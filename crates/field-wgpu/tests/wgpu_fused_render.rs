#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The hash encoding fused into the density network's forward
//! (`fused_encoding.rs`) against the unfused kernels (the encoding, then
//! the fused MLP) and the CPU (`GridLayout::encode_batch` then
//! `Mlp::forward`), and `WgpuField::render` with and without it against
//! each other and the CPU's render, for a field with a proposal network
//! (both networks fused; the fused march, which would take over the
//! field's samples, switched off).
//!
//! Tolerances: fused against unfused 1e-6 relative with a floor of 1e-3
//! of the largest value (the arithmetic and its order are the same; on
//! lavapipe the two are bit-identical, which is reported); the kernel
//! against the CPU 1e-5 relative with a floor of a tenth of the largest
//! value (as the fused MLP's test: the encoding's and the MLP's rounding);
//! renders against the CPU 2e-4 relative with a floor of 1e-3 of the
//! largest value (as `wgpu_render.rs`: the device's spherical coordinates
//! differ from the CPU's by about 2 ulp).

mod common;

use common::{assert_close, rand, rand_vec, scale};
use newton_field::{reference::Activation, reference::Mlp, reference::MlpActs, reference::MlpLayout};
use newton_field::{AdamConfig, Field, FieldConfig, OccupancyGrid, ProposalConfig};
use newton_field::{GridConfig, GridLayout};
use newton_field::{SamplerConfig, Spacing};
use newton_field_wgpu::kernels::FusedMlp;
use newton_field_wgpu::kernels::MlpBuffers;
use newton_field_wgpu::kernels::{encoding_fusable, EncodedForward};
use newton_field_wgpu::kernels::{Encoding, GpuGrid};
use newton_field_wgpu::WgpuField;

#[test]
fn wgpu_fused_encoding_forward_matches_unfused_and_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_fused_encoding_forward_matches_unfused_and_cpu");
    let encoding = Encoding::new(&gpu).unwrap();
    let shapes = [
        // The paper's grid and density network.
        (GridConfig { levels: 16, features: 2, log2_table: 19, base_resolution: 16, top_resolution: 2048 }, 64, 1, 16),
        // Dense and hashed levels, two hidden layers.
        (GridConfig { levels: 5, features: 4, log2_table: 12, base_resolution: 3, top_resolution: 100 }, 24, 2, 8),
        (GridConfig { levels: 3, features: 1, log2_table: 8, base_resolution: 2, top_resolution: 40 }, 16, 1, 5),
    ];
    for (t, (cfg, width, layers, outputs)) in shapes.into_iter().enumerate() {
        let grid = GridLayout::new(&cfg).unwrap();
        let layout = MlpLayout::new(grid.output_dim(), width, layers, outputs, Activation::None);
        assert!(encoding_fusable(&grid, &layout, &gpu.limits));
        let n = 2000 + 333 * t;
        let table = rand_vec(seed, 10 + t as u64, grid.param_count(), -1.0, 1.0);
        let mut mlp: Mlp<f32> = Mlp::init(layout.clone(), seed, t as u64);
        for (i, p) in mlp.params.iter_mut().enumerate() {
            *p += rand(seed, 20 + t as u64, i as u64, -0.05, 0.05);
        }
        let xs: Vec<[f32; 3]> = (0..n as u64)
            .map(|i| {
                [
                    rand(seed, 30, 3 * i, 0.0, 1.0),
                    rand(seed, 30, 3 * i + 1, 0.0, 1.0),
                    rand(seed, 30, 3 * i + 2, 0.0, 1.0),
                ]
            })
            .collect();
        let mut e = vec![0.0f32; n * grid.output_dim()];
        grid.encode_batch(&table, &xs, &mut e);
        let mut acts = MlpActs::default();
        mlp.forward(&e, n, &mut acts);
        let want = acts.output().to_vec();

        let t0 = std::time::Instant::now();
        let fused = EncodedForward::new(&gpu, &grid, &layout).unwrap().unwrap();
        eprintln!(
            "shape {t}: {} levels × {} features into {:?}: pipeline {:?}",
            cfg.levels,
            cfg.features,
            (width, layers, outputs),
            t0.elapsed()
        );
        let unfused = FusedMlp::new(&gpu, &layout).unwrap();
        let g = GpuGrid::new(&gpu, &grid).unwrap();
        let (tb, pb, cb) = (
            gpu.upload_f32("table", &table),
            gpu.upload_f32("params", &mlp.params),
            gpu.upload_f32("coords", &xs.concat()),
        );
        let scratch = gpu.zeros("encoding", n * grid.output_dim());
        let (a, b) = (MlpBuffers::forward_only(&gpu, &layout, n), MlpBuffers::forward_only(&gpu, &layout, n));
        let mut enc = gpu.encoder();
        fused.record(&gpu, &mut enc, &g, &tb, &pb, &cb, n, &a).unwrap();
        encoding.record_forward(&gpu, &mut enc, &g, &tb, &cb, &scratch, n).unwrap();
        unfused.record_forward(&gpu, &mut enc, &pb, &scratch, n, &b).unwrap();
        gpu.submit(enc).unwrap();
        let mut same = true;
        for (k, l) in layout.layers.iter().enumerate() {
            let (got, base) =
                (gpu.read_f32(&a.outs[k], n * l.outputs).unwrap(), gpu.read_f32(&b.outs[k], n * l.outputs).unwrap());
            assert_close(
                &format!("shape {t} layer {k}: fused against unfused"),
                &got,
                &base,
                1e-6,
                1e-3 * scale(&base),
                seed,
            );
            same &= got == base;
        }
        let got = gpu.read_f32(a.output().unwrap(), n * outputs).unwrap();
        assert_close(&format!("shape {t}: fused against the CPU"), &got, &want, 1e-5, 0.1 * scale(&want), seed);
        eprintln!("shape {t}: fused bit-identical to unfused: {same}");
    }
}

/// A field with a proposal network, far from its initialisation.
fn field(seed: u64) -> Field<f32> {
    let config = FieldConfig {
        grid: GridConfig { levels: 8, features: 2, log2_table: 13, base_resolution: 4, top_resolution: 128 },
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
    };
    let mut f: Field<f32> = Field::new(config, seed).unwrap();
    for (i, v) in f.table.iter_mut().enumerate() {
        *v = rand(seed, 1, i as u64, -0.5, 0.5);
    }
    for (i, v) in f.density.params.iter_mut().chain(f.color.params.iter_mut()).enumerate() {
        *v += rand(seed, 2, i as u64, -0.1, 0.1);
    }
    let p = f.proposal.as_mut().unwrap();
    for (i, v) in p.table.iter_mut().enumerate() {
        *v = rand(seed, 3, i as u64, -0.5, 0.5);
    }
    for (i, v) in p.mlp.params.iter_mut().enumerate() {
        *v += rand(seed, 4, i as u64, -0.1, 0.1);
    }
    f
}

fn rays(seed: u64, b: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    (0..b as u64)
        .map(|j| {
            let r = |k: u64, lo: f64, hi: f64| rand(seed, 1000 + k, j, lo, hi);
            let v = [r(0, -1.0, 1.0), r(1, -1.0, 1.0), r(2, -1.0, 1.0)];
            let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-3);
            ([r(4, -0.3, 0.3), r(5, -0.3, 0.3), r(6, -0.3, 0.3)], v.map(|x| x / len))
        })
        .unzip()
}

fn flat(r: &newton_field::Rendered<f32>) -> Vec<f32> {
    r.rays.iter().flat_map(|o| [o.rgb[0], o.rgb[1], o.rgb[2], o.depth, o.acc]).collect()
}

#[test]
fn wgpu_fused_render_matches_unfused_and_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_fused_render_matches_unfused_and_cpu");
    let field = field(seed);
    let (o, d) = rays(seed, 800);
    let sampler = SamplerConfig {
        near: 0.2,
        far: 6.0,
        samples: 24,
        proposal_samples: 32,
        spacing: Spacing::Disparity,
        ..Default::default()
    };
    let bg = [0.3, 0.6, 0.1];
    let mut wf = WgpuField::new(gpu, &field, AdamConfig::default()).unwrap();
    assert!(wf.fused_encoding(), "the test's shapes fuse on every adapter this crate opens");
    // The fused encoding's own path (the fused march, which includes it,
    // is `wgpu_fused_march.rs`'s).
    wf.set_fused_march(false);
    // Several chunks, the last one short.
    wf.render_chunk_samples = 300 * sampler.proposal_samples + 11;
    let fused = wf.render(&o, &d, &sampler, bg, None).unwrap();
    let t0 = std::time::Instant::now();
    assert_eq!(wf.render(&o, &d, &sampler, bg, None).unwrap(), fused, "the same render twice");
    let t_fused = t0.elapsed();
    let cpu = field.render_occupied(&o, &d, &sampler, bg, 64, None);
    let (g, c) = (flat(&fused), flat(&cpu));
    assert_close("fused render against the CPU", &g, &c, 2e-4, 1e-3 * scale(&c), seed);

    wf.set_fused_encoding(false);
    assert!(!wf.fused_encoding());
    let unfused = wf.render(&o, &d, &sampler, bg, None).unwrap();
    let t0 = std::time::Instant::now();
    wf.render(&o, &d, &sampler, bg, None).unwrap();
    eprintln!(
        "{} rays × ({} + {}) samples on {} (warm): fused {t_fused:?}, unfused {:?}",
        o.len(),
        sampler.proposal_samples,
        sampler.samples,
        wf.gpu.describe(),
        t0.elapsed()
    );
    let u = flat(&unfused);
    assert_close("fused render against the unfused one", &g, &u, 1e-6, 1e-3 * scale(&u), seed);
    eprintln!("fused render bit-identical to unfused: {}", g == u);

    // With a partial occupancy grid (the same coordinates on both paths, so
    // no border cases), fused again after unfused.
    let mut grid = OccupancyGrid::empty();
    for cell in 0..4096 {
        grid.set(cell, rand(seed, 50, cell as u64, 0.0, 1.0) < 0.7);
    }
    let unfused = flat(&wf.render(&o, &d, &sampler, bg, Some(&grid)).unwrap());
    wf.set_fused_encoding(true);
    let fused = flat(&wf.render(&o, &d, &sampler, bg, Some(&grid)).unwrap());
    assert_close(
        "fused render with an occupancy grid against the unfused one",
        &fused,
        &unfused,
        1e-6,
        1e-3 * scale(&unfused),
        seed,
    );
}
