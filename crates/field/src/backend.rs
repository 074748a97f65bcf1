//! What a trainer or renderer needs from a compute backend: one training
//! step on a batch of rays (losses, gradients, the occupancy update, the
//! optimiser step) and rendering a batch of rays, optionally skipping
//! empty cells. [`CpuBackend`] is the reference implementation (this
//! crate's rayon kernels); a device backend implements the same trait and
//! is tested against it.
//!
//! Parameters and optimiser state live on the host ([`Field`], [`Adam`]),
//! where snapshots, propagation and the tests read them; a device backend
//! keeps its own copies and must leave the host ones current after each
//! call.

use crate::adam::Adam;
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

/// A compute backend for `f32` fields.
pub trait Backend {
    /// One iteration: the loss of `rays` and its gradient
    /// ([`Field::loss_and_grad`]), folded into `occupancy` if given, then
    /// one `adam` step on `field`.
    fn train_step(
        &mut self,
        field: &mut Field<f32>,
        adam: &mut Adam<f32>,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
    ) -> Result<LossStats, FieldError>;

    /// Renders rays ([`Field::render_occupied`]).
    fn render(
        &self,
        field: &Field<f32>,
        origins: &[[f32; 3]],
        dirs: &[[f32; 3]],
        pass: &PassConfig,
        background: [f32; 3],
        occupancy: Option<&OccupancyGrid>,
    ) -> Rendered<f32>;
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
    pub fn new() -> CpuBackend {
        CpuBackend::default()
    }

    /// A backend whose gradient buffers come from `pool`.
    pub fn sharing(pool: &ScratchPool) -> CpuBackend {
        CpuBackend { scratch: pool.clone() }
    }
}

impl CpuBackend {
    /// [`Backend::train_step`] with the wall time of each phase added to
    /// `times` (a profile: the same bits as the untimed step).
    #[allow(clippy::too_many_arguments)]
    pub fn train_step_timed(
        &mut self,
        field: &mut Field<f32>,
        adam: &mut Adam<f32>,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
        times: &mut PhaseTimes,
    ) -> Result<LossStats, FieldError> {
        self.step(field, adam, rays, pass, jitter, occupancy, Some(times))
    }

    /// One step, timed by phase when `times` is given (the clock is read
    /// only then); the bits are the same either way.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        field: &mut Field<f32>,
        adam: &mut Adam<f32>,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
        mut times: Option<&mut PhaseTimes>,
    ) -> Result<LossStats, FieldError> {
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
    fn train_step(
        &mut self,
        field: &mut Field<f32>,
        adam: &mut Adam<f32>,
        rays: &Rays<f32>,
        pass: &PassConfig,
        jitter: Option<(u64, u64)>,
        occupancy: Option<&mut OccupancyTracker>,
    ) -> Result<LossStats, FieldError> {
        self.step(field, adam, rays, pass, jitter, occupancy, None)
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
        field.render_occupied(origins, dirs, &pass.sampler, background, pass.chunk_rays, occupancy)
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
        let (mut fa, mut fb) = (field0.clone(), field0.clone());
        let (mut aa, mut ab) = (Adam::new(AdamConfig::default(), &field0), Adam::new(AdamConfig::default(), &field0));
        let (mut oa, mut ob) =
            (OccupancyTracker::new(OccupancyConfig::default()), OccupancyTracker::new(OccupancyConfig::default()));
        let mut backend = CpuBackend::new();
        let mut grads = FieldGrads::new(&field0);
        for it in 0..3 {
            let sa = backend.train_step(&mut fa, &mut aa, &rays, &pass, Some((4, it)), Some(&mut oa)).unwrap();
            let sb = fb.loss_and_grad(&rays, &pass, Some((4, it)), &mut grads).unwrap();
            ob.update(&grads.cell_max);
            ab.step(&mut fb, &mut grads);
            assert_eq!(sa, sb);
        }
        assert_eq!(fa, fb);
        assert_eq!(aa, ab);
        assert_eq!(oa, ob);
        let grid = oa.grid().clone();
        let r = backend.render(&fa, &rays.origins, &rays.dirs, &pass, [0.1; 3], Some(&grid));
        assert_eq!(
            r,
            fa.render_occupied(&rays.origins, &rays.dirs, &pass.sampler, [0.1; 3], pass.chunk_rays, Some(&grid))
        );
    }
}
