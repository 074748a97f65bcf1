//! The local neural field of NEWTON: one radiance field defined in the
//! camera frame of its anchor keyframe. This crate owns everything inside
//! one such field: the spherical parameterisation `(θ, φ, u = 1/(1+r))`
//! ([`sphere`]), the multiresolution hash encoding over it ([`encoding`]),
//! the density and colour MLPs ([`mlp`], [`field`]), spherical harmonics of
//! the view direction ([`sh`]), sampling along rays ([`sampler`]) and the
//! proposal network that places the samples ([`proposal`]), volume
//! rendering ([`render`]), the occupancy grid that lets rendering skip
//! empty space ([`occupancy`]), the losses ([`loss`]), the optimiser
//! ([`adam`]; every random draw is `newton-rng`'s), a trainer that fits one field
//! to posed RGB-D views and renders it from any pose ([`train`]), the
//! initialisation of a new field from its predecessor ([`mod@propagate`]), and
//! the compute-backend trait training and rendering go through
//! ([`backend`]) with the test suite every backend passes (`conformance`,
//! with the `conformance` feature). Every forward and backward is written by hand and generic
//! over [`Real`] (`f32` to train, `f64` for the gradient checks), and
//! training is deterministic: results do not depend on the number of
//! threads.
//!
//! It must not know about messages, the bus, recordings or stages: it takes
//! poses, cameras and pixels, and returns parameters, losses and images.
//! Which keyframes a field trains on, when fields are created, and how the
//! renders of several fields are blended are the mapping stages' business.

pub mod adam;
#[cfg(target_arch = "x86_64")]
mod adam_avx2;
pub mod backend;
pub mod check;
#[cfg(any(test, feature = "conformance"))]
pub mod conformance;
pub mod encoding;
#[cfg(target_arch = "x86_64")]
mod encoding_avx2;
pub mod field;
pub mod loss;
pub mod mlp;
#[cfg(target_arch = "x86_64")]
mod mlp_avx2;
pub mod occupancy;
pub mod propagate;
pub mod proposal;
pub mod real;
pub mod render;
pub mod rows;
pub mod sampler;
pub mod sh;
pub mod snapshot;
pub mod sphere;
pub mod train;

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
pub use snapshot::SnapshotBase;
pub use train::{psnr, render_rows_with, render_view, render_view_with, RenderedView, TrainConfig, TrainView, Trainer};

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
