//! `newton_field::Backend` on the GPU: [`WgpuBackend`] holds one field on
//! the device ([`WgpuField`]) and trains and renders it, so
//! `newton_field::Trainer`, the trainer and the renderer run on any wgpu
//! adapter. It passes `newton_field::conformance` (tests/wgpu_conformance.rs).
//!
//! - Parameters: every training step reads them back with its losses (one
//!   round trip), so [`Backend::field`] is always current; an edit
//!   ([`Backend::edit`]) is uploaded before the next step or render.
//! - Optimiser: moments and row step counts live on the device;
//!   [`Backend::download`] reads them back and [`Backend::load`] writes
//!   them, so training goes on across backends either way. Which table
//!   rows changed is not tracked here ([`Backend::changed_rows`] is
//!   `None`), so snapshots of a GPU-trained model are full.
//! - Errors: every device failure is returned; nothing falls back to the
//!   CPU.
//! - Sampling: `WgpuField::sample`, which for a field with a proposal
//!   network runs the proposal on the device and draws the field's bins on
//!   the host (see `crate::proposal`).
//! - Determinism: by default two runs give the same bits;
//!   [`WgpuBackend::set_deterministic`]`(false)` takes the fast table
//!   gradient with atomics (`WgpuField::set_deterministic`), for live
//!   mode: the parameters then vary in their last bits from run to run.

use newton_field::{reference::check_load, reference::check_render_rays};
use newton_field::{
    Adam, AdamConfig, Backend, BackendFactory, ChangedRows, Field, FieldError, LossStats, OccupancyGrid,
    OccupancyTracker, PassConfig, Rays, Rendered,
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

/// [`WgpuBackend`]s for a stage's many fields, sharing one device (and
/// its pipelines).
pub struct WgpuBackends {
    gpu: Gpu,
    /// The table gradient: sorted (same bits every run) or atomic.
    deterministic: bool,
}

impl WgpuBackends {
    /// Opens the device (a clear error where there is no adapter).
    pub fn open() -> Result<WgpuBackends, GpuError> {
        Ok(WgpuBackends { gpu: Gpu::new()?, deterministic: true })
    }

    /// Backends made from now on take the fast, non-deterministic path
    /// (`false`; see [`WgpuBackend::set_deterministic`]).
    pub fn set_deterministic(&mut self, deterministic: bool) {
        self.deterministic = deterministic;
    }
}

impl BackendFactory for WgpuBackends {
    fn make(&self) -> Box<dyn Backend + Send> {
        let mut b = WgpuBackend::with_gpu(self.gpu.clone());
        b.set_deterministic(self.deterministic);
        Box::new(b)
    }

    fn describe(&self) -> String {
        format!("wgpu on {}", self.gpu.describe())
    }
}

/// The GPU backend (see the module notes).
pub struct WgpuBackend {
    gpu: Gpu,
    /// The loaded field.
    device: Option<WgpuField>,
    /// Whether it was loaded with an optimiser (else it only renders).
    trains: bool,
    render_chunk: Option<usize>,
    deterministic: bool,
}

impl WgpuBackend {
    /// On the adapter `Gpu::new` opens (a clear error where there is none).
    pub fn new() -> Result<WgpuBackend, GpuError> {
        Ok(WgpuBackend::with_gpu(Gpu::new()?))
    }

    pub fn with_gpu(gpu: Gpu) -> WgpuBackend {
        WgpuBackend { gpu, device: None, trains: false, render_chunk: None, deterministic: true }
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// Samples per rendering chunk (`WgpuField::render_chunk_samples`);
    /// `None`: the device copy's default, from the adapter's limits.
    pub fn set_render_chunk_samples(&mut self, samples: Option<usize>) {
        self.render_chunk = samples.map(|s| s.max(1));
    }

    /// Whether training sums the table gradients in a fixed order (the
    /// default: the same bits every run) or with atomics (`false`:
    /// faster, for live mode; the parameters then vary in their last bits
    /// from run to run). See `WgpuField::set_deterministic`.
    pub fn set_deterministic(&mut self, deterministic: bool) {
        self.deterministic = deterministic;
        if let Some(wf) = &mut self.device {
            wf.set_deterministic(deterministic);
        }
    }

    pub fn deterministic(&self) -> bool {
        self.deterministic
    }

    fn loaded(&mut self) -> Result<&mut WgpuField, FieldError> {
        self.device
            .as_mut()
            .ok_or_else(|| FieldError::InvalidInput("the backend holds no field: load one first".into()))
    }
}

impl Backend for WgpuBackend {
    fn load(&mut self, field: Field<f32>, optimizer: Option<Adam<f32>>) -> Result<(), FieldError> {
        check_load(&field, optimizer.as_ref())?;
        let config = optimizer.as_ref().map_or_else(AdamConfig::default, |a| a.config.clone());
        match self.device.as_mut() {
            // Same shape: the buffers and kernels are reused.
            Some(wf) if wf.same_shape(&field) => wf.set_params(&field)?,
            _ => {
                self.device = None;
                let mut wf = WgpuField::new(self.gpu.clone(), &field, config.clone())?;
                wf.set_deterministic(self.deterministic);
                self.device = Some(wf);
            }
        }
        let wf = self.loaded()?;
        match &optimizer {
            Some(adam) => wf.set_optimizer(adam)?,
            None => wf.reset_optimizer(config)?,
        }
        self.trains = optimizer.is_some();
        Ok(())
    }

    fn field(&self) -> Result<&Field<f32>, FieldError> {
        let wf = self
            .device
            .as_ref()
            .ok_or_else(|| FieldError::InvalidInput("the backend holds no field: load one first".into()))?;
        wf.host().ok_or_else(|| FieldError::InvalidInput("wgpu backend: parameters not read back".into()))
    }

    fn edit(&mut self) -> Result<&mut Field<f32>, FieldError> {
        Ok(self.loaded()?.host_mut()?)
    }

    fn download(&self) -> Result<(Field<f32>, Option<Adam<f32>>), FieldError> {
        let wf = self
            .device
            .as_ref()
            .ok_or_else(|| FieldError::InvalidInput("the backend holds no field: load one first".into()))?;
        let optimizer = if self.trains { Some(wf.optimizer()?) } else { None };
        Ok((wf.download()?, optimizer))
    }

    fn train_step(
        &mut self,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
    ) -> Result<LossStats, FieldError> {
        let trains = self.trains;
        let wf = self.loaded()?;
        if !trains {
            return Err(FieldError::InvalidInput(
                "the backend's field was loaded without an optimiser (render only): load one to train".into(),
            ));
        }
        let samples = wf.sample(rays, &pass.sampler, jitter)?;
        let read = Readback { cell_max: occupancy.is_some(), params: true };
        let out = wf.train_step_with(rays, &samples, &pass.loss, pass.chunk_rays, read)?;
        if let (Some(o), Some(cells)) = (occupancy, out.cell_max) {
            o.update(&cells);
        }
        Ok(out.stats)
    }

    fn render(
        &mut self,
        origins: &[[f32; 3]],
        dirs: &[[f32; 3]],
        pass: &PassConfig,
        background: [f32; 3],
        occupancy: Option<&OccupancyGrid>,
    ) -> Result<Rendered<f32>, FieldError> {
        check_render_rays(origins, dirs)?;
        let chunk = self.render_chunk;
        let wf = self.loaded()?;
        if let Some(c) = chunk {
            wf.render_chunk_samples = c;
        }
        Ok(wf.render(origins, dirs, &pass.sampler, background, occupancy)?)
    }

    fn changed_rows(&self) -> Option<&ChangedRows> {
        None
    }

    fn forget_changed_rows(&mut self) {}
}
