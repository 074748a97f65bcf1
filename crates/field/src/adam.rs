//! Adam with sparse, lazy updates of the hash table.
//!
//! As tiny-cuda-nn's `Adam` (which instant-NGP and nerfstudio's tcnn
//! fields use for the grid): the update of a parameter with step count `k`
//! is
//! `m ← β1 m + (1-β1) g`, `v ← β2 v + (1-β2) g²`,
//! `p ← p - lr · sqrt(1-β2^k) / (1-β1^k) · m / (sqrt(v) + ε)`.
//! Hash-table rows that received no gradient this iteration are skipped
//! entirely (their moments do not decay and they do not move), and each row
//! keeps its own step count `k` for the bias correction (tiny-cuda-nn keeps
//! one per value and skips values whose gradient is exactly 0; we skip per
//! row, by the rows the backward touched). A row's count is 16 bits and
//! stops at [`STEP_CAP`]: the correction is exactly 1.0 in f64 long before
//! (from about 3,700 updates at β2 = 0.99, 37,000 at 0.999), so stopping
//! changes no bit for β2 up to about 0.9994; above that, a row updated more
//! than 65,535 times keeps the correction of its 65,535th update (within
//! 0.1% of 1.0 at β2 = 0.9999). It halves what the counts cost (two bytes
//! of a table row's 18). MLP weights are updated densely
//! every iteration with the global step count. The proposal network's
//! table and MLP are updated the same way, with the same learning rate
//! (nerfacto does so too).
//!
//! The learning rate decays exponentially from `lr` to `lr_final` over
//! `decay_steps` iterations (nerfstudio's `ExponentialDecayScheduler`
//! without warm-up), then stays at `lr_final`.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::encoding::{GridLayout, Touched};
use crate::field::{Field, FieldGrads};
use crate::real::Real;
#[cfg(target_arch = "x86_64")]
use crate::real::{as_f32, as_f32_mut, has_avx2_fma};
use crate::rows::RowSet;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Learning rate after `decay_steps` iterations.
    pub lr_final: f64,
    /// Iterations of the decay; 0 keeps `lr` constant.
    pub decay_steps: u64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { lr: 1e-2, beta1: 0.9, beta2: 0.99, eps: 1e-15, lr_final: 1e-4, decay_steps: 200_000 }
    }
}

impl AdamConfig {
    /// Learning rate of iteration `step` (0-based).
    pub fn lr_at(&self, step: u64) -> f64 {
        if self.decay_steps == 0 {
            return self.lr;
        }
        let f = (step as f64 / self.decay_steps as f64).min(1.0);
        self.lr * (self.lr_final / self.lr).powf(f)
    }
}

/// Optimiser state for one [`Field`]. Serialisable whole (a stage's
/// checkpoint): a backend refuses one that does not fit its field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(bound(serialize = "T: Serialize", deserialize = "T: Deserialize<'de>"))]
pub struct Adam<T> {
    pub config: AdamConfig,
    /// Iterations taken.
    pub step: u64,
    table_m: Vec<T>,
    table_v: Vec<T>,
    /// Updates each table row has had, up to [`STEP_CAP`].
    row_steps: Vec<u16>,
    density_m: Vec<T>,
    density_v: Vec<T>,
    color_m: Vec<T>,
    color_v: Vec<T>,
    /// The proposal network's (empty without one).
    proposal_table_m: Vec<T>,
    proposal_table_v: Vec<T>,
    proposal_row_steps: Vec<u16>,
    proposal_mlp_m: Vec<T>,
    proposal_mlp_v: Vec<T>,
    /// `sqrt(1 - β2^k) / (1 - β1^k)` for k = 1, 2, ... up to the global
    /// step or [`STEP_CAP`] (computed once).
    correction: Vec<f64>,
    /// Table rows this optimiser updated since [`Adam::forget_changed_rows`].
    changed: ChangedRows,
    /// `step` at that call, and the steps [`Adam::step`] took since: when
    /// another backend advances `step` itself, the two stop adding up and
    /// the rows are no longer known.
    changed_since: u64,
    changed_steps: u64,
}

/// An [`Adam`]'s per-parameter state, group by group: first and second
/// moments (`S`, slices of values) and each table row's update count
/// (`U`), for a backend that keeps them elsewhere and hands them back.
/// The proposal's groups are empty without a proposal network.
#[derive(Debug)]
pub struct AdamState<S, U> {
    pub table_m: S,
    pub table_v: S,
    pub row_steps: U,
    pub density_m: S,
    pub density_v: S,
    pub color_m: S,
    pub color_v: S,
    pub proposal_table_m: S,
    pub proposal_table_v: S,
    pub proposal_row_steps: U,
    pub proposal_mlp_m: S,
    pub proposal_mlp_v: S,
}

/// Which hash-table rows (field and proposal, global row indices) the
/// optimiser has updated over a span of steps: what an incremental
/// snapshot must carry ([`crate::snapshot::SnapshotBase::Since`]).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ChangedRows {
    pub(crate) table: RowSet,
    pub(crate) proposal: RowSet,
}

impl ChangedRows {
    /// No row of `field`'s tables marked.
    pub fn none(field: &Field<f32>) -> ChangedRows {
        ChangedRows {
            table: RowSet::new(field.grid.total_rows),
            proposal: RowSet::new(field.proposal.as_ref().map_or(0, |p| p.grid.total_rows)),
        }
    }

    /// Rows marked, field and proposal tables together.
    pub fn count(&self) -> usize {
        self.table.count() + self.proposal.count()
    }

    fn mark(&mut self, grid: &GridLayout, touched: &[Touched], proposal: Option<(&GridLayout, &[Touched])>) {
        fn or_into(changed: &mut RowSet, grid: &GridLayout, touched: &[Touched]) {
            for (level, t) in grid.levels.iter().zip(touched) {
                changed.insert_marked(level.offset, t.marks());
            }
        }
        or_into(&mut self.table, grid, touched);
        if let Some((g, t)) = proposal {
            or_into(&mut self.proposal, g, t);
        }
    }
}

impl AdamConfig {
    /// `sqrt(1 - β2^k) / (1 - β1^k)`: the bias correction of a value's
    /// `k`-th update.
    pub fn bias_correction(&self, k: u64) -> f64 {
        (1.0 - self.beta2.powf(k as f64)).sqrt() / (1.0 - self.beta1.powf(k as f64))
    }
}

/// The bias correction of the global step `step` (the MLPs' updates):
/// from the table while it has the entry, computed past the cap.
fn dense_correction(c: &AdamConfig, step: u64, table: &[f64]) -> f64 {
    table.get(step as usize - 1).copied().unwrap_or_else(|| c.bias_correction(step))
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn update<T: Real>(p: &mut T, m: &mut T, v: &mut T, g: T, b1: T, b2: T, lr: T, eps: T) {
    *m = b1 * *m + (T::ONE - b1) * g;
    *v = b2 * *v + (T::ONE - b2) * g * g;
    *p -= lr * *m / (v.sqrt() + eps);
}

/// One table's moments and per-row step counts.
struct TableState<'a, T> {
    m: &'a mut [T],
    v: &'a mut [T],
    row_steps: &'a mut [u16],
}

/// The most updates a table row counts ([`Adam`]'s row step counts are
/// 16-bit and stop here).
pub const STEP_CAP: u16 = u16::MAX;

/// The lazy update of the touched rows of one table; row `r`'s `k`-th
/// update has the bias-corrected rate `lr · correction[k - 1]`. Levels own
/// disjoint rows, so they update in parallel (every value's update is its
/// own: the bits do not depend on the threads). A level most of whose rows
/// were touched is swept in row order (the AVX2 kernel where it applies).
#[allow(clippy::too_many_arguments)]
fn update_table<T: Real>(
    grid: &GridLayout,
    table: &mut [T],
    grad: &[T],
    touched: &[Touched],
    state: TableState<T>,
    b1: T,
    b2: T,
    eps: T,
    lr: f64,
    correction: &[f64],
) {
    let f = grid.config.features;
    // One task per level: its slices of the table, moments, steps and gradient.
    let mut tasks = Vec::with_capacity(grid.levels.len());
    let (mut table, mut m, mut v, mut steps, mut grad) = (table, state.m, state.v, state.row_steps, grad);
    for (level, touched) in grid.levels.iter().zip(touched) {
        let (t, t_rest) = std::mem::take(&mut table).split_at_mut(level.rows * f);
        let (mm, m_rest) = std::mem::take(&mut m).split_at_mut(level.rows * f);
        let (vv, v_rest) = std::mem::take(&mut v).split_at_mut(level.rows * f);
        let (st, st_rest) = std::mem::take(&mut steps).split_at_mut(level.rows);
        let (g, g_rest) = grad.split_at(level.rows * f);
        tasks.push((t, mm, vv, st, g, touched));
        (table, m, v, steps, grad) = (t_rest, m_rest, v_rest, st_rest, g_rest);
    }
    tasks.into_par_iter().for_each(|(table, m, v, steps, grad, touched)| {
        let row_update = |row: usize, table: &mut [T], m: &mut [T], v: &mut [T], steps: &mut [u16]| {
            steps[row] = steps[row].saturating_add(1);
            let lr_row = T::from_f64(lr * correction[steps[row] as usize - 1]);
            for j in row * f..(row + 1) * f {
                update(&mut table[j], &mut m[j], &mut v[j], grad[j], b1, b2, lr_row, eps);
            }
        };
        #[cfg(target_arch = "x86_64")]
        if let (true, true, Some(p), Some(mf), Some(vf), Some(g)) = (
            f == 2 && touched.is_dense(),
            has_avx2_fma(),
            as_f32_mut(table),
            as_f32_mut(m),
            as_f32_mut(v),
            as_f32(grad),
        ) {
            let c = crate::adam_avx2::Constants {
                lr,
                correction,
                b1: b1.to_f64() as f32,
                b2: b2.to_f64() as f32,
                eps: eps.to_f64() as f32,
            };
            let level = crate::adam_avx2::Level { table: p, m: mf, v: vf, steps, grad: g, marks: touched.marks() };
            // SAFETY: the CPU has AVX2 (checked above); row steps never
            // exceed the global step or the cap, for which `correction` has
            // entries.
            unsafe {
                crate::adam_avx2::update_level_f2(level, &c, |row, l| {
                    l.steps[row] = l.steps[row].saturating_add(1);
                    let lr_row = (lr * correction[l.steps[row] as usize - 1]) as f32;
                    for j in 2 * row..2 * row + 2 {
                        update(&mut l.table[j], &mut l.m[j], &mut l.v[j], l.grad[j], c.b1, c.b2, lr_row, c.eps);
                    }
                })
            };
            return;
        }
        touched.for_each_row(|row| row_update(row, table, m, v, steps));
    });
}

/// The dense update of an MLP.
#[allow(clippy::too_many_arguments)]
fn update_dense<T: Real>(params: &mut [T], m: &mut [T], v: &mut [T], grad: &[T], b1: T, b2: T, lr: T, eps: T) {
    for (((p, m), v), &g) in params.iter_mut().zip(m).zip(v).zip(grad) {
        update(p, m, v, g, b1, b2, lr, eps);
    }
}

impl<T: Real> Adam<T> {
    pub fn new(config: AdamConfig, field: &Field<T>) -> Adam<T> {
        let nt = field.table.len();
        let nd = field.density.params.len();
        let nc = field.color.params.len();
        let (npt, npr, npm) =
            field.proposal.as_ref().map_or((0, 0, 0), |p| (p.table.len(), p.grid.total_rows, p.mlp.params.len()));
        Adam {
            config,
            step: 0,
            table_m: vec![T::ZERO; nt],
            table_v: vec![T::ZERO; nt],
            row_steps: vec![0; field.grid.total_rows],
            density_m: vec![T::ZERO; nd],
            density_v: vec![T::ZERO; nd],
            color_m: vec![T::ZERO; nc],
            color_v: vec![T::ZERO; nc],
            proposal_table_m: vec![T::ZERO; npt],
            proposal_table_v: vec![T::ZERO; npt],
            proposal_row_steps: vec![0; npr],
            proposal_mlp_m: vec![T::ZERO; npm],
            proposal_mlp_v: vec![T::ZERO; npm],
            correction: Vec::new(),
            changed: ChangedRows { table: RowSet::new(field.grid.total_rows), proposal: RowSet::new(npr) },
            changed_since: 0,
            changed_steps: 0,
        }
    }

    /// Whether this optimiser's state has `field`'s shape (a backend
    /// refuses to load one that does not).
    pub fn fits(&self, field: &Field<T>) -> bool {
        let (npt, npr, npm) =
            field.proposal.as_ref().map_or((0, 0, 0), |p| (p.table.len(), p.grid.total_rows, p.mlp.params.len()));
        self.table_m.len() == field.table.len()
            && self.row_steps.len() == field.grid.total_rows
            && self.density_m.len() == field.density.params.len()
            && self.color_m.len() == field.color.params.len()
            && self.proposal_table_m.len() == npt
            && self.proposal_row_steps.len() == npr
            && self.proposal_mlp_m.len() == npm
    }

    /// The moments and row step counts, group by group.
    pub fn state(&self) -> AdamState<&[T], &[u16]> {
        AdamState {
            table_m: &self.table_m,
            table_v: &self.table_v,
            row_steps: &self.row_steps,
            density_m: &self.density_m,
            density_v: &self.density_v,
            color_m: &self.color_m,
            color_v: &self.color_v,
            proposal_table_m: &self.proposal_table_m,
            proposal_table_v: &self.proposal_table_v,
            proposal_row_steps: &self.proposal_row_steps,
            proposal_mlp_m: &self.proposal_mlp_m,
            proposal_mlp_v: &self.proposal_mlp_v,
        }
    }

    /// The moments and row step counts to overwrite (a device backend
    /// handing its optimiser back; set [`Adam::step`] with them).
    pub fn state_mut(&mut self) -> AdamState<&mut [T], &mut [u16]> {
        AdamState {
            table_m: &mut self.table_m,
            table_v: &mut self.table_v,
            row_steps: &mut self.row_steps,
            density_m: &mut self.density_m,
            density_v: &mut self.density_v,
            color_m: &mut self.color_m,
            color_v: &mut self.color_v,
            proposal_table_m: &mut self.proposal_table_m,
            proposal_table_v: &mut self.proposal_table_v,
            proposal_row_steps: &mut self.proposal_row_steps,
            proposal_mlp_m: &mut self.proposal_mlp_m,
            proposal_mlp_v: &mut self.proposal_mlp_v,
        }
    }

    /// The table rows updated since the last [`Adam::forget_changed_rows`]
    /// (or since creation), when every step since went through
    /// [`Adam::step`]; `None` when a backend stepped the optimiser itself.
    pub fn changed_rows(&self) -> Option<&ChangedRows> {
        (self.changed_since + self.changed_steps == self.step).then_some(&self.changed)
    }

    /// Starts a new span for [`Adam::changed_rows`].
    pub fn forget_changed_rows(&mut self) {
        self.changed.table.clear();
        self.changed.proposal.clear();
        self.changed_since = self.step;
        self.changed_steps = 0;
    }

    /// Updates count of table row `row` (global row index).
    pub fn row_steps(&self, row: usize) -> u16 {
        self.row_steps.get(row).copied().unwrap_or(0)
    }

    /// Updates count of the proposal table's row `row`.
    pub fn proposal_row_steps(&self, row: usize) -> u16 {
        self.proposal_row_steps.get(row).copied().unwrap_or(0)
    }

    /// One iteration: applies `grads` to `field`, then clears `grads`.
    pub fn step(&mut self, field: &mut Field<T>, grads: &mut FieldGrads<T>) {
        let c = &self.config;
        let lr = c.lr_at(self.step);
        self.step += 1;
        let (b1, b2, eps) = (T::from_f64(c.beta1), T::from_f64(c.beta2), T::from_f64(c.eps));
        // Row step counts never exceed the global one or the cap.
        while (self.correction.len() as u64) < self.step.min(u64::from(STEP_CAP)) {
            let k = self.correction.len() as u64 + 1;
            self.correction.push(c.bias_correction(k));
        }
        self.changed.mark(
            &field.grid,
            &grads.touched,
            field.proposal.as_ref().map(|p| (&p.grid, &grads.proposal_touched[..])),
        );
        self.changed_steps += 1;
        let correction = &self.correction;
        let state = TableState { m: &mut self.table_m, v: &mut self.table_v, row_steps: &mut self.row_steps };
        update_table(&field.grid, &mut field.table, &grads.table, &grads.touched, state, b1, b2, eps, lr, correction);
        let lr_dense = T::from_f64(lr * dense_correction(c, self.step, correction));
        update_dense(
            &mut field.density.params,
            &mut self.density_m,
            &mut self.density_v,
            &grads.density,
            b1,
            b2,
            lr_dense,
            eps,
        );
        update_dense(
            &mut field.color.params,
            &mut self.color_m,
            &mut self.color_v,
            &grads.color,
            b1,
            b2,
            lr_dense,
            eps,
        );
        if let Some(p) = &mut field.proposal {
            let state = TableState {
                m: &mut self.proposal_table_m,
                v: &mut self.proposal_table_v,
                row_steps: &mut self.proposal_row_steps,
            };
            update_table(
                &p.grid,
                &mut p.table,
                &grads.proposal_table,
                &grads.proposal_touched,
                state,
                b1,
                b2,
                eps,
                lr,
                correction,
            );
            update_dense(
                &mut p.mlp.params,
                &mut self.proposal_mlp_m,
                &mut self.proposal_mlp_v,
                &grads.proposal_mlp,
                b1,
                b2,
                lr_dense,
                eps,
            );
        }
        grads.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoding::GridConfig;
    use crate::field::FieldConfig;

    fn field() -> Field<f64> {
        let cfg = FieldConfig {
            grid: GridConfig { levels: 2, features: 2, log2_table: 6, base_resolution: 2, top_resolution: 6 },
            density_width: 8,
            density_layers: 1,
            geo_features: 3,
            color_width: 8,
            color_layers: 1,
            proposal: None,
        };
        Field::new(cfg, 1).unwrap()
    }

    /// Reference Adam (tiny-cuda-nn's form) on one scalar.
    fn reference(p0: f64, grads: &[f64], c: &AdamConfig, lrs: &[f64]) -> f64 {
        let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
        for (k, (&g, &lr)) in grads.iter().zip(lrs).enumerate() {
            let k = (k + 1) as i32;
            m = c.beta1 * m + (1.0 - c.beta1) * g;
            v = c.beta2 * v + (1.0 - c.beta2) * g * g;
            p -= lr * (1.0 - c.beta2.powi(k)).sqrt() / (1.0 - c.beta1.powi(k)) * m / (v.sqrt() + c.eps);
        }
        p
    }

    #[test]
    fn learning_rate_decays_exponentially() {
        let c = AdamConfig { decay_steps: 100, ..AdamConfig::default() };
        assert!((c.lr_at(0) - 1e-2).abs() < 1e-15);
        assert!((c.lr_at(50) - 1e-3).abs() < 1e-12);
        assert!((c.lr_at(100) - 1e-4).abs() < 1e-15 && (c.lr_at(1000) - 1e-4).abs() < 1e-15);
        assert_eq!(AdamConfig { decay_steps: 0, ..c }.lr_at(77), 1e-2);
    }

    /// Dense parameters follow the reference every step; a table row is
    /// updated only on the steps it was touched, with its own step count
    /// for the bias correction, and untouched rows do not move.
    #[test]
    fn dense_and_lazy_sparse_updates() {
        let mut f = field();
        let c = AdamConfig { decay_steps: 10, ..AdamConfig::default() };
        let mut adam = Adam::new(c.clone(), &f);
        let mut grads = FieldGrads::new(&f);
        let fd = f.grid.config.features;
        let row_a = 5usize; // level 0, touched on steps 0, 1, 3
        let row_b = f.grid.levels[1].offset + 2; // level 1, touched on step 2
        let p0 = f.clone();
        let ga = [0.3, -0.1, 0.7]; // row a's gradients on steps 0, 1, 3
        let gb = 0.05;
        let gd = [0.2, 0.4, -0.3, 0.1];
        for step in 0..4 {
            if step != 2 {
                grads.touched[0].touch(row_a as u32);
                grads.table[row_a * fd] = ga[if step == 3 { 2 } else { step }];
            } else {
                grads.touched[1].touch(2);
                grads.table[row_b * fd + 1] = gb;
            }
            grads.density[3] = gd[step];
            adam.step(&mut f, &mut grads);
            assert_eq!(grads.touched_rows(), 0);
            assert!(grads.table.iter().all(|&v| v == 0.0));
        }
        assert_eq!(adam.step, 4);
        // The changed rows are exactly the touched ones, until forgotten.
        let changed = adam.changed_rows().unwrap();
        assert_eq!((changed.count(), changed.table.contains(row_a), changed.table.contains(row_b)), (2, true, true));
        let mut later = adam.clone();
        later.forget_changed_rows();
        assert_eq!(later.changed_rows().unwrap().count(), 0);
        // A backend that steps the optimiser itself leaves the rows unknown.
        later.step += 1;
        assert!(later.changed_rows().is_none());
        assert_eq!(adam.row_steps(row_a), 3);
        assert_eq!(adam.row_steps(row_b), 1);
        assert_eq!(adam.row_steps(0), 0);
        let lrs: Vec<f64> = (0..4).map(|k| c.lr_at(k)).collect();
        // Row a: updates at global steps 0, 1, 3 with its local steps 1, 2, 3.
        let want_a = reference(p0.table[row_a * fd], &ga, &c, &[lrs[0], lrs[1], lrs[3]]);
        assert!((f.table[row_a * fd] - want_a).abs() < 1e-15, "{} {want_a}", f.table[row_a * fd]);
        // The other value of row a got gradient 0 three times: moments stay 0, no move.
        assert_eq!(f.table[row_a * fd + 1], p0.table[row_a * fd + 1]);
        let want_b = reference(p0.table[row_b * fd + 1], &[gb], &c, &[lrs[2]]);
        assert!((f.table[row_b * fd + 1] - want_b).abs() < 1e-15);
        // Untouched rows unchanged.
        for r in 0..f.grid.total_rows {
            if r != row_a && r != row_b {
                assert_eq!(f.table[r * fd..(r + 1) * fd], p0.table[r * fd..(r + 1) * fd]);
            }
        }
        let want_d = reference(p0.density.params[3], &gd, &c, &lrs);
        assert!((f.density.params[3] - want_d).abs() < 1e-15);
        // Dense parameters with zero gradient still step (their moments are 0: no move).
        assert_eq!(f.color.params, p0.color.params);
    }

    /// The proposal network's table rows are updated lazily (own step
    /// counts), its MLP densely, as the field's.
    #[test]
    fn proposal_parameters_are_updated() {
        let mut cfg = field().config;
        cfg.proposal = Some(crate::proposal::ProposalConfig {
            grid: GridConfig { levels: 2, features: 2, log2_table: 6, base_resolution: 2, top_resolution: 5 },
            width: 8,
            layers: 1,
        });
        let mut f: Field<f64> = Field::new(cfg, 2).unwrap();
        let c = AdamConfig { decay_steps: 0, ..AdamConfig::default() };
        let mut adam = Adam::new(c.clone(), &f);
        let mut grads = FieldGrads::new(&f);
        let p0 = f.clone();
        let row = 3usize;
        let g = [0.2, -0.4];
        for (step, &gv) in g.iter().enumerate() {
            grads.proposal_touched[0].touch(row as u32);
            grads.proposal_table[row * 2 + 1] = gv;
            grads.proposal_mlp[4] = if step == 0 { 0.5 } else { 0.0 };
            adam.step(&mut f, &mut grads);
            assert!(grads.proposal_table.iter().chain(&grads.proposal_mlp).all(|&v| v == 0.0));
            assert!(grads.proposal_touched.iter().all(|t| t.count() == 0));
        }
        let (p, q) = (f.proposal.as_ref().unwrap(), p0.proposal.as_ref().unwrap());
        assert_eq!(adam.proposal_row_steps(row), 2);
        assert_eq!(adam.proposal_row_steps(row + 1), 0);
        let want = reference(q.table[row * 2 + 1], &g, &c, &[c.lr, c.lr]);
        assert!((p.table[row * 2 + 1] - want).abs() < 1e-15);
        for (i, (a, b)) in p.table.iter().zip(&q.table).enumerate() {
            if i != row * 2 + 1 {
                assert_eq!(a, b);
            }
        }
        let want = reference(q.mlp.params[4], &[0.5, 0.0], &c, &[c.lr, c.lr]);
        assert!((p.mlp.params[4] - want).abs() < 1e-15 && p.mlp.params[4] != q.mlp.params[4]);
        assert_eq!(f.table, p0.table);
    }

    /// Row counts stop at the cap without changing a rate: the correction
    /// is exactly 1.0 there and beyond for β2 up to 0.9994 (the doc's
    /// claim), and not at 0.9995.
    #[test]
    fn the_step_cap_changes_no_rate_up_to_beta2_0_9994() {
        let correction = |c: &AdamConfig, k: u64| c.bias_correction(k);
        for beta2 in [0.99, 0.999, 0.9994] {
            let c = AdamConfig { beta2, ..AdamConfig::default() };
            for k in [u64::from(STEP_CAP), u64::from(STEP_CAP) + 1, 1 << 20, 1 << 40] {
                assert_eq!(correction(&c, k), 1.0, "beta2 {beta2}, update {k}");
            }
        }
        let c = AdamConfig { beta2: 0.9995, ..AdamConfig::default() };
        assert!(correction(&c, u64::from(STEP_CAP)) < 1.0);
    }

    /// The AVX2 sweep gives the portable update's bits, row steps included,
    /// on a level with touched and untouched rows and a ragged tail.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_table_update_gives_the_portable_bits() {
        if !has_avx2_fma() {
            return;
        }
        let rows = 1003;
        let val =
            |i: usize, k: u64| (newton_rng::splitmix64(i as u64 * 31 + k) >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
        let c = AdamConfig::default();
        let correction: Vec<f64> = (1..=u64::from(STEP_CAP)).map(|k| c.bias_correction(k)).collect();
        let (b1, b2, eps) = (c.beta1 as f32, c.beta2 as f32, c.eps as f32);
        let mut a = [(0..2 * rows).map(|i| val(i, 1)).collect::<Vec<f32>>(), vec![0.0; 2 * rows], vec![0.0; 2 * rows]];
        let mut b = a.clone();
        // Some rows start just below the cap, to be held there.
        let start = |r: usize| if r.is_multiple_of(7) { STEP_CAP - 3 } else { 0 };
        let (mut sa, mut sb): (Vec<u16>, Vec<u16>) = ((0..rows).map(start).collect(), (0..rows).map(start).collect());
        for step in 0..8u64 {
            let grad: Vec<f32> = (0..2 * rows).map(|i| val(i, 100 + step)).collect();
            let marks: Vec<bool> =
                (0..rows).map(|r| !newton_rng::splitmix64(r as u64 ^ (step << 32)).is_multiple_of(10)).collect();
            for r in (0..rows).filter(|&r| marks[r]) {
                sa[r] = sa[r].saturating_add(1);
                let lr = (c.lr * correction[sa[r] as usize - 1]) as f32;
                for j in 2 * r..2 * r + 2 {
                    let [p, m, v] = &mut a;
                    update(&mut p[j], &mut m[j], &mut v[j], grad[j], b1, b2, lr, eps);
                }
            }
            let [p, m, v] = &mut b;
            let level = crate::adam_avx2::Level { table: p, m, v, steps: &mut sb, grad: &grad, marks: &marks };
            let k = crate::adam_avx2::Constants { lr: c.lr, correction: &correction, b1, b2, eps };
            // SAFETY: AVX2 checked above; there is a correction for every count.
            unsafe {
                crate::adam_avx2::update_level_f2(level, &k, |r, l| {
                    l.steps[r] = l.steps[r].saturating_add(1);
                    let lr = (c.lr * correction[l.steps[r] as usize - 1]) as f32;
                    for j in 2 * r..2 * r + 2 {
                        update(&mut l.table[j], &mut l.m[j], &mut l.v[j], l.grad[j], b1, b2, lr, eps);
                    }
                })
            };
        }
        assert_eq!(sa, sb);
        assert_eq!(sa[0], STEP_CAP, "a row at the cap stays there");
        for (x, y) in a.iter().zip(&b) {
            assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()));
        }
        assert_ne!(a[0], (0..2 * rows).map(|i| val(i, 1)).collect::<Vec<f32>>(), "the parameters moved");
    }
}
