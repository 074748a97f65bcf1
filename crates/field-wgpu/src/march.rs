//! Fused ray marching for rendering (`shaders/march_forward.wgsl`,
//! completed per grid and pair of network shapes by [`source`]): one
//! invocation marches one ray through its samples, evaluating the hash
//! encoding, the density network, σ, the colour network (on the
//! direction's spherical harmonics, computed once per ray) and the
//! front-to-back compositing in registers, and writes only the ray's
//! outputs ([`MARCH_OUT`] values). The unfused render runs the samples'
//! placement, the fused encoding + density network, the colour input, the
//! colour network and the compositing as five kernels with per-sample
//! values in storage buffers between them; the march saves
//! [`traffic_saved_per_sample`] bytes of storage traffic per sample
//! (1100 for the tests' field; the derivation is in the shader's header)
//! and the per-sample buffers themselves.
//!
//! Samples in cells the occupancy grid marks empty are skipped (no table
//! or network reads), and the march stops once the transmittance is
//! exactly 0; both are exact (such samples have weight exactly 0 on the
//! unfused path too), so the values are the unfused path's: the same
//! arithmetic in the same order (the generated layers are
//! [`fused::forward_layers`]', the encoding, σ, the SH and the compositing
//! the same WGSL functions as the unfused kernels'), bit for bit on
//! lavapipe (`tests/wgpu_fused_march.rs`). The sixth output value is the
//! count of samples the ray evaluated.
//!
//! [`FusedMarch`] is built where the shapes and the adapter allow it
//! ([`fusable`]); `WgpuField::render` falls back to the unfused kernels
//! elsewhere, or when the march is switched off
//! (`WgpuField::set_fused_march`).

use std::fmt::Write;

use newton_field::reference::MlpLayout;
use newton_field::GridLayout;

use crate::context::{Gpu, Kernel, WG};
use crate::encoding::GpuGrid;
use crate::fused;
use crate::fused_encoding::{encode_calls, encoded, features};
use crate::params::{count, March};
use crate::shaders::compose_with;
use crate::GpuError;

/// Values per ray the march writes: r, g, b, depth, accumulation, and the
/// count of samples evaluated (as an f32, exact below 2^24).
pub const MARCH_OUT: usize = 6;

/// Storage buffers the kernel binds (levels, table, both networks'
/// parameters, origins, directions, t and δ bins, occupancy, output).
const BUFFERS: u32 = 10;

/// Spherical-harmonic coefficients of the view direction.
const SH_DIM: usize = newton_field::reference::SH_DIM;

/// Whether [`FusedMarch`] handles a field with `grid`, `density` and
/// `color` networks and `geo` geometric features on an adapter with
/// `limits`: both networks shapes the fused forward takes
/// ([`fused::mlp_fusable`]), the density network on the whole encoding with
/// 1 + G outputs, the colour network on G + 16 inputs with 3 outputs, and
/// the adapter binding its 10 storage buffers.
pub fn fusable(grid: &GridLayout, density: &MlpLayout, color: &MlpLayout, geo: usize, limits: &wgpu::Limits) -> bool {
    let outputs = |l: &MlpLayout| l.layers.last().map_or(0, |l| l.outputs);
    fused::mlp_fusable(density)
        && fused::mlp_fusable(color)
        && density.inputs() == grid.output_dim()
        && outputs(density) == 1 + geo
        && color.inputs() == geo + SH_DIM
        && outputs(color) == 3
        && BUFFERS <= limits.max_storage_buffers_per_shader_stage
}

/// Bytes of storage traffic per sample the march saves against the
/// unfused render (values written by one kernel and read by the next, 4
/// bytes each way; see `march_forward.wgsl`): 60 + 8 · (D + G + 16 + C)
/// with D and C the density and colour networks' output counts summed over
/// their layers.
pub fn traffic_saved_per_sample(density: &MlpLayout, color: &MlpLayout, geo: usize) -> usize {
    let outputs = |l: &MlpLayout| l.layers.iter().map(|l| l.outputs).sum::<usize>();
    // Coordinates, t, δ and the occupancy flag, σ: written and read; the
    // weight: written.
    let fixed = 8 * (3 + 2 + 1 + 1) + 4;
    fixed + 8 * (outputs(density) + geo + SH_DIM + outputs(color))
}

/// The kernel's WGSL (the template completed, after the pieces it
/// imports) for a field with `grid`, `density` and `color` networks and
/// `geo` geometric features.
pub fn source(grid: &GridLayout, density: &MlpLayout, color: &MlpLayout, geo: usize) -> Result<String, GpuError> {
    let (dl, cl) = (density.layers.len().saturating_sub(1), color.layers.len().saturating_sub(1));
    let what = format!(
        "a density MLP {} and a colour MLP {} (saves {} bytes of storage traffic per sample)",
        fused::shape(density),
        fused::shape(color),
        traffic_saved_per_sample(density, color, geo)
    );
    let dens_io = fused::LayerIo { weights: "w", prefix: "h", private: true };
    let mut dens = fused::forward_layers(density, &encoded(grid), dens_io);
    let _ = writeln!(dens, "    let sigma = density_sigma(h{dl}[0u]);");
    let col_in = |i: usize| if i < geo { format!("h{dl}[{}u]", 1 + i) } else { format!("sh[{}u]", i - geo) };
    let mut col = fused::forward_layers(color, &col_in, fused::LayerIo { weights: "wc", prefix: "c", private: true });
    let _ =
        writeln!(col, "    composite_add(&ray, sigma, delta_bins[k], ti, vec3<f32>(c{cl}[0u], c{cl}[1u], c{cl}[2u]));");
    compose_with(
        "march_forward",
        &[("features", &features(grid, &what)), ("encode", &encode_calls(grid)), ("density", &dens), ("color", &col)],
    )
}

/// The buffers of one march ([`FusedMarch::record`]).
pub struct MarchBuffers<'a> {
    pub grid: &'a GpuGrid,
    pub table: &'a wgpu::Buffer,
    pub density: &'a wgpu::Buffer,
    pub color: &'a wgpu::Buffer,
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
    /// Out: [`MARCH_OUT`] per ray of the call.
    pub out: &'a wgpu::Buffer,
}

/// The fused ray march of one field's shapes.
pub struct FusedMarch {
    kernel: Kernel,
}

impl FusedMarch {
    /// The kernel for these shapes, or `None` where [`fusable`] says no.
    pub fn new(
        gpu: &Gpu,
        grid: &GridLayout,
        density: &MlpLayout,
        color: &MlpLayout,
        geo: usize,
    ) -> Result<Option<FusedMarch>, GpuError> {
        if !fusable(grid, density, color, geo, &gpu.limits) {
            return Ok(None);
        }
        let code = source(grid, density, color, geo)?;
        Ok(Some(FusedMarch { kernel: Kernel::new(gpu, "march_forward", &code, "main", WG)? }))
    }

    /// Marches rays `first_ray..first_ray + rays` (`samples` each, sample
    /// `j · samples + i` of the chunk's bins for ray `first_ray + j` when
    /// they are per sample) over `background`, writing their outputs at
    /// their places in `b.out`.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        rays: usize,
        samples: usize,
        first_ray: usize,
        masked: bool,
        background: [f32; 3],
        b: &MarchBuffers,
    ) -> Result<(), GpuError> {
        let p = March {
            rays: count(rays)?,
            samples: count(samples)?,
            first_ray: count(first_ray)?,
            masked: masked as u32,
            per_sample: b.per_sample as u32,
            bg_r: background[0],
            bg_g: background[1],
            bg_b: background[2],
        };
        let bind = [
            &b.grid.levels,
            b.table,
            b.density,
            b.color,
            b.origins,
            b.dirs,
            b.t_bins,
            b.delta_bins,
            b.occupancy,
            b.out,
        ];
        self.kernel.record(gpu, enc, &p, &bind, rays as u64)
    }
}
