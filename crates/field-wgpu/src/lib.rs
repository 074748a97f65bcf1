//! The wgpu backend of NEWTON's neural field. It holds WGSL compute
//! kernels for the hash encoding, the MLP layers, volume rendering, the
//! losses (RGB, depth, distortion, proposal), Adam and the proposal
//! network (`proposal.rs`); [`WgpuField`], which chains them into one
//! training iteration and renders rays; and [`WgpuBackend`], the
//! `newton_field::Backend` that `Trainer` and `render_view_with` use.
//!
//! Each kernel's source is a `.wgsl` file under `src/shaders/`, built into
//! the kernel's code by one small composer (`shaders.rs`: `#import` of
//! shared pieces, `//@` placeholders that generated code fills, each
//! checked), and takes its uniform block as a `#[repr(C)]` struct that
//! mirrors its WGSL `Params` (`params.rs`, checked field by field against
//! the WGSL). Some code is generated per shape: the fused MLP forward and
//! backward per network shape (`fused.rs`), the encoding fused into the
//! density network's forward per grid and network shape
//! (`fused_encoding.rs`), and the fused ray march per grid and pair of
//! network shapes (`march.rs`).
//!
//! Every kernel mirrors a function of the CPU reference (`newton-field`)
//! and is tested against it on fresh random inputs (`tests/`, test names
//! contain `wgpu`); on machines without a GPU the tests run on Mesa's
//! lavapipe Vulkan driver.
//!
//! The default path is the deterministic one: no float atomics anywhere,
//! every reduction runs in a fixed order (the hash-table gradient by a
//! stable radix sort of the (row, sample) pairs, see `encoding.rs`; the
//! occupancy statistic by integer max on the weights' bits, which is
//! exact), so two runs on the same device give the same bits. For live
//! mode, `set_deterministic(false)` ([`WgpuField::set_deterministic`],
//! [`WgpuBackend::set_deterministic`]) scatters the table gradients with
//! atomics instead (a compare-exchange loop on the f32's bits), skipping
//! the sort: faster, and the results then vary in their last bits from run
//! to run. Rendering marches each ray in one kernel where the shapes and
//! the adapter allow (`march.rs`: encoding, both networks and compositing
//! in registers, only the ray's outputs written; samples in empty
//! occupancy cells and behind an opaque prefix skipped), and runs the hash
//! encoding fused into the proposal network; the separate kernels (with
//! the encoding fused into the density network where it can be) are the
//! fallback. It must not know about messages, stages or the pipeline's
//! configuration; it takes a field's parameters and batches of rays and
//! returns parameters, gradients, losses and rendered rays.
//!
//! Not here yet: sampling on the device (the host places training samples
//! and draws the bins from a proposal network's weights, with the CPU's
//! own code; see `proposal.rs` for why, so rendering with a proposal
//! network reads its weights back per chunk), compaction of the samples
//! an occupancy grid skips (the fused march skips them, but a SIMD group
//! of rays waits for its longest; the fallback evaluates them and gives
//! them σ = 0), the proposal network inside the march, the encoding fused
//! into the training forward or backward (training keeps the encoding in
//! memory for the first layer's weight gradient), and a non-deterministic
//! MLP weight gradient (its chunked reduction stays fixed-order on the
//! fast path too). Apart from the fused kernels the kernels are the plain
//! ones (one invocation per output value); they are correct first.

mod adam;
mod backend;
mod context;
mod encoding;
mod field;
mod fused;
mod fused_encoding;
mod loss;
mod march;
mod mlp;
mod params;
mod proposal;
mod render;
mod shaders;

/// The kernels one by one, as [`WgpuField`] chains them: for their tests
/// against the CPU reference (`tests/`), `examples/profile_kernels.rs` and
/// `bench-gpu`. A backend user needs none of them.
pub mod kernels {
    pub use crate::adam::{GpuAdam, Moments};
    pub use crate::encoding::{Encoding, GpuGrid, SortScratch};
    pub use crate::fused::{mlp_fusable, FusedMlp};
    pub use crate::fused_encoding::{encoding_fusable, EncodedForward};
    pub use crate::loss::{valid_depth, Distortion, Loss, LossScales, RAY_LOSS};
    pub use crate::mlp::{MlpBuffers, MlpKernels};
    pub use crate::params::{count, Count, Fill};
    pub use crate::render::{occupancy_words, RaySamples, Render, RenderSamples, SampleBuffers, RAY_GRAD, RAY_OUT};
}

pub use backend::{WgpuBackend, WgpuBackends};
/// For [`kernel_params!`](crate::kernel_params).
#[doc(hidden)]
pub use bytemuck;
pub use context::{DeviceStats, Gpu, Kernel};
pub use field::{
    proposal_bins, resample, sample_rays, Gradients, Proposed, Readback, SampleBatch, StepOutput, WgpuField,
};
pub use params::KernelParams;
/// For [`kernel_params!`](crate::kernel_params): the field types it takes.
#[doc(hidden)]
pub use params::Word;
/// The wgpu this crate is built on (for callers that record their own
/// kernels with [`Kernel`]).
pub use wgpu;

/// A trivial kernel (`out[i] = a[i] · scale + i`) for testing the plumbing.
pub const FILL_WGSL: &str = shaders::FILL;

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no wgpu adapter found ({0}); install a Vulkan driver: on Debian/Ubuntu `apt-get install mesa-vulkan-drivers libvulkan1` gives the lavapipe CPU driver, or run on a machine with a GPU and its Vulkan/Metal/DX12 driver"
    )]
    NoAdapter(String),
    #[error("could not open the device on adapter {adapter}: {message}")]
    Device { adapter: String, message: String },
    #[error("the adapter {adapter} supports {have} for {what}, need {need}")]
    Limit { adapter: String, what: &'static str, have: u64, need: u64 },
    #[error("shader {name}: {message}")]
    Shader { name: &'static str, message: String },
    #[error("wgpu: {0}")]
    Wgpu(String),
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error(transparent)]
    Field(#[from] newton_field::FieldError),
}
