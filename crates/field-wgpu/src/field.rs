//! One field trained on the GPU: [`WgpuField`] keeps a field's parameters,
//! gradients and Adam state on the device and runs the training iteration
//! of `Field::loss_and_grad` + `Adam::step` for the RGB (MSE) and depth
//! (L1) losses: hash encoding, density network, σ and the colour input,
//! colour network, volume rendering, losses, and every backward, then the
//! optimiser, in one submission.
//!
//! What it does not do yet: the distortion and proposal losses, the
//! proposal network and occupancy skipping (a field with a proposal, or a
//! non-zero `distortion_weight`, is refused), and sampling on the device:
//! the samples' positions come from the host ([`sample_rays`], the CPU
//! sampler's own code, so the GPU trains on exactly the CPU's samples).
//!
//! Summation orders follow the CPU: the MLP gradients are summed per
//! chunk of `chunk_rays` rays and the chunks in order (as
//! `Field::loss_and_grad`'s chunks), the table gradient per row in
//! (sample, corner) order, the per-ray losses on the host in f64.

use newton_field::loss::LossConfig;
use newton_field::sampler::{midpoints, SamplerConfig};
use newton_field::sphere::to_spherical;
use newton_field::{AdamConfig, Field, LossStats, Rays};

use crate::adam::{GpuAdam, Moments};
use crate::context::{Gpu, Kernel, Params, WG};
use crate::encoding::{Encoding, GpuGrid, SortScratch};
use crate::loss::{valid_depth, Loss, LossScales, RAY_LOSS};
use crate::mlp::{MlpBuffers, MlpKernels};
use crate::render::{RaySamples, Render, RAY_GRAD, RAY_OUT};
use crate::GpuError;

const COLOR_INPUT: &str = include_str!("shaders/field_color_input.wgsl");
const RAW_BACKWARD: &str = include_str!("shaders/field_raw_backward.wgsl");

/// Spherical-harmonic coefficients of the view direction.
const SH_DIM: usize = newton_field::sh::SH_DIM;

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
}

/// The samples `Field::loss_and_grad` takes for a field without a proposal
/// network: `sampler.bins` per ray (jittered by `(seed, iteration, ray)`
/// when `jitter` is given), bin midpoints, and their spherical coordinates,
/// with the CPU's own functions and arithmetic.
pub fn sample_rays(rays: &Rays<f32>, sampler: &SamplerConfig, jitter: Option<(u64, u64)>) -> Result<SampleBatch, GpuError> {
    sampler.validate()?;
    let n = sampler.samples;
    let b = rays.len().min(rays.dirs.len());
    let mut out = SampleBatch { rays: b, samples: n, t: vec![0.0; b * n], delta: vec![0.0; b * n], coords: Vec::with_capacity(3 * b * n) };
    let (mut s_edges, mut t_edges) = (vec![0.0f32; n + 1], vec![0.0f32; n + 1]);
    for j in 0..b {
        sampler.bins(jitter.map(|(seed, it)| (seed, it, j as u64)), &mut s_edges, &mut t_edges);
        let (tm, dl) = (&mut out.t[j * n..(j + 1) * n], &mut out.delta[j * n..(j + 1) * n]);
        midpoints(&t_edges, tm, dl);
        let (o, d) = (rays.origins[j], rays.dirs[j]);
        for &t in tm.iter() {
            out.coords.extend(to_spherical([o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t]));
        }
    }
    Ok(out)
}

/// Per-batch device buffers, sized for `rays × samples`.
struct Batch {
    rays: usize,
    samples: usize,
    coords: wgpu::Buffer,
    t: wgpu::Buffer,
    delta: wgpu::Buffer,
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
            d_sigma: gpu.zeros("d sigma", s),
            d_rgb: gpu.zeros("d rgb", 3 * s),
            d_col_in: gpu.zeros("d colour input", s * cin),
            d_raw: gpu.zeros("d raw", s * dout),
            d_enc: gpu.zeros("d encoding", s * e),
        }
    }
}

/// The sizes the kernels need.
struct FieldShape {
    enc_dim: usize,
    geo: usize,
    density: newton_field::mlp::MlpLayout,
    color: newton_field::mlp::MlpLayout,
}

/// The gradient of the last [`WgpuField::loss_and_grad`], read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Gradients {
    pub table: Vec<f32>,
    /// One flag per table row: 1 where the row received gradient.
    pub touched: Vec<u32>,
    pub density: Vec<f32>,
    pub color: Vec<f32>,
}

/// A field's parameters, gradients and optimiser state on the device.
pub struct WgpuField {
    pub gpu: Gpu,
    /// The host copy's configuration and layout (parameters as last
    /// uploaded; [`WgpuField::download`] reads the current ones).
    host: Field<f32>,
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
    render: Render,
    loss: Loss,
    color_input: Kernel,
    raw_backward: Kernel,
    sort: SortScratch,
    batch: Option<Batch>,
}

impl WgpuField {
    /// Uploads `field` (which must have no proposal network) with fresh
    /// Adam state.
    pub fn new(gpu: Gpu, field: &Field<f32>, adam: AdamConfig) -> Result<WgpuField, GpuError> {
        if field.proposal.is_some() {
            return Err(GpuError::InvalidInput("the wgpu field has no proposal network yet; use a field without one".into()));
        }
        let shape = FieldShape {
            enc_dim: field.grid.output_dim(),
            geo: field.config.geo_features,
            density: field.density.layout.clone(),
            color: field.color.layout.clone(),
        };
        let grid = GpuGrid::new(&gpu, &field.grid)?;
        let rows = field.grid.total_rows;
        let max_rows = field.grid.levels.iter().map(|l| l.rows).max().unwrap_or(1);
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
            render: Render::new(&gpu)?,
            loss: Loss::new(&gpu)?,
            color_input: Kernel::new(&gpu, "field_color_input", COLOR_INPUT, "main", WG)?,
            raw_backward: Kernel::new(&gpu, "field_raw_backward", RAW_BACKWARD, "main", WG)?,
            sort: SortScratch::new(&gpu, 1, max_rows),
            batch: None,
            host: field.clone(),
            shape,
            grid,
            gpu,
        })
    }

    /// Iterations Adam has taken.
    pub fn step_count(&self) -> u64 {
        self.adam.step
    }

    /// Adds the gradient of the RGB + depth loss of `rays` at `samples`
    /// (from [`sample_rays`]) to the device's gradient buffers, and returns
    /// the losses as `Field::loss_and_grad` does (distortion and proposal
    /// 0). `chunk_rays` sets the MLP gradients' reduction chunks (the CPU's
    /// `PassConfig::chunk_rays`, for the same summation order).
    pub fn loss_and_grad(&mut self, rays: &Rays<f32>, samples: &SampleBatch, loss: &LossConfig, chunk_rays: usize) -> Result<LossStats, GpuError> {
        let mut enc = self.gpu.encoder();
        let (depth_rays, depth_weight) = self.record_loss_and_grad(&mut enc, rays, samples, loss, chunk_rays)?;
        self.gpu.submit(enc)?;
        self.stats(samples, depth_rays, depth_weight)
    }

    /// Applies the accumulated gradient (Adam, lazy on the table) and
    /// clears it.
    pub fn step(&mut self) -> Result<(), GpuError> {
        let mut enc = self.gpu.encoder();
        self.record_step(&mut enc)?;
        self.gpu.submit(enc)
    }

    /// [`WgpuField::loss_and_grad`] then [`WgpuField::step`], in one
    /// submission.
    pub fn train_step(&mut self, rays: &Rays<f32>, samples: &SampleBatch, loss: &LossConfig, chunk_rays: usize) -> Result<LossStats, GpuError> {
        let mut enc = self.gpu.encoder();
        let (depth_rays, depth_weight) = self.record_loss_and_grad(&mut enc, rays, samples, loss, chunk_rays)?;
        self.record_step(&mut enc)?;
        self.gpu.submit(enc)?;
        self.stats(samples, depth_rays, depth_weight)
    }

    fn record_step(&mut self, enc: &mut wgpu::CommandEncoder) -> Result<(), GpuError> {
        let rates = self.adam.begin_step(&self.gpu);
        let (rows, f) = (self.host.grid.total_rows, self.host.grid.config.features);
        self.adam.record_rows(&self.gpu, enc, rates, rows, f, &self.table, &self.m_table, &self.g_table, &self.touched, &self.row_steps)?;
        self.adam.record_dense(&self.gpu, enc, rates, &self.density, &self.m_density, &self.g_density)?;
        self.adam.record_dense(&self.gpu, enc, rates, &self.color, &self.m_color, &self.g_color)
    }

    /// Records the whole forward and backward; returns the count of rays
    /// with a valid depth and the depth weight, for the statistics.
    fn record_loss_and_grad(&mut self, enc: &mut wgpu::CommandEncoder, rays: &Rays<f32>, samples: &SampleBatch, loss: &LossConfig, chunk_rays: usize) -> Result<(usize, f64), GpuError> {
        let b = rays.len();
        let n = samples.samples;
        if b == 0 || rays.dirs.len() != b || rays.rgb.len() != b || rays.depth.len() != b {
            return Err(GpuError::InvalidInput(format!(
                "rays: need equal, non-zero counts of origins, dirs, rgb and depth, got {} {} {} {}",
                b,
                rays.dirs.len(),
                rays.rgb.len(),
                rays.depth.len()
            )));
        }
        if samples.rays != b || n == 0 || samples.t.len() != b * n || samples.delta.len() != b * n || samples.coords.len() != 3 * b * n {
            return Err(GpuError::InvalidInput(format!("samples: {} rays × {} samples do not match {b} rays", samples.rays, n)));
        }
        if loss.distortion_weight != 0.0 {
            return Err(GpuError::InvalidInput("the wgpu field has no distortion loss yet; set distortion_weight = 0".into()));
        }
        let s = b * n;
        let gpu = &self.gpu;
        if self.batch.as_ref().is_none_or(|bt| bt.rays < b || bt.samples != n) {
            self.batch = Some(Batch::new(gpu, &self.shape, b, n));
        }
        let Some(bt) = self.batch.as_mut() else {
            return Err(GpuError::InvalidInput("no batch buffers".into()));
        };
        gpu.write_f32(&bt.coords, 0, &samples.coords);
        gpu.write_f32(&bt.t, 0, &samples.t);
        gpu.write_f32(&bt.delta, 0, &samples.delta);
        gpu.write_f32(&bt.dirs, 0, &rays.dirs.concat());
        gpu.write_f32(&bt.target_rgb, 0, &rays.rgb.concat());
        gpu.write_f32(&bt.target_depth, 0, &rays.depth);
        let depth_rays = rays.depth.iter().filter(|&&d| valid_depth(d)).count();
        let scales = LossScales::for_batch(b, depth_rays, loss.depth_weight);
        let bg = loss.background.map(|v| v as f32);
        let sh = &self.shape;
        // Forward.
        self.encoding.record_forward(gpu, enc, &self.grid, &self.table, &bt.coords, &bt.enc, s)?;
        self.mlp.record_forward(gpu, enc, &sh.density, &self.density, &bt.enc, s, &bt.dens)?;
        let raw = bt.dens.output().ok_or_else(|| GpuError::InvalidInput("density network without layers".into()))?;
        let p = Params::new().n(s)?.n(n)?.n(sh.geo)?;
        self.color_input.record(gpu, enc, &p, &[raw, &bt.dirs, &bt.sigma, &bt.col_in], s as u64)?;
        self.mlp.record_forward(gpu, enc, &sh.color, &self.color, &bt.col_in, s, &bt.col)?;
        let rgb = bt.col.output().ok_or_else(|| GpuError::InvalidInput("colour network without layers".into()))?;
        let rs = RaySamples { rays: b, samples: n, sigma: &bt.sigma, rgb, t: &bt.t, delta: &bt.delta };
        self.render.record_forward(gpu, enc, &rs, bg, &bt.weights, &bt.ray_out)?;
        self.loss.record(gpu, enc, b, scales, &bt.ray_out, &bt.target_rgb, &bt.target_depth, &bt.ray_grad, &bt.ray_loss)?;
        // Backward.
        self.render.record_backward(gpu, enc, &rs, bg, &bt.weights, &bt.ray_grad, None, &bt.d_sigma, &bt.d_rgb)?;
        self.mlp.chunk = chunk_rays.max(1) * n;
        self.mlp.record_backward(gpu, enc, &sh.color, &self.color, &bt.col_in, s, &mut bt.col, &bt.d_rgb, Some(&bt.d_col_in), &self.g_color)?;
        let p = Params::new().n(s)?.n(sh.geo)?;
        self.raw_backward.record(gpu, enc, &p, &[&bt.d_sigma, &bt.sigma, &bt.d_col_in, &bt.d_raw], s as u64)?;
        self.mlp.record_backward(gpu, enc, &sh.density, &self.density, &bt.enc, s, &mut bt.dens, &bt.d_raw, Some(&bt.d_enc), &self.g_density)?;
        self.encoding.record_backward(gpu, enc, &self.grid, &bt.coords, &bt.d_enc, s, &self.g_table, &self.touched, &mut self.sort)?;
        Ok((depth_rays, loss.depth_weight))
    }

    fn stats(&self, samples: &SampleBatch, depth_rays: usize, depth_weight: f64) -> Result<LossStats, GpuError> {
        let b = samples.rays;
        let Some(bt) = self.batch.as_ref() else {
            return Err(GpuError::InvalidInput("no batch has run".into()));
        };
        let per_ray = self.gpu.read_f32(&bt.ray_loss, b * RAY_LOSS)?;
        let (mut rgb_sq, mut depth_abs) = (0.0f64, 0.0f64);
        for r in per_ray.chunks_exact(RAY_LOSS) {
            rgb_sq += r[0] as f64;
            depth_abs += r[1] as f64;
        }
        let rgb_mse = rgb_sq / (3.0 * b as f64);
        let depth_l1 = if depth_rays > 0 { depth_abs / depth_rays as f64 } else { 0.0 };
        Ok(LossStats {
            total: rgb_mse + depth_weight * depth_l1,
            rgb_mse,
            depth_l1,
            distortion: 0.0,
            proposal: 0.0,
            rays: b,
            depth_rays,
            samples: b * samples.samples,
        })
    }

    /// The accumulated gradient (not cleared).
    pub fn gradients(&self) -> Result<Gradients, GpuError> {
        let h = &self.host;
        Ok(Gradients {
            table: self.gpu.read_f32(&self.g_table, h.table.len())?,
            touched: self.gpu.read_u32(&self.touched, h.grid.total_rows)?,
            density: self.gpu.read_f32(&self.g_density, h.density.params.len())?,
            color: self.gpu.read_f32(&self.g_color, h.color.params.len())?,
        })
    }

    /// The current parameters as a CPU field.
    pub fn download(&self) -> Result<Field<f32>, GpuError> {
        let mut f = self.host.clone();
        f.table = self.gpu.read_f32(&self.table, f.table.len())?;
        f.density.params = self.gpu.read_f32(&self.density, f.density.params.len())?;
        f.color.params = self.gpu.read_f32(&self.color, f.color.params.len())?;
        Ok(f)
    }

    /// Each table row's Adam step count.
    pub fn row_steps(&self) -> Result<Vec<u32>, GpuError> {
        self.gpu.read_u32(&self.row_steps, self.host.grid.total_rows)
    }
}
