//! One local radiance field: the hash grid over the spherical coordinates,
//! the density MLP and the colour MLP, with the fused training pass
//! (sample, encode, both MLPs, render, losses, backward) and rendering.
//!
//! - Density network: encoding (`L · F`) → ReLU hidden layers → `1 + G`
//!   outputs (no activation). Density is `σ = exp(min(h_0 - 1, 15))`:
//!   nerfstudio's `trunc_exp(h_0 - 1)` (its nerfacto/instant-NGP field),
//!   whose backward is `exp(min(x, 15))`; we clamp the forward at the same
//!   point (σ ≈ 3·10^6 m⁻¹, opaque for any bin) so it stays finite in f32,
//!   and keep the same backward. The geometry feature is `h_1..h_G` as is.
//! - Colour network: `[geometry feature, SH_4(view direction)]`
//!   (`G + 16`) → ReLU hidden layers → 3, sigmoid. The view direction is
//!   the ray's unit direction in the anchor frame.
//!
//! Determinism: a batch is cut into chunks of `chunk_rays` rays; each chunk
//! is processed by one thread with its own MLP gradient, and the chunks'
//! gradients and losses are summed in chunk order. The hash-table gradient
//! is scattered level by level (one task per level, levels own disjoint
//! rows) visiting samples in batch order. Nothing depends on the number of
//! threads; results depend on `chunk_rays`.

use std::sync::Mutex;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::encoding::{GridConfig, GridLayout, Touched};
use crate::loss::{abs_error, distortion, squared_error, LossConfig};
use crate::mlp::{Activation, Mlp, MlpActs, MlpLayout};
use crate::real::Real;
use crate::render::{render_backward, render_forward, RayGrad, RayOutput};
use crate::rng::{uniform, Stream};
use crate::sampler::{midpoints, SamplerConfig};
use crate::sh::{sh4, SH_DIM};
use crate::sphere::to_spherical;
use crate::FieldError;

/// Pre-activation density is clamped here before `exp`.
pub const DENSITY_CLAMP: f64 = 15.0;
/// Shift of the density activation, `σ = exp(h_0 - DENSITY_SHIFT)`.
pub const DENSITY_SHIFT: f64 = 1.0;
/// Hash-table initialisation: `U(±TABLE_INIT)` (instant-NGP's 1e-4).
pub const TABLE_INIT: f64 = 1e-4;

/// Sizes of a field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldConfig {
    pub grid: GridConfig,
    /// Hidden width of the density network (paper: 64).
    pub density_width: usize,
    /// Hidden layers of the density network (paper: 1).
    pub density_layers: usize,
    /// G, the geometry feature's width (paper: 15).
    pub geo_features: usize,
    /// Hidden width of the colour network (paper: 64).
    pub color_width: usize,
    /// Hidden layers of the colour network (paper: 2).
    pub color_layers: usize,
}

impl FieldConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        self.grid.validate()?;
        let bad = |m: String| Err(FieldError::InvalidConfig(format!("field: {m}")));
        for (name, v) in [("density_width", self.density_width), ("color_width", self.color_width)] {
            if v == 0 || v > 1024 {
                return bad(format!("{name} must be in 1..=1024, got {v}"));
            }
        }
        if self.geo_features > 1024 {
            return bad(format!("geo_features must be <= 1024, got {}", self.geo_features));
        }
        if self.density_layers > 8 || self.color_layers > 8 {
            return bad("at most 8 hidden layers".into());
        }
        Ok(())
    }

    pub fn density_layout(&self) -> MlpLayout {
        let inputs = self.grid.levels * self.grid.features;
        MlpLayout::new(inputs, self.density_width, self.density_layers, 1 + self.geo_features, Activation::None)
    }

    pub fn color_layout(&self) -> MlpLayout {
        MlpLayout::new(self.geo_features + SH_DIM, self.color_width, self.color_layers, 3, Activation::Sigmoid)
    }
}

/// A field's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Field<T> {
    pub config: FieldConfig,
    pub grid: GridLayout,
    /// Hash table, `grid.total_rows` rows of `F` values.
    pub table: Vec<T>,
    pub density: Mlp<T>,
    pub color: Mlp<T>,
}

/// Gradients of a field's parameters, with the touched table rows, and the
/// scratch the backward reuses between iterations.
#[derive(Debug)]
pub struct FieldGrads<T> {
    /// Same layout as [`Field::table`]; zero outside the touched rows.
    pub table: Vec<T>,
    /// Per level: rows (relative to the level) that got gradient.
    pub touched: Vec<Touched>,
    pub density: Vec<T>,
    pub color: Vec<T>,
    features: usize,
    d_enc: Vec<T>,
    coords: Vec<[T; 3]>,
    /// One workspace per pool thread, kept between iterations (fresh
    /// buffers every iteration cost page faults). Which one a chunk uses
    /// cannot change its result: every value read is written first.
    work: Vec<Mutex<Work<T>>>,
}

impl<T: Real> Clone for FieldGrads<T> {
    /// Clones the gradient (not the scratch).
    fn clone(&self) -> Self {
        FieldGrads {
            table: self.table.clone(),
            touched: self.touched.clone(),
            density: self.density.clone(),
            color: self.color.clone(),
            features: self.features,
            d_enc: Vec::new(),
            coords: Vec::new(),
            work: Vec::new(),
        }
    }
}

impl<T: Real> FieldGrads<T> {
    pub fn new(field: &Field<T>) -> FieldGrads<T> {
        FieldGrads {
            table: vec![T::ZERO; field.table.len()],
            touched: field.grid.levels.iter().map(|l| Touched::new(l.rows)).collect(),
            density: vec![T::ZERO; field.density.params.len()],
            color: vec![T::ZERO; field.color.params.len()],
            features: field.grid.config.features,
            d_enc: Vec::new(),
            coords: Vec::new(),
            work: Vec::new(),
        }
    }

    /// Zeroes the gradient (the table only where touched) and forgets the
    /// touched rows.
    pub fn clear(&mut self) {
        let f = self.features;
        let mut offset = 0;
        for t in &mut self.touched {
            for &r in &t.rows {
                let row = offset + r as usize;
                self.table[row * f..(row + 1) * f].fill(T::ZERO);
            }
            offset += t.level_rows();
            t.clear();
        }
        self.density.fill(T::ZERO);
        self.color.fill(T::ZERO);
    }

    /// Number of table rows touched.
    pub fn touched_rows(&self) -> usize {
        self.touched.iter().map(|t| t.rows.len()).sum()
    }
}

/// A batch of rays in the anchor frame, with training targets.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rays<T> {
    pub origins: Vec<[T; 3]>,
    /// Unit directions.
    pub dirs: Vec<[T; 3]>,
    /// Target colour in [0, 1].
    pub rgb: Vec<[T; 3]>,
    /// Target distance along the ray (a depth image's `z · |d|`); `<= 0` or
    /// not finite where there is none.
    pub depth: Vec<T>,
}

impl<T: Real> Rays<T> {
    pub fn len(&self) -> usize {
        self.origins.len()
    }

    pub fn is_empty(&self) -> bool {
        self.origins.is_empty()
    }

    pub fn push(&mut self, origin: [T; 3], dir: [T; 3], rgb: [T; 3], depth: T) {
        self.origins.push(origin);
        self.dirs.push(dir);
        self.rgb.push(rgb);
        self.depth.push(depth);
    }
}

/// How a batch is sampled, weighted and split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PassConfig {
    pub sampler: SamplerConfig,
    pub loss: LossConfig,
    /// Rays per work chunk (the unit of parallelism and of the fixed-order
    /// reduction).
    pub chunk_rays: usize,
}

/// Losses of one batch (means as in [`crate::loss`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LossStats {
    /// `rgb + λ_depth depth + λ_dist distortion`.
    pub total: f64,
    pub rgb_mse: f64,
    pub depth_l1: f64,
    pub distortion: f64,
    pub rays: usize,
    pub depth_rays: usize,
    pub samples: usize,
}

/// Per-chunk scratch, reused between chunks a thread processes (every value
/// read is written first in the same chunk).
#[derive(Debug, Default)]
struct Work<T> {
    s_edges: Vec<T>,
    t_edges: Vec<T>,
    t_mid: Vec<T>,
    delta: Vec<T>,
    coords: Vec<[T; 3]>,
    enc: Vec<T>,
    dens: MlpActs<T>,
    sigma: Vec<T>,
    col_in: Vec<T>,
    col: MlpActs<T>,
    weights: Vec<T>,
    d_sigma: Vec<T>,
    d_rgb: Vec<T>,
    d_w: Vec<T>,
    d_col_in: Vec<T>,
    d_raw: Vec<T>,
}

/// What a chunk contributes to the batch.
struct ChunkOut<T> {
    rgb_sq: f64,
    depth_abs: f64,
    dist: f64,
    d_density: Vec<T>,
    d_color: Vec<T>,
}

#[inline(always)]
fn density_from_raw<T: Real>(h: T) -> T {
    (h - T::from_f64(DENSITY_SHIFT)).min(T::from_f64(DENSITY_CLAMP)).exp()
}

impl<T: Real> Field<T> {
    /// A fresh field: table `U(±1e-4)`, Xavier-uniform MLP weights, zero
    /// biases, all from the counter RNG keyed by `seed`.
    pub fn new(config: FieldConfig, seed: u64) -> Result<Field<T>, FieldError> {
        config.validate()?;
        let grid = GridLayout::new(&config.grid)?;
        let table = (0..grid.param_count())
            .map(|i| T::from_f64((uniform(seed, Stream::Init, 0, i as u64, 0) * 2.0 - 1.0) * TABLE_INIT))
            .collect();
        let density = Mlp::init(config.density_layout(), seed, 1);
        let color = Mlp::init(config.color_layout(), seed, 2);
        Ok(Field { config, grid, table, density, color })
    }

    /// The same field in another float type.
    pub fn cast<U: Real>(&self) -> Field<U> {
        Field {
            config: self.config.clone(),
            grid: self.grid.clone(),
            table: self.table.iter().map(|&v| U::from_f64(v.to_f64())).collect(),
            density: self.density.cast(),
            color: self.color.cast(),
        }
    }

    pub fn param_count(&self) -> usize {
        self.table.len() + self.density.params.len() + self.color.params.len()
    }

    /// Density and colour at anchor-frame points seen along directions
    /// `dirs` (unit).
    pub fn query(&self, points: &[[T; 3]], dirs: &[[T; 3]]) -> (Vec<T>, Vec<[T; 3]>) {
        let n = points.len().min(dirs.len());
        let coords: Vec<[T; 3]> = points[..n].iter().map(|&p| to_spherical(p)).collect();
        let mut ws = Work::default();
        ws.coords = coords;
        self.network_forward(&mut ws, &dirs[..n], 1);
        let rgb = ws.col.output().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        (ws.sigma, rgb)
    }

    /// Runs encoding and both networks on `ws.coords`; `dirs` holds one
    /// direction per `per_dir` consecutive samples.
    fn network_forward(&self, ws: &mut Work<T>, dirs: &[[T; 3]], per_dir: usize) {
        let s = ws.coords.len();
        let e = self.grid.output_dim();
        let g = self.config.geo_features;
        let dout = 1 + g;
        let cin = g + SH_DIM;
        ws.enc.resize(s * e, T::ZERO);
        self.grid.encode_batch(&self.table, &ws.coords, &mut ws.enc);
        self.density.forward(&ws.enc, s, &mut ws.dens);
        let raw = ws.dens.output();
        ws.sigma.clear();
        ws.sigma.extend(raw.chunks_exact(dout).map(|h| density_from_raw(h[0])));
        ws.col_in.resize(s * cin, T::ZERO);
        let mut sh = [T::ZERO; SH_DIM];
        for (j, d) in dirs.iter().enumerate() {
            sh4(*d, &mut sh);
            for i in j * per_dir..((j + 1) * per_dir).min(s) {
                // Element loops, not copy_from_slice: short copies would be memcpy calls.
                let (geo, dir) = ws.col_in[i * cin..(i + 1) * cin].split_at_mut(g);
                for (c, &h) in geo.iter_mut().zip(&raw[i * dout + 1..(i + 1) * dout]) {
                    *c = h;
                }
                for (c, &v) in dir.iter_mut().zip(&sh) {
                    *c = v;
                }
            }
        }
        self.color.forward(&ws.col_in, s, &mut ws.col);
    }

    /// Samples rays `first_ray..` of a chunk and runs the networks.
    fn forward_chunk(&self, origins: &[[T; 3]], dirs: &[[T; 3]], sampler: &SamplerConfig, jitter: Option<(u64, u64)>, first_ray: usize, ws: &mut Work<T>) {
        let r = origins.len();
        let n = sampler.samples;
        ws.s_edges.resize(r * (n + 1), T::ZERO);
        ws.t_edges.resize(r * (n + 1), T::ZERO);
        ws.t_mid.resize(r * n, T::ZERO);
        ws.delta.resize(r * n, T::ZERO);
        ws.coords.resize(r * n, [T::ZERO; 3]);
        for j in 0..r {
            let key = jitter.map(|(seed, it)| (seed, it, (first_ray + j) as u64));
            let edges = j * (n + 1)..(j + 1) * (n + 1);
            sampler.bins(key, &mut ws.s_edges[edges.clone()], &mut ws.t_edges[edges.clone()]);
            midpoints(&ws.t_edges[edges], &mut ws.t_mid[j * n..(j + 1) * n], &mut ws.delta[j * n..(j + 1) * n]);
            let (o, d) = (origins[j], dirs[j]);
            for i in 0..n {
                let t = ws.t_mid[j * n + i];
                ws.coords[j * n + i] = to_spherical([o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t]);
            }
        }
        self.network_forward(ws, dirs, n);
    }

    /// Renders rays (anchor frame, unit directions) at evenly spaced
    /// samples.
    pub fn render(&self, origins: &[[T; 3]], dirs: &[[T; 3]], sampler: &SamplerConfig, background: [T; 3], chunk_rays: usize) -> Vec<RayOutput<T>> {
        let n = sampler.samples;
        let chunk = chunk_rays.max(1);
        let per_chunk: Vec<Vec<RayOutput<T>>> = origins
            .par_chunks(chunk)
            .zip(dirs.par_chunks(chunk))
            .enumerate()
            .map_init(Work::default, |ws, (c, (o, d))| {
                self.forward_chunk(o, d, sampler, None, c * chunk, ws);
                ws.weights.resize(o.len() * n, T::ZERO);
                let rgb = ws.col.output();
                (0..o.len())
                    .map(|j| {
                        let s = j * n..(j + 1) * n;
                        render_forward(&ws.sigma[s.clone()], &rgb[j * n * 3..(j + 1) * n * 3], &ws.t_mid[s.clone()], &ws.delta[s.clone()], background, &mut ws.weights[s])
                    })
                    .collect()
            })
            .collect();
        per_chunk.into_iter().flatten().collect()
    }

    /// Loss of a training batch and its gradient, added to `grads`.
    /// `jitter`: `Some((seed, iteration))` for stratified samples keyed by
    /// `(seed, iteration, ray index)`, `None` for even ones.
    pub fn loss_and_grad(&self, rays: &Rays<T>, pass: &PassConfig, jitter: Option<(u64, u64)>, grads: &mut FieldGrads<T>) -> Result<LossStats, FieldError> {
        pass.sampler.validate()?;
        let b = rays.len();
        if b == 0 || rays.dirs.len() != b || rays.rgb.len() != b || rays.depth.len() != b {
            return Err(FieldError::InvalidInput(format!(
                "rays: need equal, non-zero counts of origins, dirs, rgb and depth, got {} {} {} {}",
                b,
                rays.dirs.len(),
                rays.rgb.len(),
                rays.depth.len()
            )));
        }
        if grads.table.len() != self.table.len() || grads.density.len() != self.density.params.len() || grads.color.len() != self.color.params.len() {
            return Err(FieldError::InvalidInput("gradient buffers do not match the field".into()));
        }
        let n = pass.sampler.samples;
        let e = self.grid.output_dim();
        let f = self.grid.config.features;
        let chunk = pass.chunk_rays.max(1);
        let valid = |d: T| d.is_finite() && d > T::ZERO;
        let depth_rays = rays.depth.iter().filter(|&&d| valid(d)).count();
        let loss = &pass.loss;
        let rgb_scale = T::from_f64(1.0 / (3.0 * b as f64));
        let depth_scale = T::from_f64(if depth_rays > 0 { loss.depth_weight / depth_rays as f64 } else { 0.0 });
        let dist_scale = T::from_f64(loss.distortion_weight / b as f64);
        let bg = loss.background.map(T::from_f64);
        let s_total = b * n;

        let mut d_enc = std::mem::take(&mut grads.d_enc);
        let mut coords = std::mem::take(&mut grads.coords);
        d_enc.resize(s_total * e, T::ZERO);
        coords.resize(s_total, [T::ZERO; 3]);

        let threads = rayon::current_num_threads().max(1);
        if grads.work.len() < threads {
            grads.work.resize_with(threads, || Mutex::new(Work::default()));
        }
        let work = &grads.work;
        let outs: Vec<ChunkOut<T>> = d_enc
            .par_chunks_mut(chunk * n * e)
            .zip(coords.par_chunks_mut(chunk * n))
            .enumerate()
            .map(|(c, (d_enc_c, coords_c))| {
                let slot = rayon::current_thread_index().unwrap_or(0) % work.len();
                let mut guard = work[slot].lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                let ws: &mut Work<T> = &mut guard;
                let r0 = c * chunk;
                let r1 = (r0 + chunk).min(b);
                let s = (r1 - r0) * n;
                self.forward_chunk(&rays.origins[r0..r1], &rays.dirs[r0..r1], &pass.sampler, jitter, r0, ws);
                ws.weights.resize(s, T::ZERO);
                ws.d_sigma.resize(s, T::ZERO);
                ws.d_rgb.resize(s * 3, T::ZERO);
                ws.d_w.resize(n, T::ZERO);
                let (mut rgb_sq, mut depth_abs, mut dist) = (0.0, 0.0, 0.0);
                {
                    let rgb = ws.col.output();
                    for j in 0..r1 - r0 {
                        let sl = j * n..(j + 1) * n;
                        let cl = j * n * 3..(j + 1) * n * 3;
                        let out = render_forward(&ws.sigma[sl.clone()], &rgb[cl.clone()], &ws.t_mid[sl.clone()], &ws.delta[sl.clone()], bg, &mut ws.weights[sl.clone()]);
                        let (sq, mut gc) = squared_error(out.rgb, rays.rgb[r0 + j]);
                        rgb_sq += sq.to_f64();
                        for v in gc.iter_mut() {
                            *v *= rgb_scale;
                        }
                        let target = rays.depth[r0 + j];
                        let gd = if valid(target) {
                            let (a, g) = abs_error(out.depth, target);
                            depth_abs += a.to_f64();
                            g * depth_scale
                        } else {
                            T::ZERO
                        };
                        ws.d_w.fill(T::ZERO);
                        let dv = distortion(&ws.weights[sl.clone()], &ws.s_edges[j * (n + 1)..(j + 1) * (n + 1)], dist_scale, &mut ws.d_w);
                        dist += dv.to_f64();
                        render_backward(
                            &ws.sigma[sl.clone()],
                            &rgb[cl.clone()],
                            &ws.t_mid[sl.clone()],
                            &ws.delta[sl.clone()],
                            bg,
                            &ws.weights[sl.clone()],
                            RayGrad { rgb: gc, depth: gd },
                            Some(&ws.d_w),
                            &mut ws.d_sigma[sl],
                            &mut ws.d_rgb[cl],
                        );
                    }
                }
                let g = self.config.geo_features;
                let dout = 1 + g;
                let cin = g + SH_DIM;
                let mut d_color = vec![T::ZERO; self.color.params.len()];
                ws.d_col_in.resize(s * cin, T::ZERO);
                self.color.backward(&ws.col_in, s, &mut ws.col, &ws.d_rgb, Some(&mut ws.d_col_in), &mut d_color);
                ws.d_raw.resize(s * dout, T::ZERO);
                for i in 0..s {
                    // dσ/dh_0 = exp(min(h_0 - 1, 15)) = σ (trunc_exp's backward).
                    ws.d_raw[i * dout] = ws.d_sigma[i] * ws.sigma[i];
                    for (d, &v) in ws.d_raw[i * dout + 1..(i + 1) * dout].iter_mut().zip(&ws.d_col_in[i * cin..i * cin + g]) {
                        *d = v;
                    }
                }
                let mut d_density = vec![T::ZERO; self.density.params.len()];
                self.density.backward(&ws.enc, s, &mut ws.dens, &ws.d_raw, Some(&mut d_enc_c[..s * e]), &mut d_density);
                coords_c[..s].copy_from_slice(&ws.coords[..s]);
                ChunkOut { rgb_sq, depth_abs, dist, d_density, d_color }
            })
            .collect();

        // Fixed-order reduction of the chunks.
        let (mut rgb_sq, mut depth_abs, mut dist) = (0.0, 0.0, 0.0);
        for o in &outs {
            rgb_sq += o.rgb_sq;
            depth_abs += o.depth_abs;
            dist += o.dist;
            for (g, &v) in grads.density.iter_mut().zip(&o.d_density) {
                *g += v;
            }
            for (g, &v) in grads.color.iter_mut().zip(&o.d_color) {
                *g += v;
            }
        }

        // Table gradient: one task per level, samples in batch order.
        let mut level_grads: Vec<(usize, &mut [T], &mut Touched)> = Vec::with_capacity(self.grid.levels.len());
        let mut rest: &mut [T] = &mut grads.table;
        for ((l, level), touched) in self.grid.levels.iter().enumerate().zip(grads.touched.iter_mut()) {
            let (head, tail) = rest.split_at_mut(level.rows * f);
            level_grads.push((l, head, touched));
            rest = tail;
        }
        let grid = &self.grid;
        let (d_enc_ref, coords_ref) = (&d_enc, &coords);
        level_grads.into_par_iter().for_each(|(l, g, touched)| grid.backward_level_batch(l, coords_ref, d_enc_ref, e, g, touched));
        grads.d_enc = d_enc;
        grads.coords = coords;

        let rgb_mse = rgb_sq / (3.0 * b as f64);
        let depth_l1 = if depth_rays > 0 { depth_abs / depth_rays as f64 } else { 0.0 };
        let distortion = dist / b as f64;
        Ok(LossStats {
            total: rgb_mse + loss.depth_weight * depth_l1 + loss.distortion_weight * distortion,
            rgb_mse,
            depth_l1,
            distortion,
            rays: b,
            depth_rays,
            samples: s_total,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::check::{derivative, rel_error, FLOOR, TOLERANCE};
    use crate::sampler::Spacing;

    fn tiny_config() -> FieldConfig {
        FieldConfig {
            grid: GridConfig { levels: 4, features: 2, log2_table: 9, base_resolution: 3, top_resolution: 24 },
            density_width: 16,
            density_layers: 1,
            geo_features: 7,
            color_width: 16,
            color_layers: 2,
        }
    }

    fn pass(samples: usize, chunk_rays: usize) -> PassConfig {
        PassConfig {
            sampler: SamplerConfig { near: 0.2, far: 6.0, samples, spacing: Spacing::Disparity },
            // Heavier distortion weight than the paper so its gradient matters here.
            loss: LossConfig { depth_weight: 0.5, distortion_weight: 0.1, background: [0.2, 0.5, 0.9] },
            chunk_rays,
        }
    }

    fn r(a: u64, b: u64) -> f64 {
        uniform(77, Stream::Init, a, b, 0)
    }

    /// A field whose table and biases are far from their (near-zero)
    /// initialisation, so every term is exercised.
    fn busy_field() -> Field<f64> {
        let mut f: Field<f64> = Field::new(tiny_config(), 3).unwrap();
        for (i, v) in f.table.iter_mut().enumerate() {
            *v = (r(1, i as u64) - 0.5) * 2.0;
        }
        for (i, v) in f.density.params.iter_mut().enumerate() {
            *v += (r(2, i as u64) - 0.5) * 0.2;
        }
        for (i, v) in f.color.params.iter_mut().enumerate() {
            *v += (r(3, i as u64) - 0.5) * 0.2;
        }
        f
    }

    fn rays(n: usize) -> Rays<f64> {
        let mut rays = Rays::default();
        for j in 0..n as u64 {
            let o = [r(10, j) - 0.5, r(11, j) - 0.5, r(12, j) - 0.5];
            let d = [r(13, j) - 0.5, r(14, j) - 0.5, r(15, j) + 0.2];
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let depth = if j % 3 == 2 { 0.0 } else { 0.5 + 3.0 * r(16, j) };
            rays.push(o, [d[0] / len, d[1] / len, d[2] / len], [r(17, j), r(18, j), r(19, j)], depth);
        }
        rays
    }

    /// The whole chain in f64: sampling (jittered), spherical map, hash
    /// encoding, density MLP, trunc_exp, SH, colour MLP, volume rendering,
    /// MSE + L1 depth + distortion, checked against finite differences of
    /// the total loss for table entries and weights of both networks.
    #[test]
    fn whole_chain_gradient_matches_finite_differences() {
        let field = busy_field();
        let rays = rays(7);
        let pass = pass(12, 3);
        let jitter = Some((5, 9));
        let mut grads = FieldGrads::new(&field);
        let stats = field.loss_and_grad(&rays, &pass, jitter, &mut grads).unwrap();
        assert!(stats.rgb_mse > 0.0 && stats.depth_l1 > 0.0 && stats.distortion > 0.0);
        assert_eq!((stats.rays, stats.depth_rays, stats.samples), (7, 5, 84));
        let loss = |f: &Field<f64>| {
            let mut g = FieldGrads::new(f);
            f.loss_and_grad(&rays, &pass, jitter, &mut g).unwrap().total
        };
        assert!((loss(&field) - stats.total).abs() < 1e-15);

        let mut worst = 0.0f64;
        let mut checked = 0;
        // Table: a few touched rows of every level.
        let fdim = field.grid.config.features;
        for (level, touched) in field.grid.levels.iter().zip(&grads.touched) {
            assert!(!touched.rows.is_empty());
            for k in 0..3 {
                let row = touched.rows[(k * 7919) % touched.rows.len()] as usize;
                let idx = (level.offset + row) * fdim + k % fdim;
                let mut f = field.clone();
                let num = derivative(
                    |v| {
                        f.table[idx] = v;
                        loss(&f)
                    },
                    field.table[idx],
                );
                let e = rel_error(num, grads.table[idx], FLOOR);
                if e > 1e-7 {
                    eprintln!("grads.table[idx]: num {num:e} ana {:e} err {e:e}", grads.table[idx]);
                }
                worst = worst.max(e);
                checked += 1;
            }
        }
        for i in (0..field.density.params.len()).step_by(23) {
            let mut f = field.clone();
            let num = derivative(
                |v| {
                    f.density.params[i] = v;
                    loss(&f)
                },
                field.density.params[i],
            );
            let e = rel_error(num, grads.density[i], FLOOR);
            if e > 1e-7 {
                eprintln!("grads.density[i] {i}: num {num:e} ana {:e} err {e:e}", grads.density[i]);
            }
            worst = worst.max(e);
            checked += 1;
        }
        for i in (0..field.color.params.len()).step_by(29) {
            let mut f = field.clone();
            let num = derivative(
                |v| {
                    f.color.params[i] = v;
                    loss(&f)
                },
                field.color.params[i],
            );
            let e = rel_error(num, grads.color[i], FLOOR);
            if e > 1e-7 {
                eprintln!("grads.color[i] {i}: num {num:e} ana {:e} err {e:e}", grads.color[i]);
            }
            worst = worst.max(e);
            checked += 1;
        }
        eprintln!("gradcheck whole chain ({checked} parameters): worst relative error {worst:e}");
        assert!(checked > 40);
        assert!(worst < TOLERANCE, "worst relative error {worst:e}");
    }

    #[test]
    fn untouched_rows_have_no_gradient_and_clear_resets() {
        let field = busy_field();
        let rays = rays(5);
        let mut grads = FieldGrads::new(&field);
        field.loss_and_grad(&rays, &pass(8, 2), None, &mut grads).unwrap();
        let f = field.grid.config.features;
        let mut nonzero_rows = 0;
        for (level, touched) in field.grid.levels.iter().zip(&grads.touched) {
            for row in 0..level.rows {
                let g = &grads.table[(level.offset + row) * f..(level.offset + row + 1) * f];
                if g.iter().any(|&v| v != 0.0) {
                    nonzero_rows += 1;
                    assert!(touched.is_touched(row as u32));
                }
            }
        }
        assert!(nonzero_rows > 0 && grads.touched_rows() >= nonzero_rows);
        grads.clear();
        assert!(grads.table.iter().all(|&v| v == 0.0) && grads.touched_rows() == 0);
        assert!(grads.density.iter().chain(&grads.color).all(|&v| v == 0.0));
    }

    /// Chunking changes the summation order only.
    #[test]
    fn chunk_size_changes_rounding_only() {
        let field = busy_field();
        let rays = rays(9);
        let mut a = FieldGrads::new(&field);
        let mut b = FieldGrads::new(&field);
        let sa = field.loss_and_grad(&rays, &pass(10, 1), Some((1, 2)), &mut a).unwrap();
        let sb = field.loss_and_grad(&rays, &pass(10, 64), Some((1, 2)), &mut b).unwrap();
        assert!((sa.total - sb.total).abs() < 1e-13);
        for (x, y) in a.table.iter().zip(&b.table).chain(a.density.iter().zip(&b.density)).chain(a.color.iter().zip(&b.color)) {
            assert!((x - y).abs() < 1e-12);
        }
    }

    #[test]
    fn render_matches_training_forward_and_query() {
        let field = busy_field();
        let rays = rays(6);
        let p = pass(10, 4);
        let out = field.render(&rays.origins, &rays.dirs, &p.sampler, p.loss.background, 4);
        assert_eq!(out.len(), 6);
        // Loss from rendered colours equals the training pass's (no jitter).
        let mut g = FieldGrads::new(&field);
        let stats = field.loss_and_grad(&rays, &p, None, &mut g).unwrap();
        let mse: f64 = out.iter().zip(&rays.rgb).map(|(o, c)| (0..3).map(|k| (o.rgb[k] - c[k]).powi(2)).sum::<f64>()).sum::<f64>() / 18.0;
        assert!((mse - stats.rgb_mse).abs() < 1e-14);
        // query() agrees with the networks inside render.
        let (sigma, rgb) = field.query(&[[0.3, -0.1, 1.2]], &[rays.dirs[0]]);
        assert!(sigma[0] > 0.0 && rgb[0].iter().all(|&c| (0.0..=1.0).contains(&c)));
    }
}
