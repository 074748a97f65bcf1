//! The proposal network (mip-NeRF 360, nerfacto's proposal sampler): a
//! small density-only hash grid over the same spherical coordinates as the
//! field, that tells each ray where to put the field's samples.
//!
//! Per ray: `proposal_samples` bins spaced evenly in disparity (jittered
//! while training) → proposal densities → volume-rendering weights →
//! the field's `samples` bins drawn from those weights by inverse CDF
//! ([`crate::sampler::pdf_edges`]) → the field renders at them. The new
//! bins are constants (no gradient flows through sample positions). The
//! proposal learns only from the proposal loss
//! ([`crate::loss::interlevel`]): its weights must bound the field's
//! (held constant) on every field bin.
//!
//! Network: encoding (`L · F`) → ReLU hidden layers of `width` → 1, with
//! the field's density activation `σ = exp(min(h - 1, 15))`
//! (nerfstudio's `HashMLPDensityField`, with the same shift as the field).

use serde::{Deserialize, Serialize};

use crate::encoding::{GridConfig, GridLayout};
use crate::field::{density_from_raw, TABLE_INIT};
use crate::mlp::{Activation, Mlp, MlpActs, MlpLayout};
use crate::real::Real;
use crate::FieldError;
use newton_rng::{uniform, Purpose};

/// Counter-RNG tags of the proposal's initialisation (the field uses 0-2).
const TABLE_TAG: u64 = 5;
const MLP_TAG: u64 = 6;

/// Sizes of the proposal network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProposalConfig {
    pub grid: GridConfig,
    /// Hidden width (nerfacto: 16).
    pub width: usize,
    /// Hidden layers (nerfacto: 1).
    pub layers: usize,
}

impl Default for ProposalConfig {
    /// nerfacto's first proposal network with a smaller table: 5 levels of
    /// 2 features, 2^14 rows, resolution 16 to 128, width 16.
    fn default() -> Self {
        ProposalConfig {
            grid: GridConfig { levels: 5, features: 2, log2_table: 14, base_resolution: 16, top_resolution: 128 },
            width: 16,
            layers: 1,
        }
    }
}

impl ProposalConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        self.grid.validate().map_err(|e| FieldError::InvalidConfig(format!("proposal {e}")))?;
        if self.width == 0 || self.width > 1024 {
            return Err(FieldError::InvalidConfig(format!("proposal: width must be in 1..=1024, got {}", self.width)));
        }
        if self.layers > 8 {
            return Err(FieldError::InvalidConfig("proposal: at most 8 hidden layers".into()));
        }
        Ok(())
    }

    pub fn layout(&self) -> MlpLayout {
        MlpLayout::new(self.grid.levels * self.grid.features, self.width, self.layers, 1, Activation::None)
    }
}

/// The proposal network's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Proposal<T> {
    pub config: ProposalConfig,
    pub grid: GridLayout,
    /// Hash table, `grid.total_rows` rows of `F` values.
    pub table: Vec<T>,
    pub mlp: Mlp<T>,
}

/// What the proposal's forward keeps for its backward.
#[derive(Debug, Default)]
pub(crate) struct ProposalActs<T> {
    pub enc: Vec<T>,
    pub acts: MlpActs<T>,
    pub d_raw: Vec<T>,
}

impl<T: Real> Proposal<T> {
    /// A fresh network: table `U(±1e-4)`, Xavier-uniform weights, zero
    /// biases, from the counter RNG keyed by `seed`.
    pub fn new(config: ProposalConfig, seed: u64) -> Result<Proposal<T>, FieldError> {
        config.validate()?;
        let grid = GridLayout::new(&config.grid)?;
        let table = (0..grid.param_count())
            .map(|i| T::from_f64((uniform(seed, Purpose::Init, [TABLE_TAG, i as u64, 0]) * 2.0 - 1.0) * TABLE_INIT))
            .collect();
        let mlp = Mlp::init(config.layout(), seed, MLP_TAG);
        Ok(Proposal { config, grid, table, mlp })
    }

    pub fn cast<U: Real>(&self) -> Proposal<U> {
        Proposal {
            config: self.config.clone(),
            grid: self.grid.clone(),
            table: self.table.iter().map(|&v| U::from_f64(v.to_f64())).collect(),
            mlp: self.mlp.cast(),
        }
    }

    pub fn param_count(&self) -> usize {
        self.table.len() + self.mlp.params.len()
    }

    /// Densities at spherical coordinates `coords`, appended to `sigma`
    /// (cleared first); `work` keeps what the backward needs.
    pub(crate) fn forward(&self, coords: &[[T; 3]], work: &mut ProposalActs<T>, sigma: &mut Vec<T>) {
        let s = coords.len();
        work.enc.resize(s * self.grid.output_dim(), T::ZERO);
        self.grid.encode_batch(&self.table, coords, &mut work.enc);
        self.mlp.forward(&work.enc, s, &mut work.acts);
        sigma.clear();
        sigma.extend(work.acts.output().iter().map(|&h| density_from_raw(h)));
    }

    /// Backward of [`Proposal::forward`] (the last one on `work`): from
    /// `∂L/∂σ`, adds the MLP gradient to `d_mlp` and writes `∂L/∂encoding`
    /// to `d_enc` (`s · L · F`).
    pub(crate) fn backward(
        &self,
        work: &mut ProposalActs<T>,
        sigma: &[T],
        d_sigma: &[T],
        d_enc: &mut [T],
        d_mlp: &mut [T],
    ) {
        let s = sigma.len();
        work.d_raw.clear();
        // dσ/dh = exp(min(h - 1, 15)) = σ (trunc_exp's backward).
        work.d_raw.extend(d_sigma.iter().zip(sigma).map(|(&d, &v)| d * v));
        let ProposalActs { enc, acts, d_raw } = work;
        self.mlp.backward(enc, s, acts, d_raw, Some(d_enc), d_mlp);
    }
}
