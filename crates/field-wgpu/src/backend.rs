//! `newton_field::Backend` on the GPU: [`WgpuBackend`] trains a field with
//! [`WgpuField`] and renders with it, so `newton_field::Trainer` and
//! `render_view_with` run on any wgpu adapter.
//!
//! The trait keeps parameters and optimiser state on the host (`Field`,
//! `Adam`) and asks a device backend to leave them current after each
//! call. Here:
//! - Parameters: every step reads them back with its losses (one round
//!   trip) into the caller's `Field`, and the device copy is re-uploaded
//!   whenever the caller's field differs from what the device last held
//!   (compared in full, so edits between steps are honoured).
//! - Optimiser: the device keeps the moments and per-row step counts;
//!   `Adam::step` (public) is kept equal to the device's count, but
//!   `newton_field::Adam`'s moments are private, so the host `Adam`'s
//!   moments are *not* current: continuing with that `Adam` on another
//!   backend restarts its moments from zero. For the same reason this
//!   backend can only start from a fresh `Adam` (step 0); an `Adam` that
//!   has stepped elsewhere is refused.
//! - Rendering (`Backend::render` returns no `Result`): a device error
//!   falls back to the CPU's `render_occupied` and is kept for
//!   [`WgpuBackend::take_errors`] (and logged), so a caller can fail
//!   loudly instead of silently timing the CPU.
//! - Sampling: `WgpuField::sample`, which for a field with a proposal
//!   network runs the proposal on the device and draws the field's bins on
//!   the host (see `crate::proposal`).
//! - Determinism: by default two runs give the same bits;
//!   [`WgpuBackend::set_deterministic`]`(false)` takes the fast table
//!   gradient with atomics (`WgpuField::set_deterministic`), for live
//!   mode: the parameters then vary in their last bits from run to run.

use std::cell::RefCell;

use newton_field::{
    Adam, AdamConfig, Backend, BackendKind, CpuBackend, Field, FieldError, LossStats, OccupancyGrid, OccupancyTracker,
    PassConfig, Rays, Rendered, ScratchPool,
};

use crate::field::{Readback, WgpuField};
use crate::{Gpu, GpuError};

impl From<GpuError> for FieldError {
    fn from(e: GpuError) -> FieldError {
        match e {
            GpuError::Field(e) => e,
            GpuError::InvalidInput(m) => FieldError::InvalidInput(m),
            other => FieldError::InvalidInput(format!("wgpu backend: {other}")),
        }
    }
}

/// Backends of one kind for a stage's many fields, sharing one device.
pub struct Backends {
    /// None: the CPU.
    gpu: Option<Gpu>,
    /// The GPU's table gradient: sorted (same bits every run) or atomic.
    deterministic: bool,
    /// The CPU backends' shared gradient buffers.
    scratch: ScratchPool,
}

impl Backends {
    /// Opens the device `kind` needs (a clear error where there is no adapter).
    pub fn open(kind: BackendKind) -> Result<Backends, GpuError> {
        Ok(Backends {
            gpu: match kind {
                BackendKind::Cpu => None,
                BackendKind::Wgpu => Some(Gpu::new()?),
            },
            deterministic: true,
            scratch: ScratchPool::default(),
        })
    }

    /// GPU backends made from now on take the fast, non-deterministic
    /// path (`false`; see [`WgpuBackend::set_deterministic`]).
    pub fn set_deterministic(&mut self, deterministic: bool) {
        self.deterministic = deterministic;
    }

    /// A backend for one more field (on a GPU each keeps its own device
    /// buffers; on the CPU they share their gradient buffers).
    pub fn make(&self) -> Box<dyn Backend + Send> {
        match &self.gpu {
            None => Box::new(CpuBackend::sharing(&self.scratch)),
            Some(gpu) => {
                let mut b = WgpuBackend::with_gpu(gpu.clone());
                b.set_deterministic(self.deterministic);
                Box::new(b)
            }
        }
    }

    /// `cpu`, or the adapter in words.
    pub fn describe(&self) -> String {
        self.gpu.as_ref().map_or_else(|| "cpu".to_string(), |g| format!("wgpu on {}", g.describe()))
    }
}

/// The GPU backend (see the module notes).
pub struct WgpuBackend {
    gpu: Gpu,
    /// The trained field on the device.
    train: RefCell<Option<WgpuField>>,
    /// A device copy of the last other field rendered.
    other: RefCell<Option<WgpuField>>,
    errors: RefCell<Vec<String>>,
    render_chunk: Option<usize>,
    deterministic: bool,
}

impl WgpuBackend {
    /// On the adapter `Gpu::new` opens (a clear error where there is none).
    pub fn new() -> Result<WgpuBackend, GpuError> {
        Ok(WgpuBackend::with_gpu(Gpu::new()?))
    }

    pub fn with_gpu(gpu: Gpu) -> WgpuBackend {
        WgpuBackend {
            gpu,
            train: RefCell::new(None),
            other: RefCell::new(None),
            errors: RefCell::new(Vec::new()),
            render_chunk: None,
            deterministic: true,
        }
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// Errors that made [`Backend::render`] fall back to the CPU, oldest
    /// first; cleared.
    pub fn take_errors(&self) -> Vec<String> {
        std::mem::take(&mut *self.errors.borrow_mut())
    }

    /// Samples per rendering chunk (`WgpuField::render_chunk_samples`);
    /// `None`: each device copy's default, from the adapter's limits.
    pub fn set_render_chunk_samples(&mut self, samples: Option<usize>) {
        self.render_chunk = samples.map(|s| s.max(1));
    }

    /// Whether training sums the table gradients in a fixed order (the
    /// default: the same bits every run) or with atomics (`false`:
    /// faster, for live mode; the parameters then vary in their last bits
    /// from run to run). See `WgpuField::set_deterministic`.
    pub fn set_deterministic(&mut self, deterministic: bool) {
        self.deterministic = deterministic;
        if let Some(wf) = self.train.get_mut() {
            wf.set_deterministic(deterministic);
        }
    }

    pub fn deterministic(&self) -> bool {
        self.deterministic
    }

    /// The device copy of `field` for training, made or brought up to date.
    fn trained(&mut self, field: &Field<f32>, adam: &Adam<f32>) -> Result<&mut WgpuField, GpuError> {
        let refuse = |step: u64| {
            GpuError::InvalidInput(format!(
                "the wgpu backend cannot take over an optimiser that has taken {step} steps elsewhere (newton_field::Adam's moments are private); start from a fresh Adam"
            ))
        };
        let slot = self.train.get_mut();
        match slot {
            Some(wf) if wf.same_shape(field) => {
                if adam.step != wf.step_count() {
                    if adam.step != 0 {
                        return Err(refuse(adam.step));
                    }
                    wf.reset_optimizer(adam.config.clone())?;
                }
                wf.set_adam_config(adam.config.clone());
                if wf.host() != Some(field) {
                    wf.set_params(field)?;
                }
            }
            _ => {
                if adam.step != 0 {
                    return Err(refuse(adam.step));
                }
                let mut wf = WgpuField::new(self.gpu.clone(), field, adam.config.clone())?;
                wf.set_deterministic(self.deterministic);
                *slot = Some(wf);
            }
        }
        slot.as_mut().ok_or_else(|| GpuError::InvalidInput("no device field".into()))
    }

    fn render_on_device(
        &self,
        field: &Field<f32>,
        origins: &[[f32; 3]],
        dirs: &[[f32; 3]],
        pass: &PassConfig,
        background: [f32; 3],
        occupancy: Option<&OccupancyGrid>,
    ) -> Result<Rendered<f32>, GpuError> {
        {
            let mut train = self.train.borrow_mut();
            if let Some(wf) = train.as_mut() {
                if wf.host() == Some(field) {
                    if let Some(c) = self.render_chunk {
                        wf.render_chunk_samples = c;
                    }
                    return wf.render(origins, dirs, &pass.sampler, background, occupancy);
                }
            }
        }
        let mut other = self.other.borrow_mut();
        match other.as_mut() {
            Some(wf) if wf.same_shape(field) => {
                if wf.host() != Some(field) {
                    wf.set_params(field)?;
                }
            }
            _ => *other = Some(WgpuField::new(self.gpu.clone(), field, AdamConfig::default())?),
        }
        let wf = other.as_mut().ok_or_else(|| GpuError::InvalidInput("no device field".into()))?;
        if let Some(c) = self.render_chunk {
            wf.render_chunk_samples = c;
        }
        wf.render(origins, dirs, &pass.sampler, background, occupancy)
    }
}

impl Backend for WgpuBackend {
    fn train_step(
        &mut self,
        field: &mut Field<f32>,
        adam: &mut Adam<f32>,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
    ) -> Result<LossStats, FieldError> {
        let wf = self.trained(field, adam)?;
        let samples = wf.sample(rays, &pass.sampler, jitter)?;
        let read = Readback { cell_max: occupancy.is_some(), params: true };
        let out = wf.train_step_with(rays, &samples, &pass.loss, pass.chunk_rays, read)?;
        let host =
            wf.host().ok_or_else(|| FieldError::InvalidInput("wgpu backend: parameters not read back".into()))?;
        field.table.copy_from_slice(&host.table);
        field.density.params.copy_from_slice(&host.density.params);
        field.color.params.copy_from_slice(&host.color.params);
        if let (Some(p), Some(hp)) = (field.proposal.as_mut(), host.proposal.as_ref()) {
            p.table.copy_from_slice(&hp.table);
            p.mlp.params.copy_from_slice(&hp.mlp.params);
        }
        adam.step = wf.step_count();
        if let (Some(o), Some(cells)) = (occupancy, out.cell_max) {
            o.update(&cells);
        }
        Ok(out.stats)
    }

    fn render(
        &self,
        field: &Field<f32>,
        origins: &[[f32; 3]],
        dirs: &[[f32; 3]],
        pass: &PassConfig,
        background: [f32; 3],
        occupancy: Option<&OccupancyGrid>,
    ) -> Rendered<f32> {
        match self.render_on_device(field, origins, dirs, pass, background, occupancy) {
            Ok(r) => r,
            Err(e) => {
                log::warn!("wgpu render failed, rendering on the CPU instead: {e}");
                self.errors.borrow_mut().push(e.to_string());
                field.render_occupied(origins, dirs, &pass.sampler, background, pass.chunk_rays, occupancy)
            }
        }
    }
}
