//! The hash encoding kernels against `crates/field/src/encoding.rs`.
//!
//! Tolerances (relative, floor 1e-3, i.e. absolute below 1e-3): forward
//! 1e-5, backward 1e-4 — the corner indices and the summation order are
//! the CPU's, so the only differences are fused versus separate
//! multiply-adds (a few ulps per term). The touched rows must match
//! exactly, and two GPU runs must give the same bits. The fast backward
//! (atomics, any order): 1e-5 relative to the largest gradient value (the
//! reordered sums' rounding, relative to the largest partial sum), the
//! touched rows exactly.

mod common;

use common::{assert_close, rand, rand_vec, scale};
use newton_field::{reference::Touched, GridConfig, GridLayout};
use newton_field_wgpu::kernels::{Encoding, GpuGrid, SortScratch};

fn configs() -> Vec<GridConfig> {
    vec![
        // Two dense levels and two hashed ones.
        GridConfig { levels: 4, features: 2, log2_table: 10, base_resolution: 4, top_resolution: 32 },
        // Wider rows, more levels, a larger table (3-4 radix passes).
        GridConfig { levels: 6, features: 4, log2_table: 14, base_resolution: 3, top_resolution: 200 },
        GridConfig { levels: 3, features: 1, log2_table: 8, base_resolution: 2, top_resolution: 40 },
        // The paper's table size and resolutions (5 radix passes on the hashed level).
        GridConfig { levels: 2, features: 2, log2_table: 19, base_resolution: 16, top_resolution: 2048 },
    ]
}

/// Random coordinates in [0, 1]^3, with some on the edges and corners of
/// the grid (θ = 0 and just below 1, φ and u at 0 and 1).
fn coords(seed: u64, n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let i = i as u64;
            let mut c = [
                rand(seed, 10, 3 * i, 0.0, 1.0),
                rand(seed, 10, 3 * i + 1, 0.0, 1.0),
                rand(seed, 10, 3 * i + 2, 0.0, 1.0),
            ];
            match i % 13 {
                0 => c[0] = 0.0,
                1 => c[0] = 1.0 - f32::EPSILON,
                2 => c[1] = 1.0,
                3 => c[2] = 0.0,
                4 => c = [0.25, 0.5, 0.75],
                5 => c[2] = 1.0,
                _ => {}
            }
            c
        })
        .collect()
}

#[test]
fn wgpu_encoding_forward_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_encoding_forward_matches_cpu");
    let kernels = Encoding::new(&gpu).unwrap();
    for (ci, cfg) in configs().into_iter().enumerate() {
        let layout = GridLayout::new(&cfg).unwrap();
        let n = 3000 + ci * 517;
        let table = rand_vec(seed, 20 + ci as u64, layout.param_count(), -1.0, 1.0);
        let xs = coords(seed ^ ci as u64, n);
        let mut want = vec![0.0f32; n * layout.output_dim()];
        layout.encode_batch(&table, &xs, &mut want);

        let grid = GpuGrid::new(&gpu, &layout).unwrap();
        let t = gpu.upload_f32("table", &table);
        let c = gpu.upload_f32("coords", &xs.concat());
        let out = gpu.zeros("enc", want.len());
        let mut enc = gpu.encoder();
        kernels.record_forward(&gpu, &mut enc, &grid, &t, &c, &out, n).unwrap();
        gpu.submit(enc).unwrap();
        let t0 = std::time::Instant::now();
        let got = gpu.read_f32(&out, want.len()).unwrap();
        eprintln!("config {ci}: {n} samples, {} levels: {:?}", cfg.levels, t0.elapsed());
        assert_close(&format!("encoding forward, config {ci}"), &got, &want, 1e-5, 1e-3, seed);
    }
}

/// The CPU's table gradient and touched rows (one flag per row), level by
/// level into a zeroed gradient.
fn cpu_backward(layout: &GridLayout, xs: &[[f32; 3]], d_enc: &[f32]) -> (Vec<f32>, Vec<u32>) {
    let (f, e) = (layout.config.features, layout.output_dim());
    let mut grad = vec![0.0f32; layout.param_count()];
    let mut touched = vec![0u32; layout.total_rows];
    for (l, level) in layout.levels.iter().enumerate() {
        let mut t = Touched::new(level.rows);
        layout.backward_level_batch(
            l,
            xs,
            d_enc,
            e,
            &mut grad[level.offset * f..(level.offset + level.rows) * f],
            &mut t,
        );
        t.for_each_row(|r| touched[level.offset + r] = 1);
    }
    (grad, touched)
}

#[test]
fn wgpu_encoding_backward_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_encoding_backward_matches_cpu");
    let kernels = Encoding::new(&gpu).unwrap();
    let mut scratch = SortScratch::new(&gpu, 1, 1);
    for (ci, cfg) in configs().into_iter().enumerate() {
        let layout = GridLayout::new(&cfg).unwrap();
        let f = cfg.features;
        let e = layout.output_dim();
        let n = 2500 + ci * 911;
        let xs = coords(seed ^ (ci as u64 + 100), n);
        let d_enc = rand_vec(seed, 30 + ci as u64, n * e, -1.0, 1.0);
        let (want, want_touched) = cpu_backward(&layout, &xs, &d_enc);

        let grid = GpuGrid::new(&gpu, &layout).unwrap();
        let c = gpu.upload_f32("coords", &xs.concat());
        let d = gpu.upload_f32("d_enc", &d_enc);
        let mut runs = Vec::new();
        for _ in 0..2 {
            let grad = gpu.zeros("grad", layout.param_count());
            let touched = gpu.zeros("touched", layout.total_rows);
            let t0 = std::time::Instant::now();
            let mut enc = gpu.encoder();
            kernels.record_backward(&gpu, &mut enc, &grid, &c, &d, n, &grad, &touched, &mut scratch).unwrap();
            gpu.submit(enc).unwrap();
            let g = gpu.read_f32(&grad, layout.param_count()).unwrap();
            eprintln!("config {ci}: backward of {n} samples: {:?}", t0.elapsed());
            runs.push((g, gpu.read_u32(&touched, layout.total_rows).unwrap()));
        }
        let (got, got_touched) = &runs[0];
        assert_eq!(got_touched, &want_touched, "touched rows differ, config {ci}; seed {seed}");
        assert_close(&format!("encoding backward, config {ci}"), got, &want, 1e-4, 1e-3, seed);
        assert!(
            runs[0].0.iter().zip(&runs[1].0).all(|(a, b)| a.to_bits() == b.to_bits()),
            "two runs differ; seed {seed}"
        );
        // Untouched rows have exactly zero gradient.
        for (r, &t) in got_touched.iter().enumerate() {
            if t == 0 {
                assert!(got[r * f..(r + 1) * f].iter().all(|&v| v == 0.0));
            }
        }
    }
}

/// The fast backward (`Encoding::deterministic = false`: atomics, no sort)
/// against the CPU, with both paths' times (on lavapipe, Mesa's CPU
/// driver, these say little about a GPU).
#[test]
fn wgpu_encoding_backward_atomic_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_encoding_backward_atomic_matches_cpu");
    let mut kernels = Encoding::new(&gpu).unwrap();
    let mut scratch = SortScratch::new(&gpu, 1, 1);
    for (ci, cfg) in configs().into_iter().enumerate() {
        let layout = GridLayout::new(&cfg).unwrap();
        let n = 20000 + ci * 911;
        let xs = coords(seed ^ (ci as u64 + 200), n);
        let d_enc = rand_vec(seed, 40 + ci as u64, n * layout.output_dim(), -1.0, 1.0);
        let (want, want_touched) = cpu_backward(&layout, &xs, &d_enc);
        let grid = GpuGrid::new(&gpu, &layout).unwrap();
        let c = gpu.upload_f32("coords", &xs.concat());
        let d = gpu.upload_f32("d_enc", &d_enc);
        let mut times = [std::time::Duration::ZERO; 2];
        let mut got = (Vec::new(), Vec::new());
        for (i, deterministic) in [true, false].into_iter().enumerate() {
            kernels.deterministic = deterministic;
            // A warm-up, then the timed run.
            for _ in 0..2 {
                let grad = gpu.zeros("grad", layout.param_count());
                let touched = gpu.zeros("touched", layout.total_rows);
                gpu.wait().unwrap();
                let t0 = std::time::Instant::now();
                let mut enc = gpu.encoder();
                kernels.record_backward(&gpu, &mut enc, &grid, &c, &d, n, &grad, &touched, &mut scratch).unwrap();
                gpu.submit(enc).unwrap();
                gpu.wait().unwrap();
                times[i] = t0.elapsed();
                got = (
                    gpu.read_f32(&grad, layout.param_count()).unwrap(),
                    gpu.read_u32(&touched, layout.total_rows).unwrap(),
                );
            }
        }
        let (got, got_touched) = got;
        eprintln!(
            "config {ci}: backward of {n} samples: sorted {:?}, atomic {:?} ({:.2}×; lavapipe, not a GPU)",
            times[0],
            times[1],
            times[0].as_secs_f64() / times[1].as_secs_f64()
        );
        assert_eq!(got_touched, want_touched, "touched rows differ, config {ci}; seed {seed}");
        assert_close(&format!("atomic encoding backward, config {ci}"), &got, &want, 1e-5, scale(&want), seed);
    }
}
