//! One test suite for every [`Backend`]: each check drives the backend
//! under test and the CPU reference ([`CpuBackend`]) through the same
//! calls and compares what they give, within a [`Tolerance`]. This crate
//! runs it for the CPU itself (exactly), `newton-field-wgpu` for its
//! backend (on lavapipe in CI); a new backend passes it before anything
//! else trains on it.
//!
//! The checks: training (losses, parameters, occupancy, step counts),
//! rendering (with and without the occupancy grid), snapshots (a rebuilt
//! field renders the same; deltas where the backend tracks changed rows),
//! hand-over (the optimiser's moments travel with [`Backend::download`]
//! and [`Backend::load`], both ways), edits between steps, and errors
//! (calls before a load, an optimiser of another field, training a
//! render-only field, mismatched rays).
//!
//! Test support, built with the `conformance` feature: a failed check
//! panics with what differed.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::adam::{Adam, AdamConfig};
use crate::backend::{Backend, CpuBackend};
use crate::encoding::GridConfig;
use crate::field::{Field, FieldConfig, PassConfig, Rays, Rendered};
use crate::loss::LossConfig;
use crate::occupancy::{OccupancyConfig, OccupancyTracker, RES};
use crate::sampler::{midpoints, SamplerConfig, Spacing};
use crate::snapshot::SnapshotBase;
use newton_rng::{uniform, Purpose};

/// How far a backend may be from the CPU reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    /// Losses, relative.
    pub loss: f64,
    /// Parameters after a few steps, absolute; where it is exceeded the
    /// difference must stay below 8 learning rates and touch fewer than
    /// 0.5% of a group (Adam's first steps move a parameter by ±lr
    /// whatever its gradient's size, so a near-zero gradient rounded to
    /// the other sign moves it the other way).
    pub params: f64,
    /// Rendered values, relative with a floor of 1e-3 of the largest;
    /// rays with a sample within 1e-4 of an occupancy cell's border are
    /// left out (the two sides may put it in different cells).
    pub render: f64,
}

impl Tolerance {
    /// Bit for bit (the reference against itself).
    pub const EXACT: Tolerance = Tolerance { loss: 0.0, params: 0.0, render: 0.0 };
    /// f32 kernels that sum in another order (a GPU): each step's
    /// difference, about 1e-7 relative, feeds the next.
    pub const DEVICE: Tolerance = Tolerance { loss: 1e-4, params: 2e-4, render: 2e-4 };

    fn exact(&self) -> bool {
        *self == Tolerance::EXACT
    }
}

const SEED: u64 = 0xc0f0_5eed;

/// The small field every check trains (no proposal network).
pub fn field_config() -> FieldConfig {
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

/// The pass every check trains and renders with: depth and distortion
/// losses, 24 samples in disparity.
pub fn pass() -> PassConfig {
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

fn adam_field_config() -> AdamConfig {
    AdamConfig { decay_steps: 20, ..AdamConfig::default() }
}

fn occupancy() -> OccupancyTracker {
    OccupancyTracker::new(OccupancyConfig { weight_threshold: 0.02, decay: 0.1 })
}

/// Random rays from near the origin, with targets (every fifth without depth).
fn rays(it: u64, b: usize) -> Rays<f32> {
    let mut rays = Rays::default();
    for j in 0..b {
        let r = |k: u64, lo: f64, hi: f64| {
            (lo + (hi - lo) * uniform(SEED, Purpose::Init, [1000 + 20 * it + k, j as u64, 7])) as f32
        };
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

/// A fresh field and optimiser.
fn fresh() -> (Field<f32>, Adam<f32>) {
    let field = Field::new(field_config(), SEED).unwrap();
    let adam = Adam::new(adam_field_config(), &field);
    (field, adam)
}

/// Steps `from..to` on `b`, with the occupancy tracker `o`; the losses.
fn train(b: &mut dyn Backend, o: &mut OccupancyTracker, from: u64, to: u64) -> Vec<crate::LossStats> {
    (from..to).map(|it| b.train_step(&rays(it, 256), &pass(), Some((SEED, it)), Some(o)).unwrap()).collect()
}

fn compare_losses(what: &str, got: &[crate::LossStats], want: &[crate::LossStats], tol: &Tolerance) {
    if tol.exact() {
        assert_eq!(got, want, "{what}: losses");
        return;
    }
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        for (name, a, b) in [
            ("total", g.total, w.total),
            ("rgb", g.rgb_mse, w.rgb_mse),
            ("depth", g.depth_l1, w.depth_l1),
            ("distortion", g.distortion, w.distortion),
        ] {
            assert!(rel(a, b) <= tol.loss, "{what}: step {k} {name} loss {a} against the reference's {b}");
        }
        assert_eq!((g.rays, g.depth_rays, g.samples), (w.rays, w.depth_rays, w.samples), "{what}: step {k} counts");
    }
}

fn compare_params(what: &str, got: &[f32], want: &[f32], tol: &Tolerance) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let lr = adam_field_config().lr;
    let mut apart = 0;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let d = (g as f64 - w as f64).abs();
        if d > tol.params {
            assert!(!tol.exact() && d < 8.0 * lr, "{what}[{i}]: {g} against the reference's {w}");
            apart += 1;
        }
    }
    assert!(apart * 200 <= want.len(), "{what}: {apart} of {} parameters apart", want.len());
}

fn compare_fields(what: &str, got: &Field<f32>, want: &Field<f32>, tol: &Tolerance) {
    if tol.exact() {
        assert_eq!(got, want, "{what}: parameters");
        return;
    }
    compare_params(&format!("{what}: table"), &got.table, &want.table, tol);
    compare_params(&format!("{what}: density network"), &got.density.params, &want.density.params, tol);
    compare_params(&format!("{what}: colour network"), &got.color.params, &want.color.params, tol);
}

/// Whether a sample of the ray lies within 1e-4 (cell units) of an
/// occupancy cell's border.
fn near_border(o: &[f32; 3], d: &[f32; 3], sampler: &SamplerConfig) -> bool {
    let n = sampler.samples;
    let (mut s_e, mut t_e) = (vec![0.0f32; n + 1], vec![0.0f32; n + 1]);
    sampler.bins(None, &mut s_e, &mut t_e);
    let (mut t, mut delta) = (vec![0.0f32; n], vec![0.0f32; n]);
    midpoints(&t_e, &mut t, &mut delta);
    t.iter().any(|&ti| {
        let c = crate::sphere::to_spherical([o[0] + d[0] * ti, o[1] + d[1] * ti, o[2] + d[2] * ti]);
        c.iter().any(|&v| {
            let q = v as f64 * RES as f64;
            (q - q.round()).abs() < 1e-4
        })
    })
}

fn compare_renders(what: &str, batch: &Rays<f32>, got: &Rendered<f32>, want: &Rendered<f32>, tol: &Tolerance) {
    if tol.exact() {
        assert_eq!(got, want, "{what}");
        return;
    }
    assert_eq!(got.samples_total, want.samples_total, "{what}: samples");
    assert_eq!(got.rays.len(), want.rays.len(), "{what}: rays");
    let (mut g, mut w, mut excluded) = (Vec::new(), Vec::new(), 0);
    for j in 0..batch.len() {
        if near_border(&batch.origins[j], &batch.dirs[j], &pass().sampler) {
            excluded += 1;
            continue;
        }
        let (a, b) = (&got.rays[j], &want.rays[j]);
        g.extend([a.rgb[0], a.rgb[1], a.rgb[2], a.depth, a.acc]);
        w.extend([b.rgb[0], b.rgb[1], b.rgb[2], b.depth, b.acc]);
    }
    assert!(excluded * 20 < batch.len(), "{what}: {excluded} rays near cell borders");
    let floor = 1e-3 * w.iter().fold(0.0f64, |m, &x| m.max(x.abs() as f64));
    for (i, (&a, &b)) in g.iter().zip(&w).enumerate() {
        let e = (a as f64 - b as f64).abs() / (a.abs().max(b.abs()) as f64).max(floor).max(1e-30);
        assert!(e <= tol.render, "{what}: value {i}: {a} against the reference's {b} (relative {e:e})");
    }
}

/// The backend under test and the reference, both trained `steps` steps
/// from the same fresh field, with their occupancy trackers.
fn trained<B: Backend>(make: &dyn Fn() -> B, steps: u64) -> (B, CpuBackend, OccupancyTracker, OccupancyTracker) {
    let (field, adam) = fresh();
    let mut b = make();
    b.load(field.clone(), Some(adam.clone())).unwrap();
    let mut r = CpuBackend::with(field, Some(adam)).unwrap();
    let (mut ob, mut or) = (occupancy(), occupancy());
    train(&mut b, &mut ob, 0, steps);
    train(&mut r, &mut or, 0, steps);
    (b, r, ob, or)
}

/// Four steps: the same losses, parameters and occupancy grid as the
/// reference; [`Backend::field`] and [`Backend::download`] agree.
pub fn training<B: Backend>(make: &dyn Fn() -> B, tol: &Tolerance) {
    let (field, adam) = fresh();
    let mut b = make();
    b.load(field.clone(), Some(adam.clone())).unwrap();
    let mut r = CpuBackend::with(field, Some(adam)).unwrap();
    let (mut ob, mut or) = (occupancy(), occupancy());
    let (lb, lr) = (train(&mut b, &mut ob, 0, 4), train(&mut r, &mut or, 0, 4));
    compare_losses("training", &lb, &lr, tol);
    compare_fields("after 4 steps", b.field().unwrap(), r.field().unwrap(), tol);
    assert_eq!(ob.grid(), or.grid(), "occupancy grids after 4 steps");
    assert!(ob.grid().occupied() < ob.grid().to_bytes().len() * 8, "the tracker marked no cell empty");
    let (f, a) = b.download().unwrap();
    assert_eq!(&f, b.field().unwrap(), "download and field disagree");
    assert_eq!(a.map(|a| a.step), Some(4), "the downloaded optimiser's step count");
}

/// The trained field rendered with its occupancy grid and without, and a
/// field loaded to render only.
pub fn rendering<B: Backend>(make: &dyn Fn() -> B, tol: &Tolerance) {
    let (mut b, mut r, ob, _) = trained(make, 4);
    let batch = rays(9, 400);
    let bg = [0.1, 0.2, 0.3];
    for (what, grid) in [("render with the occupancy grid", Some(ob.grid())), ("render without a grid", None)] {
        let got = b.render(&batch.origins, &batch.dirs, &pass(), bg, grid).unwrap();
        let want = r.render(&batch.origins, &batch.dirs, &pass(), bg, grid).unwrap();
        compare_renders(what, &batch, &got, &want, tol);
    }
    // Each ray renders alone, so a view rendered in tiles (the renderer
    // stage's bounded working memory) is the whole view bit for bit.
    let whole = b.render(&batch.origins, &batch.dirs, &pass(), bg, Some(ob.grid())).unwrap();
    let mut parts = Vec::new();
    for (o, d) in batch.origins.chunks(150).zip(batch.dirs.chunks(150)) {
        parts.extend(b.render(o, d, &pass(), bg, Some(ob.grid())).unwrap().rays);
    }
    assert_eq!(parts, whole.rays, "rays rendered in parts are the batch rendered whole");
    let (field, _) = fresh();
    let mut only = make();
    only.load(field.clone(), None).unwrap();
    let got = only.render(&batch.origins, &batch.dirs, &pass(), bg, None).unwrap();
    let want = CpuBackend::with(field, None).unwrap().render(&batch.origins, &batch.dirs, &pass(), bg, None).unwrap();
    compare_renders("render of a render-only field", &batch, &got, &want, tol);
}

/// A snapshot of the trained field rebuilds it exactly, and the rebuilt
/// field, loaded into a fresh backend, renders bit for bit as the trained
/// one; where the backend knows the changed rows, a delta over an earlier
/// snapshot rebuilds it too.
pub fn snapshots<B: Backend>(make: &dyn Fn() -> B, _tol: &Tolerance) {
    let (mut b, _, mut ob, _) = trained(make, 2);
    let earlier = b.field().unwrap().clone();
    b.forget_changed_rows();
    train(&mut b, &mut ob, 2, 4);
    let now = b.field().unwrap().clone();
    let bytes = now.snapshot(SEED, SnapshotBase::Initial);
    let rebuilt = Field::from_snapshot(&bytes, None).unwrap();
    assert_eq!(rebuilt, now, "a full snapshot rebuilds the parameters");
    if let Some(changed) = b.changed_rows() {
        let delta = now.snapshot(SEED, SnapshotBase::Since { iteration: 2, changed });
        assert!(delta.len() < bytes.len(), "a delta of 2 steps is smaller than the full snapshot");
        assert_eq!(Field::from_snapshot(&delta, Some(&earlier)).unwrap(), now, "a delta rebuilds the parameters");
    }
    let mut other = make();
    other.load(rebuilt, None).unwrap();
    let batch = rays(11, 200);
    let got = other.render(&batch.origins, &batch.dirs, &pass(), [0.0; 3], Some(ob.grid())).unwrap();
    let want = b.render(&batch.origins, &batch.dirs, &pass(), [0.0; 3], Some(ob.grid())).unwrap();
    assert_eq!(got, want, "the rebuilt field renders as the trained one");
}

/// Training goes on across backends: two steps here and two on the CPU,
/// and two on the CPU and two here, both match four on the CPU (the
/// moments travel with the optimiser); the downloaded moments match the
/// reference's.
pub fn hand_over<B: Backend>(make: &dyn Fn() -> B, tol: &Tolerance) {
    let (b, r, mut ob, mut or) = trained(make, 2);
    let (fb, ab) = b.download().unwrap();
    let (_, ar) = r.download().unwrap();
    let (ab, ar) = (ab.unwrap(), ar.unwrap());
    assert_eq!(ab.step, 2, "the downloaded optimiser's step count");
    let (sb, sr) = (ab.state(), ar.state());
    assert_eq!(sb.row_steps, sr.row_steps, "row step counts");
    if tol.exact() {
        assert_eq!(ab, ar, "the downloaded optimiser");
    } else {
        for (what, g, w) in [
            ("table m", sb.table_m, sr.table_m),
            ("table v", sb.table_v, sr.table_v),
            ("density m", sb.density_m, sr.density_m),
            ("density v", sb.density_v, sr.density_v),
            ("colour m", sb.color_m, sr.color_m),
            ("colour v", sb.color_v, sr.color_v),
        ] {
            let floor = 1e-2 * w.iter().fold(0.0f64, |m, &x| m.max(x.abs() as f64));
            for (i, (&x, &y)) in g.iter().zip(w).enumerate() {
                let e = (x as f64 - y as f64).abs() / (x.abs().max(y.abs()) as f64).max(floor).max(1e-30);
                assert!(e < 1e-2, "moments {what}[{i}]: {x} against the reference's {y}");
            }
        }
    }
    // Here, then the CPU.
    let mut cpu = CpuBackend::with(fb, Some(ab)).unwrap();
    train(&mut cpu, &mut ob, 2, 4);
    // The CPU, then here.
    let (fr, ar) = r.download().unwrap();
    let mut here = make();
    here.load(fr, ar).unwrap();
    let mut oh = or.clone();
    let lh = train(&mut here, &mut oh, 2, 4);
    let mut reference = r;
    let lr = train(&mut reference, &mut or, 2, 4);
    compare_losses("continued here after 2 CPU steps", &lh, &lr, tol);
    let want = reference.field().unwrap();
    compare_fields("2 steps here, 2 on the CPU", cpu.field().unwrap(), want, tol);
    compare_fields("2 steps on the CPU, 2 here", here.field().unwrap(), want, tol);
}

/// Parameters changed between steps ([`Backend::edit`]) are what the next
/// step and render use.
pub fn edits<B: Backend>(make: &dyn Fn() -> B, tol: &Tolerance) {
    let (mut b, mut r, mut ob, mut or) = trained(make, 2);
    for backend in [&mut b as &mut dyn Backend, &mut r] {
        let f = backend.edit().unwrap();
        f.table[7] += 0.25;
        f.color.params[3] -= 0.1;
    }
    assert_eq!(b.field().unwrap().color.params[3], r.field().unwrap().color.params[3], "the edit reads back");
    let batch = rays(5, 300);
    let got = b.render(&batch.origins, &batch.dirs, &pass(), [0.0; 3], None).unwrap();
    let want = r.render(&batch.origins, &batch.dirs, &pass(), [0.0; 3], None).unwrap();
    compare_renders("render after an edit", &batch, &got, &want, tol);
    let (lb, lr) = (train(&mut b, &mut ob, 2, 3), train(&mut r, &mut or, 2, 3));
    compare_losses("a step after an edit", &lb, &lr, tol);
    compare_fields("a step after an edit", b.field().unwrap(), r.field().unwrap(), tol);
}

/// What a backend refuses, with an error, and without holding anything
/// it was refused.
pub fn errors<B: Backend>(make: &dyn Fn() -> B, _tol: &Tolerance) {
    let batch = rays(1, 16);
    let p = pass();
    let mut b = make();
    assert!(b.field().is_err(), "field() before a load");
    assert!(b.download().is_err(), "download() before a load");
    assert!(b.train_step(&batch, &p, None, None).is_err(), "a step before a load");
    assert!(b.render(&batch.origins, &batch.dirs, &p, [0.0; 3], None).is_err(), "a render before a load");

    let (field, _) = fresh();
    let mut other = field_config();
    other.grid.log2_table = 11;
    let foreign = Adam::new(adam_field_config(), &Field::new(other, SEED).unwrap());
    let e = b.load(field.clone(), Some(foreign)).unwrap_err().to_string();
    assert!(e.contains("optimiser"), "an optimiser of another field: {e}");
    assert!(b.field().is_err(), "a refused load leaves nothing loaded");

    b.load(field, None).unwrap();
    let e = b.train_step(&batch, &p, None, None).unwrap_err().to_string();
    assert!(e.contains("optimiser"), "training a render-only field: {e}");
    let e = b.render(&batch.origins, &batch.dirs[..5], &p, [0.0; 3], None).unwrap_err().to_string();
    assert!(e.contains("16") && e.contains('5'), "mismatched origins and directions: {e}");

    let (field, adam) = fresh();
    b.load(field, Some(adam)).unwrap();
    let mut short = batch.clone();
    short.rgb.truncate(3);
    assert!(b.train_step(&short, &p, None, None).is_err(), "rays with 3 colours for 16 rays");
    let none = Rays::default();
    assert!(b.train_step(&none, &p, None, None).is_err(), "an empty batch");
    b.train_step(&batch, &p, None, None).unwrap();
}

/// Every check, in order.
pub fn run_all<B: Backend>(make: &dyn Fn() -> B, tol: &Tolerance) {
    errors(make, tol);
    training(make, tol);
    rendering(make, tol);
    snapshots(make, tol);
    hand_over(make, tol);
    edits(make, tol);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference against itself, bit for bit: the suite's own check
    /// (and the CPU backend's).
    #[test]
    fn cpu_backend_conforms_exactly() {
        run_all(&CpuBackend::new, &Tolerance::EXACT);
    }
}
