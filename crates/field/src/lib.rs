//! The local neural field of NEWTON: one radiance field defined in the
//! camera frame of its anchor keyframe. This crate owns everything inside
//! one such field: the spherical parameterisation `(θ, φ, u = 1/(1+r))`
//! (`sphere.rs`), the multiresolution hash encoding over it
//! (`encoding.rs`), the density and colour MLPs (`mlp.rs`, `field/`),
//! spherical harmonics of the view direction (`sh.rs`), sampling along
//! rays (`sampler.rs`) and the proposal network that places the samples
//! (`proposal.rs`), volume rendering (`render.rs`), the occupancy grid that
//! lets rendering skip empty space (`occupancy.rs`), the losses
//! (`loss.rs`), the optimiser (`adam.rs`; every random draw is
//! `newton-rng`'s), snapshots (`snapshot.rs`), a [`Trainer`] that fits one
//! field to posed RGB-D views and renders it from any pose (`train.rs`),
//! the initialisation of a new field from its predecessor ([`propagate()`]),
//! and the compute-backend trait training and rendering go through
//! ([`Backend`]) with the test suite every backend passes (`conformance`,
//! with the `conformance` feature).
//!
//! Every forward and backward is written by hand and generic over [`Real`]
//! (`f32` to train, `f64` for the gradient checks), and training is
//! deterministic: results do not depend on the number of threads. The
//! modules are private: what a user of fields needs is re-exported at the
//! root, and the single pieces another backend mirrors and tests its
//! kernels against are in [`reference`](mod@reference).
//!
//! It must not know about messages, the bus, recordings or stages: it takes
//! poses, cameras and pixels, and returns parameters, losses and images.
//! Which keyframes a field trains on, when fields are created, and how the
//! renders of several fields are blended are the mapping stages' business.

mod adam;
#[cfg(target_arch = "x86_64")]
mod adam_avx2;
mod backend;
#[cfg(test)]
mod check;
#[cfg(any(test, feature = "conformance"))]
pub mod conformance;
mod encoding;
#[cfg(target_arch = "x86_64")]
mod encoding_avx2;
mod field;
mod loss;
mod mlp;
#[cfg(target_arch = "x86_64")]
mod mlp_avx2;
mod occupancy;
mod propagate;
mod proposal;
mod real;
mod render;
mod rows;
mod sampler;
mod sh;
mod snapshot;
mod sphere;
mod train;

pub use adam::{Adam, AdamConfig, AdamState, ChangedRows, STEP_CAP};
pub use backend::{Backend, BackendFactory, BackendKind, CpuBackend, CpuBackends, ScratchPool};
pub use encoding::{GridConfig, GridLayout};
pub use field::{Field, FieldConfig, FieldGrads, LossStats, PassConfig, Phase, PhaseTimes, Rays, Rendered};
pub use loss::LossConfig;
pub use occupancy::{OccupancyConfig, OccupancyGrid, OccupancyTracker};
pub use propagate::propagate;
pub use proposal::ProposalConfig;
pub use real::Real;
pub use render::RayOutput;
pub use rows::RowSet;
pub use sampler::{SamplerConfig, Spacing};
pub use snapshot::{delta_base, SnapshotBase};
pub use train::{
    pixel_ray, psnr, render_rows_with, render_view, render_view_with, RenderedView, TrainConfig, TrainView, Trainer,
};

/// The CPU reference's single pieces, for another backend to build on and
/// to test its kernels against one by one (`newton-field-wgpu`'s kernels
/// mirror these layouts, constants and functions); a user of fields needs
/// only the crate root.
pub mod reference {
    pub use crate::backend::{check_load, check_render_rays};
    pub use crate::encoding::Touched;
    pub use crate::field::{DENSITY_CLAMP, DENSITY_SHIFT};
    pub use crate::loss::{abs_error, distortion, squared_error};
    pub use crate::mlp::{Activation, Linear, Mlp, MlpActs, MlpLayout};
    pub use crate::occupancy::{cell_of, CELLS, FIELD_THRESHOLD, RES};
    pub use crate::proposal::Proposal;
    pub use crate::render::{render_backward, render_forward, weights_forward, RayGrad};
    pub use crate::sampler::{midpoints, pdf_edges};
    pub use crate::sh::SH_DIM;
    pub use crate::sphere::to_spherical;
}

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum FieldError {
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("snapshot: {0}")]
    Snapshot(String),
}

/// Runs `f` in a fresh rayon pool of `threads` threads (for callers that
/// do not depend on rayon themselves, e.g. benchmarks). Results of this
/// crate do not depend on the count; only the speed does.
pub fn with_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> Result<R, FieldError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| FieldError::InvalidConfig(format!("thread pool of {threads}: {e}")))?;
    Ok(pool.install(f))
}
