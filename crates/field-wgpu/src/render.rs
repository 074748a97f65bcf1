//! Volume rendering on the GPU, forward and backward, one invocation per
//! ray (`render_forward.wgsl`, `render_backward.wgsl`), the same recurrences
//! as `crates/field/src/render.rs`: a ray's samples are walked in order by one
//! invocation, so there is nothing to reduce across invocations. The
//! forward's compositing (`composite.wgsl`) is shared with the fused ray
//! march ([`crate::march`]).

use crate::context::{Gpu, Kernel, WG};
use crate::params::{count, RenderBackward, RenderForward, RenderSamples as RenderSamplesParams};
use crate::shaders::compose;
use crate::GpuError;

/// Values per ray of the forward's output: r, g, b, depth, accumulation.
pub const RAY_OUT: usize = 5;
/// Values per ray of the upstream gradient: ∂L/∂(r, g, b), ∂L/∂depth.
pub const RAY_GRAD: usize = 4;

/// The samples of a batch of rays (`samples` per ray, ray-major).
pub struct RaySamples<'a> {
    pub rays: usize,
    pub samples: usize,
    pub sigma: &'a wgpu::Buffer,
    /// 3 per sample.
    pub rgb: &'a wgpu::Buffer,
    /// Distance along the ray.
    pub t: &'a wgpu::Buffer,
    /// Bin length.
    pub delta: &'a wgpu::Buffer,
}

pub struct Render {
    forward: Kernel,
    backward: Kernel,
}

impl Render {
    pub fn new(gpu: &Gpu) -> Result<Render, GpuError> {
        Ok(Render {
            forward: Kernel::new(gpu, "render_forward", &compose("render_forward")?, "main", WG)?,
            backward: Kernel::new(gpu, "render_backward", &compose("render_backward")?, "main", WG)?,
        })
    }

    /// Writes each sample's weight to `weights` and each ray's
    /// [`RAY_OUT`] values to `out`.
    pub fn record_forward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        s: &RaySamples,
        background: [f32; 3],
        weights: &wgpu::Buffer,
        out: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        let p = RenderForward {
            rays: count(s.rays)?,
            samples: count(s.samples)?,
            bg_r: background[0],
            bg_g: background[1],
            bg_b: background[2],
        };
        self.forward.record(gpu, enc, &p, &[s.sigma, s.rgb, s.t, s.delta, weights, out], s.rays as u64)
    }

    /// Writes `∂L/∂σ` and `∂L/∂c` (3 per sample) from the rays' upstream
    /// gradients `ray_grad` ([`RAY_GRAD`] per ray) and, if given, a direct
    /// `∂L/∂w` per sample.
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        s: &RaySamples,
        background: [f32; 3],
        weights: &wgpu::Buffer,
        ray_grad: &wgpu::Buffer,
        d_weights: Option<&wgpu::Buffer>,
        d_sigma: &wgpu::Buffer,
        d_rgb: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        let p = RenderBackward {
            rays: count(s.rays)?,
            samples: count(s.samples)?,
            bg_r: background[0],
            bg_g: background[1],
            bg_b: background[2],
            has_dw: d_weights.is_some() as u32,
        };
        // Without a direct gradient any buffer fills the binding; it is not read.
        let dw = d_weights.unwrap_or(weights);
        self.backward.record(
            gpu,
            enc,
            &p,
            &[s.sigma, s.rgb, s.t, s.delta, weights, ray_grad, dw, d_sigma, d_rgb],
            s.rays as u64,
        )
    }
}

/// The buffers of [`RenderSamples::record`].
pub struct SampleBuffers<'a> {
    /// 3 per ray (the whole call's rays).
    pub origins: &'a wgpu::Buffer,
    pub dirs: &'a wgpu::Buffer,
    /// The bins' midpoints and lengths: `samples` values every ray shares,
    /// or, with `per_sample`, one per sample of the chunk.
    pub t_bins: &'a wgpu::Buffer,
    pub delta_bins: &'a wgpu::Buffer,
    pub per_sample: bool,
    /// The occupancy grid's 4096 bits as 128 words (read only when masked).
    pub occupancy: &'a wgpu::Buffer,
    /// Out: 3 per sample, then t, δ and the keep flag per sample.
    pub coords: &'a wgpu::Buffer,
    pub t: &'a wgpu::Buffer,
    pub delta: &'a wgpu::Buffer,
    pub keep: &'a wgpu::Buffer,
}

/// The samples of rays to render, on the device (`render_samples.wgsl`):
/// positions `o + t d` at the given bins (shared by every ray, or one per
/// sample), their spherical coordinates and occupancy flags.
pub struct RenderSamples {
    kernel: Kernel,
}

impl RenderSamples {
    pub fn new(gpu: &Gpu) -> Result<RenderSamples, GpuError> {
        Ok(RenderSamples { kernel: Kernel::new(gpu, "render_samples", &compose("render_samples")?, "main", WG)? })
    }

    /// Samples rays `first_ray..first_ray + rays` (`samples` each) into
    /// the output buffers, sample `j · samples + i` for ray `first_ray + j`.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        rays: usize,
        samples: usize,
        first_ray: usize,
        masked: bool,
        b: &SampleBuffers,
    ) -> Result<(), GpuError> {
        let p = RenderSamplesParams {
            rays: count(rays)?,
            samples: count(samples)?,
            first_ray: count(first_ray)?,
            masked: masked as u32,
            per_sample: b.per_sample as u32,
        };
        self.kernel.record(
            gpu,
            enc,
            &p,
            &[b.origins, b.dirs, b.t_bins, b.delta_bins, b.occupancy, b.coords, b.t, b.delta, b.keep],
            (rays * samples) as u64,
        )
    }
}

/// An occupancy grid as the shaders read it: 128 words, cell `c` at bit
/// `c % 32` of word `c / 32`.
pub fn occupancy_words(grid: &newton_field::OccupancyGrid) -> Vec<u32> {
    grid.to_bytes().chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}
