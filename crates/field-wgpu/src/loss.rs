//! The RGB (MSE) and depth (L1) losses on the GPU, per ray
//! (`loss.wgsl`): each ray's squared colour error and absolute depth error,
//! and the upstream gradient the render backward takes. The batch means'
//! scales are set by the caller, who knows the batch (as in
//! `Field::loss_and_grad`: `1 / (3 · rays)` for colour,
//! `λ_depth / rays with valid depth` for depth); the per-ray values come
//! back to be summed in f64 on the host.

use crate::context::{Gpu, Kernel, WG};
use crate::params::{count, Distortion as DistortionParams, Loss as LossParams};
use crate::shaders::compose;
use crate::GpuError;

/// Values per ray of the loss output: squared colour error, absolute depth
/// error.
pub const RAY_LOSS: usize = 2;

pub struct Loss {
    kernel: Kernel,
}

/// The scales of the loss gradients.
#[derive(Debug, Clone, Copy)]
pub struct LossScales {
    pub rgb: f32,
    pub depth: f32,
}

impl LossScales {
    /// `Field::loss_and_grad`'s: `1 / (3 rays)` and `λ_depth / depth_rays`
    /// (0 without valid depths).
    pub fn for_batch(rays: usize, depth_rays: usize, depth_weight: f64) -> LossScales {
        LossScales {
            rgb: (1.0 / (3.0 * rays.max(1) as f64)) as f32,
            depth: if depth_rays > 0 { (depth_weight / depth_rays as f64) as f32 } else { 0.0 },
        }
    }
}

/// Whether a target depth counts (finite and positive), as the CPU.
pub fn valid_depth(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

impl Loss {
    pub fn new(gpu: &Gpu) -> Result<Loss, GpuError> {
        Ok(Loss { kernel: Kernel::new(gpu, "loss", &compose("loss")?, "main", WG)? })
    }

    /// From the rendered rays `out` (5 per ray) and the targets, writes the
    /// upstream gradient `ray_grad` (4 per ray) and the per-ray losses
    /// `ray_loss` ([`RAY_LOSS`] per ray).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        rays: usize,
        scales: LossScales,
        out: &wgpu::Buffer,
        target_rgb: &wgpu::Buffer,
        target_depth: &wgpu::Buffer,
        ray_grad: &wgpu::Buffer,
        ray_loss: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        let p = LossParams { rays: count(rays)?, rgb_scale: scales.rgb, depth_scale: scales.depth };
        self.kernel.record(gpu, enc, &p, &[out, target_rgb, target_depth, ray_grad, ray_loss], rays as u64)
    }
}

/// The distortion loss (`distortion.wgsl`, `newton_field::reference::distortion`).
pub struct Distortion {
    kernel: Kernel,
}

impl Distortion {
    pub fn new(gpu: &Gpu) -> Result<Distortion, GpuError> {
        Ok(Distortion { kernel: Kernel::new(gpu, "distortion", &compose("distortion")?, "main", WG)? })
    }

    /// From the weights (`samples` per ray) and the bins' edges in the
    /// normalised coordinate (`samples + 1` per ray), writes `scale ·
    /// ∂/∂w` to `d_weights` and each ray's unscaled value to `value`.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        rays: usize,
        samples: usize,
        scale: f32,
        weights: &wgpu::Buffer,
        s_edges: &wgpu::Buffer,
        d_weights: &wgpu::Buffer,
        value: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        let p = DistortionParams { rays: count(rays)?, samples: count(samples)?, scale };
        self.kernel.record(gpu, enc, &p, &[weights, s_edges, d_weights, value], rays as u64)
    }
}
