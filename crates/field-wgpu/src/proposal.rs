//! The proposal network on the GPU (`crates/field/src/proposal.rs`): its hash
//! grid and MLP with their gradients and Adam state, the forward from
//! proposal samples to their densities and weights
//! (`proposal_weights.wgsl`), and the backward of the proposal loss
//! (`proposal_backward.wgsl`: mip-NeRF 360's bound loss, the weights' and
//! the density activation's backward) into the MLP and the table. The
//! encoding, the MLP, Adam and the table gradient's sort are the field's
//! own kernels on another shape; rendering runs the encoding fused into
//! the MLP where it can ([`crate::fused_encoding`]).
//!
//! Where the samples are drawn: the field's samples depend on the
//! proposal's weights through the inverse CDF (`sampler::pdf_edges`). The
//! device computes the proposal's weights, the host reads them back (`rays
//! × proposal_samples` values), draws the field's bins with the CPU's own
//! `pdf_edges` and `SamplerConfig::distance` (in f64, as the CPU) and
//! sends the samples back ([`crate::field::resample`]). That costs one
//! extra round trip per training step (per chunk when rendering) but no
//! device copy of the counter RNG or of f64 arithmetic, and the GPU trains
//! on exactly the samples the CPU draws from the same weights: the inverse
//! CDF is continuous in the weights, so the GPU's weights (equal to the
//! CPU's up to rounding) move the samples by as little. The per-ray
//! kernels (weights and loss) walk a ray's samples in order in one
//! invocation: no atomics, the CPU's summation order.

use newton_field::reference::Proposal;

use crate::adam::{GpuAdam, Moments, StepRates};
use crate::context::{Gpu, Kernel, WG};
use crate::encoding::{Encoding, GpuGrid, SortScratch};
use crate::field::SampleBatch;
use crate::fused::Network;
use crate::fused_encoding::{self, Encoded, EncodedForward};
use crate::mlp::{MlpBuffers, MlpKernels};
use crate::params::{count, ProposalBackward, ProposalWeights};
use crate::shaders::compose;
use crate::GpuError;

/// The device buffers of one batch of proposal samples (`samples` per ray).
pub struct ProposalBatch {
    pub rays: usize,
    pub samples: usize,
    /// 3 per sample; then t, δ and the occupancy flag per sample (t and the
    /// flag only when rendering).
    pub coords: wgpu::Buffer,
    pub t: wgpu::Buffer,
    pub delta: wgpu::Buffer,
    pub keep: wgpu::Buffer,
    /// The bins' edges in the sampler's normalised coordinate (`samples +
    /// 1` per ray; training only).
    s_edges: wgpu::Buffer,
    enc: wgpu::Buffer,
    mlp: MlpBuffers,
    sigma: wgpu::Buffer,
    pub weights: wgpu::Buffer,
    d_w: wgpu::Buffer,
    d_raw: wgpu::Buffer,
    d_enc: wgpu::Buffer,
    /// Each ray's (unscaled) proposal loss.
    pub value: wgpu::Buffer,
}

impl ProposalBatch {
    /// Buffers for `rays × samples` proposal samples; `backward`: with the
    /// loss's and the backward's (training), else forward only, and then
    /// with the encoding's buffer only if `unfused` (the forward will not
    /// run the fused kernel, [`GpuProposal::record_forward`]).
    pub fn new(
        gpu: &Gpu,
        proposal: &GpuProposal,
        rays: usize,
        samples: usize,
        backward: bool,
        unfused: bool,
    ) -> ProposalBatch {
        let s = rays * samples;
        let e = proposal.grid.output_dim();
        let train = |n: usize| if backward { n } else { 1 };
        let enc = if backward || unfused { s * e } else { 1 };
        ProposalBatch {
            rays,
            samples,
            coords: gpu.zeros("proposal coords", 3 * s),
            t: gpu.zeros("proposal t", s),
            delta: gpu.zeros("proposal delta", s),
            keep: gpu.zeros("proposal keep", s),
            s_edges: gpu.zeros("proposal s edges", train(rays * (samples + 1))),
            enc: gpu.zeros("proposal encoding", enc),
            mlp: if backward {
                MlpBuffers::new(gpu, &proposal.net.layout, s)
            } else {
                MlpBuffers::forward_only(gpu, &proposal.net.layout, s)
            },
            sigma: gpu.zeros("proposal sigma", s),
            weights: gpu.zeros("proposal weights", s),
            d_w: gpu.zeros("proposal d weights", train(s)),
            d_raw: gpu.zeros("proposal d raw", train(s)),
            d_enc: gpu.zeros("proposal d encoding", train(s * e)),
            value: gpu.zeros("proposal loss", train(rays)),
        }
    }
}

/// A proposal network's parameters, gradients and optimiser state on the
/// device, and its training batch.
pub struct GpuProposal {
    pub grid: GpuGrid,
    pub net: Network,
    /// The encoding fused into the MLP's forward, where the shapes and
    /// the adapter allow it (rendering).
    pub fused: Option<EncodedForward>,
    pub table: wgpu::Buffer,
    pub mlp: wgpu::Buffer,
    pub g_table: wgpu::Buffer,
    pub g_mlp: wgpu::Buffer,
    /// One flag per table row (1 = received gradient), and each row's Adam
    /// step count.
    pub touched: wgpu::Buffer,
    pub row_steps: wgpu::Buffer,
    m_table: Moments,
    m_mlp: Moments,
    weights: Kernel,
    backward: Kernel,
    /// The buffers of the last training batch forwarded.
    batch: Option<ProposalBatch>,
}

impl GpuProposal {
    /// Uploads `p` with fresh Adam state.
    pub fn new(gpu: &Gpu, p: &Proposal<f32>) -> Result<GpuProposal, GpuError> {
        let rows = p.grid.total_rows;
        Ok(GpuProposal {
            grid: GpuGrid::new(gpu, &p.grid)?,
            net: Network::new(gpu, &p.mlp.layout)?,
            fused: EncodedForward::new(gpu, &p.grid, &p.mlp.layout)?,
            table: gpu.upload_f32("proposal table", &p.table),
            mlp: gpu.upload_f32("proposal mlp", &p.mlp.params),
            g_table: gpu.zeros("proposal table grad", p.table.len()),
            g_mlp: gpu.zeros("proposal mlp grad", p.mlp.params.len()),
            touched: gpu.zeros("proposal touched", rows),
            row_steps: gpu.zeros("proposal row steps", rows),
            m_table: Moments::new(gpu, p.table.len()),
            m_mlp: Moments::new(gpu, p.mlp.params.len()),
            weights: Kernel::new(gpu, "proposal_weights", &compose("proposal_weights")?, "main", WG)?,
            backward: Kernel::new(gpu, "proposal_backward", &compose("proposal_backward")?, "main", WG)?,
            batch: None,
        })
    }

    /// Overwrites the parameters with `p`'s (same shapes).
    pub fn upload(&self, gpu: &Gpu, p: &Proposal<f32>) {
        gpu.write_f32(&self.table, 0, &p.table);
        gpu.write_f32(&self.mlp, 0, &p.mlp.params);
    }

    /// The parameter buffers and their lengths (table, MLP), for reading back.
    pub fn param_reads(&self) -> [(&wgpu::Buffer, usize); 2] {
        [(&self.table, self.m_table.len), (&self.mlp, self.m_mlp.len)]
    }

    /// The moment buffers and their lengths (table m, v, MLP m, v) and the
    /// row step counts, for reading back.
    pub fn optimizer_reads(&self, rows: usize) -> [(&wgpu::Buffer, usize); 5] {
        let (t, m) = (&self.m_table, &self.m_mlp);
        [(&t.m, t.len), (&t.v, t.len), (&m.m, m.len), (&m.v, m.len), (&self.row_steps, rows)]
    }

    /// Overwrites the moments and row step counts.
    pub fn write_optimizer(&self, gpu: &Gpu, table: (&[f32], &[f32]), mlp: (&[f32], &[f32]), row_steps: &[u32]) {
        gpu.write_f32(&self.m_table.m, 0, table.0);
        gpu.write_f32(&self.m_table.v, 0, table.1);
        gpu.write_f32(&self.m_mlp.m, 0, mlp.0);
        gpu.write_f32(&self.m_mlp.v, 0, mlp.1);
        gpu.write_u32(&self.row_steps, 0, row_steps);
    }

    /// Records the clearing of the moments, gradients, touched flags and
    /// row step counts.
    pub fn record_clear(&self, enc: &mut wgpu::CommandEncoder) {
        for b in [
            &self.m_table.m,
            &self.m_table.v,
            &self.m_mlp.m,
            &self.m_mlp.v,
            &self.g_table,
            &self.g_mlp,
            &self.touched,
            &self.row_steps,
        ] {
            enc.clear_buffer(b, 0, None);
        }
    }

    /// Records the densities and weights of `rays` rays of `b`'s samples
    /// (`b.coords`, `b.delta`); `masked`: σ = 0 where `b.keep` is 0;
    /// `fused`: the encoding fused into the MLP where there is that kernel
    /// (no encoding left in `b` for a backward).
    #[allow(clippy::too_many_arguments)]
    pub fn record_forward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        encoding: &Encoding,
        mlp: &MlpKernels,
        b: &ProposalBatch,
        rays: usize,
        masked: bool,
        fused: bool,
    ) -> Result<(), GpuError> {
        let s = rays * b.samples;
        let e = Encoded {
            grid: &self.grid,
            table: &self.table,
            net: &self.net,
            params: &self.mlp,
            fused: self.fused.as_ref().filter(|_| fused),
        };
        fused_encoding::record(gpu, enc, encoding, mlp, &e, &b.coords, &b.enc, s, &b.mlp)?;
        let raw = b.mlp.output().ok_or_else(|| GpuError::InvalidInput("proposal network without layers".into()))?;
        let p = ProposalWeights { rays: count(rays)?, samples: count(b.samples)?, masked: masked as u32 };
        self.weights.record(gpu, enc, &p, &[raw, &b.delta, &b.keep, &b.sigma, &b.weights], rays as u64)
    }

    /// Uploads a training batch's proposal samples (from
    /// [`crate::field::proposal_bins`]) and records their forward; the
    /// weights are then in [`GpuProposal::train_batch`]'s `weights`.
    pub fn record_train_forward(
        &mut self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        encoding: &Encoding,
        mlp: &MlpKernels,
        samples: &SampleBatch,
    ) -> Result<(), GpuError> {
        let (b, m) = (samples.rays, samples.samples);
        if self.batch.as_ref().is_none_or(|pb| pb.rays < b || pb.samples != m) {
            self.batch = Some(ProposalBatch::new(gpu, self, b, m, true, true));
        }
        let pb = self.batch.as_ref().ok_or_else(|| GpuError::InvalidInput("no proposal batch".into()))?;
        gpu.write_f32(&pb.coords, 0, &samples.coords);
        gpu.write_f32(&pb.delta, 0, &samples.delta);
        gpu.write_f32(&pb.s_edges, 0, &samples.s_edges);
        self.record_forward(gpu, enc, encoding, mlp, pb, b, false, false)
    }

    /// The training batch's buffers (after [`GpuProposal::record_train_forward`]).
    pub fn train_batch(&self) -> Result<&ProposalBatch, GpuError> {
        self.batch
            .as_ref()
            .ok_or_else(|| GpuError::InvalidInput("the proposal network has not run on a training batch".into()))
    }

    /// Records the proposal loss of the training batch's first `rays` rays
    /// against the field's bins (`fine_s`, `n + 1` per ray) and weights
    /// (`fine_w`, `n` per ray, constants), scaled by `scale`, and its
    /// backward: adds the MLP's and the table's gradient and marks the
    /// touched rows. `chunk_rays` sets the MLP gradient's reduction chunks
    /// (the CPU's).
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward(
        &mut self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        encoding: &Encoding,
        mlp: &mut MlpKernels,
        sort: &mut SortScratch,
        fine_s: &wgpu::Buffer,
        fine_w: &wgpu::Buffer,
        rays: usize,
        n: usize,
        scale: f32,
        chunk_rays: usize,
    ) -> Result<(), GpuError> {
        let Some(b) = self.batch.as_mut() else {
            return Err(GpuError::InvalidInput("the proposal network has not run on a training batch".into()));
        };
        let m = b.samples;
        let s = rays * m;
        let p = ProposalBackward { rays: count(rays)?, samples: count(n)?, prop: count(m)?, scale };
        self.backward.record(
            gpu,
            enc,
            &p,
            &[fine_s, fine_w, &b.s_edges, &b.weights, &b.sigma, &b.delta, &b.d_w, &b.d_raw, &b.value],
            rays as u64,
        )?;
        mlp.chunk = chunk_rays.max(1) * m;
        self.net.record_backward(
            gpu,
            enc,
            mlp,
            &self.mlp,
            &b.enc,
            s,
            &mut b.mlp,
            &b.d_raw,
            Some(&b.d_enc),
            &self.g_mlp,
        )?;
        encoding.record_backward(gpu, enc, &self.grid, &b.coords, &b.d_enc, s, &self.g_table, &self.touched, sort)
    }

    /// Records the Adam step of the table (lazy) and the MLP (dense).
    pub fn record_step(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        adam: &GpuAdam,
        rates: StepRates,
    ) -> Result<(), GpuError> {
        let l = &self.grid.layout;
        adam.record_rows(
            gpu,
            enc,
            rates,
            l.total_rows,
            l.config.features,
            &self.table,
            &self.m_table,
            &self.g_table,
            &self.touched,
            &self.row_steps,
        )?;
        adam.record_dense(gpu, enc, rates, &self.mlp, &self.m_mlp, &self.g_mlp)
    }
}
