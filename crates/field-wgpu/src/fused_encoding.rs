//! The hash encoding fused into a network's forward, for rendering
//! (`shaders/encoding_mlp_forward.wgsl`, completed per grid and network
//! shape by [`source`]): one kernel per sample computes the encoding in
//! registers and runs every layer of the network on it, so the encoded
//! features (L·F floats per sample) are neither written to nor read back
//! from a storage buffer. That saves 8·L·F bytes of memory traffic per
//! sample (256 at the paper's 16 levels × 2 features) and the encoding
//! buffer itself. The encoding part (`#import encode_level`, [`encode_calls`])
//! is shared with the fused ray march (`march.rs`).
//!
//! Rendering only: training needs the encoding for the first layer's
//! weight gradient, so it keeps the separate kernels. [`EncodedForward`]
//! is built where the shape and the adapter allow it ([`encoding_fusable`]); the
//! callers fall back to [`Encoding::record_forward`] then
//! [`Network::record_forward`] elsewhere ([`record`]). The values equal
//! the unfused kernels' (the same arithmetic in the same order; bit for
//! bit on lavapipe, `tests/wgpu_fused_render.rs`).

use std::fmt::Write;

use newton_field::reference::MlpLayout;
use newton_field::GridLayout;

use crate::context::{Gpu, Kernel, WG};
use crate::encoding::{Encoding, GpuGrid};
use crate::fused::{self, Network};
use crate::mlp::{MlpBuffers, MlpKernels};
use crate::params::{count, Count};
use crate::shaders::compose_with;
use crate::GpuError;

/// Storage buffers the kernel binds besides the layers' outputs (levels,
/// coordinates, table, parameters).
const INPUT_BUFFERS: u32 = 4;

/// Whether [`EncodedForward`] handles `grid` feeding `layout` on an adapter
/// with `limits`: a network the fused MLP forward takes
/// ([`fused::mlp_fusable`]) whose input is the whole encoding, and a storage
/// binding per layer output beyond the inputs.
pub fn encoding_fusable(grid: &GridLayout, layout: &MlpLayout, limits: &wgpu::Limits) -> bool {
    fused::mlp_fusable(layout)
        && layout.inputs() == grid.output_dim()
        && INPUT_BUFFERS + layout.layers.len() as u32 <= limits.max_storage_buffers_per_shader_stage
}

/// The kernel's WGSL for `grid` and `layout`: the template completed,
/// after the pieces it imports (the corner lookup of `grid.wgsl` and
/// `encode_level.wgsl`, which read the kernel's `levels`, `table` and
/// FEATURES, [`features`]).
pub fn source(grid: &GridLayout, layout: &MlpLayout) -> Result<String, GpuError> {
    let layers = fused::forward_layers(layout, &encoded(grid), fused::LayerIo::STORAGE);
    compose_with(
        "encoding_mlp_forward",
        &[
            ("features", &features(grid, &format!("an MLP {}", fused::shape(layout)))),
            ("outputs", &fused::output_bindings(layout, INPUT_BUFFERS as usize + 1)),
            ("encode", &encode_calls(grid)),
            ("layers", &layers),
        ],
    )
}

/// The generated header of a kernel encoding with `grid` into `what`: a
/// comment and the constant FEATURES.
pub fn features(grid: &GridLayout, what: &str) -> String {
    let f = grid.config.features;
    format!("// Generated for {} levels × {f} features into {what}.\nconst FEATURES: u32 = {f}u;", grid.levels.len())
}

/// One `let v{l} = encode_level(l, x);` per level of `grid` (the sample's
/// coordinates in `x`).
pub fn encode_calls(grid: &GridLayout) -> String {
    let mut s = String::new();
    for l in 0..grid.levels.len() {
        let _ = writeln!(s, "    let v{l} = encode_level({l}u, x);");
    }
    s
}

/// Encoded feature `i` as the registers [`encode_calls`] fills hold it.
pub fn encoded(grid: &GridLayout) -> impl Fn(usize) -> String {
    let f = grid.config.features;
    move |i| format!("v{}[{}]", i / f, i % f)
}

/// The fused encoding + network forward of one grid and network.
pub struct EncodedForward {
    layers: usize,
    kernel: Kernel,
}

impl EncodedForward {
    /// The kernel for `grid` into `layout`, or `None` where [`encoding_fusable`]
    /// says no.
    pub fn new(gpu: &Gpu, grid: &GridLayout, layout: &MlpLayout) -> Result<Option<EncodedForward>, GpuError> {
        if !encoding_fusable(grid, layout, &gpu.limits) {
            return Ok(None);
        }
        let kernel = Kernel::new(gpu, "encoding_mlp_forward", &source(grid, layout)?, "main", WG)?;
        Ok(Some(EncodedForward { layers: layout.layers.len(), kernel }))
    }

    /// The network's forward of the encoding of `n` samples (`coords`, 3
    /// per sample) into `bufs` (every layer's output; the network's is
    /// `bufs.output()`).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        grid: &GpuGrid,
        table: &wgpu::Buffer,
        params: &wgpu::Buffer,
        coords: &wgpu::Buffer,
        n: usize,
        bufs: &MlpBuffers,
    ) -> Result<(), GpuError> {
        if n > bufs.capacity || bufs.outs.len() != self.layers {
            return Err(GpuError::InvalidInput(format!(
                "fused encoding: buffers for {} samples and {} layers, got {n} samples",
                bufs.capacity,
                bufs.outs.len()
            )));
        }
        let mut bind: Vec<&wgpu::Buffer> = vec![&grid.levels, coords, table, params];
        bind.extend(bufs.outs.iter());
        self.kernel.record(gpu, enc, &Count { n: count(n)? }, &bind, n as u64)
    }
}

/// One grid and the network it feeds, for a forward without gradients.
pub struct Encoded<'a> {
    pub grid: &'a GpuGrid,
    pub table: &'a wgpu::Buffer,
    pub net: &'a Network,
    pub params: &'a wgpu::Buffer,
    /// Its fused kernel, if there is one and it is to be used.
    pub fused: Option<&'a EncodedForward>,
}

/// The forward of `e` on `n` samples (`coords`) into `bufs`: the fused
/// kernel where there is one, else the encoding into `scratch` (`L · F`
/// per sample) and the network on it.
#[allow(clippy::too_many_arguments)]
pub fn record(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    encoding: &Encoding,
    mlp: &MlpKernels,
    e: &Encoded,
    coords: &wgpu::Buffer,
    scratch: &wgpu::Buffer,
    n: usize,
    bufs: &MlpBuffers,
) -> Result<(), GpuError> {
    match e.fused {
        Some(f) => f.record(gpu, enc, e.grid, e.table, e.params, coords, n, bufs),
        None => {
            encoding.record_forward(gpu, enc, e.grid, e.table, coords, scratch, n)?;
            e.net.record_forward(gpu, enc, mlp, e.params, scratch, n, bufs)
        }
    }
}
