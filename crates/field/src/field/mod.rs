//! One local radiance field: the hash grid over the spherical coordinates,
//! the density MLP and the colour MLP (and, optionally, the proposal
//! network that places their samples, [`crate::proposal`]), with the fused
//! training pass (sample, encode, both MLPs, render, losses, backward) and
//! rendering.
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
//! - Samples: without a proposal network, the sampler's bins (jittered
//!   while training); with one, drawn from its weights along each ray.
//!   Rendering can skip samples in cells an [`OccupancyGrid`] marks empty
//!   (proposal and field samples alike: `σ = 0`, the networks do not run).
//!   Training marks, per occupancy cell, the largest weight of its samples
//!   ([`FieldGrads::cell_max`]), and never skips.
//!
//! Determinism: a batch is cut into chunks of `chunk_rays` rays; each chunk
//! is processed by one thread with its own MLP gradient, and the chunks'
//! gradients and losses are summed in chunk order. In training the field's
//! encoding of a group of chunks runs level by level (each level's table
//! stays in cache), between the chunks' sampling and their networks; each
//! sample's values are the same either way. The hash-table gradient
//! is scattered level by level (one task per level, levels own disjoint
//! rows; the proposal's levels likewise) visiting samples in batch order.
//! Nothing depends on the number of threads; results depend on
//! `chunk_rays`.
//!
//! Here: the configuration, the parameters, gradients and batch types, and
//! point queries; `forward` samples, encodes, evaluates and renders;
//! `backward` is the training pass ([`Field::loss_and_grad`]); `phases`
//! times a profiled pass.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::encoding::{GridConfig, GridLayout, Touched};
use crate::loss::{abs_error, distortion, interlevel, squared_error, LossConfig};
use crate::mlp::{Activation, Mlp, MlpActs, MlpLayout};
use crate::occupancy::{cell_of, OccupancyGrid, CELLS};
use crate::proposal::{Proposal, ProposalActs, ProposalConfig};
use crate::real::Real;
use crate::render::{render_backward, render_forward, weights_backward, weights_forward, RayGrad, RayOutput};
use crate::sampler::{midpoints, pdf_edges, SamplerConfig};
use crate::sh::{sh4, SH_DIM};
use crate::sphere::to_spherical;
use crate::FieldError;
use newton_rng::{uniform, Purpose};

mod backward;
mod forward;
mod phases;

use phases::PhaseClock;
pub use phases::{Phase, PhaseTimes};

/// Pre-activation density is clamped here before `exp`.
pub const DENSITY_CLAMP: f64 = 15.0;
/// Shift of the density activation, `σ = exp(h_0 - DENSITY_SHIFT)`.
pub const DENSITY_SHIFT: f64 = 1.0;
/// Hash-table initialisation: `U(±TABLE_INIT)` (instant-NGP's 1e-4).
pub const TABLE_INIT: f64 = 1e-4;
/// Points per block of [`Field::density_at`].
pub const DENSITY_BLOCK: usize = 4096;

/// The output of [`Field::render_occupied`].
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered<T> {
    pub rays: Vec<RayOutput<T>>,
    /// Field samples the networks ran on (a proposal network's samples are
    /// not counted).
    pub samples_evaluated: usize,
    /// Field samples along all rays, skipped ones included.
    pub samples_total: usize,
}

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
    /// The proposal network; `None` samples the field at the sampler's
    /// evenly spaced bins.
    #[serde(default)]
    pub proposal: Option<ProposalConfig>,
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
        if let Some(p) = &self.proposal {
            p.validate()?;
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
    /// Present when `config.proposal` is.
    pub proposal: Option<Proposal<T>>,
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
    /// The proposal network's table gradient (layout of
    /// [`Proposal::table`]; empty without one), touched rows, and MLP
    /// gradient.
    pub proposal_table: Vec<T>,
    pub proposal_touched: Vec<Touched>,
    pub proposal_mlp: Vec<T>,
    /// Largest volume-rendering weight of the training samples in each
    /// occupancy cell (`occupancy.rs`) since the last clear.
    pub cell_max: Vec<T>,
    features: usize,
    proposal_features: usize,
    d_enc: Vec<T>,
    coords: Vec<[T; 3]>,
    p_d_enc: Vec<T>,
    p_coords: Vec<[T; 3]>,
    /// One workspace per chunk of a group ([`GROUP_CHUNKS`]), kept between
    /// iterations (fresh buffers every iteration cost page faults). Which
    /// one a chunk uses cannot change its result: every value read is
    /// written first.
    work: Vec<Work<T>>,
    /// A group's field encoding, level-major (`[level][sample][F]`).
    enc_levels: Vec<T>,
}

impl<T: Real> Clone for FieldGrads<T> {
    /// Clones the gradient (not the scratch).
    fn clone(&self) -> Self {
        FieldGrads {
            table: self.table.clone(),
            touched: self.touched.clone(),
            density: self.density.clone(),
            color: self.color.clone(),
            proposal_table: self.proposal_table.clone(),
            proposal_touched: self.proposal_touched.clone(),
            proposal_mlp: self.proposal_mlp.clone(),
            cell_max: self.cell_max.clone(),
            features: self.features,
            proposal_features: self.proposal_features,
            d_enc: Vec::new(),
            coords: Vec::new(),
            p_d_enc: Vec::new(),
            p_coords: Vec::new(),
            work: Vec::new(),
            enc_levels: Vec::new(),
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
            proposal_table: field.proposal.as_ref().map_or(Vec::new(), |p| vec![T::ZERO; p.table.len()]),
            proposal_touched: field
                .proposal
                .as_ref()
                .map_or(Vec::new(), |p| p.grid.levels.iter().map(|l| Touched::new(l.rows)).collect()),
            proposal_mlp: field.proposal.as_ref().map_or(Vec::new(), |p| vec![T::ZERO; p.mlp.params.len()]),
            cell_max: vec![T::ZERO; CELLS],
            features: field.grid.config.features,
            proposal_features: field.proposal.as_ref().map_or(0, |p| p.grid.config.features),
            d_enc: Vec::new(),
            coords: Vec::new(),
            p_d_enc: Vec::new(),
            p_coords: Vec::new(),
            work: Vec::new(),
            enc_levels: Vec::new(),
        }
    }

    /// Zeroes the gradient (the table only where touched) and the cell
    /// maxima, and forgets the touched rows.
    pub fn clear(&mut self) {
        clear_table(&mut self.table, &mut self.touched, self.features);
        clear_table(&mut self.proposal_table, &mut self.proposal_touched, self.proposal_features);
        self.density.fill(T::ZERO);
        self.color.fill(T::ZERO);
        self.proposal_mlp.fill(T::ZERO);
        self.cell_max.fill(T::ZERO);
    }

    /// Whether these buffers have the shapes of `field`'s parameters.
    pub fn matches(&self, field: &Field<T>) -> bool {
        let (pt, pm) = field.proposal.as_ref().map_or((0, 0), |p| (p.table.len(), p.mlp.params.len()));
        self.table.len() == field.table.len()
            && self.density.len() == field.density.params.len()
            && self.color.len() == field.color.params.len()
            && self.proposal_table.len() == pt
            && self.proposal_mlp.len() == pm
    }

    /// Number of table rows touched (the field's; the proposal's are
    /// [`FieldGrads::proposal_touched`]).
    pub fn touched_rows(&self) -> usize {
        self.touched.iter().map(Touched::count).sum()
    }
}

/// Zeroes the touched rows of a table gradient and forgets them.
fn clear_table<T: Real>(table: &mut [T], touched: &mut [Touched], f: usize) {
    let mut offset = 0;
    for t in touched {
        let level = &mut table[offset * f..(offset + t.level_rows()) * f];
        if t.is_dense() {
            level.fill(T::ZERO);
        } else {
            t.for_each_row(|r| level[r * f..(r + 1) * f].fill(T::ZERO));
        }
        offset += t.level_rows();
        t.clear();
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

    /// The ray count of a batch to train on: non-zero, and the same in
    /// every field; otherwise what is wrong, for the caller's error.
    pub fn checked_len(&self) -> Result<usize, String> {
        let b = self.len();
        if b == 0 || self.dirs.len() != b || self.rgb.len() != b || self.depth.len() != b {
            return Err(format!(
                "rays: need equal, non-zero counts of origins, dirs, rgb and depth, got {} {} {} {}",
                b,
                self.dirs.len(),
                self.rgb.len(),
                self.depth.len()
            ));
        }
        Ok(b)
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

/// Losses of one batch (means as in `loss.rs`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LossStats {
    /// `rgb + λ_depth depth + λ_dist distortion + λ_prop proposal`.
    pub total: f64,
    pub rgb_mse: f64,
    pub depth_l1: f64,
    pub distortion: f64,
    /// The proposal loss (0 without a proposal network).
    pub proposal: f64,
    pub rays: usize,
    pub depth_rays: usize,
    /// Samples the field ran on (proposal samples not counted).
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
    /// Ray (within the chunk) of each sample.
    ray_of: Vec<u32>,
    /// SH of each ray's direction.
    sh: Vec<[T; SH_DIM]>,
    /// Occupancy skipping: the kept samples, their coordinates and rays,
    /// and σ and colour scattered back to every sample.
    keep: Vec<u32>,
    sub_coords: Vec<[T; 3]>,
    sub_ray_of: Vec<u32>,
    sub_sigma: Vec<T>,
    sub_rgb: Vec<T>,
    /// Whether the colours of the last forward are in `sub_rgb` (some
    /// samples skipped) rather than `col.output()`.
    scattered: bool,
    /// Largest weight per occupancy cell in this chunk, and the cells set.
    cell_max: Vec<T>,
    cells_hit: Vec<u16>,
    /// The proposal's bins, coordinates, densities, weights and backward.
    p_s_edges: Vec<T>,
    p_t_edges: Vec<T>,
    p_t_mid: Vec<T>,
    p_delta: Vec<T>,
    p_coords: Vec<[T; 3]>,
    p_sigma: Vec<T>,
    p_weights: Vec<T>,
    p_work: ProposalActs<T>,
    p_d_w: Vec<T>,
    p_d_sigma: Vec<T>,
    cdf: Vec<T>,
    scratch: Vec<T>,
    /// Phase timing of a profiled pass (off otherwise).
    clock: PhaseClock,
}

impl<T> Work<T> {
    /// Every field sample of the chunk.
    fn sampled(&self) -> &[[T; 3]] {
        &self.coords
    }
}

#[inline(always)]
pub(crate) fn density_from_raw<T: Real>(h: T) -> T {
    (h - T::from_f64(DENSITY_SHIFT)).min(T::from_f64(DENSITY_CLAMP)).exp()
}

impl<T: Real> Field<T> {
    /// A fresh field: table `U(±1e-4)`, Xavier-uniform MLP weights, zero
    /// biases, all from the counter RNG keyed by `seed`.
    pub fn new(config: FieldConfig, seed: u64) -> Result<Field<T>, FieldError> {
        config.validate()?;
        let grid = GridLayout::new(&config.grid)?;
        let table = (0..grid.param_count())
            .map(|i| T::from_f64((uniform(seed, Purpose::Init, [0, i as u64, 0]) * 2.0 - 1.0) * TABLE_INIT))
            .collect();
        let density = Mlp::init(config.density_layout(), seed, 1);
        let color = Mlp::init(config.color_layout(), seed, 2);
        let proposal = match &config.proposal {
            Some(p) => Some(Proposal::new(p.clone(), seed)?),
            None => None,
        };
        Ok(Field { config, grid, table, density, color, proposal })
    }

    /// The same field in another float type.
    pub fn cast<U: Real>(&self) -> Field<U> {
        Field {
            config: self.config.clone(),
            grid: self.grid.clone(),
            table: self.table.iter().map(|&v| U::from_f64(v.to_f64())).collect(),
            density: self.density.cast(),
            color: self.color.cast(),
            proposal: self.proposal.as_ref().map(|p| p.cast()),
        }
    }

    pub fn param_count(&self) -> usize {
        self.table.len()
            + self.density.params.len()
            + self.color.params.len()
            + self.proposal.as_ref().map_or(0, |p| p.param_count())
    }

    /// Density and colour at anchor-frame points seen along directions
    /// `dirs` (unit).
    pub fn query(&self, points: &[[T; 3]], dirs: &[[T; 3]]) -> (Vec<T>, Vec<[T; 3]>) {
        let n = points.len().min(dirs.len());
        let coords: Vec<[T; 3]> = points[..n].iter().map(|&p| to_spherical(p)).collect();
        let ray_of: Vec<u32> = (0..n as u32).collect();
        let mut ws = Work::default();
        self.network_forward(&coords, &dirs[..n], &ray_of, &mut ws);
        let rgb = ws.col.output().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        (ws.sigma, rgb)
    }

    /// Density at spherical coordinates `coords` (encoding and density
    /// network only), in blocks of `DENSITY_BLOCK` (4096) points.
    pub fn density_at(&self, coords: &[[T; 3]]) -> Vec<T> {
        let e = self.grid.output_dim();
        let dout = 1 + self.config.geo_features;
        let mut enc = Vec::new();
        let mut acts = MlpActs::default();
        let mut sigma = Vec::with_capacity(coords.len());
        for block in coords.chunks(DENSITY_BLOCK) {
            enc.resize(block.len() * e, T::ZERO);
            self.grid.encode_batch(&self.table, block, &mut enc);
            self.density.forward(&enc, block.len(), &mut acts);
            sigma.extend(acts.output().chunks_exact(dout).map(|h| density_from_raw(h[0])));
        }
        sigma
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
            proposal: None,
        }
    }

    fn pass(samples: usize, chunk_rays: usize) -> PassConfig {
        PassConfig {
            sampler: SamplerConfig { near: 0.2, far: 6.0, samples, spacing: Spacing::Disparity, ..Default::default() },
            // Heavier distortion weight than the paper so its gradient matters here.
            loss: LossConfig {
                depth_weight: 0.5,
                distortion_weight: 0.1,
                proposal_weight: 1.0,
                background: [0.2, 0.5, 0.9],
            },
            chunk_rays,
        }
    }

    fn r(a: u64, b: u64) -> f64 {
        uniform(77, Purpose::Init, [a, b, 0])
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
            let rows = touched.rows();
            assert!(!rows.is_empty());
            for k in 0..3 {
                let row = rows[(k * 7919) % rows.len()] as usize;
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
        for (x, y) in
            a.table.iter().zip(&b.table).chain(a.density.iter().zip(&b.density)).chain(a.color.iter().zip(&b.color))
        {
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
        let mse: f64 =
            out.iter().zip(&rays.rgb).map(|(o, c)| (0..3).map(|k| (o.rgb[k] - c[k]).powi(2)).sum::<f64>()).sum::<f64>()
                / 18.0;
        assert!((mse - stats.rgb_mse).abs() < 1e-14);
        // query() agrees with the networks inside render.
        let (sigma, rgb) = field.query(&[[0.3, -0.1, 1.2]], &[rays.dirs[0]]);
        assert!(sigma[0] > 0.0 && rgb[0].iter().all(|&c| (0.0..=1.0).contains(&c)));
        // density_at() agrees with query().
        let d = field.density_at(&[to_spherical([0.3, -0.1, 1.2])]);
        assert_eq!(d[0], sigma[0]);
    }

    fn tiny_proposal_config() -> FieldConfig {
        FieldConfig {
            proposal: Some(ProposalConfig {
                grid: GridConfig { levels: 3, features: 2, log2_table: 8, base_resolution: 2, top_resolution: 10 },
                width: 8,
                layers: 1,
            }),
            ..tiny_config()
        }
    }

    /// [`busy_field`] with a busy proposal network.
    fn busy_proposal_field() -> Field<f64> {
        let mut f: Field<f64> = Field::new(tiny_proposal_config(), 3).unwrap();
        let plain = busy_field();
        f.table = plain.table;
        f.density = plain.density;
        f.color = plain.color;
        let p = f.proposal.as_mut().unwrap();
        for (i, v) in p.table.iter_mut().enumerate() {
            *v = (r(4, i as u64) - 0.5) * 2.0;
        }
        for (i, v) in p.mlp.params.iter_mut().enumerate() {
            *v += (r(5, i as u64) - 0.5) * 0.2;
        }
        f
    }

    fn proposal_pass(samples: usize, proposal_samples: usize, chunk_rays: usize) -> PassConfig {
        let mut p = pass(samples, chunk_rays);
        p.sampler.proposal_samples = proposal_samples;
        p
    }

    /// The field's bins (`s`) and weights of a training forward, all rays
    /// in one chunk.
    fn field_bins(
        field: &Field<f64>,
        rays: &Rays<f64>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
    ) -> (Vec<f64>, Vec<f64>) {
        let mut ws = Work::default();
        field.forward_chunk(&rays.origins, &rays.dirs, &pass.sampler, jitter, 0, &mut ws);
        let n = pass.sampler.samples;
        let mut w = vec![0.0; rays.len() * n];
        let rgb = ws.col.output();
        for j in 0..rays.len() {
            let sl = j * n..(j + 1) * n;
            render_forward(
                &ws.sigma[sl.clone()],
                &rgb[j * n * 3..(j + 1) * n * 3],
                &ws.t_mid[sl.clone()],
                &ws.delta[sl.clone()],
                [0.0; 3],
                &mut w[sl],
            );
        }
        (ws.s_edges.clone(), w)
    }

    /// The weighted proposal loss with the field's bins and weights held at
    /// `fixed` (what its gradient is the gradient of).
    fn frozen_proposal_loss(
        field: &Field<f64>,
        rays: &Rays<f64>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        fixed: &(Vec<f64>, Vec<f64>),
    ) -> f64 {
        let mut ws = Work::default();
        field.sample_chunk(&rays.origins, &rays.dirs, &pass.sampler, jitter, 0, None, &mut ws);
        let (n, m) = (pass.sampler.samples, pass.sampler.proposal_samples);
        let mut scratch = Vec::new();
        let mut d = vec![0.0; m];
        let mut sum = 0.0;
        for j in 0..rays.len() {
            sum += interlevel(
                &fixed.0[j * (n + 1)..(j + 1) * (n + 1)],
                &fixed.1[j * n..(j + 1) * n],
                &ws.p_s_edges[j * (m + 1)..(j + 1) * (m + 1)],
                &ws.p_weights[j * m..(j + 1) * m],
                0.0,
                &mut scratch,
                &mut d,
            );
        }
        pass.loss.proposal_weight * sum / (rays.len() * n) as f64
    }

    /// With a proposal network, in f64: the proposal's table and MLP
    /// against finite differences of the proposal loss with the field's
    /// samples held fixed (they are constants to its gradient), and the
    /// field's parameters against finite differences of the other losses
    /// (the proposal loss holds the field's weights constant, and the
    /// field's samples do not move when only the field changes).
    #[test]
    fn proposal_chain_gradient_matches_finite_differences() {
        let field = busy_proposal_field();
        let rays = rays(7);
        let mut pass = proposal_pass(10, 14, 3);
        // A mean over rays and samples is small: weigh it up so its
        // gradients clear the check's floor.
        pass.loss.proposal_weight = 100.0;
        let jitter = Some((5, 9));
        let mut grads = FieldGrads::new(&field);
        let stats = field.loss_and_grad(&rays, &pass, jitter, &mut grads).unwrap();
        assert!(stats.proposal > 0.0 && stats.rgb_mse > 0.0 && stats.distortion > 0.0);
        let fixed = field_bins(&field, &rays, &pass, jitter);
        let prop_loss = frozen_proposal_loss(&field, &rays, &pass, jitter, &fixed);
        assert!(
            (prop_loss - pass.loss.proposal_weight * stats.proposal).abs() < 1e-14,
            "{prop_loss} {}",
            stats.proposal
        );
        let mut worst = 0.0f64;
        let mut checked = 0;
        let mut large = 0;
        let mut check = |num: f64, ana: f64, what: &str| {
            let e = rel_error(num, ana, FLOOR);
            if e > 1e-7 {
                eprintln!("{what}: num {num:e} ana {ana:e} err {e:e}");
            }
            worst = worst.max(e);
            checked += 1;
            if what.starts_with("proposal") && ana.abs() > FLOOR {
                large += 1;
            }
        };
        let p = field.proposal.as_ref().unwrap();
        let fdim = p.grid.config.features;
        for (level, touched) in p.grid.levels.iter().zip(&grads.proposal_touched) {
            let rows = touched.rows();
            assert!(!rows.is_empty());
            for k in 0..4 {
                let row = rows[(k * 7919) % rows.len()] as usize;
                let idx = (level.offset + row) * fdim + k % fdim;
                let mut f = field.clone();
                let num = derivative(
                    |v| {
                        f.proposal.as_mut().unwrap().table[idx] = v;
                        frozen_proposal_loss(&f, &rays, &pass, jitter, &fixed)
                    },
                    p.table[idx],
                );
                check(num, grads.proposal_table[idx], "proposal table");
            }
        }
        for i in (0..p.mlp.params.len()).step_by(5) {
            let mut f = field.clone();
            let num = derivative(
                |v| {
                    f.proposal.as_mut().unwrap().mlp.params[i] = v;
                    frozen_proposal_loss(&f, &rays, &pass, jitter, &fixed)
                },
                p.mlp.params[i],
            );
            check(num, grads.proposal_mlp[i], "proposal mlp");
        }
        // The field's parameters: the loss without its proposal term.
        let mut rest = pass.clone();
        rest.loss.proposal_weight = 0.0;
        let loss = |f: &Field<f64>| {
            let mut g = FieldGrads::new(f);
            f.loss_and_grad(&rays, &rest, jitter, &mut g).unwrap().total
        };
        for (level, touched) in field.grid.levels.iter().zip(&grads.touched) {
            let rows = touched.rows();
            let row = rows[rows.len() / 2] as usize;
            let idx = (level.offset + row) * field.grid.config.features;
            let mut f = field.clone();
            let num = derivative(
                |v| {
                    f.table[idx] = v;
                    loss(&f)
                },
                field.table[idx],
            );
            check(num, grads.table[idx], "table");
        }
        for i in (0..field.density.params.len()).step_by(37) {
            let mut f = field.clone();
            let num = derivative(
                |v| {
                    f.density.params[i] = v;
                    loss(&f)
                },
                field.density.params[i],
            );
            check(num, grads.density[i], "density");
        }
        for i in (0..field.color.params.len()).step_by(41) {
            let mut f = field.clone();
            let num = derivative(
                |v| {
                    f.color.params[i] = v;
                    loss(&f)
                },
                field.color.params[i],
            );
            check(num, grads.color[i], "color");
        }
        eprintln!("gradcheck proposal chain ({checked} parameters, {large} proposal gradients above the floor): worst relative error {worst:e}");
        assert!(checked > 40 && large > 10, "{checked} {large}");
        assert!(worst < TOLERANCE, "worst relative error {worst:e}");
    }

    /// With a proposal network: chunking changes rounding only, the render
    /// (stratum midpoints, no jitter) reproduces the training forward, and
    /// the proposal densities skip empty cells too.
    #[test]
    fn proposal_render_and_chunking() {
        let field = busy_proposal_field();
        let rays = rays(9);
        let mut a = FieldGrads::new(&field);
        let mut b = FieldGrads::new(&field);
        let sa = field.loss_and_grad(&rays, &proposal_pass(10, 14, 1), Some((1, 2)), &mut a).unwrap();
        let sb = field.loss_and_grad(&rays, &proposal_pass(10, 14, 64), Some((1, 2)), &mut b).unwrap();
        assert!((sa.total - sb.total).abs() < 1e-13 && sa.proposal > 0.0);
        for (x, y) in a
            .proposal_table
            .iter()
            .zip(&b.proposal_table)
            .chain(a.proposal_mlp.iter().zip(&b.proposal_mlp))
            .chain(a.table.iter().zip(&b.table))
        {
            assert!((x - y).abs() < 1e-12);
        }
        let p = proposal_pass(10, 14, 4);
        let out = field.render(&rays.origins, &rays.dirs, &p.sampler, p.loss.background, 4);
        let mut g = FieldGrads::new(&field);
        let stats = field.loss_and_grad(&rays, &p, None, &mut g).unwrap();
        let mse: f64 =
            out.iter().zip(&rays.rgb).map(|(o, c)| (0..3).map(|k| (o.rgb[k] - c[k]).powi(2)).sum::<f64>()).sum::<f64>()
                / 27.0;
        assert!((mse - stats.rgb_mse).abs() < 1e-14);
        // Sampled where the proposal puts weight: not the even bins.
        let plain = field.render(&rays.origins, &rays.dirs, &pass(10, 4).sampler, p.loss.background, 4);
        assert_ne!(out, plain);
        let full = field.render_occupied(
            &rays.origins,
            &rays.dirs,
            &p.sampler,
            p.loss.background,
            4,
            Some(&OccupancyGrid::full()),
        );
        assert_eq!(full.rays, out);
        let empty = field.render_occupied(
            &rays.origins,
            &rays.dirs,
            &p.sampler,
            p.loss.background,
            4,
            Some(&OccupancyGrid::empty()),
        );
        assert_eq!(empty.samples_evaluated, 0);
        assert!(empty.rays.iter().all(|o| o.acc == 0.0));
    }

    /// No grid and a full grid skip nothing (the same bits as `render`);
    /// an empty grid renders the background with nothing evaluated; a
    /// partial one evaluates exactly the samples in occupied cells, and
    /// rays with none of theirs skipped render as before.
    #[test]
    fn occupancy_skips_exactly_the_empty_cells() {
        let field = busy_field();
        let rays = rays(12);
        let p = pass(10, 5);
        let bg = p.loss.background;
        let plain = field.render(&rays.origins, &rays.dirs, &p.sampler, bg, 5);
        let none = field.render_occupied(&rays.origins, &rays.dirs, &p.sampler, bg, 5, None);
        let full = field.render_occupied(&rays.origins, &rays.dirs, &p.sampler, bg, 5, Some(&OccupancyGrid::full()));
        assert_eq!(none.rays, plain);
        assert_eq!(full, none);
        assert_eq!((none.samples_evaluated, none.samples_total), (120, 120));
        let empty = field.render_occupied(&rays.origins, &rays.dirs, &p.sampler, bg, 5, Some(&OccupancyGrid::empty()));
        assert_eq!(empty.samples_evaluated, 0);
        assert!(empty.rays.iter().all(|o| o.rgb == bg && o.acc == 0.0 && o.depth == 0.0));
        // Occupied: the cells holding the even samples of every ray.
        let mut ws = Work::default();
        field.sample_chunk(&rays.origins, &rays.dirs, &p.sampler, None, 0, None, &mut ws);
        let mut grid = OccupancyGrid::empty();
        for c in ws.coords.iter().step_by(2) {
            grid.set(cell_of(*c), true);
        }
        let kept = ws.coords.iter().filter(|c| grid.contains(**c)).count();
        let part = field.render_occupied(&rays.origins, &rays.dirs, &p.sampler, bg, 5, Some(&grid));
        assert_eq!(part.samples_evaluated, kept);
        assert!((60..120).contains(&kept));
        let mut unchanged = 0;
        for (j, (a, b)) in part.rays.iter().zip(&plain).enumerate() {
            if ws.coords[j * 10..(j + 1) * 10].iter().all(|c| grid.contains(*c)) {
                assert_eq!(a, b);
                unchanged += 1;
            } else {
                assert!(a.acc < b.acc);
            }
        }
        eprintln!("occupancy: {kept}/120 samples kept, {unchanged}/12 rays untouched");
    }
}
