//! newton-trainer: the trainer stage of the NEWTON dataflow (DESIGN.md
//! section 5). It keeps one local field per model the allocator created,
//! the RGB-D data and current poses of every training keyframe, and after
//! each step of virtual time runs a fixed number of iterations on the
//! paper's schedule (`schedule.rs`). Models are trained in their anchors'
//! frames (`model.rs`), so `tracker/poses` only moves anchors and views.
//!
//! Outputs: `trainer/progress` (per step, one message per model trained,
//! with its iteration count and mean loss: replay reproduces a run from
//! these counts) and `trainer/snapshot` (the parameters of every model that
//! changed since its last snapshot, every `snapshot_every_keyframes`
//! keyframes and at the end): what the renderer renders from. A loop
//! closure brings none: it moves anchors, not fields, and the renderer
//! moves them too. An idle model is not published again (in a long run most
//! models are idle once the camera has moved on); consumers keep the last
//! snapshot of each model. A snapshot is a delta (the table rows the
//! optimiser updated since the model's previous snapshot, and the MLPs)
//! except the first, any after propagation, and one after every
//! `snapshot_max_deltas` deltas, which are full (the rows that left their
//! initial value): a consumer that saw every snapshot rebuilds the exact
//! parameters (`crates/field/src/snapshot.rs`).
//!
//! Workers (`workers = n`): the stage runs as n instances `trainer.1` ..
//! `trainer.n`, threads of one process or `newton stage trainer --worker
//! k/n` processes. Worker k owns the models with `id % n == k - 1`; every
//! worker reads every input and follows the same global schedule, training
//! only its own models, so the fields do not depend on n. A model started
//! by feature propagation from another worker's model gets the source's
//! parameters on `trainer.k/handoff` (consumed one step late, see
//! `newton_dataflow::merge`); to keep n = 1 equal to every n, such a model
//! always starts training one step after it was created.
//!
//! Lockstep mode trains a fixed number of iterations per step of virtual
//! time. Live mode trains as fast as it can, in empty steps of
//! `iterations_per_step` iterations whenever no input is waiting
//! ([`Consumer::works_while_idle`]), and only there
//! ([`TrainerStage::train_only_when_idle`]): a step with input (every
//! frame is one) only takes it in, so the trainer keeps up with a camera
//! however long an iteration takes, and trains in the gaps between frames.
//! Which steps had input is in the recorded watermarks, so replay takes the
//! same steps and trains exactly as often.
//!
//! Fields train on `backend = "cpu"` or `"wgpu"` (one device per stage, a
//! backend per model; `gpu_path = "fast"` takes the GPU's atomic path in
//! live mode). Between steps the stage answers queries on
//! `newton-query/<run>/trainer[.k]` with the current snapshot of every
//! model it trains (the renderer's `fresh` renders ask for them).

mod checkpoint;
mod model;
mod schedule;

use newton_viewstore::{Pixels, ViewStore};

use std::collections::{BTreeMap, BTreeSet};

use newton_dataflow::PendingFrames;
use newton_dataflow::{
    Answers, Ask, Consumer, DataflowError, Envelope, InvalidKey, Outbox, Ports, Result, Stage, StageRole, Stateful,
};
use newton_field::propagate;
use newton_field::{BackendFactory, BackendKind, Field, TrainConfig};
use newton_geom::{Camera, Pose};
use newton_msgs::topics::Typed;
use newton_msgs::{pb, topics, Topic};
use rayon::prelude::*;
use serde::Deserialize;

pub use model::Model;

/// Name of the stage, as in `[stages.trainer]` and in topic keys.
pub const NAME: &str = "trainer";
/// Ingested frames kept at most until the tracker says whether they are keyframes.
const PENDING_FRAMES: usize = 256;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainerKind {
    /// The paper's schedule on the CPU field.
    Standard,
}

/// How the GPU sums the hash-table gradient (`gpu_path`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GpuPath {
    #[default]
    Deterministic,
    Fast,
}

/// How snapshot values are stored (`snapshot_precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SnapshotPrecision {
    /// Lossless: the renderer renders the trainer's exact field.
    #[default]
    F32,
    /// Rounded to f16: about half the bytes, at a rendering cost.
    F16,
}

/// Field sizes (see `newton_field::TrainConfig`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    Small,
    Cpu,
    Paper,
}

impl Profile {
    pub fn train_config(self) -> TrainConfig {
        match self {
            Profile::Small => TrainConfig::small(),
            Profile::Cpu => TrainConfig::cpu(),
            Profile::Paper => TrainConfig::paper(),
        }
    }
}

/// `[stages.trainer]` of `pipeline.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerConfig {
    pub kind: TrainerKind,
    /// Worker instances (threads, or `--worker k/n` processes); 1: unsplit.
    #[serde(default = "default_workers")]
    pub workers: u16,
    /// Where the fields train: `cpu` (the reference) or `wgpu` (any GPU).
    #[serde(default)]
    pub backend: BackendKind,
    /// wgpu only: `deterministic` (sorted gradient sums, the same bits every
    /// run) or `fast` (atomic sums; live mode only, replay then retraces the
    /// steps but not the last bits).
    #[serde(default)]
    pub gpu_path: GpuPath,
    #[serde(default = "default_profile")]
    pub profile: Profile,
    /// Training iterations after each ingest step (each trains up to 3 models).
    #[serde(default = "default_iterations")]
    pub iterations_per_step: u32,
    /// Rays per model per iteration.
    #[serde(default = "default_rays")]
    pub rays_per_batch: usize,
    /// Samples per ray (the renderer uses the trainer's sampling).
    #[serde(default = "default_samples")]
    pub samples: usize,
    /// Proposal samples per ray (the proposal network's pass, which places
    /// the `samples`; ignored by profiles without one).
    #[serde(default = "default_proposal_samples")]
    pub proposal_samples: usize,
    /// Distance (m) of the first sample along a ray.
    #[serde(default = "default_near")]
    pub near: f64,
    /// Distance (m) of the last sample: a little past the farthest depth
    /// that matters (samples are spaced uniformly in disparity between).
    #[serde(default = "default_far")]
    pub far: f64,
    /// Publish every model's snapshot after this many keyframes.
    #[serde(default = "default_snapshot_every")]
    pub snapshot_every_keyframes: u64,
    /// A model's snapshot carries only the rows changed since its previous
    /// one, except after this many such deltas (then, and first, it is
    /// full); 0: every snapshot full.
    #[serde(default = "default_snapshot_max_deltas")]
    pub snapshot_max_deltas: u32,
    /// `f32` (lossless, the default) or `f16` (the published values rounded
    /// to half precision: about half the bytes; training stays f32).
    #[serde(default)]
    pub snapshot_precision: SnapshotPrecision,
    /// Seed of the fields' initialisation and the ray streams.
    #[serde(default)]
    pub seed: u64,
    /// Megabytes of training keyframes' pixels kept in memory; the others
    /// wait in a temporary file, read pixel by pixel when trained on
    /// (results do not depend on it; 0: every keyframe in the file).
    #[serde(default = "default_keyframe_cache_mb")]
    pub keyframe_cache_mb: f64,
    /// λ_depth of the depth loss (paper: 0.5; 0 = RGB only, its Table 3).
    #[serde(default = "default_depth_weight")]
    pub depth_weight: f64,
    /// λ_dist of the distortion loss (paper: 0.002).
    #[serde(default = "default_distortion_weight")]
    pub distortion_weight: f64,
    /// λ_prop of the proposal network's loss (paper: 1.0).
    #[serde(default = "default_proposal_weight")]
    pub proposal_weight: f64,
}

fn default_depth_weight() -> f64 {
    newton_field::LossConfig::default().depth_weight
}
fn default_distortion_weight() -> f64 {
    newton_field::LossConfig::default().distortion_weight
}
fn default_proposal_weight() -> f64 {
    newton_field::LossConfig::default().proposal_weight
}

fn default_workers() -> u16 {
    1
}
fn default_profile() -> Profile {
    Profile::Cpu
}
fn default_iterations() -> u32 {
    6
}
fn default_rays() -> usize {
    448
}
fn default_samples() -> usize {
    16
}
fn default_proposal_samples() -> usize {
    64
}
fn default_near() -> f64 {
    0.3
}
fn default_far() -> f64 {
    12.0
}
fn default_snapshot_every() -> u64 {
    50
}
fn default_snapshot_max_deltas() -> u32 {
    8
}
fn default_keyframe_cache_mb() -> f64 {
    1024.0
}

impl TrainerConfig {
    pub fn validate(&self) -> std::result::Result<(), InvalidKey> {
        let bad = |k: &str, why: &str| Err(InvalidKey::new(format!("stages.trainer.{k}"), why));
        if self.gpu_path == GpuPath::Fast && self.backend != BackendKind::Wgpu {
            return bad("gpu_path", "\"fast\" is a path of backend = \"wgpu\"");
        }
        if self.workers == 0 || self.workers > topics::MAX_INSTANCES {
            return bad("workers", &format!("must be in 1..={}", topics::MAX_INSTANCES));
        }
        if self.rays_per_batch == 0 || self.rays_per_batch > 1 << 20 {
            return bad("rays_per_batch", "must be in 1..=1048576");
        }
        if self.samples == 0 || self.samples > 1024 {
            return bad("samples", "must be in 1..=1024");
        }
        if self.proposal_samples == 0 || self.proposal_samples > 4096 {
            return bad("proposal_samples", "must be in 1..=4096");
        }
        if !(self.near.is_finite() && self.near > 0.0) {
            return bad("near", "must be a positive distance in metres");
        }
        if self.far.is_nan() || self.far <= self.near {
            return bad("far", "must be farther than near");
        }
        if !(self.keyframe_cache_mb.is_finite() && (0.0..=1e9).contains(&self.keyframe_cache_mb)) {
            return bad("keyframe_cache_mb", "must be megabytes from 0 (every keyframe in a temporary file) to 1e9");
        }
        if self.snapshot_every_keyframes == 0 {
            return bad("snapshot_every_keyframes", "must be at least 1");
        }
        if self.snapshot_max_deltas > 1000 {
            return bad(
                "snapshot_max_deltas",
                "must be in 0..=1000 (a reader rebuilds a model from its last full snapshot and the deltas after it)",
            );
        }
        for (key, w) in [
            ("depth_weight", self.depth_weight),
            ("distortion_weight", self.distortion_weight),
            ("proposal_weight", self.proposal_weight),
        ] {
            if !(w.is_finite() && (0.0..=1e3).contains(&w)) {
                return bad(key, "must be a loss weight in 0..=1000 (0 turns the loss off)");
            }
        }
        Ok(())
    }

    /// The field configuration this trainer trains with.
    pub fn train_config(&self) -> TrainConfig {
        let mut c = self.profile.train_config();
        c.rays_per_batch = self.rays_per_batch;
        c.pass.sampler.samples = self.samples;
        c.pass.sampler.proposal_samples = self.proposal_samples;
        c.pass.sampler.near = self.near;
        c.pass.sampler.far = self.far;
        c.seed = self.seed;
        c.pass.loss.depth_weight = self.depth_weight;
        c.pass.loss.distortion_weight = self.distortion_weight;
        c.pass.loss.proposal_weight = self.proposal_weight;
        c
    }
}

/// A training keyframe's camera and current pose; its pixels are in the
/// [`KeyframeBook`]'s store.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeView {
    pub frame_index: u64,
    pub camera: Camera,
    /// Current world_from_camera.
    pub pose: Pose,
}

/// Every keyframe's current pose, and the data of the training keyframes.
#[derive(Debug)]
pub struct KeyframeBook {
    poses: BTreeMap<u64, Pose>,
    /// Training keyframes' pixels within `keyframe_cache_mb`: the rest in
    /// a temporary file, read back ray by ray, so memory does not grow
    /// with the stream and results do not depend on the budget.
    views: ViewStore<KeyframeView>,
    /// Held-out keyframes: their data is never kept.
    test: BTreeSet<u64>,
}

impl KeyframeBook {
    /// A book keeping up to `cache_bytes` of keyframe pixels in memory.
    pub fn new(cache_bytes: usize) -> KeyframeBook {
        KeyframeBook { poses: BTreeMap::new(), views: ViewStore::new(cache_bytes), test: BTreeSet::new() }
    }

    pub fn pose(&self, keyframe: u64) -> Option<Pose> {
        self.poses.get(&keyframe).copied()
    }

    /// A training keyframe: camera and pose (its pixels through [`KeyframeBook::pixel`]).
    pub fn view(&self, keyframe: u64) -> Option<&KeyframeView> {
        self.views.meta(keyframe)
    }

    /// Pixel `p` of a training keyframe, from memory or the cache's file.
    pub fn pixel(&self, keyframe: u64, p: usize) -> std::io::Result<([u8; 3], f32)> {
        self.views.pixel(keyframe, p)
    }
}

/// A message's pose; strict decoding has checked it is there and valid.
fn pose_from_pb(p: Option<&pb::Pose>) -> Pose {
    p.and_then(pb::Pose::to_pose).unwrap_or_default()
}

/// Which snapshot round [`TrainerStage::emit_snapshots`] publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Round {
    /// On the snapshot cadence: the models go on training.
    Periodic,
    /// At the end of the run: each model is dropped once published.
    Final,
}

pub struct TrainerStage {
    cfg: TrainerConfig,
    /// 0 when unsplit, else this worker's number (1..=workers).
    instance: u16,
    /// `trainer` or `trainer.<instance>`.
    name: String,
    train: TrainConfig,
    backends: Box<dyn BackendFactory>,
    frames: PendingFrames,
    book: KeyframeBook,
    /// Every model of the map, whoever trains it (the schedule draws from
    /// all), with its anchor keyframe.
    all_models: BTreeMap<u64, u64>,
    /// The models this worker trains.
    models: BTreeMap<u64, Model>,
    /// Own models created by propagation this step: they train from the next.
    created: BTreeSet<u64>,
    /// Own models waiting for their propagation source's hand-off: (model, source).
    awaiting: BTreeMap<u64, u64>,
    /// Models of the latest training keyframe (primary first).
    latest: Vec<u64>,
    /// Global iterations so far (keys the schedule's draws).
    iteration: u64,
    keyframes: u64,
    snapshot_due: bool,
    /// A fingerprint of each model's last published snapshot.
    published: BTreeMap<u64, u64>,
    /// Input messages since the last step ended (0: an idle step).
    inputs_this_step: usize,
    /// Live mode: steps with input only take it in (see the crate docs).
    train_only_when_idle: bool,
}

impl TrainerStage {
    /// The unsplit trainer (`workers` must be 1), training on `backends`.
    pub fn new(cfg: &TrainerConfig, backends: Box<dyn BackendFactory>) -> Result<TrainerStage> {
        TrainerStage::worker(cfg, 0, backends)
    }

    /// Instance `instance` of the trainer: 0 when `cfg.workers` is 1, else
    /// worker 1..=workers. `backends` must be of `cfg.backend`'s kind.
    pub fn worker(cfg: &TrainerConfig, instance: u16, backends: Box<dyn BackendFactory>) -> Result<TrainerStage> {
        if !topics::instances(cfg.workers).contains(&instance) {
            return Err(DataflowError::Config(format!(
                "stages.trainer.workers = {}: there is no trainer worker {instance} (workers are {:?})",
                cfg.workers,
                topics::instances(cfg.workers)
            )));
        }
        let train = cfg.train_config();
        train.validate().map_err(|e| DataflowError::Config(format!("stages.trainer: {e}")))?;
        let name = topics::instance_name(NAME, instance);
        log::info!("{name}: training on {} ({:?} path)", backends.describe(), cfg.gpu_path);
        Ok(TrainerStage {
            cfg: cfg.clone(),
            instance,
            name,
            train,
            backends,
            frames: PendingFrames::new(PENDING_FRAMES),
            book: KeyframeBook::new((cfg.keyframe_cache_mb * 1e6) as usize),
            all_models: BTreeMap::new(),
            models: BTreeMap::new(),
            created: BTreeSet::new(),
            awaiting: BTreeMap::new(),
            latest: Vec::new(),
            iteration: 0,
            keyframes: 0,
            snapshot_due: false,
            published: BTreeMap::new(),
            inputs_this_step: 0,
            train_only_when_idle: false,
        })
    }

    /// Live mode: train only in steps without input (see the crate docs).
    pub fn train_only_when_idle(mut self, yes: bool) -> TrainerStage {
        self.train_only_when_idle = yes;
        self
    }

    /// The models this worker trains.
    pub fn models(&self) -> &BTreeMap<u64, Model> {
        &self.models
    }

    /// Whether model `id` is this worker's to train.
    pub fn owns(&self, id: u64) -> bool {
        self.instance == 0 || id % self.cfg.workers as u64 == (self.instance - 1) as u64
    }

    fn topic<M>(&self, output: Typed<M>) -> Typed<M> {
        output.of_instance(self.instance)
    }

    fn on_keyframe(&mut self, kf: pb::Keyframe) -> Result<()> {
        self.keyframes += 1;
        if self.keyframes.is_multiple_of(self.cfg.snapshot_every_keyframes) {
            self.snapshot_due = true;
        }
        self.book.poses.insert(kf.keyframe_id, pose_from_pb(kf.pose.as_ref()));
        match self.frames.claim(kf.frame_seq, kf.keyframe_id) {
            Some(frame) => self.attach_frame(kf.keyframe_id, &frame),
            None => Ok(()), // dropped (logged), or handed over when it comes
        }
    }

    /// Keeps keyframe `keyframe`'s image and depth to train on (test views excepted).
    fn attach_frame(&mut self, keyframe: u64, frame: &Envelope) -> Result<()> {
        if self.book.test.contains(&keyframe) {
            return Ok(());
        }
        let f = topics::INGEST_FRAMES.decode(frame.topic, &frame.payload)?;
        let view = KeyframeView {
            frame_index: f.frame_index,
            camera: f.camera.unwrap_or_default().to_camera(),
            pose: self.book.pose(keyframe).unwrap_or_default(),
        };
        let pixels = Pixels { depth: newton_msgs::codec::frame_depth(&f), rgb: f.rgb };
        self.book.views.insert(keyframe, view, pixels);
        // A new view is the one most likely trained on next: make room beside it now.
        self.book.views.make_resident(&[keyframe]).map_err(|e| self.cache_error(&e))
    }

    fn on_poses(&mut self, snap: pb::PoseSnapshot) {
        for kp in &snap.poses {
            let pose = pose_from_pb(kp.pose.as_ref());
            self.book.poses.insert(kp.keyframe_id, pose);
            if let Some(view) = self.book.views.meta_mut(kp.keyframe_id) {
                view.pose = pose;
            }
        }
    }

    fn on_model(&mut self, m: pb::ModelCreated, out: &mut Outbox) -> Result<()> {
        self.all_models.insert(m.model_id, m.anchor_keyframe_id);
        let source = (m.has_propagation_source && self.all_models.contains_key(&m.propagation_source))
            .then_some(m.propagation_source);
        if m.has_propagation_source && source.is_none() {
            log::warn!(
                "{}: model {} starts fresh: its source model {} is unknown",
                self.name,
                m.model_id,
                m.propagation_source
            );
        }
        let (mine, source_mine) = (self.owns(m.model_id), source.is_some_and(|s| self.owns(s)));
        if let (Some(src), true, false) = (source, source_mine, mine) {
            // The source's parameters as they are now, for the worker that owns the new model.
            if let Some(m) = self.models.get(&src) {
                let parameters = m.full_parameters().map_err(|e| self.model_error(src, &e))?;
                let snapshot = self.snapshot_of(m, parameters);
                out.emit(self.topic(topics::TRAINER_HANDOFF), |header| pb::TrainerSnapshot {
                    header: Some(header),
                    ..snapshot
                })?;
            }
        }
        if !mine {
            return Ok(());
        }
        let mut model = Model::new(m.model_id, m.anchor_keyframe_id, &self.train, self.cfg.seed, self.backends.make())
            .map_err(|e| DataflowError::stage(&self.name, format!("model {}: {e}", m.model_id)))?;
        log::info!("{}: model {} anchored at keyframe {}", self.name, m.model_id, m.anchor_keyframe_id);
        match source {
            Some(src) if source_mine => {
                let field = self.models.get(&src).map(|s| s.field().cloned()).transpose();
                if let Some(field) = field.map_err(|e| self.model_error(src, &e))? {
                    self.propagate_into(&mut model, src, &field)?;
                }
                self.created.insert(m.model_id);
            }
            Some(src) => {
                self.awaiting.insert(m.model_id, src);
            }
            None => {}
        }
        self.models.insert(m.model_id, model);
        Ok(())
    }

    /// Feature propagation: `model` starts from its covisible predecessor's
    /// coarse levels and MLPs, seen through both anchors.
    fn propagate_into(&self, model: &mut Model, src: u64, src_field: &Field<f32>) -> Result<()> {
        let src_anchor = self.all_models.get(&src).and_then(|&k| self.book.pose(k));
        match (src_anchor, self.book.pose(model.anchor_keyframe)) {
            (Some(src_pose), Some(dst_pose)) => {
                let id = model.id;
                let field = model.edit_parameters().map_err(|e| self.model_error(id, &e))?;
                propagate(src_field, &src_pose, field, &dst_pose)
                    .map_err(|e| DataflowError::stage(&self.name, format!("propagating model {src} into {id}: {e}")))?;
                Ok(())
            }
            _ => {
                log::warn!(
                    "{}: model {} starts fresh: the anchor of its source model {src} is unknown",
                    self.name,
                    model.id
                );
                Ok(())
            }
        }
    }

    /// Another worker's hand-off of a propagation source.
    fn on_handoff(&mut self, h: pb::TrainerSnapshot) -> Result<()> {
        let targets: Vec<u64> = self.awaiting.iter().filter(|(_, &src)| src == h.model_id).map(|(&m, _)| m).collect();
        if targets.is_empty() {
            return Ok(());
        }
        let field = Field::from_bytes(&h.parameters)
            .map_err(|e| DataflowError::stage(&self.name, format!("hand-off of model {}: {e}", h.model_id)))?;
        for id in targets {
            self.awaiting.remove(&id);
            if let Some(mut model) = self.models.remove(&id) {
                let r = self.propagate_into(&mut model, h.model_id, &field);
                self.models.insert(id, model);
                r?;
            }
        }
        Ok(())
    }

    fn on_assignment(&mut self, a: pb::Assignment) {
        if a.role == pb::ViewRole::Test as i32 {
            // Held out: never trained on, so its data is not kept.
            self.book.views.remove(a.keyframe_id);
            self.book.test.insert(a.keyframe_id);
            return;
        }
        let mut latest = vec![a.primary_model];
        latest.extend(&a.extra_models);
        for m in &latest {
            if let Some(model) = self.models.get_mut(m) {
                model.add_view(a.keyframe_id);
            }
        }
        self.latest = latest;
    }

    /// Whether this worker trains model `id` now.
    fn trainable(&self, id: u64) -> bool {
        self.models.get(&id).is_some_and(|m| m.views.iter().any(|&k| self.book.views.contains(k)))
            && !self.created.contains(&id)
            && !self.awaiting.contains_key(&id)
    }

    /// Runs this step's iterations; returns (iterations, loss sum) per model.
    /// `idle` (a live-mode step without input): iterations that would train
    /// none of this worker's models are passed over, so a worker does not
    /// spin through the others' share of the schedule.
    fn train(&mut self, idle: bool) -> Result<BTreeMap<u64, (u64, f64)>> {
        /// Draws passed over at most per iteration.
        const MAX_SKIPPED: u32 = 256;
        let mut trained: BTreeMap<u64, (u64, f64)> = BTreeMap::new();
        let all: Vec<u64> = self.all_models.keys().copied().collect();
        if all.is_empty() {
            return Ok(trained);
        }
        for _ in 0..self.cfg.iterations_per_step {
            let mut picked = schedule::models_to_train(&self.latest, &all, self.cfg.seed, self.iteration);
            for _ in 0..if idle { MAX_SKIPPED } else { 0 } {
                if picked.iter().any(|&id| self.trainable(id)) {
                    break;
                }
                self.iteration += 1;
                picked = schedule::models_to_train(&self.latest, &all, self.cfg.seed, self.iteration);
            }
            picked.retain(|&id| self.trainable(id));
            let needed: Vec<u64> = self
                .models
                .iter()
                .filter(|(id, _)| picked.contains(id))
                .flat_map(|(_, m)| m.views.iter().copied())
                .collect();
            self.book.views.make_resident(&needed).map_err(|e| self.cache_error(&e))?;
            // The picked models are independent: on the CPU they train at
            // once (each step is also split into chunks inside), which
            // keeps both cores busy through the serial parts of a step
            // (reductions, Adam). Every model's result is its own, so the
            // bits do not depend on this.
            let (book, train) = (&self.book, &self.train);
            let mut batch: Vec<&mut Model> =
                self.models.iter_mut().filter(|(id, _)| picked.contains(id)).map(|(_, m)| m).collect();
            let step = |m: &mut &mut Model| (m.id, m.iteration, m.step(book, train));
            let results: Vec<_> = if self.cfg.backend == BackendKind::Cpu {
                batch.par_iter_mut().map(step).collect()
            } else {
                batch.iter_mut().map(step).collect()
            };
            for (id, iteration, stats) in results {
                let stats = stats
                    .map_err(|e| DataflowError::stage(&self.name, format!("model {id}, iteration {iteration}: {e}")))?;
                if let Some(s) = stats {
                    let e = trained.entry(id).or_insert((0, 0.0));
                    e.0 += 1;
                    e.1 += s.total;
                }
            }
            self.iteration += 1;
        }
        Ok(trained)
    }

    fn cache_error(&self, e: &std::io::Error) -> DataflowError {
        DataflowError::stage(
            &self.name,
            format!(
                "keyframe cache: the temporary file of keyframes beyond stages.trainer.keyframe_cache_mb failed: {e}"
            ),
        )
    }

    /// An error of model `id`'s backend, as this stage's.
    fn model_error(&self, id: u64, e: &dyn std::fmt::Display) -> DataflowError {
        DataflowError::stage(&self.name, format!("model {id}: {e}"))
    }

    /// A model's snapshot message with `parameters` (no header).
    fn snapshot_of(&self, model: &Model, parameters: Vec<u8>) -> pb::TrainerSnapshot {
        let training_views = model
            .views
            .iter()
            .filter_map(|&k| self.book.pose(k).map(|p| (k, p)))
            .map(|(k, p)| pb::TrainingView {
                keyframe_id: k,
                x: p.translation.x,
                y: p.translation.y,
                z: p.translation.z,
            })
            .collect();
        let sampler = &self.train.pass.sampler;
        pb::TrainerSnapshot {
            header: None,
            model_id: model.id,
            iteration: model.iteration,
            parameters,
            occupancy: model.occupancy().to_bytes(),
            training_views,
            sampler: Some(pb::Sampler {
                near: sampler.near,
                far: sampler.far,
                samples: sampler.samples as u32,
                spacing: match sampler.spacing {
                    newton_field::Spacing::Disparity => pb::Spacing::Disparity,
                    newton_field::Spacing::Linear => pb::Spacing::Linear,
                } as i32,
                proposal_samples: sampler.proposal_samples as u32,
                histogram_padding: sampler.histogram_padding,
            }),
        }
    }

    /// Publishes the snapshots of the models that changed since their last
    /// published one: a model idle since (no training, no moved view) is
    /// left out, which also keeps the final round after a last step that
    /// already published from repeating it. `Round::Final` lets each model
    /// go once its last snapshot is encoded, so the final round never holds
    /// every model's optimiser and every encoded snapshot at once (the
    /// run's peak memory otherwise).
    fn emit_snapshots(&mut self, out: &mut Outbox, round: Round) -> Result<()> {
        let ids: Vec<u64> = self.models.keys().copied().collect();
        for id in ids {
            let Some(print) = self.models.get(&id).map(|m| self.fingerprint(m)) else { continue };
            if self.published.get(&id) == Some(&print) {
                if round == Round::Final {
                    self.models.remove(&id);
                }
                continue;
            }
            self.published.insert(id, print);
            let (max_deltas, f16) =
                (self.cfg.snapshot_max_deltas, self.cfg.snapshot_precision == SnapshotPrecision::F16);
            let Some(parameters) = self.models.get_mut(&id).map(|m| m.publish_parameters(max_deltas, f16)) else {
                continue;
            };
            let parameters = parameters.map_err(|e| self.model_error(id, &e))?;
            let Some(snapshot) = self.models.get(&id).map(|m| self.snapshot_of(m, parameters)) else { continue };
            if round == Round::Final {
                self.models.remove(&id);
            }
            out.emit(self.topic(topics::TRAINER_SNAPSHOT), |header| pb::TrainerSnapshot {
                header: Some(header),
                ..snapshot
            })?;
        }
        Ok(())
    }

    /// A 64-bit fingerprint of what a model's snapshot would say: equal
    /// prints, equal snapshots, within one run. The parameters change only
    /// by training (the iteration count) or by propagation (the edit
    /// count), so neither they nor an encoding of them are hashed.
    fn fingerprint(&self, model: &Model) -> u64 {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        (model.id, model.iteration, model.edits(), model.occupancy().to_bytes()).hash(&mut h);
        for &k in &model.views {
            let p = self.book.pose(k).map(|p| p.translation);
            (k, p.map(|t| (t.x.to_bits(), t.y.to_bits(), t.z.to_bits()))).hash(&mut h);
        }
        h.finish()
    }
}

/// Whether worker `k` is another worker of `workers` than `instance`: the
/// workers whose hand-offs `instance` reads.
fn is_peer(workers: u16, instance: u16, k: u16) -> bool {
    k != instance && k != 0 && k <= workers
}

/// What trainer worker `instance` (0: the unsplit trainer) of `workers`
/// consumes (the other workers' hand-offs among them) and publishes.
pub fn ports(workers: u16, instance: u16) -> Ports {
    let peers = topics::instances(workers).filter(|&k| is_peer(workers, instance, k));
    let inputs = [
        topics::INGEST_FRAMES.topic(),
        topics::TRACKER_KEYFRAME.topic(),
        topics::TRACKER_POSES.topic(),
        topics::ALLOCATOR_MODELS.topic(),
        topics::ALLOCATOR_ASSIGNMENT.topic(),
    ]
    .into_iter()
    .chain(peers.map(|k| topics::TRAINER_HANDOFF.of_instance(k).topic()))
    .collect();
    let mut outputs = vec![
        topics::TRAINER_SNAPSHOT.of_instance(instance).topic(),
        topics::TRAINER_PROGRESS.of_instance(instance).topic(),
    ];
    if instance != 0 {
        outputs.push(topics::TRAINER_HANDOFF.of_instance(instance).topic());
    }
    Ports { inputs, outputs }
}

impl Stage for TrainerStage {
    fn name(&self) -> &str {
        &self.name
    }

    fn inputs(&self) -> Vec<Topic> {
        ports(self.cfg.workers, self.instance).inputs
    }

    fn outputs(&self) -> Vec<Topic> {
        ports(self.cfg.workers, self.instance).outputs
    }

    fn role(&mut self) -> StageRole<'_> {
        StageRole::Consumer(self)
    }

    fn state(&mut self) -> Option<&mut dyn Stateful> {
        Some(self)
    }

    fn queries(&mut self) -> Option<&mut dyn Answers> {
        Some(self)
    }
}

impl Consumer for TrainerStage {
    fn on_message(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()> {
        if msg.topic.stage != NAME {
            self.inputs_this_step += 1; // not a peer's hand-off: every worker sees it
        }
        // A frame waits encoded until its keyframe claims it.
        if msg.topic == topics::INGEST_FRAMES {
            if let Some((keyframe, frame)) = self.frames.push(msg) {
                self.attach_frame(keyframe, &frame)?;
            }
            return Ok(());
        }
        if let Some(kf) = msg.read(topics::TRACKER_KEYFRAME)? {
            return self.on_keyframe(kf);
        }
        if let Some(snap) = msg.read(topics::TRACKER_POSES)? {
            self.on_poses(snap);
            return Ok(());
        }
        if let Some(m) = msg.read(topics::ALLOCATOR_MODELS)? {
            return self.on_model(m, out);
        }
        if let Some(a) = msg.read(topics::ALLOCATOR_ASSIGNMENT)? {
            self.on_assignment(a);
            return Ok(());
        }
        if is_peer(self.cfg.workers, self.instance, msg.topic.instance) {
            if let Some(handoff) = msg.read(topics::TRAINER_HANDOFF)? {
                return self.on_handoff(handoff);
            }
        }
        Err(msg.not_an_input(&self.name))
    }

    fn works_while_idle(&self) -> bool {
        self.cfg.iterations_per_step > 0 && self.models.keys().any(|&id| self.trainable(id))
    }

    fn end_step(&mut self, out: &mut Outbox) -> Result<()> {
        let idle = std::mem::take(&mut self.inputs_this_step) == 0;
        let trained = if idle || !self.train_only_when_idle { self.train(idle)? } else { BTreeMap::new() };
        self.created.clear();
        if std::mem::take(&mut self.snapshot_due) {
            self.emit_snapshots(out, Round::Periodic)?;
        }
        for (id, (n, loss_sum)) in trained {
            let iteration = self.models.get(&id).map_or(0, |m| m.iteration);
            out.emit(self.topic(topics::TRAINER_PROGRESS), |header| pb::TrainerProgress {
                header: Some(header),
                model_id: id,
                iteration,
                loss: loss_sum / n as f64,
            })?;
        }
        Ok(())
    }

    fn finish(&mut self, out: &mut Outbox) -> Result<()> {
        log::info!(
            "{}: {} models, {} iterations ({})",
            self.name,
            self.models.len(),
            self.iteration,
            self.models.values().map(|m| format!("{}: {}", m.id, m.iteration)).collect::<Vec<_>>().join(", ")
        );
        let cache = self.book.views.stats();
        log::info!(
            "{}: keyframe cache: at most {:.1} MB of pixels in memory, {} keyframes written out, {} read back",
            self.name,
            cache.peak_resident_bytes as f64 / 1e6,
            cache.written,
            cache.read_back
        );
        self.emit_snapshots(out, Round::Final)
    }
}

impl Stateful for TrainerStage {
    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<()> {
        self.save_state(into, None)
    }

    fn snapshot_with(&self, into: &mut dyn std::io::Write, blobs: &dyn newton_dataflow::Blobs) -> Result<()> {
        self.save_state(into, Some(blobs))
    }

    fn restore_from(&mut self, from: &mut dyn std::io::Read) -> Result<()> {
        self.restore_state(from, None)
    }

    fn restore_with(&mut self, from: &mut dyn std::io::Read, blobs: &dyn newton_dataflow::Blobs) -> Result<()> {
        self.restore_state(from, Some(blobs))
    }
}

impl Answers for TrainerStage {
    /// Snapshots on request (zenoh `get` on `newton-query/<run>/trainer`,
    /// or `.../trainer.k` for a worker, any payload): one
    /// `TrainerSnapshot` reply per model this worker trains, as it is now.
    fn answer(&mut self, _request: &[u8], _ask: &dyn Ask) -> Result<Vec<Vec<u8>>> {
        let header =
            pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, stage: self.name.clone(), ..Default::default() };
        self.models
            .values()
            .map(|m| {
                let s = self.snapshot_of(m, m.full_parameters().map_err(|e| self.model_error(m.id, &e))?);
                Ok(newton_msgs::encode(&pb::TrainerSnapshot { header: Some(header.clone()), ..s }))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu() -> Box<dyn BackendFactory> {
        Box::new(newton_field::CpuBackends::default())
    }

    const W: u32 = 16;
    const H: u32 = 12;

    fn header(seq: u64) -> Option<pb::Header> {
        Some(pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, seq, ..Default::default() })
    }

    fn env<M: prost::Message>(topic: Topic, seq: u64, stamp_ns: u64, msg: &M) -> Envelope {
        Envelope { topic, seq, stamp_ns, payload: newton_msgs::encode(msg).into() }
    }

    fn pose(x: f64) -> pb::Pose {
        pb::Pose { tx: x, qw: 1.0, ..Default::default() }
    }

    fn frame(i: u64) -> Envelope {
        let n = (W * H) as usize;
        let f = pb::RgbdFrame {
            header: header(i),
            frame_index: i,
            camera: Some(pb::Camera { width: W, height: H, fx: 12.0, fy: 12.0, cx: 8.0, cy: 6.0 }),
            rgb: (0..3 * n).map(|k| (k * 7 % 251) as u8).collect(),
            depth: newton_msgs::codec::depth_to_bytes(&vec![2.0; n]),
            ..Default::default()
        };
        env(topics::INGEST_FRAMES.topic(), i, i, &f)
    }

    fn keyframe(id: u64, x: f64) -> Envelope {
        env(
            topics::TRACKER_KEYFRAME.topic(),
            id,
            id,
            &pb::Keyframe {
                header: header(id),
                keyframe_id: id,
                frame_index: id,
                frame_seq: id,
                pose: Some(pose(x)),
                covisible: vec![],
            },
        )
    }

    fn assignment(seq: u64, kf: u64, role: pb::ViewRole) -> Envelope {
        env(
            topics::ALLOCATOR_ASSIGNMENT.topic(),
            seq,
            kf,
            &pb::Assignment {
                header: header(seq),
                keyframe_id: kf,
                primary_model: 0,
                extra_models: vec![],
                role: role as i32,
            },
        )
    }

    fn step(t: &mut TrainerStage, out: &mut Outbox, msgs: &[Envelope]) -> Vec<Envelope> {
        for m in msgs {
            out.consume(m);
            t.on_message(m, out).unwrap();
        }
        t.end_step(out).unwrap();
        out.take()
    }

    fn snapshots(outs: &[Envelope]) -> Vec<pb::TrainerSnapshot> {
        outs.iter()
            .filter(|e| e.topic == topics::TRAINER_SNAPSHOT)
            .map(|e| newton_msgs::decode(&e.topic.name(), &e.payload).unwrap())
            .collect()
    }

    #[test]
    fn trains_on_training_keyframes_and_a_loop_closure_moves_poses_not_fields() {
        let cfg: TrainerConfig = toml::from_str(
            "kind = \"standard\"\nprofile = \"small\"\niterations_per_step = 2\nrays_per_batch = 64\nsamples = 8\nsnapshot_every_keyframes = 100",
        )
        .unwrap();
        let mut t = TrainerStage::new(&cfg, cpu()).unwrap();
        let mut out = Outbox::new(NAME, t.outputs());
        let model = pb::ModelCreated {
            header: header(0),
            model_id: 0,
            anchor_keyframe_id: 0,
            anchor_pose: Some(pose(0.0)),
            ..Default::default()
        };
        let outs = step(
            &mut t,
            &mut out,
            &[
                frame(0),
                keyframe(0, 0.0),
                env(topics::ALLOCATOR_MODELS.topic(), 0, 0, &model),
                assignment(0, 0, pb::ViewRole::Train),
            ],
        );
        let progress: Vec<pb::TrainerProgress> = outs
            .iter()
            .filter(|e| e.topic == topics::TRAINER_PROGRESS)
            .map(|e| newton_msgs::decode(&e.topic.name(), &e.payload).unwrap())
            .collect();
        assert_eq!((progress.len(), progress[0].iteration), (1, 2));
        assert!(snapshots(&outs).is_empty(), "no snapshot before it is due");
        step(&mut t, &mut out, &[frame(1), keyframe(1, 0.5), assignment(1, 1, pb::ViewRole::Test)]);
        assert_eq!(t.models()[&0].views, vec![0], "the test view is not trained on");

        // A loop closure moves keyframe 0; the field is not touched by it.
        let before = t.models()[&0].field().unwrap().table.clone();
        let closure = pb::PoseSnapshot {
            header: header(0),
            cause: pb::PoseUpdateCause::LoopClosure as i32,
            poses: vec![pb::KeyframePose { keyframe_id: 0, pose: Some(pose(0.25)) }],
        };
        let msg = env(topics::TRACKER_POSES.topic(), 0, 2, &closure);
        out.consume(&msg);
        t.on_message(&msg, &mut out).unwrap();
        assert_eq!(t.models()[&0].field().unwrap().table, before);
        assert_eq!(t.book.pose(0).unwrap().translation.x, 0.25);
        t.end_step(&mut out).unwrap();
        assert!(snapshots(&out.take()).is_empty(), "a loop closure brings no snapshot: the fields did not change");
        t.emit_snapshots(&mut out, Round::Periodic).unwrap();
        let snaps = snapshots(&out.take());
        assert_eq!(snaps.len(), 1, "the next round carries the moved view");
        assert_eq!((snaps[0].iteration, snaps[0].training_views.len(), snaps[0].training_views[0].x), (6, 1, 0.25));
        assert_eq!(snaps[0].occupancy.len(), 512);
        let field = newton_field::Field::from_bytes(&snaps[0].parameters).unwrap();
        assert_eq!(field.table, t.models()[&0].field().unwrap().table);

        // The final snapshots leave out a model unchanged since its last
        // one (the renderer would evaluate the same map twice), and keep
        // one that trained since.
        t.emit_snapshots(&mut out, Round::Periodic).unwrap();
        assert!(snapshots(&out.take()).is_empty(), "nothing changed since the last round");
        step(&mut t, &mut out, &[frame(3)]);
        t.finish(&mut out).unwrap();
        let last = snapshots(&out.take());
        assert_eq!((last.len(), last[0].iteration), (1, 8));
        assert!(t.models().is_empty(), "the final round lets every model go");
    }

    /// Live mode: a step with input only takes it in; the steps without
    /// input train, and a trainer with nothing to iterate asks for none.
    #[test]
    fn in_live_mode_only_steps_without_input_train() {
        let cfg: TrainerConfig = toml::from_str(
            "kind = \"standard\"\nprofile = \"small\"\niterations_per_step = 2\nrays_per_batch = 64\nsamples = 8",
        )
        .unwrap();
        let mut t = TrainerStage::new(&cfg, cpu()).unwrap().train_only_when_idle(true);
        let mut out = Outbox::new(NAME, t.outputs());
        let model = pb::ModelCreated { header: header(0), anchor_pose: Some(pose(0.0)), ..Default::default() };
        let inputs = [
            frame(0),
            keyframe(0, 0.0),
            env(topics::ALLOCATOR_MODELS.topic(), 0, 0, &model),
            assignment(0, 0, pb::ViewRole::Train),
        ];
        let trained = |outs: &[Envelope]| outs.iter().filter(|e| e.topic == topics::TRAINER_PROGRESS).count();
        assert_eq!(trained(&step(&mut t, &mut out, &inputs)), 0, "a step with input only takes it in");
        assert!(t.works_while_idle());
        assert_eq!(trained(&step(&mut t, &mut out, &[])), 1, "a step without input trains");
        assert_eq!(t.models()[&0].iteration, 2);

        let idle: TrainerConfig =
            toml::from_str("kind = \"standard\"\nprofile = \"small\"\niterations_per_step = 0").unwrap();
        let mut t = TrainerStage::new(&idle, cpu()).unwrap().train_only_when_idle(true);
        let mut out = Outbox::new(NAME, t.outputs());
        step(&mut t, &mut out, &inputs);
        assert!(!t.works_while_idle(), "with no iterations per step there is nothing to do between inputs");
    }

    /// A stream of ten steps: two models (the second propagated from the
    /// first), training and test views, snapshot rounds with deltas, and a
    /// loop closure.
    fn checkpoint_stream() -> Vec<Vec<Envelope>> {
        let created = |id: u64, anchor: u64, source: Option<u64>| {
            let m = pb::ModelCreated {
                header: header(id),
                model_id: id,
                anchor_keyframe_id: anchor,
                anchor_pose: Some(pose(anchor as f64 * 0.1)),
                has_propagation_source: source.is_some(),
                propagation_source: source.unwrap_or(0),
            };
            env(topics::ALLOCATOR_MODELS.topic(), id, anchor, &m)
        };
        let assign = |seq: u64, kf: u64, model: u64, role: pb::ViewRole| {
            let a = pb::Assignment {
                header: header(seq),
                keyframe_id: kf,
                primary_model: model,
                extra_models: vec![],
                role: role as i32,
            };
            env(topics::ALLOCATOR_ASSIGNMENT.topic(), seq, kf, &a)
        };
        // Each keyframe comes a step after its frame, so frames wait
        // between steps too.
        (0..11u64)
            .map(|i| {
                let mut step = vec![frame(i)];
                let Some(k) = i.checked_sub(1) else { return step };
                step.push(keyframe(k, k as f64 * 0.1));
                match k {
                    0 => step.push(created(0, 0, None)),
                    5 => step.push(created(1, 5, Some(0))),
                    _ => {}
                }
                let role = if k % 4 == 3 { pb::ViewRole::Test } else { pb::ViewRole::Train };
                step.push(assign(k, k, u64::from(k >= 5), role));
                if k == 7 {
                    let closure = pb::PoseSnapshot {
                        header: header(0),
                        cause: pb::PoseUpdateCause::LoopClosure as i32,
                        poses: vec![pb::KeyframePose { keyframe_id: 2, pose: Some(pose(0.25)) }],
                    };
                    step.push(env(topics::TRACKER_POSES.topic(), 0, i, &closure));
                }
                step
            })
            .collect()
    }

    /// A trainer saved after any step and restored into a fresh one (with
    /// another keyframe cache) publishes exactly what the saved one would
    /// have: progress, delta and full snapshots, hand-offs, the final round.
    #[test]
    fn a_restored_trainer_continues_exactly() {
        let config = |cache_mb: f64| -> TrainerConfig {
            toml::from_str(&format!(
                r#"kind = "standard"
                profile = "small"
                iterations_per_step = 2
                rays_per_batch = 32
                samples = 8
                snapshot_every_keyframes = 2
                snapshot_max_deltas = 2
                keyframe_cache_mb = {cache_mb}"#
            ))
            .unwrap()
        };
        let stream = checkpoint_stream();
        let run = |t: &mut TrainerStage, out: &mut Outbox, steps: &[Vec<Envelope>]| -> Vec<Envelope> {
            steps.iter().flat_map(|s| step(t, out, s)).collect()
        };
        let mut whole = TrainerStage::new(&config(1024.0), cpu()).unwrap();
        let mut out = Outbox::new(NAME, whole.outputs());
        let mut want = run(&mut whole, &mut out, &stream);
        whole.finish(&mut out).unwrap();
        want.extend(out.take());
        // The first difference, by position and topic (the payloads are long).
        let first_difference = |got: &[Envelope], want: &[Envelope]| {
            let n = got.len().max(want.len());
            (0..n)
                .find(|&i| {
                    got.get(i).map(|m| (m.topic, &m.payload[..])) != want.get(i).map(|m| (m.topic, &m.payload[..]))
                })
                .map(|i| (i, got.get(i).map(|m| m.topic.name()), want.get(i).map(|m| m.topic.name())))
        };
        assert!(snapshots(&want).len() >= 4, "the stream has snapshot rounds");

        for cut in [1, 6, 9] {
            // Saved from a trainer whose views are all written out.
            let mut first = TrainerStage::new(&config(0.0), cpu()).unwrap();
            let mut out = Outbox::new(NAME, first.outputs());
            let mut got = run(&mut first, &mut out, &stream[..cut]);
            let saved = first.snapshot_bytes().unwrap();
            drop(first);
            let mut second = TrainerStage::new(&config(1024.0), cpu()).unwrap();
            second.restore(&saved).unwrap();
            got.extend(run(&mut second, &mut out, &stream[cut..]));
            second.finish(&mut out).unwrap();
            got.extend(out.take());
            assert_eq!(first_difference(&got, &want), None, "restored after step {cut}");
        }

        // Through blobs, as checkpoints save: each keyframe's pixels are
        // stored once, and a later checkpoint refers to them.
        let blobs = newton_dataflow::checkpoint::MemoryBlobs::default();
        let mut first = TrainerStage::new(&config(0.0), cpu()).unwrap();
        let mut out = Outbox::new(NAME, first.outputs());
        let mut got = run(&mut first, &mut out, &stream[..6]);
        let (mut early, mut saved) = (Vec::new(), Vec::new());
        first.snapshot_with(&mut early, &blobs).unwrap();
        let stored = blobs.sizes().0;
        first.snapshot_with(&mut saved, &blobs).unwrap();
        let (count, pixels) = blobs.sizes();
        assert_eq!((stored, count), (4, 4), "each training keyframe's pixels, once");
        let inline = first.snapshot_bytes().unwrap();
        let left = inline.len() - saved.len();
        assert!(left <= pixels && left + 4 * 64 >= pixels, "the pixels ({pixels} bytes) left it ({left} bytes fewer)");
        let mut second = TrainerStage::new(&config(1024.0), cpu()).unwrap();
        second.restore_with(&mut saved.as_slice(), &blobs).unwrap();
        got.extend(run(&mut second, &mut out, &stream[6..]));
        second.finish(&mut out).unwrap();
        got.extend(out.take());
        assert_eq!(first_difference(&got, &want), None, "restored through blobs");
        let err = TrainerStage::new(&config(1024.0), cpu()).unwrap().restore(&saved).unwrap_err().to_string();
        assert!(err.contains("stored beside the checkpoint"), "{err}");

        let mut t = TrainerStage::new(&config(1024.0), cpu()).unwrap();
        let err = t.restore(b"NTTRAIN\0garbage").unwrap_err().to_string();
        assert!(err.contains("damaged"), "{err}");
        assert!(t.restore(b"{}").unwrap_err().to_string().contains("not a saved trainer state"));
    }

    #[test]
    fn bad_settings_name_their_key() {
        let cfg: TrainerConfig = toml::from_str("kind = \"standard\"\nfar = 0.1").unwrap();
        assert_eq!(cfg.validate().unwrap_err().key, "stages.trainer.far");
        let cfg: TrainerConfig = toml::from_str("kind = \"standard\"\nworkers = 0").unwrap();
        assert_eq!(cfg.validate().unwrap_err().key, "stages.trainer.workers");
        let two: TrainerConfig = toml::from_str("kind = \"standard\"\nprofile = \"small\"\nworkers = 2").unwrap();
        assert!(TrainerStage::worker(&two, 0, cpu()).is_err() && TrainerStage::worker(&two, 3, cpu()).is_err());
        let w2 = TrainerStage::worker(&two, 2, cpu()).unwrap();
        assert_eq!((w2.name(), w2.owns(1), w2.owns(2)), ("trainer.2", true, false));
        assert_eq!(w2.inputs().last().unwrap().name(), "trainer.1/handoff");
        assert!(toml::from_str::<TrainerConfig>("kind = \"standard\"\nthreads = 2").is_err());
    }
}
