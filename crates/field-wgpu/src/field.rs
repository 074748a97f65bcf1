//! One field trained and rendered on the GPU: [`WgpuField`] keeps a
//! field's parameters, gradients and Adam state on the device (its
//! proposal network's too, [`crate::proposal`]) and runs the training
//! iteration of `Field::loss_and_grad` + `Adam::step` for the RGB (MSE),
//! depth (L1), distortion and proposal losses: hash encoding, density
//! network, σ and the colour input, colour network, volume rendering,
//! losses, and every backward, then the optimiser, in one submission; it
//! can also fold the batch's weights into the occupancy statistic
//! (`FieldGrads::cell_max`), and render rays without training
//! ([`WgpuField::render`], `Field::render_occupied`'s values).
//!
//! Sampling is on the host, with the CPU sampler's own code, so the GPU
//! trains on exactly the CPU's samples: evenly spaced (jittered) bins
//! ([`sample_rays`]) or, with a proposal network, bins drawn from the
//! proposal's weights, which the device computes first
//! ([`WgpuField::sample`], [`resample`]; why there, see
//! [`crate::proposal`]). Rendering places evenly spaced samples on the
//! device (every ray shares the same bins); with a proposal network the
//! host draws each ray's bins from the weights the device read back, and
//! the device places the samples. Where the shapes and the adapter allow,
//! one kernel marches each ray through the field's samples
//! ([`crate::march`], [`WgpuField::set_fused_march`]): it skips samples in
//! cells the occupancy grid marks empty and stops at an exactly opaque
//! prefix, with the same values. Otherwise the field's samples go through
//! the separate kernels, which evaluate every sample and give those in
//! empty cells `σ = 0` (the same values as skipping them). Rendering runs
//! the hash encoding fused into the density network (the proposal's too)
//! where the adapter allows ([`crate::fused_encoding`],
//! [`WgpuField::set_fused_encoding`]).
//!
//! The table gradient is deterministic by default (a sort, see
//! [`crate::encoding`]); [`WgpuField::set_deterministic`]`(false)` takes
//! the fast scatter with atomics instead, for live mode, whose sums then
//! vary in their last bits from run to run.
//!
//! Summation orders follow the CPU: the MLP gradients are summed per
//! chunk of `chunk_rays` rays and the chunks in order (as
//! `Field::loss_and_grad`'s chunks), the table gradient per row in
//! (sample, corner) order, the per-ray losses on the host in f64.

use newton_field::reference::to_spherical;
use newton_field::reference::CELLS;
use newton_field::LossConfig;
use newton_field::{reference::midpoints, reference::pdf_edges, SamplerConfig};
use newton_field::{Adam, AdamConfig, Field, LossStats, OccupancyGrid, RayOutput, Rays, Rendered};

use crate::adam::{GpuAdam, Moments};
use crate::context::{Gpu, Kernel, WG};
use crate::encoding::{Encoding, GpuGrid, SortScratch};
use crate::fused::Network;
use crate::fused_encoding::{self, Encoded, EncodedForward};
use crate::loss::{valid_depth, Distortion, Loss, LossScales, RAY_LOSS};
use crate::march::{FusedMarch, MarchBuffers, MARCH_OUT};
use crate::mlp::{MlpBuffers, MlpKernels};
use crate::params::{count, ColorInput, Count, RawBackward};
use crate::proposal::{GpuProposal, ProposalBatch};
use crate::render::{occupancy_words, RaySamples, Render, RenderSamples, SampleBuffers, RAY_GRAD, RAY_OUT};
use crate::shaders::compose;
use crate::GpuError;

/// Spherical-harmonic coefficients of the view direction.
const SH_DIM: usize = newton_field::reference::SH_DIM;

/// Samples per rendering chunk unless the device's buffer limit asks for
/// fewer ([`WgpuField::render_chunk_samples`]).
pub const RENDER_CHUNK_SAMPLES: usize = 1 << 18;

/// The samples of a batch of rays: `samples` per ray, ray-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleBatch {
    pub rays: usize,
    pub samples: usize,
    /// Distance of each sample along its ray (the bin's midpoint).
    pub t: Vec<f32>,
    /// Bin lengths.
    pub delta: Vec<f32>,
    /// `(θ, φ, u)` of each sample, 3 values per sample.
    pub coords: Vec<f32>,
    /// The bins' edges in the sampler's normalised coordinate, `samples +
    /// 1` per ray (the distortion and proposal losses').
    pub s_edges: Vec<f32>,
    /// For a field with a proposal network: the proposal's samples these
    /// were drawn from, and its weights there.
    pub proposal: Option<Box<Proposed>>,
}

/// A proposal network's samples of a batch and its weights at them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Proposed {
    pub samples: SampleBatch,
    /// One per proposal sample.
    pub weights: Vec<f32>,
}

impl SampleBatch {
    fn new(rays: usize, samples: usize) -> SampleBatch {
        SampleBatch {
            rays,
            samples,
            t: vec![0.0; rays * samples],
            delta: vec![0.0; rays * samples],
            coords: vec![0.0; 3 * rays * samples],
            s_edges: vec![0.0; rays * (samples + 1)],
            proposal: None,
        }
    }

    /// Ray `j`'s samples from its bins' edges in distance (its `s_edges`
    /// are set): midpoints, lengths and spherical coordinates, with the
    /// CPU's functions.
    fn place(&mut self, j: usize, t_edges: &[f32], o: [f32; 3], d: [f32; 3]) {
        let n = self.samples;
        let (tm, dl) = (&mut self.t[j * n..(j + 1) * n], &mut self.delta[j * n..(j + 1) * n]);
        midpoints(t_edges, tm, dl);
        for (c, &t) in self.coords[3 * j * n..3 * (j + 1) * n].chunks_exact_mut(3).zip(tm.iter()) {
            c.copy_from_slice(&to_spherical([o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t]));
        }
    }
}

/// `n` evenly spaced bins per ray (`sampler.bins_n`, jittered by `(seed,
/// iteration, ray)` when `jitter` is given) and their samples.
fn even_bins(rays: &Rays<f32>, sampler: &SamplerConfig, n: usize, jitter: Option<(u64, u64)>) -> SampleBatch {
    let b = rays.len().min(rays.dirs.len());
    let mut out = SampleBatch::new(b, n);
    let mut t_edges = vec![0.0f32; n + 1];
    for j in 0..b {
        sampler.bins_n(
            n,
            jitter.map(|(seed, it)| (seed, it, j as u64)),
            &mut out.s_edges[j * (n + 1)..(j + 1) * (n + 1)],
            &mut t_edges,
        );
        out.place(j, &t_edges, rays.origins[j], rays.dirs[j]);
    }
    out
}

/// The samples `Field::loss_and_grad` takes for a field without a proposal
/// network: `sampler.bins` per ray (jittered by `(seed, iteration, ray)`
/// when `jitter` is given), bin midpoints, and their spherical coordinates,
/// with the CPU's own functions and arithmetic. (With a proposal network:
/// [`WgpuField::sample`].)
pub fn sample_rays(
    rays: &Rays<f32>,
    sampler: &SamplerConfig,
    jitter: Option<(u64, u64)>,
) -> Result<SampleBatch, GpuError> {
    sampler.validate()?;
    Ok(even_bins(rays, sampler, sampler.samples, jitter))
}

/// The proposal network's samples of a training batch: `sampler.bins_n`
/// with `proposal_samples` bins per ray, as `Field::loss_and_grad`.
pub fn proposal_bins(
    rays: &Rays<f32>,
    sampler: &SamplerConfig,
    jitter: Option<(u64, u64)>,
) -> Result<SampleBatch, GpuError> {
    sampler.validate()?;
    Ok(even_bins(rays, sampler, sampler.proposal_samples, jitter))
}

/// One ray's field bins drawn from its proposal weights, as the CPU's
/// sampler: `pdf_edges` with the sampler's padding (`key`: the jitter's
/// `(seed, iteration, ray)`, `None` for the strata's midpoints), then each
/// edge's distance in f64.
fn draw_edges(
    sampler: &SamplerConfig,
    p_s_edges: &[f32],
    weights: &[f32],
    key: Option<(u64, u64, u64)>,
    cdf: &mut Vec<f32>,
    s_edges: &mut [f32],
    t_edges: &mut [f32],
) {
    pdf_edges(p_s_edges, weights, sampler.histogram_padding as f32, key, cdf, s_edges);
    for (t, &s) in t_edges.iter_mut().zip(s_edges.iter()) {
        *t = sampler.distance(s as f64) as f32;
    }
}

/// The field's samples of a training batch drawn from its proposal
/// network's `weights` at `proposal` (from [`proposal_bins`]), with the
/// CPU's own functions: `sampler.samples` bins per ray by inverse CDF
/// (jittered by `(seed, iteration, ray)` when `jitter` is given), their
/// midpoints and spherical coordinates. The result carries `proposal` and
/// `weights` ([`SampleBatch::proposal`]).
pub fn resample(
    rays: &Rays<f32>,
    sampler: &SamplerConfig,
    proposal: SampleBatch,
    weights: Vec<f32>,
    jitter: Option<(u64, u64)>,
) -> Result<SampleBatch, GpuError> {
    sampler.validate()?;
    let (b, m, n) = (proposal.rays, proposal.samples, sampler.samples);
    if b > rays.len().min(rays.dirs.len()) || weights.len() != b * m || proposal.s_edges.len() != b * (m + 1) {
        return Err(GpuError::InvalidInput(format!(
            "resample: {} weights and {} edges for {b} rays × {m} proposal samples",
            weights.len(),
            proposal.s_edges.len()
        )));
    }
    let mut out = SampleBatch::new(b, n);
    let (mut t_edges, mut cdf) = (vec![0.0f32; n + 1], Vec::new());
    for j in 0..b {
        let key = jitter.map(|(seed, it)| (seed, it, j as u64));
        let p_s = &proposal.s_edges[j * (m + 1)..(j + 1) * (m + 1)];
        draw_edges(
            sampler,
            p_s,
            &weights[j * m..(j + 1) * m],
            key,
            &mut cdf,
            &mut out.s_edges[j * (n + 1)..(j + 1) * (n + 1)],
            &mut t_edges,
        );
        out.place(j, &t_edges, rays.origins[j], rays.dirs[j]);
    }
    out.proposal = Some(Box::new(Proposed { samples: proposal, weights }));
    Ok(out)
}

/// Per-batch device buffers, sized for `rays × samples`.
struct Batch {
    rays: usize,
    samples: usize,
    coords: wgpu::Buffer,
    t: wgpu::Buffer,
    delta: wgpu::Buffer,
    s_edges: wgpu::Buffer,
    dirs: wgpu::Buffer,
    target_rgb: wgpu::Buffer,
    target_depth: wgpu::Buffer,
    enc: wgpu::Buffer,
    dens: MlpBuffers,
    sigma: wgpu::Buffer,
    col_in: wgpu::Buffer,
    col: MlpBuffers,
    weights: wgpu::Buffer,
    ray_out: wgpu::Buffer,
    ray_grad: wgpu::Buffer,
    ray_loss: wgpu::Buffer,
    ray_dist: wgpu::Buffer,
    d_w: wgpu::Buffer,
    d_sigma: wgpu::Buffer,
    d_rgb: wgpu::Buffer,
    d_col_in: wgpu::Buffer,
    d_raw: wgpu::Buffer,
    d_enc: wgpu::Buffer,
}

impl Batch {
    fn new(gpu: &Gpu, field: &FieldShape, rays: usize, samples: usize) -> Batch {
        let s = rays * samples;
        let (e, dout, cin) = (field.enc_dim, 1 + field.geo, field.geo + SH_DIM);
        Batch {
            rays,
            samples,
            coords: gpu.zeros("coords", 3 * s),
            t: gpu.zeros("t", s),
            delta: gpu.zeros("delta", s),
            s_edges: gpu.zeros("s edges", rays * (samples + 1)),
            dirs: gpu.zeros("dirs", 3 * rays),
            target_rgb: gpu.zeros("target rgb", 3 * rays),
            target_depth: gpu.zeros("target depth", rays),
            enc: gpu.zeros("encoding", s * e),
            dens: MlpBuffers::new(gpu, &field.density, s),
            sigma: gpu.zeros("sigma", s),
            col_in: gpu.zeros("colour input", s * cin),
            col: MlpBuffers::new(gpu, &field.color, s),
            weights: gpu.zeros("weights", s),
            ray_out: gpu.zeros("ray out", rays * RAY_OUT),
            ray_grad: gpu.zeros("ray grad", rays * RAY_GRAD),
            ray_loss: gpu.zeros("ray loss", rays * RAY_LOSS),
            ray_dist: gpu.zeros("ray distortion", rays),
            d_w: gpu.zeros("d weights", s),
            d_sigma: gpu.zeros("d sigma", s),
            d_rgb: gpu.zeros("d rgb", 3 * s),
            d_col_in: gpu.zeros("d colour input", s * cin),
            d_raw: gpu.zeros("d raw", s * dout),
            d_enc: gpu.zeros("d encoding", s * e),
        }
    }
}

/// Rendering's device buffers: the whole call's rays and outputs, and one
/// chunk's samples.
struct RenderBatch {
    /// Rays the ray buffers hold.
    rays: usize,
    /// Rays a chunk may have.
    chunk_rays: usize,
    /// Field samples per ray the bin buffers hold (as shared bins, or per
    /// sample of a chunk with a proposal network).
    bins: usize,
    /// Proposal samples per ray (0 without a proposal network).
    proposal_bins: usize,
    /// Whether the encodings' buffers are allocated (an unfused forward
    /// runs).
    unfused: bool,
    /// Whether the field's per-sample buffers are allocated (the unfused
    /// render runs; the fused march needs none).
    per_sample: bool,
    origins: wgpu::Buffer,
    dirs: wgpu::Buffer,
    out: wgpu::Buffer,
    /// The fused march's output, [`MARCH_OUT`] per ray.
    march_out: wgpu::Buffer,
    t_bins: wgpu::Buffer,
    delta_bins: wgpu::Buffer,
    occupancy: wgpu::Buffer,
    coords: wgpu::Buffer,
    t: wgpu::Buffer,
    delta: wgpu::Buffer,
    keep: wgpu::Buffer,
    enc: wgpu::Buffer,
    dens: MlpBuffers,
    sigma: wgpu::Buffer,
    col_in: wgpu::Buffer,
    col: MlpBuffers,
    weights: wgpu::Buffer,
    ray_out: wgpu::Buffer,
    /// With a proposal network: its chunk buffers and its shared bins.
    proposal: Option<(ProposalBatch, wgpu::Buffer, wgpu::Buffer)>,
}

impl RenderBatch {
    /// For `rays` rays in chunks of `chunk_rays`, `bins` field samples per
    /// ray and, with `proposal`, `proposal_bins` proposal samples; the
    /// encodings' buffers only if `unfused`, the field's per-sample
    /// buffers only if `per_sample`.
    #[allow(clippy::too_many_arguments)]
    fn new(
        gpu: &Gpu,
        field: &FieldShape,
        rays: usize,
        chunk_rays: usize,
        bins: usize,
        proposal: Option<&GpuProposal>,
        proposal_bins: usize,
        unfused: bool,
        per_sample: bool,
    ) -> RenderBatch {
        let samples = chunk_rays * bins;
        // The per-sample buffers of the unfused render (one value when the
        // march runs instead: empty bindings are invalid).
        let s = if per_sample { samples } else { 1 };
        // Bins drawn per ray come as one value per sample.
        let bin_values = if proposal.is_some() { samples } else { bins };
        RenderBatch {
            rays,
            chunk_rays,
            bins,
            proposal_bins,
            unfused,
            per_sample,
            origins: gpu.zeros("render origins", 3 * rays),
            dirs: gpu.zeros("render dirs", 3 * rays),
            out: gpu.zeros("render out", RAY_OUT * rays),
            march_out: gpu.zeros("march out", MARCH_OUT * rays),
            t_bins: gpu.zeros("render t bins", bin_values),
            delta_bins: gpu.zeros("render delta bins", bin_values),
            occupancy: gpu.zeros("occupancy", CELLS / 32),
            coords: gpu.zeros("render coords", 3 * s),
            t: gpu.zeros("render t", s),
            delta: gpu.zeros("render delta", s),
            keep: gpu.zeros("render keep", s),
            enc: gpu.zeros("render encoding", if unfused && per_sample { s * field.enc_dim } else { 1 }),
            dens: MlpBuffers::forward_only(gpu, &field.density, s),
            sigma: gpu.zeros("render sigma", s),
            col_in: gpu.zeros("render colour input", s * (field.geo + SH_DIM)),
            col: MlpBuffers::forward_only(gpu, &field.color, s),
            weights: gpu.zeros("render weights", s),
            // A chunk has at most one ray per sample.
            ray_out: gpu.zeros("render ray out", RAY_OUT * s),
            proposal: proposal.map(|p| {
                let batch = ProposalBatch::new(gpu, p, chunk_rays, proposal_bins, false, unfused);
                (
                    batch,
                    gpu.zeros("render proposal t bins", proposal_bins),
                    gpu.zeros("render proposal delta bins", proposal_bins),
                )
            }),
        }
    }

    /// Whether these buffers fit a call of `rays` rays in chunks of
    /// `chunk_rays`, `bins` and `proposal_bins` samples per ray (the
    /// proposal's buffers are laid out by their samples per ray), with an
    /// unfused forward if `unfused` and the unfused render if `per_sample`.
    fn fits(
        &self,
        rays: usize,
        chunk_rays: usize,
        bins: usize,
        proposal_bins: usize,
        unfused: bool,
        per_sample: bool,
    ) -> bool {
        self.rays >= rays
            && self.chunk_rays >= chunk_rays
            && self.bins >= bins
            && self.proposal_bins == proposal_bins
            && (self.unfused || !unfused)
            && (self.per_sample || !per_sample)
    }
}

/// The sizes the kernels need.
struct FieldShape {
    enc_dim: usize,
    geo: usize,
    density: newton_field::reference::MlpLayout,
    color: newton_field::reference::MlpLayout,
    /// The proposal network's encoding width and MLP, if there is one.
    proposal: Option<(usize, newton_field::reference::MlpLayout)>,
}

impl FieldShape {
    /// The most 32-bit values one sample needs in any one buffer.
    fn widest(&self) -> usize {
        let widest = |l: &newton_field::reference::MlpLayout| {
            l.layers.iter().map(|l| l.inputs.max(l.outputs)).max().unwrap_or(1)
        };
        let proposal = self.proposal.as_ref().map_or(1, |(e, l)| (*e).max(widest(l)));
        self.enc_dim.max(self.geo + SH_DIM).max(widest(&self.density)).max(widest(&self.color)).max(3).max(proposal)
    }
}

/// The gradient of the last [`WgpuField::loss_and_grad`], read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Gradients {
    pub table: Vec<f32>,
    /// One flag per table row: 1 where the row received gradient.
    pub touched: Vec<u32>,
    pub density: Vec<f32>,
    pub color: Vec<f32>,
    /// The proposal network's table gradient, touched rows and MLP
    /// gradient (empty without one).
    pub proposal_table: Vec<f32>,
    pub proposal_touched: Vec<u32>,
    pub proposal_mlp: Vec<f32>,
}

/// What [`WgpuField::train_step_with`] reads back besides the losses (in
/// the same round trip).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Readback {
    /// The batch's largest weight per occupancy cell.
    pub cell_max: bool,
    /// The parameters after the step (then [`WgpuField::host`] is
    /// current).
    pub params: bool,
}

/// The result of [`WgpuField::train_step_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    pub stats: LossStats,
    /// `FieldGrads::cell_max` of the batch (`CELLS` values), if asked for.
    pub cell_max: Option<Vec<f32>>,
}

/// Row step counts as the kernels keep them (32-bit words).
fn widened(steps: &[u16]) -> Vec<u32> {
    steps.iter().map(|&k| u32::from(k)).collect()
}

/// A device row step count as [`Adam`] keeps it: stopped at
/// [`newton_field::STEP_CAP`], from which the bias correction is 1.0.
fn narrowed(k: u32) -> u16 {
    u16::try_from(k).unwrap_or(newton_field::STEP_CAP)
}

/// A field's parameters, gradients and optimiser state on the device.
pub struct WgpuField {
    pub gpu: Gpu,
    /// Samples per rendering chunk (bounded by the device's largest
    /// storage binding).
    pub render_chunk_samples: usize,
    /// The host copy: configuration, layout, and the parameters as last
    /// uploaded or read back ([`WgpuField::host`] says whether they are
    /// current).
    host: Field<f32>,
    synced: bool,
    /// The host copy was changed through [`WgpuField::host_mut`] and not
    /// uploaded yet.
    edited: bool,
    shape: FieldShape,
    grid: GpuGrid,
    table: wgpu::Buffer,
    density: wgpu::Buffer,
    color: wgpu::Buffer,
    g_table: wgpu::Buffer,
    g_density: wgpu::Buffer,
    g_color: wgpu::Buffer,
    touched: wgpu::Buffer,
    row_steps: wgpu::Buffer,
    m_table: Moments,
    m_density: Moments,
    m_color: Moments,
    adam: GpuAdam,
    encoding: Encoding,
    mlp: MlpKernels,
    density_net: Network,
    color_net: Network,
    /// The encoding fused into the density network, where the shapes and
    /// the adapter allow it.
    fused_density: Option<EncodedForward>,
    /// Whether rendering takes the fused kernels where there are some.
    use_fused: bool,
    /// The fused ray march, where the shapes and the adapter allow it.
    march: Option<FusedMarch>,
    /// Whether rendering takes the fused march where there is one.
    use_march: bool,
    proposal: Option<GpuProposal>,
    /// The proposal samples whose forward the proposal's training batch
    /// holds, while the parameters have not changed since.
    proposed: Option<SampleBatch>,
    render: Render,
    render_samples: RenderSamples,
    loss: Loss,
    distortion: Distortion,
    color_input: Kernel,
    raw_backward: Kernel,
    cell_max: Kernel,
    cells: wgpu::Buffer,
    /// Fills the colour input's mask binding when nothing is masked.
    no_mask: wgpu::Buffer,
    sort: SortScratch,
    batch: Option<Batch>,
    render_batch: Option<RenderBatch>,
}

impl WgpuField {
    /// Uploads `field` with fresh Adam state.
    pub fn new(gpu: Gpu, field: &Field<f32>, adam: AdamConfig) -> Result<WgpuField, GpuError> {
        let shape = FieldShape {
            enc_dim: field.grid.output_dim(),
            geo: field.config.geo_features,
            density: field.density.layout.clone(),
            color: field.color.layout.clone(),
            proposal: field.proposal.as_ref().map(|p| (p.grid.output_dim(), p.mlp.layout.clone())),
        };
        let grid = GpuGrid::new(&gpu, &field.grid)?;
        let rows = field.grid.total_rows;
        let max_rows = field.grid.levels.iter().map(|l| l.rows).max().unwrap_or(1);
        let binding = gpu.limits.max_storage_buffer_binding_size.min(gpu.limits.max_buffer_size);
        let render_chunk_samples = ((binding / (4 * shape.widest() as u64)) as usize).clamp(1, RENDER_CHUNK_SAMPLES);
        Ok(WgpuField {
            table: gpu.upload_f32("table", &field.table),
            density: gpu.upload_f32("density params", &field.density.params),
            color: gpu.upload_f32("colour params", &field.color.params),
            g_table: gpu.zeros("table grad", field.table.len()),
            g_density: gpu.zeros("density grad", field.density.params.len()),
            g_color: gpu.zeros("colour grad", field.color.params.len()),
            touched: gpu.zeros("touched", rows),
            row_steps: gpu.zeros("row steps", rows),
            m_table: Moments::new(&gpu, field.table.len()),
            m_density: Moments::new(&gpu, field.density.params.len()),
            m_color: Moments::new(&gpu, field.color.params.len()),
            adam: GpuAdam::new(&gpu, adam)?,
            encoding: Encoding::new(&gpu)?,
            mlp: MlpKernels::new(&gpu)?,
            density_net: Network::new(&gpu, &shape.density)?,
            color_net: Network::new(&gpu, &shape.color)?,
            fused_density: EncodedForward::new(&gpu, &field.grid, &shape.density)?,
            use_fused: true,
            march: FusedMarch::new(&gpu, &field.grid, &shape.density, &shape.color, shape.geo)?,
            use_march: true,
            proposal: match &field.proposal {
                Some(p) => Some(GpuProposal::new(&gpu, p)?),
                None => None,
            },
            proposed: None,
            render: Render::new(&gpu)?,
            render_samples: RenderSamples::new(&gpu)?,
            loss: Loss::new(&gpu)?,
            distortion: Distortion::new(&gpu)?,
            color_input: Kernel::new(&gpu, "field_color_input", &compose("field_color_input")?, "main", WG)?,
            raw_backward: Kernel::new(&gpu, "field_raw_backward", &compose("field_raw_backward")?, "main", WG)?,
            cell_max: Kernel::new(&gpu, "cell_max", &compose("cell_max")?, "main", WG)?,
            cells: gpu.zeros("cell max", CELLS),
            no_mask: gpu.zeros("no mask", 1),
            sort: SortScratch::new(&gpu, 1, max_rows),
            batch: None,
            render_batch: None,
            render_chunk_samples,
            host: field.clone(),
            synced: true,
            edited: false,
            shape,
            grid,
            gpu,
        })
    }

    /// Iterations Adam has taken.
    pub fn step_count(&self) -> u64 {
        self.adam.step
    }

    /// The optimiser's configuration.
    pub fn adam_config(&self) -> &AdamConfig {
        &self.adam.config
    }

    /// Whether the table gradients (the field's and the proposal's) are
    /// summed in a fixed order (the default: the same bits every run) or
    /// scattered with atomics (`false`: faster, for live mode; the sums,
    /// and so the parameters, then vary in their last bits from run to
    /// run). See `encoding.rs`.
    pub fn set_deterministic(&mut self, deterministic: bool) {
        self.encoding.deterministic = deterministic;
    }

    pub fn deterministic(&self) -> bool {
        self.encoding.deterministic
    }

    /// Whether rendering runs the hash encoding fused into the density
    /// network (and the proposal network) where the adapter allows (the
    /// default), or the separate kernels (`false`; for comparisons). The
    /// values are the same.
    pub fn set_fused_encoding(&mut self, fused: bool) {
        self.use_fused = fused;
    }

    /// Whether rendering runs a fused encoding kernel (the switch is on
    /// and there is one for the density network or the proposal's).
    pub fn fused_encoding(&self) -> bool {
        self.use_fused && (self.fused_density.is_some() || self.proposal.as_ref().is_some_and(|p| p.fused.is_some()))
    }

    /// Whether rendering marches each ray in one fused kernel where the
    /// shapes and the adapter allow (`march.rs`; the default), or
    /// runs the field's samples through the separate kernels (`false`;
    /// for comparisons). The march includes the fused encoding, so
    /// [`WgpuField::set_fused_encoding`]`(false)` turns it off too. The
    /// values are the same.
    pub fn set_fused_march(&mut self, fused: bool) {
        self.use_march = fused;
    }

    /// Whether rendering runs the fused march (both switches are on and
    /// the shapes and the adapter allow it).
    pub fn fused_march(&self) -> bool {
        self.use_march && self.use_fused && self.march.is_some()
    }

    /// The field as on the device, when the host copy is current (after
    /// [`WgpuField::new`], [`WgpuField::set_params`] or a step that read
    /// the parameters back); `None` after a step that did not.
    pub fn host(&self) -> Option<&Field<f32>> {
        self.synced.then_some(&self.host)
    }

    /// Whether `field` has this one's configuration (the same buffers fit).
    pub fn same_shape(&self, field: &Field<f32>) -> bool {
        let proposal = |f: &Field<f32>| {
            f.proposal.as_ref().map(|p| (p.grid.clone(), p.mlp.layout.clone(), p.table.len(), p.mlp.params.len()))
        };
        field.config == self.host.config
            && field.grid == self.host.grid
            && field.density.layout == self.host.density.layout
            && field.color.layout == self.host.color.layout
            && proposal(field) == proposal(&self.host)
    }

    /// Replaces the parameters by `field`'s (same configuration), keeping
    /// the optimiser state.
    pub fn set_params(&mut self, field: &Field<f32>) -> Result<(), GpuError> {
        if !self.same_shape(field) {
            return Err(GpuError::InvalidInput(
                "set_params: the field's configuration differs from the device's".into(),
            ));
        }
        self.gpu.write_f32(&self.table, 0, &field.table);
        self.gpu.write_f32(&self.density, 0, &field.density.params);
        self.gpu.write_f32(&self.color, 0, &field.color.params);
        if let (Some(gp), Some(p)) = (&self.proposal, &field.proposal) {
            gp.upload(&self.gpu, p);
        }
        self.proposed = None;
        self.host.clone_from(field);
        self.synced = true;
        self.edited = false;
        Ok(())
    }

    /// The host copy of the parameters, to change; they are uploaded by
    /// [`WgpuField::upload_edits`] (read back first if a step left them
    /// on the device only).
    pub fn host_mut(&mut self) -> Result<&mut Field<f32>, GpuError> {
        self.sync_host()?;
        self.edited = true;
        Ok(&mut self.host)
    }

    /// Uploads the parameters changed through [`WgpuField::host_mut`], if
    /// any (the optimiser state stays).
    pub fn upload_edits(&mut self) {
        if std::mem::take(&mut self.edited) {
            self.gpu.write_f32(&self.table, 0, &self.host.table);
            self.gpu.write_f32(&self.density, 0, &self.host.density.params);
            self.gpu.write_f32(&self.color, 0, &self.host.color.params);
            if let (Some(gp), Some(p)) = (&self.proposal, &self.host.proposal) {
                gp.upload(&self.gpu, p);
            }
            self.proposed = None;
        }
    }

    /// Takes over `adam`'s state (moments, row step counts, step count and
    /// configuration) for the field's parameters; accumulated gradients
    /// are dropped.
    pub fn set_optimizer(&mut self, adam: &Adam<f32>) -> Result<(), GpuError> {
        if !adam.fits(&self.host) {
            return Err(GpuError::InvalidInput("the optimiser's state does not fit the field".into()));
        }
        self.reset_optimizer(adam.config.clone())?;
        let s = adam.state();
        for (moments, m, v) in [
            (&self.m_table, s.table_m, s.table_v),
            (&self.m_density, s.density_m, s.density_v),
            (&self.m_color, s.color_m, s.color_v),
        ] {
            self.gpu.write_f32(&moments.m, 0, m);
            self.gpu.write_f32(&moments.v, 0, v);
        }
        self.gpu.write_u32(&self.row_steps, 0, &widened(s.row_steps));
        if let Some(gp) = &self.proposal {
            gp.write_optimizer(
                &self.gpu,
                (s.proposal_table_m, s.proposal_table_v),
                (s.proposal_mlp_m, s.proposal_mlp_v),
                &widened(s.proposal_row_steps),
            );
        }
        self.adam.restore(&self.gpu, adam.config.clone(), adam.step);
        Ok(())
    }

    /// The optimiser's state read back: moments, row step counts, step
    /// count and configuration.
    pub fn optimizer(&self) -> Result<Adam<f32>, GpuError> {
        let mut adam = Adam::new(self.adam.config.clone(), &self.host);
        adam.step = self.adam.step;
        let rows = self.host.grid.total_rows;
        let mut reads = vec![
            (&self.m_table.m, self.m_table.len),
            (&self.m_table.v, self.m_table.len),
            (&self.m_density.m, self.m_density.len),
            (&self.m_density.v, self.m_density.len),
            (&self.m_color.m, self.m_color.len),
            (&self.m_color.v, self.m_color.len),
            (&self.row_steps, rows),
        ];
        if let (Some(gp), Some(p)) = (&self.proposal, &self.host.proposal) {
            reads.extend(gp.optimizer_reads(p.grid.total_rows));
        }
        let mut words = self.gpu.read_many(&reads)?.into_iter();
        let mut next = || words.next().unwrap_or_default();
        let s = adam.state_mut();
        let floats = |dst: &mut [f32], src: Vec<u32>| dst.iter_mut().zip(src).for_each(|(d, w)| *d = f32::from_bits(w));
        for dst in [s.table_m, s.table_v, s.density_m, s.density_v, s.color_m, s.color_v] {
            floats(dst, next());
        }
        s.row_steps.iter_mut().zip(next()).for_each(|(d, w)| *d = narrowed(w));
        if self.proposal.is_some() {
            floats(s.proposal_table_m, next());
            floats(s.proposal_table_v, next());
            floats(s.proposal_mlp_m, next());
            floats(s.proposal_mlp_v, next());
            s.proposal_row_steps.iter_mut().zip(next()).for_each(|(d, w)| *d = narrowed(w));
        }
        Ok(adam)
    }

    /// Fresh optimiser state (zero moments and step counts) with `config`;
    /// any accumulated gradient is dropped.
    pub fn reset_optimizer(&mut self, config: AdamConfig) -> Result<(), GpuError> {
        let mut enc = self.gpu.encoder();
        for b in
            [&self.m_table.m, &self.m_table.v, &self.m_density.m, &self.m_density.v, &self.m_color.m, &self.m_color.v]
        {
            enc.clear_buffer(b, 0, None);
        }
        for b in [&self.g_table, &self.g_density, &self.g_color, &self.touched, &self.row_steps] {
            enc.clear_buffer(b, 0, None);
        }
        if let Some(p) = &self.proposal {
            p.record_clear(&mut enc);
        }
        self.gpu.submit(enc)?;
        self.adam.reset(config);
        Ok(())
    }

    /// Changes the optimiser's configuration (learning-rate schedule,
    /// β's, ε), keeping its state.
    pub fn set_adam_config(&mut self, config: AdamConfig) {
        if config != self.adam.config {
            self.adam.set_config(&self.gpu, config);
        }
    }

    /// The samples of a training batch: for a field without a proposal
    /// network [`sample_rays`]; with one, its evenly spaced bins
    /// ([`proposal_bins`]), its weights there computed on the device and
    /// read back, and the field's bins drawn from them on the host
    /// ([`resample`]). The proposal's forward stays on the device for the
    /// next [`WgpuField::loss_and_grad`] on these samples.
    pub fn sample(
        &mut self,
        rays: &Rays<f32>,
        sampler: &SamplerConfig,
        jitter: Option<(u64, u64)>,
    ) -> Result<SampleBatch, GpuError> {
        self.upload_edits();
        let Some(prop) = self.proposal.as_mut() else {
            return sample_rays(rays, sampler, jitter);
        };
        let bins = proposal_bins(rays, sampler, jitter)?;
        let mut enc = self.gpu.encoder();
        prop.record_train_forward(&self.gpu, &mut enc, &self.encoding, &self.mlp, &bins)?;
        self.gpu.submit(enc)?;
        let weights = self.gpu.read_f32(&prop.train_batch()?.weights, bins.rays * bins.samples)?;
        self.proposed = Some(bins.clone());
        resample(rays, sampler, bins, weights, jitter)
    }

    /// Adds the gradient of the RGB + depth + distortion (+ proposal) loss
    /// of `rays` at `samples` to the device's gradient buffers, and
    /// returns the losses as `Field::loss_and_grad` does. `samples`: from
    /// [`sample_rays`] without a proposal network; with one, from
    /// [`WgpuField::sample`] or [`resample`] (the proposal runs again on
    /// the device unless its forward of these samples is still there).
    /// `chunk_rays` sets the MLP gradients' reduction chunks (the CPU's
    /// `PassConfig::chunk_rays`, for the same summation order).
    pub fn loss_and_grad(
        &mut self,
        rays: &Rays<f32>,
        samples: &SampleBatch,
        loss: &LossConfig,
        chunk_rays: usize,
    ) -> Result<LossStats, GpuError> {
        self.upload_edits();
        let mut enc = self.gpu.encoder();
        let depth_rays = self.record_loss_and_grad(&mut enc, rays, samples, loss, chunk_rays, false)?;
        self.gpu.submit(enc)?;
        Ok(self.read_step(samples, depth_rays, loss, Readback::default())?.stats)
    }

    /// Applies the accumulated gradient (Adam, lazy on the table) and
    /// clears it.
    pub fn step(&mut self) -> Result<(), GpuError> {
        let mut enc = self.gpu.encoder();
        self.record_step(&mut enc)?;
        self.synced = false;
        self.gpu.submit(enc)
    }

    /// [`WgpuField::loss_and_grad`] then [`WgpuField::step`], in one
    /// submission.
    pub fn train_step(
        &mut self,
        rays: &Rays<f32>,
        samples: &SampleBatch,
        loss: &LossConfig,
        chunk_rays: usize,
    ) -> Result<LossStats, GpuError> {
        Ok(self.train_step_with(rays, samples, loss, chunk_rays, Readback::default())?.stats)
    }

    /// [`WgpuField::train_step`], also reading back what `read` asks for
    /// (in the losses' round trip).
    pub fn train_step_with(
        &mut self,
        rays: &Rays<f32>,
        samples: &SampleBatch,
        loss: &LossConfig,
        chunk_rays: usize,
        read: Readback,
    ) -> Result<StepOutput, GpuError> {
        self.upload_edits();
        let mut enc = self.gpu.encoder();
        let depth_rays = self.record_loss_and_grad(&mut enc, rays, samples, loss, chunk_rays, read.cell_max)?;
        self.record_step(&mut enc)?;
        self.synced = false;
        self.gpu.submit(enc)?;
        self.read_step(samples, depth_rays, loss, read)
    }

    fn record_step(&mut self, enc: &mut wgpu::CommandEncoder) -> Result<(), GpuError> {
        let rates = self.adam.begin_step(&self.gpu);
        let (rows, f) = (self.host.grid.total_rows, self.host.grid.config.features);
        self.adam.record_rows(
            &self.gpu,
            enc,
            rates,
            rows,
            f,
            &self.table,
            &self.m_table,
            &self.g_table,
            &self.touched,
            &self.row_steps,
        )?;
        self.adam.record_dense(&self.gpu, enc, rates, &self.density, &self.m_density, &self.g_density)?;
        self.adam.record_dense(&self.gpu, enc, rates, &self.color, &self.m_color, &self.g_color)?;
        if let Some(p) = &self.proposal {
            p.record_step(&self.gpu, enc, &self.adam, rates)?;
        }
        // The proposal's forward was of the old parameters.
        self.proposed = None;
        Ok(())
    }

    /// Records the whole forward and backward (and, if `cells`, the
    /// occupancy statistic); returns the count of rays with a valid depth.
    fn record_loss_and_grad(
        &mut self,
        enc: &mut wgpu::CommandEncoder,
        rays: &Rays<f32>,
        samples: &SampleBatch,
        loss: &LossConfig,
        chunk_rays: usize,
        cells: bool,
    ) -> Result<usize, GpuError> {
        let b = rays.checked_len().map_err(GpuError::InvalidInput)?;
        let n = samples.samples;
        if samples.rays != b
            || n == 0
            || samples.t.len() != b * n
            || samples.delta.len() != b * n
            || samples.coords.len() != 3 * b * n
            || samples.s_edges.len() != b * (n + 1)
        {
            return Err(GpuError::InvalidInput(format!(
                "samples: {} rays × {} samples do not match {b} rays",
                samples.rays, n
            )));
        }
        let gpu = &self.gpu;
        if let Some(prop) = self.proposal.as_mut() {
            let Some(p) = samples.proposal.as_deref() else {
                return Err(GpuError::InvalidInput("a field with a proposal network trains on samples drawn from it: take them from WgpuField::sample (or resample)".into()));
            };
            let ps = &p.samples;
            let m = ps.samples;
            if ps.rays != b
                || m == 0
                || ps.coords.len() != 3 * b * m
                || ps.delta.len() != b * m
                || ps.s_edges.len() != b * (m + 1)
            {
                return Err(GpuError::InvalidInput(format!(
                    "proposal samples: {} rays × {m} samples do not match {b} rays",
                    ps.rays
                )));
            }
            if self.proposed.as_ref() != Some(ps) {
                prop.record_train_forward(gpu, enc, &self.encoding, &self.mlp, ps)?;
                self.proposed = Some(ps.clone());
            }
        }
        let s = b * n;
        if self.batch.as_ref().is_none_or(|bt| bt.rays < b || bt.samples != n) {
            self.batch = Some(Batch::new(gpu, &self.shape, b, n));
        }
        let Some(bt) = self.batch.as_mut() else {
            return Err(GpuError::InvalidInput("no batch buffers".into()));
        };
        gpu.write_f32(&bt.coords, 0, &samples.coords);
        gpu.write_f32(&bt.t, 0, &samples.t);
        gpu.write_f32(&bt.delta, 0, &samples.delta);
        gpu.write_f32(&bt.s_edges, 0, &samples.s_edges);
        gpu.write_f32(&bt.dirs, 0, &rays.dirs.concat());
        gpu.write_f32(&bt.target_rgb, 0, &rays.rgb.concat());
        gpu.write_f32(&bt.target_depth, 0, &rays.depth);
        let depth_rays = rays.depth.iter().filter(|&&d| valid_depth(d)).count();
        let scales = LossScales::for_batch(b, depth_rays, loss.depth_weight);
        let dist_scale = (loss.distortion_weight / b as f64) as f32;
        // The proposal loss is a mean over rays and field samples.
        let prop_scale = (loss.proposal_weight / s as f64) as f32;
        let bg = loss.background.map(|v| v as f32);
        let sh = &self.shape;
        // Forward.
        self.encoding.record_forward(gpu, enc, &self.grid, &self.table, &bt.coords, &bt.enc, s)?;
        self.density_net.record_forward(gpu, enc, &self.mlp, &self.density, &bt.enc, s, &bt.dens)?;
        let raw = bt.dens.output().ok_or_else(|| GpuError::InvalidInput("density network without layers".into()))?;
        let p = ColorInput { n: count(s)?, samples: count(n)?, geo: count(sh.geo)?, ray_offset: 0, masked: 0 };
        self.color_input.record(gpu, enc, &p, &[raw, &bt.dirs, &bt.sigma, &bt.col_in, &self.no_mask], s as u64)?;
        self.color_net.record_forward(gpu, enc, &self.mlp, &self.color, &bt.col_in, s, &bt.col)?;
        let rgb = bt.col.output().ok_or_else(|| GpuError::InvalidInput("colour network without layers".into()))?;
        let rs = RaySamples { rays: b, samples: n, sigma: &bt.sigma, rgb, t: &bt.t, delta: &bt.delta };
        self.render.record_forward(gpu, enc, &rs, bg, &bt.weights, &bt.ray_out)?;
        self.loss.record(
            gpu,
            enc,
            b,
            scales,
            &bt.ray_out,
            &bt.target_rgb,
            &bt.target_depth,
            &bt.ray_grad,
            &bt.ray_loss,
        )?;
        self.distortion.record(gpu, enc, b, n, dist_scale, &bt.weights, &bt.s_edges, &bt.d_w, &bt.ray_dist)?;
        if cells {
            enc.clear_buffer(&self.cells, 0, None);
            self.cell_max.record(
                gpu,
                enc,
                &Count { n: count(s)? },
                &[&bt.coords, &bt.weights, &self.cells],
                s as u64,
            )?;
        }
        // Backward.
        self.render.record_backward(
            gpu,
            enc,
            &rs,
            bg,
            &bt.weights,
            &bt.ray_grad,
            Some(&bt.d_w),
            &bt.d_sigma,
            &bt.d_rgb,
        )?;
        self.mlp.chunk = chunk_rays.max(1) * n;
        self.color_net.record_backward(
            gpu,
            enc,
            &self.mlp,
            &self.color,
            &bt.col_in,
            s,
            &mut bt.col,
            &bt.d_rgb,
            Some(&bt.d_col_in),
            &self.g_color,
        )?;
        let p = RawBackward { n: count(s)?, geo: count(sh.geo)? };
        self.raw_backward.record(gpu, enc, &p, &[&bt.d_sigma, &bt.sigma, &bt.d_col_in, &bt.d_raw], s as u64)?;
        self.density_net.record_backward(
            gpu,
            enc,
            &self.mlp,
            &self.density,
            &bt.enc,
            s,
            &mut bt.dens,
            &bt.d_raw,
            Some(&bt.d_enc),
            &self.g_density,
        )?;
        self.encoding.record_backward(
            gpu,
            enc,
            &self.grid,
            &bt.coords,
            &bt.d_enc,
            s,
            &self.g_table,
            &self.touched,
            &mut self.sort,
        )?;
        if let Some(prop) = self.proposal.as_mut() {
            prop.record_backward(
                gpu,
                enc,
                &self.encoding,
                &mut self.mlp,
                &mut self.sort,
                &bt.s_edges,
                &bt.weights,
                b,
                n,
                prop_scale,
                chunk_rays,
            )?;
        }
        Ok(depth_rays)
    }

    /// The parameter buffers and their lengths, in the order
    /// [`WgpuField::take_params`] reads them.
    fn param_reads(&self) -> Vec<(&wgpu::Buffer, usize)> {
        let h = &self.host;
        let mut reads = vec![
            (&self.table, h.table.len()),
            (&self.density, h.density.params.len()),
            (&self.color, h.color.params.len()),
        ];
        if let Some(p) = &self.proposal {
            reads.extend(p.param_reads());
        }
        reads
    }

    /// Sets `field`'s parameters from the read-back values of
    /// [`WgpuField::param_reads`].
    fn take_params(field: &mut Field<f32>, words: &mut impl Iterator<Item = Vec<u32>>) {
        let mut next = || words.next().unwrap_or_default().into_iter().map(f32::from_bits).collect::<Vec<f32>>();
        field.table = next();
        field.density.params = next();
        field.color.params = next();
        if let Some(p) = field.proposal.as_mut() {
            p.table = next();
            p.mlp.params = next();
        }
    }

    /// Reads the losses (and what `read` asks for) in one round trip.
    fn read_step(
        &mut self,
        samples: &SampleBatch,
        depth_rays: usize,
        loss: &LossConfig,
        read: Readback,
    ) -> Result<StepOutput, GpuError> {
        let b = samples.rays;
        let Some(bt) = self.batch.as_ref() else {
            return Err(GpuError::InvalidInput("no batch has run".into()));
        };
        let mut reads = vec![(&bt.ray_loss, b * RAY_LOSS), (&bt.ray_dist, b)];
        if let Some(p) = &self.proposal {
            reads.push((&p.train_batch()?.value, b));
        }
        if read.cell_max {
            reads.push((&self.cells, CELLS));
        }
        if read.params {
            reads.extend(self.param_reads());
        }
        let mut words = self.gpu.read_many(&reads)?.into_iter();
        let mut next_f32 = || words.next().unwrap_or_default().into_iter().map(f32::from_bits).collect::<Vec<f32>>();
        let per_ray = next_f32();
        let per_ray_dist = next_f32();
        let per_ray_prop = if self.proposal.is_some() { next_f32() } else { Vec::new() };
        let cell_max = read.cell_max.then(&mut next_f32);
        if read.params {
            Self::take_params(&mut self.host, &mut words);
            self.synced = true;
        }
        let (mut rgb_sq, mut depth_abs) = (0.0f64, 0.0f64);
        for r in per_ray.chunks_exact(RAY_LOSS) {
            rgb_sq += r[0] as f64;
            depth_abs += r[1] as f64;
        }
        let dist: f64 = per_ray_dist.iter().map(|&v| v as f64).sum();
        let prop: f64 = per_ray_prop.iter().map(|&v| v as f64).sum();
        let rgb_mse = rgb_sq / (3.0 * b as f64);
        let depth_l1 = if depth_rays > 0 { depth_abs / depth_rays as f64 } else { 0.0 };
        let distortion = dist / b as f64;
        let proposal = prop / (b * samples.samples) as f64;
        let stats = LossStats {
            total: rgb_mse
                + loss.depth_weight * depth_l1
                + loss.distortion_weight * distortion
                + loss.proposal_weight * proposal,
            rgb_mse,
            depth_l1,
            distortion,
            proposal,
            rays: b,
            depth_rays,
            samples: b * samples.samples,
        };
        Ok(StepOutput { stats, cell_max })
    }

    /// Renders rays (anchor frame, unit directions) as
    /// `Field::render_occupied` does: `sampler.samples` evenly spaced bins
    /// per ray (no jitter), or, with a proposal network, bins at the
    /// midpoints of the strata of its weights' CDF (the weights computed on
    /// the device, read back per chunk, the bins drawn on the host);
    /// samples in cells `occupancy` marks empty taken as empty (the
    /// proposal's too). The fused march ([`WgpuField::set_fused_march`])
    /// evaluates only the field samples in occupied cells up to an exactly
    /// opaque prefix and counts them in `samples_evaluated`; the unfused
    /// kernels evaluate every field sample (the networks run on skipped
    /// samples too; their σ is then set to 0), so `samples_evaluated` is
    /// then `samples_total`. The values are the same. The encodings run
    /// fused into the networks where they can
    /// ([`WgpuField::set_fused_encoding`]).
    pub fn render(
        &mut self,
        origins: &[[f32; 3]],
        dirs: &[[f32; 3]],
        sampler: &SamplerConfig,
        background: [f32; 3],
        occupancy: Option<&OccupancyGrid>,
    ) -> Result<Rendered<f32>, GpuError> {
        self.upload_edits();
        sampler.validate()?;
        let n = sampler.samples;
        let m = if self.proposal.is_some() { sampler.proposal_samples } else { 0 };
        let b = origins.len().min(dirs.len());
        if b == 0 {
            return Ok(Rendered { rays: Vec::new(), samples_evaluated: 0, samples_total: 0 });
        }
        // Evenly spaced bins: the field's, or the proposal's.
        let shared = if m > 0 { m } else { n };
        let (mut s_edges, mut t_edges) = (vec![0.0f32; shared + 1], vec![0.0f32; shared + 1]);
        sampler.bins_n(shared, None, &mut s_edges, &mut t_edges);
        let (mut t_bins, mut delta_bins) = (vec![0.0f32; shared], vec![0.0f32; shared]);
        midpoints(&t_edges, &mut t_bins, &mut delta_bins);
        let masked = occupancy.is_some_and(|g| !g.is_full());
        let chunk_rays = (self.render_chunk_samples / n.max(m)).clamp(1, b);
        let gpu = &self.gpu;
        let fused_density = self.fused_density.as_ref().filter(|_| self.use_fused);
        let march = self.march.as_ref().filter(|_| self.use_march && self.use_fused);
        let per_sample = march.is_none();
        let unfused = (per_sample && fused_density.is_none())
            || self.proposal.as_ref().is_some_and(|p| p.fused.is_none() || !self.use_fused);
        if self.render_batch.as_ref().is_none_or(|rb| !rb.fits(b, chunk_rays, n, m, unfused, per_sample)) {
            let (r0, c0, n0) = self.render_batch.as_ref().map_or((0, 0, 0), |rb| (rb.rays, rb.chunk_rays, rb.bins));
            // Keep what the buffers already hold (switching paths back and
            // forth reallocates once).
            let (u0, p0) = self.render_batch.as_ref().map_or((false, false), |rb| (rb.unfused, rb.per_sample));
            self.render_batch = Some(RenderBatch::new(
                gpu,
                &self.shape,
                b.max(r0),
                chunk_rays.max(c0),
                n.max(n0),
                self.proposal.as_ref(),
                m,
                unfused || u0,
                per_sample || p0,
            ));
        }
        let Some(rb) = self.render_batch.as_ref() else {
            return Err(GpuError::InvalidInput("no render buffers".into()));
        };
        gpu.write_f32(&rb.origins, 0, &origins[..b].concat());
        gpu.write_f32(&rb.dirs, 0, &dirs[..b].concat());
        let (bins_t, bins_delta) = match &rb.proposal {
            Some((_, t, d)) => (t, d),
            None => (&rb.t_bins, &rb.delta_bins),
        };
        gpu.write_f32(bins_t, 0, &t_bins);
        gpu.write_f32(bins_delta, 0, &delta_bins);
        if let (true, Some(g)) = (masked, occupancy) {
            gpu.write_u32(&rb.occupancy, 0, &occupancy_words(g));
        }
        let sh = &self.shape;
        let raw = rb.dens.output().ok_or_else(|| GpuError::InvalidInput("density network without layers".into()))?;
        let rgb = rb.col.output().ok_or_else(|| GpuError::InvalidInput("colour network without layers".into()))?;
        let bufs = SampleBuffers {
            origins: &rb.origins,
            dirs: &rb.dirs,
            t_bins: &rb.t_bins,
            delta_bins: &rb.delta_bins,
            per_sample: m > 0,
            occupancy: &rb.occupancy,
            coords: &rb.coords,
            t: &rb.t,
            delta: &rb.delta,
            keep: &rb.keep,
        };
        let density = Encoded {
            grid: &self.grid,
            table: &self.table,
            net: &self.density_net,
            params: &self.density,
            fused: fused_density,
        };
        let mbufs = MarchBuffers {
            grid: &self.grid,
            table: &self.table,
            density: &self.density,
            color: &self.color,
            origins: &rb.origins,
            dirs: &rb.dirs,
            t_bins: &rb.t_bins,
            delta_bins: &rb.delta_bins,
            per_sample: m > 0,
            occupancy: &rb.occupancy,
            out: &rb.march_out,
        };
        // Per-ray field bins drawn from the proposal's weights.
        let (mut f_s, mut f_t, mut cdf) = (vec![0.0f32; n + 1], vec![0.0f32; n + 1], Vec::new());
        let (mut chunk_t, mut chunk_delta) = (vec![0.0f32; chunk_rays * n], vec![0.0f32; chunk_rays * n]);
        let mut enc = gpu.encoder();
        let mut first = 0;
        while first < b {
            let r = chunk_rays.min(b - first);
            let s = r * n;
            if let (Some(prop), Some((pb, pt, pd))) = (&self.proposal, &rb.proposal) {
                let pbufs = SampleBuffers {
                    t_bins: pt,
                    delta_bins: pd,
                    per_sample: false,
                    coords: &pb.coords,
                    t: &pb.t,
                    delta: &pb.delta,
                    keep: &pb.keep,
                    ..bufs
                };
                self.render_samples.record(gpu, &mut enc, r, m, first, masked, &pbufs)?;
                prop.record_forward(gpu, &mut enc, &self.encoding, &self.mlp, pb, r, masked, self.use_fused)?;
                gpu.submit(std::mem::replace(&mut enc, gpu.encoder()))?;
                let w = gpu.read_f32(&pb.weights, r * m)?;
                for j in 0..r {
                    draw_edges(sampler, &s_edges, &w[j * m..(j + 1) * m], None, &mut cdf, &mut f_s, &mut f_t);
                    midpoints(&f_t, &mut chunk_t[j * n..(j + 1) * n], &mut chunk_delta[j * n..(j + 1) * n]);
                }
                gpu.write_f32(&rb.t_bins, 0, &chunk_t[..s]);
                gpu.write_f32(&rb.delta_bins, 0, &chunk_delta[..s]);
            }
            if let Some(march) = march {
                march.record(gpu, &mut enc, r, n, first, masked, background, &mbufs)?;
                first += r;
                continue;
            }
            self.render_samples.record(gpu, &mut enc, r, n, first, masked, &bufs)?;
            fused_encoding::record(
                gpu,
                &mut enc,
                &self.encoding,
                &self.mlp,
                &density,
                &rb.coords,
                &rb.enc,
                s,
                &rb.dens,
            )?;
            let p = ColorInput {
                n: count(s)?,
                samples: count(n)?,
                geo: count(sh.geo)?,
                ray_offset: count(first)?,
                masked: masked as u32,
            };
            self.color_input.record(gpu, &mut enc, &p, &[raw, &rb.dirs, &rb.sigma, &rb.col_in, &rb.keep], s as u64)?;
            self.color_net.record_forward(gpu, &mut enc, &self.mlp, &self.color, &rb.col_in, s, &rb.col)?;
            let rs = RaySamples { rays: r, samples: n, sigma: &rb.sigma, rgb, t: &rb.t, delta: &rb.delta };
            self.render.record_forward(gpu, &mut enc, &rs, background, &rb.weights, &rb.ray_out)?;
            enc.copy_buffer_to_buffer(&rb.ray_out, 0, &rb.out, (4 * RAY_OUT * first) as u64, (4 * RAY_OUT * r) as u64);
            first += r;
        }
        gpu.submit(enc)?;
        let stride = if march.is_some() { MARCH_OUT } else { RAY_OUT };
        let out = gpu.read_f32(if march.is_some() { &rb.march_out } else { &rb.out }, stride * b)?;
        let rays =
            out.chunks_exact(stride).map(|o| RayOutput { rgb: [o[0], o[1], o[2]], depth: o[3], acc: o[4] }).collect();
        // The march counts the samples it evaluated; the unfused render
        // evaluates every one.
        let samples_evaluated =
            if march.is_some() { out.chunks_exact(MARCH_OUT).map(|o| o[5] as usize).sum() } else { b * n };
        Ok(Rendered { rays, samples_evaluated, samples_total: b * n })
    }

    /// The accumulated gradient (not cleared).
    pub fn gradients(&self) -> Result<Gradients, GpuError> {
        let h = &self.host;
        let (proposal_table, proposal_touched, proposal_mlp) = match (&self.proposal, &h.proposal) {
            (Some(gp), Some(p)) => (
                self.gpu.read_f32(&gp.g_table, p.table.len())?,
                self.gpu.read_u32(&gp.touched, p.grid.total_rows)?,
                self.gpu.read_f32(&gp.g_mlp, p.mlp.params.len())?,
            ),
            _ => (Vec::new(), Vec::new(), Vec::new()),
        };
        Ok(Gradients {
            table: self.gpu.read_f32(&self.g_table, h.table.len())?,
            touched: self.gpu.read_u32(&self.touched, h.grid.total_rows)?,
            density: self.gpu.read_f32(&self.g_density, h.density.params.len())?,
            color: self.gpu.read_f32(&self.g_color, h.color.params.len())?,
            proposal_table,
            proposal_touched,
            proposal_mlp,
        })
    }

    /// The current parameters as a CPU field.
    pub fn download(&self) -> Result<Field<f32>, GpuError> {
        let mut f = self.host.clone();
        if !self.synced {
            Self::take_params(&mut f, &mut self.gpu.read_many(&self.param_reads())?.into_iter());
        }
        Ok(f)
    }

    /// Reads the parameters back into the host copy (then
    /// [`WgpuField::host`] is current).
    pub fn sync_host(&mut self) -> Result<&Field<f32>, GpuError> {
        if !self.synced {
            self.host = self.download()?;
            self.synced = true;
        }
        Ok(&self.host)
    }

    /// Each table row's Adam step count.
    pub fn row_steps(&self) -> Result<Vec<u32>, GpuError> {
        self.gpu.read_u32(&self.row_steps, self.host.grid.total_rows)
    }

    /// Each proposal table row's Adam step count (empty without a
    /// proposal network).
    pub fn proposal_row_steps(&self) -> Result<Vec<u32>, GpuError> {
        match (&self.proposal, &self.host.proposal) {
            (Some(gp), Some(p)) => self.gpu.read_u32(&gp.row_steps, p.grid.total_rows),
            _ => Ok(Vec::new()),
        }
    }
}
