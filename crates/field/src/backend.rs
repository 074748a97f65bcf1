//! What a trainer or renderer needs from a compute backend. A backend
//! owns the field it computes on: [`Backend::load`] hands it a field (and,
//! to train, the field's optimiser), then [`Backend::train_step`] takes one
//! iteration on a batch of rays (losses, gradients, the occupancy update,
//! the optimiser step) and [`Backend::render`] renders a batch of rays,
//! optionally skipping empty cells; [`Backend::field`] reads the
//! parameters, [`Backend::edit`] changes them, and [`Backend::download`]
//! gives back parameters and optimiser state, moments included, to go on
//! elsewhere. Every call returns a `Result`: a device that fails says so,
//! it never falls back to another backend behind the caller's back.
//!
//! [`CpuBackend`] is the reference implementation (this crate's rayon
//! kernels); a device backend implements the same trait and passes the
//! same suite ([`crate::conformance`], run for every backend).

use crate::adam::{Adam, ChangedRows};
use std::time::Instant;

use crate::field::{Field, FieldGrads, LossStats, PassConfig, Phase, PhaseTimes, Rays, Rendered};
use crate::occupancy::{OccupancyGrid, OccupancyTracker};
use crate::FieldError;

/// Which backend a stage computes on: `backend = "cpu" | "wgpu"` in its
/// `pipeline.toml` section (`newton_field_wgpu::Backends::open` opens it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BackendKind {
    /// [`CpuBackend`], the reference.
    #[default]
    Cpu,
    /// The WGSL kernels of `newton-field-wgpu`, on any Vulkan/Metal/DX12 adapter.
    Wgpu,
}

/// A compute backend for one `f32` field (see the module notes).
pub trait Backend: Send {
    /// Makes `field` this backend's field, with `optimizer` to train it
    /// (`None`: render only), replacing what it held. An optimiser that
    /// does not fit the field is an error.
    fn load(&mut self, field: Field<f32>, optimizer: Option<Adam<f32>>) -> Result<(), FieldError>;

    /// The loaded field's parameters as they stand (current after every
    /// call; an error before [`Backend::load`]).
    fn field(&self) -> Result<&Field<f32>, FieldError>;

    /// The parameters, to change outside training (feature propagation).
    /// A device backend uploads them before its next step or render.
    fn edit(&mut self) -> Result<&mut Field<f32>, FieldError>;

    /// Copies of the parameters and the optimiser with its moments and
    /// step counts, to go on training elsewhere ([`Backend::load`] of
    /// another backend continues where this one stopped).
    fn download(&self) -> Result<(Field<f32>, Option<Adam<f32>>), FieldError>;

    /// One iteration: the loss of `rays` and its gradient
    /// ([`Field::loss_and_grad`]), folded into `occupancy` if given, then
    /// one optimiser step. An error without a loaded optimiser.
    fn train_step(
        &mut self,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
    ) -> Result<LossStats, FieldError>;

    /// Renders rays through the loaded field ([`Field::render_occupied`]).
    fn render(
        &mut self,
        origins: &[[f32; 3]],
        dirs: &[[f32; 3]],
        pass: &PassConfig,
        background: [f32; 3],
        occupancy: Option<&OccupancyGrid>,
    ) -> Result<Rendered<f32>, FieldError>;

    /// The table rows the optimiser updated since the last
    /// [`Backend::forget_changed_rows`] (what an incremental snapshot
    /// carries), where this backend knows them; `None` otherwise.
    fn changed_rows(&self) -> Option<&ChangedRows>;

    /// Starts a new span for [`Backend::changed_rows`].
    fn forget_changed_rows(&mut self);
}

/// The error of a call that needs a loaded field.
pub(crate) fn nothing_loaded() -> FieldError {
    FieldError::InvalidInput("the backend holds no field: load one first".into())
}

/// The error of a training step without an optimiser.
pub(crate) fn no_optimizer() -> FieldError {
    FieldError::InvalidInput(
        "the backend's field was loaded without an optimiser (render only): load one to train".into(),
    )
}

/// Checks what [`Backend::load`] is given.
pub fn check_load(field: &Field<f32>, optimizer: Option<&Adam<f32>>) -> Result<(), FieldError> {
    match optimizer {
        Some(adam) if !adam.fits(field) => Err(FieldError::InvalidInput(
            "the optimiser's state does not fit the field (it belongs to a field of another configuration)".into(),
        )),
        _ => Ok(()),
    }
}

/// Checks a batch of rays to render.
pub fn check_render_rays(origins: &[[f32; 3]], dirs: &[[f32; 3]]) -> Result<(), FieldError> {
    if origins.len() != dirs.len() {
        return Err(FieldError::InvalidInput(format!("{} ray origins but {} directions", origins.len(), dirs.len())));
    }
    Ok(())
}

/// Where a stage gets the backend of each of its fields: every backend one
/// factory makes computes on the same device. The stage crates see only
/// this trait; which device it is, is the command's choice.
pub trait BackendFactory: Send {
    /// A backend for one more field (holding nothing yet).
    fn make(&self) -> Box<dyn Backend + Send>;
    /// `cpu`, or the device in words.
    fn describe(&self) -> String;
}

/// [`CpuBackend`]s sharing their gradient buffers ([`ScratchPool`]).
#[derive(Debug, Clone, Default)]
pub struct CpuBackends {
    scratch: ScratchPool,
}

impl BackendFactory for CpuBackends {
    fn make(&self) -> Box<dyn Backend + Send> {
        Box::new(CpuBackend::sharing(&self.scratch))
    }

    fn describe(&self) -> String {
        "cpu".into()
    }
}

/// The CPU reference: rayon over fixed-size chunks of rays, in the current
/// pool (results do not depend on its size). Keeps the gradient buffers
/// between steps, in a pool that the backends of one stage's fields can
/// share ([`CpuBackend::sharing`]): a step takes a set and gives it back
/// cleared, so a trainer holds as many sets as steps run at once, not one
/// per model (on the default job 3 instead of 12, about 18 MB each).
#[derive(Debug, Clone, Default)]
pub struct CpuBackend {
    scratch: ScratchPool,
    field: Option<Field<f32>>,
    optimizer: Option<Adam<f32>>,
}

/// Gradient buffers between steps, shareable between [`CpuBackend`]s
/// (cloning shares). Which set a step takes cannot change its result:
/// a set is returned only after [`Adam::step`] cleared it.
#[derive(Debug, Clone, Default)]
pub struct ScratchPool(std::sync::Arc<std::sync::Mutex<Vec<FieldGrads<f32>>>>);

impl ScratchPool {
    fn take(&self, field: &Field<f32>) -> FieldGrads<f32> {
        let mut sets = self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        match sets.iter().position(|g| g.matches(field)) {
            Some(i) => sets.swap_remove(i),
            None => FieldGrads::new(field),
        }
    }

    fn give(&self, grads: FieldGrads<f32>) {
        self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(grads);
    }
}

impl CpuBackend {
    /// A backend holding no field yet.
    pub fn new() -> CpuBackend {
        CpuBackend::default()
    }

    /// A backend whose gradient buffers come from `pool`.
    pub fn sharing(pool: &ScratchPool) -> CpuBackend {
        CpuBackend { scratch: pool.clone(), ..CpuBackend::default() }
    }

    /// A backend holding `field` and, to train, `optimizer`.
    pub fn with(field: Field<f32>, optimizer: Option<Adam<f32>>) -> Result<CpuBackend, FieldError> {
        let mut b = CpuBackend::new();
        b.load(field, optimizer)?;
        Ok(b)
    }

    /// The optimiser, to change its configuration between steps (on the
    /// CPU nothing has to be uploaded afterwards).
    pub fn optimizer_mut(&mut self) -> Result<&mut Adam<f32>, FieldError> {
        self.optimizer.as_mut().ok_or_else(no_optimizer)
    }

    /// [`Backend::train_step`] with the wall time of each phase added to
    /// `times` (a profile: the same bits as the untimed step).
    pub fn train_step_timed(
        &mut self,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
        times: &mut PhaseTimes,
    ) -> Result<LossStats, FieldError> {
        self.step(rays, pass, jitter, occupancy, Some(times))
    }

    /// One step, timed by phase when `times` is given (the clock is read
    /// only then); the bits are the same either way.
    fn step(
        &mut self,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
        mut times: Option<&mut PhaseTimes>,
    ) -> Result<LossStats, FieldError> {
        let field = self.field.as_mut().ok_or_else(nothing_loaded)?;
        let adam = self.optimizer.as_mut().ok_or_else(no_optimizer)?;
        let mut grads = self.scratch.take(field);
        let stats = field.loss_and_grad_timed(rays, pass, jitter, &mut grads, times.as_deref_mut())?;
        let t = times.is_some().then(Instant::now);
        if let Some(o) = occupancy {
            o.update(&grads.cell_max);
        }
        let t = lap(&mut times, Phase::OccupancyUpdate, t);
        adam.step(field, &mut grads);
        lap(&mut times, Phase::Adam, t);
        // Cleared by the step; a set a failed step left is dropped instead.
        self.scratch.give(grads);
        Ok(stats)
    }
}

/// Adds the time since `since` to `phase` (when timing) and restarts the
/// clock.
fn lap(times: &mut Option<&mut PhaseTimes>, phase: Phase, since: Option<Instant>) -> Option<Instant> {
    let (times, since) = (times.as_deref_mut()?, since?);
    let now = Instant::now();
    times.add(phase, (now - since).as_secs_f64());
    Some(now)
}

impl Backend for CpuBackend {
    fn load(&mut self, field: Field<f32>, optimizer: Option<Adam<f32>>) -> Result<(), FieldError> {
        check_load(&field, optimizer.as_ref())?;
        self.field = Some(field);
        self.optimizer = optimizer;
        Ok(())
    }

    fn field(&self) -> Result<&Field<f32>, FieldError> {
        self.field.as_ref().ok_or_else(nothing_loaded)
    }

    fn edit(&mut self) -> Result<&mut Field<f32>, FieldError> {
        self.field.as_mut().ok_or_else(nothing_loaded)
    }

    fn download(&self) -> Result<(Field<f32>, Option<Adam<f32>>), FieldError> {
        Ok((self.field()?.clone(), self.optimizer.clone()))
    }

    fn train_step(
        &mut self,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
    ) -> Result<LossStats, FieldError> {
        self.step(rays, pass, jitter, occupancy, None)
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
        let field = self.field()?;
        Ok(field.render_occupied(origins, dirs, &pass.sampler, background, pass.chunk_rays, occupancy))
    }

    fn changed_rows(&self) -> Option<&ChangedRows> {
        self.optimizer.as_ref()?.changed_rows()
    }

    fn forget_changed_rows(&mut self) {
        if let Some(adam) = &mut self.optimizer {
            adam.forget_changed_rows();
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::adam::AdamConfig;
    use crate::occupancy::OccupancyConfig;
    use crate::train::TrainConfig;

    /// The CPU backend is exactly the field's own pass, occupancy update
    /// and Adam step, and its render is `render_occupied`.
    #[test]
    fn cpu_backend_is_the_reference_pass() {
        let mut cfg = TrainConfig::small().field;
        cfg.grid.levels = 4;
        cfg.grid.log2_table = 10;
        cfg.proposal = Some(crate::proposal::ProposalConfig::default());
        let mut pass = TrainConfig::small().pass;
        pass.sampler.samples = 8;
        pass.sampler.proposal_samples = 12;
        pass.sampler.near = 0.2;
        pass.sampler.far = 8.0;
        let mut rays = Rays::default();
        for j in 0..20 {
            let a = j as f32 * 0.3;
            let d = [a.sin() * 0.5, 0.2, 1.0];
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            rays.push([0.0; 3], [d[0] / l, d[1] / l, d[2] / l], [0.5, 0.2, 0.1 * (j % 7) as f32], 2.0);
        }
        let field0 = Field::<f32>::new(cfg, 1).unwrap();
        let (fa, mut fb) = (field0.clone(), field0.clone());
        let (aa, mut ab) = (Adam::new(AdamConfig::default(), &field0), Adam::new(AdamConfig::default(), &field0));
        let (mut oa, mut ob) =
            (OccupancyTracker::new(OccupancyConfig::default()), OccupancyTracker::new(OccupancyConfig::default()));
        let mut backend = CpuBackend::with(fa, Some(aa)).unwrap();
        let mut grads = FieldGrads::new(&field0);
        for it in 0..3 {
            let sa = backend.train_step(&rays, &pass, Some((4, it)), Some(&mut oa)).unwrap();
            let sb = fb.loss_and_grad(&rays, &pass, Some((4, it)), &mut grads).unwrap();
            ob.update(&grads.cell_max);
            ab.step(&mut fb, &mut grads);
            assert_eq!(sa, sb);
        }
        let (fa, aa) = backend.download().unwrap();
        assert_eq!(fa, fb);
        assert_eq!(aa, Some(ab));
        assert_eq!(oa, ob);
        let grid = oa.grid().clone();
        let r = backend.render(&rays.origins, &rays.dirs, &pass, [0.1; 3], Some(&grid)).unwrap();
        assert_eq!(
            r,
            fa.render_occupied(&rays.origins, &rays.dirs, &pass.sampler, [0.1; 3], pass.chunk_rays, Some(&grid))
        );
    }
}
