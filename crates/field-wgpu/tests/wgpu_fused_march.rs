#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The fused ray march (`march.rs`) against the unfused GPU render
//! (`WgpuField::set_fused_march(false)`: sample placement, the fused
//! encoding + density network, the colour input, the colour network and
//! the compositing as separate kernels) and against the CPU's
//! `Field::render_occupied`, for a field without and with a proposal
//! network and one dense enough that rays become opaque (the march stops
//! early), with and without an occupancy grid, over several render chunks
//! (the last one short); and the render time of both paths.
//!
//! Tolerances: march against unfused 1e-6 relative with a floor of 1e-3
//! of the largest value (the same arithmetic in the same order; on
//! lavapipe the two are bit-identical, which is reported); against the
//! CPU 2e-4 relative with a floor of 1e-3 of the largest value (as
//! `wgpu_render.rs`: the device's spherical coordinates differ from the
//! CPU's by about 2 ulp). With an occupancy grid the CPU comparison uses
//! rays from the origin and a grid that depends on the cell's θ and φ
//! only, so whether a sample is kept depends on the ray's direction alone:
//! rays whose direction lies within 1e-4 of a cell border (in cell units)
//! may be kept on one side and not the other; they are left out, counted,
//! and must be rare (as `wgpu_render.rs`).

mod common;

use common::{assert_close, rand, scale};
use newton_field::reference::to_spherical;
use newton_field::reference::RES;
use newton_field::GridConfig;
use newton_field::{AdamConfig, Field, FieldConfig, OccupancyGrid, ProposalConfig, Rendered};
use newton_field::{SamplerConfig, Spacing};
use newton_field_wgpu::WgpuField;

fn config(proposal: bool) -> FieldConfig {
    FieldConfig {
        grid: GridConfig { levels: 8, features: 2, log2_table: 13, base_resolution: 4, top_resolution: 128 },
        density_width: 32,
        density_layers: 1,
        geo_features: 7,
        color_width: 32,
        color_layers: 2,
        proposal: proposal.then_some(ProposalConfig {
            grid: GridConfig { levels: 5, features: 2, log2_table: 12, base_resolution: 4, top_resolution: 64 },
            width: 16,
            layers: 1,
        }),
    }
}

/// A field far from its initialisation; `density_bias` is added to the
/// bias of the density network's σ output (σ = exp(h₀ - 1)).
fn field(seed: u64, proposal: bool, density_bias: f32) -> Field<f32> {
    let mut f: Field<f32> = Field::new(config(proposal), seed).unwrap();
    for (i, v) in f.table.iter_mut().enumerate() {
        *v = rand(seed, 1, i as u64, -0.5, 0.5);
    }
    for (i, v) in f.density.params.iter_mut().chain(f.color.params.iter_mut()).enumerate() {
        *v += rand(seed, 2, i as u64, -0.1, 0.1);
    }
    let layout = f.density.layout.clone();
    let last = layout.layers.len() - 1;
    let l = layout.layers[last];
    f.density.params[layout.offset(last) + l.inputs * l.outputs] += density_bias;
    if let Some(p) = f.proposal.as_mut() {
        for (i, v) in p.table.iter_mut().enumerate() {
            *v = rand(seed, 3, i as u64, -0.5, 0.5);
        }
        for (i, v) in p.mlp.params.iter_mut().enumerate() {
            *v += rand(seed, 4, i as u64, -0.1, 0.1);
        }
    }
    f
}

/// `b` rays with unit directions, from random origins near the centre or,
/// with `centred`, from the origin.
fn rays(seed: u64, b: usize, centred: bool) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    (0..b as u64)
        .map(|j| {
            let r = |k: u64, lo: f64, hi: f64| rand(seed, 1000 + k, j, lo, hi);
            let v = [r(0, -1.0, 1.0), r(1, -1.0, 1.0), r(2, -1.0, 1.0)];
            let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-3);
            let o = if centred { [0.0; 3] } else { [r(4, -0.3, 0.3), r(5, -0.3, 0.3), r(6, -0.3, 0.3)] };
            (o, v.map(|x| x / len))
        })
        .unzip()
}

/// About `empty` of the cells marked empty at random (`angular`: the same
/// for every u, so the mark depends on θ and φ only).
fn grid(seed: u64, empty: f64, angular: bool) -> OccupancyGrid {
    let mut g = OccupancyGrid::full();
    for c in 0..RES * RES * RES {
        let key = if angular { c % (RES * RES) } else { c };
        if (rand(seed, 60 + angular as u64, key as u64, 0.0, 1.0) as f64) < empty {
            g.set(c, false);
        }
    }
    g
}

fn flat(r: &Rendered<f32>) -> Vec<f32> {
    r.rays.iter().flat_map(|o| [o.rgb[0], o.rgb[1], o.rgb[2], o.depth, o.acc]).collect()
}

/// Whether the direction `d` from the origin lies within `eps` (cell
/// units) of an occupancy cell's border in θ or φ.
fn near_angular_border(d: [f32; 3], eps: f64) -> bool {
    let c = to_spherical(d);
    [c[0], c[1]].iter().any(|&v| {
        let q = v as f64 * RES as f64;
        (q - q.round()).abs() < eps
    })
}

/// The march, then the unfused render, of the same rays.
fn both(
    wf: &mut WgpuField,
    o: &[[f32; 3]],
    d: &[[f32; 3]],
    sampler: &SamplerConfig,
    bg: [f32; 3],
    occ: Option<&OccupancyGrid>,
) -> (Rendered<f32>, Rendered<f32>) {
    wf.set_fused_march(true);
    assert!(wf.fused_march());
    let march = wf.render(o, d, sampler, bg, occ).unwrap();
    wf.set_fused_march(false);
    assert!(!wf.fused_march());
    let unfused = wf.render(o, d, sampler, bg, occ).unwrap();
    wf.set_fused_march(true);
    (march, unfused)
}

fn check(name: &str, seed: u64, proposal: bool, density_bias: f32) {
    let gpu = common::gpu();
    let field = field(seed, proposal, density_bias);
    let sampler = SamplerConfig {
        near: 0.2,
        far: 6.0,
        samples: 24,
        proposal_samples: 32,
        spacing: Spacing::Disparity,
        ..Default::default()
    };
    let (n, m) = (sampler.samples, if proposal { sampler.proposal_samples } else { 0 });
    let bg = [0.3, 0.6, 0.1];
    let mut wf = WgpuField::new(gpu, &field, AdamConfig::default()).unwrap();
    assert!(wf.fused_march(), "the test's shapes fuse on every adapter this crate opens");
    // Several chunks, the last one short.
    wf.render_chunk_samples = 190 * n.max(m) + 7;
    let tight = |what: &str, a: &Rendered<f32>, b: &Rendered<f32>| {
        let (g, u) = (flat(a), flat(b));
        assert_close(&format!("{name}: march against unfused ({what})"), &g, &u, 1e-6, 1e-3 * scale(&u), seed);
        eprintln!("{name}: march bit-identical to unfused ({what}): {}", g == u);
        assert_eq!(a.samples_total, b.samples_total);
    };

    // Without a grid.
    let (o, d) = rays(seed, 700, false);
    let (march, unfused) = both(&mut wf, &o, &d, &sampler, bg, None);
    tight("no grid", &march, &unfused);
    let cpu = field.render_occupied(&o, &d, &sampler, bg, 64, None);
    let c = flat(&cpu);
    assert_close(&format!("{name}: march against the CPU (no grid)"), &flat(&march), &c, 2e-4, 1e-3 * scale(&c), seed);
    eprintln!("{name}: no grid: march evaluated {} of {} samples", march.samples_evaluated, march.samples_total);
    assert!(march.samples_evaluated <= march.samples_total);
    if density_bias > 0.0 {
        assert!(march.samples_evaluated < march.samples_total, "{name}: opaque rays stop early");
    }

    // A random grid, random rays: march against unfused.
    let g = grid(seed, 0.4, false);
    let (march, unfused) = both(&mut wf, &o, &d, &sampler, bg, Some(&g));
    tight("random grid", &march, &unfused);
    assert!(march.samples_evaluated < march.samples_total, "{name}: the grid skips samples");
    assert_ne!(flat(&march), flat(&both(&mut wf, &o, &d, &sampler, bg, None).0), "{name}: the grid changes the render");

    // An angular grid, rays from the origin: march against unfused and the CPU.
    let g = grid(seed, 0.4, true);
    let (o, d) = rays(seed ^ 0x9e37, 700, true);
    let (march, unfused) = both(&mut wf, &o, &d, &sampler, bg, Some(&g));
    tight("angular grid", &march, &unfused);
    let cpu = field.render_occupied(&o, &d, &sampler, bg, 64, Some(&g));
    let (mut gv, mut cv, mut excluded) = (Vec::new(), Vec::new(), 0);
    for ((dj, a), b) in d.iter().zip(&march.rays).zip(&cpu.rays) {
        if near_angular_border(*dj, 1e-4) {
            excluded += 1;
            continue;
        }
        gv.extend([a.rgb[0], a.rgb[1], a.rgb[2], a.depth, a.acc]);
        cv.extend([b.rgb[0], b.rgb[1], b.rgb[2], b.depth, b.acc]);
    }
    eprintln!(
        "{name}: angular grid: {excluded} of {} rays near a cell border; march evaluated {} samples, the CPU {}, of {}",
        o.len(),
        march.samples_evaluated,
        cpu.samples_evaluated,
        cpu.samples_total
    );
    assert!(excluded * 20 < o.len(), "too many rays near borders: {excluded}");
    assert_close(&format!("{name}: march against the CPU (angular grid)"), &gv, &cv, 2e-4, 1e-3 * scale(&cv), seed);
}

#[test]
fn wgpu_fused_march_matches_unfused_and_cpu() {
    let seed = common::seed("wgpu_fused_march_matches_unfused_and_cpu");
    check("no proposal", seed, false, 0.0);
}

#[test]
fn wgpu_fused_march_with_proposal_matches_unfused_and_cpu() {
    let seed = common::seed("wgpu_fused_march_with_proposal_matches_unfused_and_cpu");
    check("proposal", seed, true, 0.0);
}

#[test]
fn wgpu_fused_march_opaque_rays_match_unfused_and_cpu() {
    let seed = common::seed("wgpu_fused_march_opaque_rays_match_unfused_and_cpu");
    // σ about e^6 = 400: rays become opaque within a few samples.
    check("opaque", seed, false, 7.0);
}
