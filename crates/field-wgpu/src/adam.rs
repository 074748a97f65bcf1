//! Adam on the GPU (`adam.wgsl`), with `crates/field/src/adam.rs`'s semantics:
//! the learning-rate schedule (`AdamConfig::lr_at`), bias correction, MLP
//! weights updated densely with the global step count, hash-table rows
//! updated lazily (only rows the backward touched; each row keeps its own
//! step count for the bias correction, untouched rows neither move nor
//! decay). Each update clears the gradient it consumed and the touched
//! flags, as the CPU's `Adam::step` clears `FieldGrads`.
//!
//! The bias corrections `sqrt(1-β2^k)/(1-β1^k)` are computed on the host
//! in f64 (one new entry per step, appended to a device table). The dense
//! rate is rounded to f32 from f64 exactly as the CPU does; a row's rate is
//! `f32(lr) · f32(correction)` on the device, which can differ from the
//! CPU's `f32(lr · correction)` in the last bit.

use newton_field::AdamConfig;

use crate::context::{Gpu, Kernel, WG};
use crate::params::{count, Adam};
use crate::shaders::compose;
use crate::GpuError;

/// One parameter group's moments on the device.
pub struct Moments {
    pub m: wgpu::Buffer,
    pub v: wgpu::Buffer,
    pub len: usize,
}

impl Moments {
    pub fn new(gpu: &Gpu, len: usize) -> Moments {
        Moments { m: gpu.zeros("adam m", len), v: gpu.zeros("adam v", len), len }
    }
}

/// The optimiser: kernels, configuration, step count and the table of bias
/// corrections.
pub struct GpuAdam {
    pub config: AdamConfig,
    /// Iterations taken.
    pub step: u64,
    dense: Kernel,
    rows: Kernel,
    /// f64 corrections for k = 1..=step (host copy) and their f32 table.
    correction: Vec<f64>,
    table: wgpu::Buffer,
    table_len: usize,
}

/// The rates of one iteration.
#[derive(Debug, Clone, Copy)]
pub struct StepRates {
    /// `f32(lr_at(step) · correction(step))`, the dense rate.
    pub dense: f32,
    /// `f32(lr_at(step))`; rows multiply it by their own correction.
    pub base: f32,
}

impl GpuAdam {
    pub fn new(gpu: &Gpu, config: AdamConfig) -> Result<GpuAdam, GpuError> {
        Ok(GpuAdam {
            config,
            step: 0,
            dense: Kernel::new(gpu, "adam_dense", &compose("adam")?, "adam_dense", WG)?,
            rows: Kernel::new(gpu, "adam_rows", &compose("adam")?, "adam_rows", WG)?,
            correction: Vec::new(),
            table: gpu.zeros("adam corrections", 1024),
            table_len: 1024,
        })
    }

    /// Forgets the steps taken (the caller zeroes the moments and row step
    /// counts).
    pub fn reset(&mut self, config: AdamConfig) {
        self.config = config;
        self.step = 0;
        self.correction.clear();
    }

    /// Takes over an optimiser that has taken `step` steps with `config`
    /// (the caller writes its moments and row step counts).
    pub fn restore(&mut self, gpu: &Gpu, config: AdamConfig, step: u64) {
        let c = &config;
        self.correction = (1..=step).map(|k| c.bias_correction(k)).collect();
        self.config = config;
        self.step = step;
        if self.correction.len() > self.table_len {
            self.table_len = self.correction.len().next_power_of_two();
            self.table = gpu.zeros("adam corrections", self.table_len);
        }
        let all: Vec<f32> = self.correction.iter().map(|&v| v as f32).collect();
        gpu.write_f32(&self.table, 0, &all);
    }

    /// Changes the configuration, keeping the step count; new β's
    /// recompute the bias corrections of the steps so far.
    pub fn set_config(&mut self, gpu: &Gpu, config: AdamConfig) {
        let betas_changed = config.beta1 != self.config.beta1 || config.beta2 != self.config.beta2;
        self.config = config;
        if betas_changed && !self.correction.is_empty() {
            let c = &self.config;
            self.correction = (1..=self.correction.len()).map(|k| c.bias_correction(k as u64)).collect();
            let all: Vec<f32> = self.correction.iter().map(|&v| v as f32).collect();
            gpu.write_f32(&self.table, 0, &all);
        }
    }

    /// Starts an iteration: advances the step count and returns its rates
    /// (the schedule of `Adam::step`).
    pub fn begin_step(&mut self, gpu: &Gpu) -> StepRates {
        let c = &self.config;
        let lr = c.lr_at(self.step);
        self.step += 1;
        while (self.correction.len() as u64) < self.step {
            let k = self.correction.len() as u64 + 1;
            self.correction.push(c.bias_correction(k));
        }
        let n = self.correction.len();
        if n > self.table_len {
            // Grow by doubling; rewrite the whole table into the new buffer.
            self.table_len = (2 * self.table_len).max(n);
            self.table = gpu.zeros("adam corrections", self.table_len);
            let all: Vec<f32> = self.correction.iter().map(|&v| v as f32).collect();
            gpu.write_f32(&self.table, 0, &all);
        } else {
            gpu.write_f32(&self.table, n - 1, &[self.correction[n - 1] as f32]);
        }
        StepRates { dense: (lr * self.correction[n - 1]) as f32, base: lr as f32 }
    }

    fn params(&self, rows: usize, features: usize, lr: f32) -> Result<Adam, GpuError> {
        let c = &self.config;
        Ok(Adam {
            count: count(rows)?,
            features: count(features)?,
            beta1: c.beta1 as f32,
            beta2: c.beta2 as f32,
            eps: c.eps as f32,
            lr,
        })
    }

    /// The dense update of `moments.len` values of `params` from `grad`
    /// (cleared).
    pub fn record_dense(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        rates: StepRates,
        params: &wgpu::Buffer,
        moments: &Moments,
        grad: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        let p = self.params(moments.len, 1, rates.dense)?;
        self.dense.record(gpu, enc, &p, &[params, &moments.m, &moments.v, grad], moments.len as u64)
    }

    /// The lazy update of a table of `rows` rows of `features` values: rows
    /// with `touched[row] != 0` step (`row_steps[row] += 1`), then their
    /// flags and gradients are cleared.
    #[allow(clippy::too_many_arguments)]
    pub fn record_rows(
        &self,
        gpu: &Gpu,
        enc: &mut wgpu::CommandEncoder,
        rates: StepRates,
        rows: usize,
        features: usize,
        table: &wgpu::Buffer,
        moments: &Moments,
        grad: &wgpu::Buffer,
        touched: &wgpu::Buffer,
        row_steps: &wgpu::Buffer,
    ) -> Result<(), GpuError> {
        if moments.len != rows * features {
            return Err(GpuError::InvalidInput(format!("adam: {} moments for {rows} rows of {features}", moments.len)));
        }
        let p = self.params(rows, features, rates.base)?;
        self.rows.record(
            gpu,
            enc,
            &p,
            &[table, &moments.m, &moments.v, grad, touched, row_steps, &self.table],
            rows as u64,
        )
    }
}
