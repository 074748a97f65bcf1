#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Rendering without training (`WgpuField::render`) against the CPU's
//! `Field::render` / `Field::render_occupied`, and the device's sampling
//! (spherical coordinates, occupancy flags) against `sphere::to_spherical`
//! and `occupancy::cell_of`.
//!
//! Tolerances: coordinates 2e-6 absolute (θ, φ from our own atan2 / asin
//! polynomials, about 2 ulp, against libm; u from a division); t and δ
//! exactly (copied from the host's bins). Rendered colour, depth and
//! opacity 2e-4 relative with a floor of 1e-3 of the largest value: the
//! coordinate differences move the trilinear weights of the finest levels
//! by about 2e-4 of a cell, and σ = exp(h) turns the density network's
//! absolute error into a relative one. With an occupancy grid the same
//! tolerance, except for rays with a sample within 1e-4 of a cell's border
//! (in cell units), where the two sides may put a sample in different
//! cells; those are counted and must be rare.

mod common;

use common::{assert_close, rand, scale};
use newton_field::reference::to_spherical;
use newton_field::GridConfig;
use newton_field::{reference::cell_of, reference::RES};
use newton_field::{reference::midpoints, SamplerConfig, Spacing};
use newton_field::{AdamConfig, Field, FieldConfig, OccupancyGrid};
use newton_field_wgpu::kernels::{occupancy_words, RenderSamples, SampleBuffers};
use newton_field_wgpu::WgpuField;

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

/// A field far from its near-zero initialisation.
fn field(seed: u64) -> Field<f32> {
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
    field
}

fn rays(seed: u64, b: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let (mut o, mut d) = (Vec::new(), Vec::new());
    for j in 0..b {
        let r = |k: u64, lo: f64, hi: f64| rand(seed, 1000 + k, j as u64, lo, hi);
        let v = [r(0, -1.0, 1.0), r(1, -1.0, 1.0), r(2, -1.0, 1.0)];
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-3);
        o.push([r(4, -0.3, 0.3), r(5, -0.3, 0.3), r(6, -0.3, 0.3)]);
        d.push(v.map(|x| x / len));
    }
    // Straight along the axes and through the θ seam too.
    o.extend([[0.0; 3], [0.0; 3], [0.0; 3], [0.1, 0.0, 0.0]]);
    d.extend([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, -1e-7]]);
    (o, d)
}

fn sampler() -> SamplerConfig {
    SamplerConfig { near: 0.2, far: 6.0, samples: 32, spacing: Spacing::Disparity, ..Default::default() }
}

/// A grid with about a third of the cells empty, in a pattern.
fn grid(seed: u64) -> OccupancyGrid {
    let mut g = OccupancyGrid::full();
    for c in 0..RES * RES * RES {
        if rand(seed, 9, c as u64, 0.0, 1.0) < 0.35 {
            g.set(c, false);
        }
    }
    g
}

/// Whether spherical coordinates lie within `eps` (cell units) of a cell
/// border of the occupancy grid.
fn near_border(c: [f32; 3], eps: f64) -> bool {
    c.iter().any(|&v| {
        let q = v as f64 * RES as f64;
        (q - q.round()).abs() < eps
    })
}

#[test]
fn wgpu_spherical_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_spherical_matches_cpu");
    let k = RenderSamples::new(&gpu).unwrap();
    let (o, d) = rays(seed, 2000);
    let b = o.len();
    let sampler = sampler();
    let n = sampler.samples;
    let (mut s_e, mut t_e) = (vec![0.0f32; n + 1], vec![0.0f32; n + 1]);
    sampler.bins(None, &mut s_e, &mut t_e);
    let (mut t, mut delta) = (vec![0.0f32; n], vec![0.0f32; n]);
    midpoints(&t_e, &mut t, &mut delta);
    let g = grid(seed);
    let bufs_in = (
        gpu.upload_f32("o", &o.concat()),
        gpu.upload_f32("d", &d.concat()),
        gpu.upload_f32("t", &t),
        gpu.upload_f32("delta", &delta),
        gpu.upload_u32("occ", &occupancy_words(&g)),
    );
    let out =
        (gpu.zeros("coords", 3 * b * n), gpu.zeros("t", b * n), gpu.zeros("delta", b * n), gpu.zeros("keep", b * n));
    let bufs = SampleBuffers {
        origins: &bufs_in.0,
        dirs: &bufs_in.1,
        t_bins: &bufs_in.2,
        delta_bins: &bufs_in.3,
        per_sample: false,
        occupancy: &bufs_in.4,
        coords: &out.0,
        t: &out.1,
        delta: &out.2,
        keep: &out.3,
    };
    // Two chunks, the second starting mid-way.
    let mut enc = gpu.encoder();
    let half = b / 2;
    k.record(&gpu, &mut enc, half, n, 0, true, &bufs).unwrap();
    gpu.submit(enc).unwrap();
    let first = (gpu.read_f32(&out.0, 3 * half * n).unwrap(), gpu.read_u32(&out.3, half * n).unwrap());
    let mut enc = gpu.encoder();
    k.record(&gpu, &mut enc, b - half, n, half, true, &bufs).unwrap();
    gpu.submit(enc).unwrap();
    let mut coords = first.0;
    coords.extend(gpu.read_f32(&out.0, 3 * (b - half) * n).unwrap());
    let mut keep = first.1;
    keep.extend(gpu.read_u32(&out.3, (b - half) * n).unwrap());
    let (tg, dg) = (gpu.read_f32(&out.1, (b - half) * n).unwrap(), gpu.read_f32(&out.2, (b - half) * n).unwrap());
    for j in 0..b - half {
        assert_eq!(&tg[j * n..(j + 1) * n], &t[..], "t of ray {j}");
        assert_eq!(&dg[j * n..(j + 1) * n], &delta[..], "delta of ray {j}");
    }
    let (mut worst, mut flips, mut near) = (0.0f64, 0, 0);
    for j in 0..b {
        for (i, &ti) in t.iter().enumerate() {
            let c = to_spherical([o[j][0] + d[j][0] * ti, o[j][1] + d[j][1] * ti, o[j][2] + d[j][2] * ti]);
            let s = j * n + i;
            let got = [coords[3 * s], coords[3 * s + 1], coords[3 * s + 2]];
            for a in 0..3 {
                let mut e = (got[a] as f64 - c[a] as f64).abs();
                if a == 0 {
                    // θ wraps.
                    e = e.min(1.0 - e);
                }
                worst = worst.max(e);
                assert!(e < 2e-6, "ray {j} sample {i} axis {a}: gpu {} cpu {}; seed {seed}", got[a], c[a]);
            }
            let want = g.get(cell_of(c)) as u32;
            if keep[s] != want {
                assert!(
                    near_border(c, 1e-4),
                    "ray {j} sample {i}: occupancy flag {} for cell {}; seed {seed}",
                    keep[s],
                    cell_of(c)
                );
                flips += 1;
            }
            near += near_border(c, 1e-4) as usize;
        }
    }
    eprintln!("spherical coordinates: worst absolute error {worst:.2e} over {} samples; {flips} occupancy flags differ ({near} samples near a border)", b * n);
}

#[test]
fn wgpu_render_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_render_matches_cpu");
    let field = field(seed);
    let (o, d) = rays(seed, 1500);
    let sampler = sampler();
    let bg = [0.2, 0.5, 0.9];
    let t0 = std::time::Instant::now();
    let cpu = field.render(&o, &d, &sampler, bg, 64);
    let cpu_time = t0.elapsed();
    let mut wf = WgpuField::new(gpu, &field, AdamConfig::default()).unwrap();
    // Several chunks, the last one short.
    wf.render_chunk_samples = 700 * sampler.samples + 5;
    let t0 = std::time::Instant::now();
    let got = wf.render(&o, &d, &sampler, bg, None).unwrap();
    eprintln!(
        "{} rays × {}: CPU {cpu_time:?}, wgpu ({}) {:?}",
        o.len(),
        sampler.samples,
        wf.gpu.describe(),
        t0.elapsed()
    );
    assert_eq!(got.rays.len(), cpu.len());
    assert_eq!((got.samples_total, got.samples_evaluated), (o.len() * sampler.samples, o.len() * sampler.samples));
    let flat = |r: &[newton_field::RayOutput<f32>]| -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        (r.iter().flat_map(|x| x.rgb).collect(), r.iter().map(|x| x.depth).collect(), r.iter().map(|x| x.acc).collect())
    };
    let (gc, gd, ga) = flat(&got.rays);
    let (cc, cd, ca) = flat(&cpu);
    assert_close("render colour", &gc, &cc, 2e-4, 1e-3 * scale(&cc), seed);
    assert_close("render depth", &gd, &cd, 2e-4, 1e-3 * scale(&cd), seed);
    assert_close("render opacity", &ga, &ca, 2e-4, 1e-3 * scale(&ca), seed);
    let (lo, hi) = ca.iter().fold((1.0f32, 0.0f32), |(lo, hi), &a| (lo.min(a), hi.max(a)));
    eprintln!("opacity from {lo} to {hi}");
    // Again in one chunk, and again with a full grid (nothing skipped): the same bits.
    wf.render_chunk_samples = 1 << 20;
    let t0 = std::time::Instant::now();
    let one = wf.render(&o, &d, &sampler, bg, None).unwrap();
    eprintln!("again in one chunk: {:?}", t0.elapsed());
    assert_eq!(one, got, "chunking changes nothing");
    assert_eq!(wf.render(&o, &d, &sampler, bg, Some(&OccupancyGrid::full())).unwrap(), got);
}

#[test]
fn wgpu_render_occupied_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_render_occupied_matches_cpu");
    let field = field(seed);
    let (o, d) = rays(seed, 1500);
    let sampler = sampler();
    let n = sampler.samples;
    let bg = [0.7, 0.1, 0.3];
    let g = grid(seed);
    let cpu = field.render_occupied(&o, &d, &sampler, bg, 64, Some(&g));
    assert!(cpu.samples_evaluated < cpu.samples_total);
    let mut wf = WgpuField::new(gpu, &field, AdamConfig::default()).unwrap();
    let got = wf.render(&o, &d, &sampler, bg, Some(&g)).unwrap();
    assert_eq!(got.samples_total, cpu.samples_total);
    // Rays with a sample near a cell border may differ.
    let (mut s_e, mut t_e) = (vec![0.0f32; n + 1], vec![0.0f32; n + 1]);
    sampler.bins(None, &mut s_e, &mut t_e);
    let (mut t, mut delta) = (vec![0.0f32; n], vec![0.0f32; n]);
    midpoints(&t_e, &mut t, &mut delta);
    let (mut gv, mut cv) = (Vec::new(), Vec::new());
    let mut excluded = 0;
    for j in 0..o.len() {
        let near = t.iter().any(|&ti| {
            near_border(to_spherical([o[j][0] + d[j][0] * ti, o[j][1] + d[j][1] * ti, o[j][2] + d[j][2] * ti]), 1e-4)
        });
        if near {
            excluded += 1;
            continue;
        }
        let (a, b) = (&got.rays[j], &cpu.rays[j]);
        gv.extend([a.rgb[0], a.rgb[1], a.rgb[2], a.depth, a.acc]);
        cv.extend([b.rgb[0], b.rgb[1], b.rgb[2], b.depth, b.acc]);
    }
    eprintln!(
        "{excluded} of {} rays have a sample near a cell border; {} of {} samples in occupied cells",
        o.len(),
        cpu.samples_evaluated,
        cpu.samples_total
    );
    assert!(excluded * 20 < o.len(), "too many rays near borders: {excluded}");
    assert_close("occupied render (colour, depth, opacity)", &gv, &cv, 2e-4, 1e-3 * scale(&cv), seed);
    let full = wf.render(&o, &d, &sampler, bg, None).unwrap();
    assert_ne!(full.rays, got.rays, "the grid skips something");
}
