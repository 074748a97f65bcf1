//! newton-trainer: the trainer stage of the NEWTON dataflow (DESIGN.md
//! section 5). It keeps one local field per model the allocator created,
//! the RGB-D data and current poses of every training keyframe, and after
//! each step of virtual time runs a fixed number of iterations on the
//! paper's schedule ([`schedule`]). Models are trained in their anchors'
//! frames ([`model`]), so `tracker/poses` only moves anchors and views.
//!
//! Outputs: `trainer/progress` (per step, one message per model trained,
//! with its iteration count and mean loss: replay reproduces a run from
//! these counts) and `trainer/snapshot` (every model's parameters, every
//! `snapshot_every_keyframes` keyframes, after a loop closure and at the
//! end): what the renderer renders from.
//!
//! The iteration count per step is fixed in both modes; the live mode's
//! "train as fast as it can between messages" is not implemented.

pub mod model;
pub mod schedule;

use std::collections::{BTreeMap, VecDeque};

use newton_dataflow::{DataflowError, Envelope, Outbox, Result, Stage};
use newton_field::propagate::propagate;
use newton_field::TrainConfig;
use newton_geom::{Camera, Pose};
use newton_msgs::{pb, topics, Topic};
use serde::Deserialize;

pub use model::Model;

/// Name of the stage, as in `[stages.trainer]` and in topic keys.
pub const NAME: &str = "trainer";
/// Ingested frames kept until the tracker says whether they are keyframes.
const FRAME_RING: usize = 8;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainerKind {
    /// The paper's schedule on the CPU field.
    Standard,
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
    /// Seed of the fields' initialisation and the ray streams.
    #[serde(default)]
    pub seed: u64,
}

fn default_profile() -> Profile {
    Profile::Cpu
}
fn default_iterations() -> u32 {
    4
}
fn default_rays() -> usize {
    1024
}
fn default_samples() -> usize {
    48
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

impl TrainerConfig {
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let bad = |k: &str, why: &str| Err((format!("stages.trainer.{k}"), why.to_string()));
        if self.rays_per_batch == 0 || self.rays_per_batch > 1 << 20 {
            return bad("rays_per_batch", "must be in 1..=1048576");
        }
        if self.samples == 0 || self.samples > 1024 {
            return bad("samples", "must be in 1..=1024");
        }
        if !(self.near.is_finite() && self.near > 0.0) {
            return bad("near", "must be a positive distance in metres");
        }
        if self.far.is_nan() || self.far <= self.near {
            return bad("far", "must be farther than near");
        }
        if self.snapshot_every_keyframes == 0 {
            return bad("snapshot_every_keyframes", "must be at least 1");
        }
        Ok(())
    }

    /// The field configuration this trainer trains with.
    pub fn train_config(&self) -> TrainConfig {
        let mut c = self.profile.train_config();
        c.rays_per_batch = self.rays_per_batch;
        c.pass.sampler.samples = self.samples;
        c.pass.sampler.near = self.near;
        c.pass.sampler.far = self.far;
        c.seed = self.seed;
        c
    }
}

/// One keyframe's data, as trained on.
#[derive(Debug, Clone)]
pub struct KeyframeView {
    pub frame_index: u64,
    pub camera: Camera,
    /// Current world_from_camera.
    pub pose: Pose,
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// z-depth (m), 0 where unmeasured.
    pub depth: Vec<f32>,
}

/// Every keyframe's current pose, and the data of the training keyframes.
#[derive(Debug, Default)]
pub struct KeyframeBook {
    poses: BTreeMap<u64, Pose>,
    views: BTreeMap<u64, KeyframeView>,
}

impl KeyframeBook {
    pub fn pose(&self, keyframe: u64) -> Option<Pose> {
        self.poses.get(&keyframe).copied()
    }

    pub fn view(&self, keyframe: u64) -> Option<&KeyframeView> {
        self.views.get(&keyframe)
    }
}

/// A message's pose; strict decoding has checked it is there and valid.
fn pose_from_pb(p: Option<&pb::Pose>) -> Pose {
    p.and_then(pb::Pose::to_pose).unwrap_or_default()
}

pub struct TrainerStage {
    cfg: TrainerConfig,
    train: TrainConfig,
    frames: VecDeque<Envelope>,
    book: KeyframeBook,
    models: BTreeMap<u64, Model>,
    /// Models of the latest training keyframe (primary first).
    latest: Vec<u64>,
    /// Global iterations so far (keys the schedule's draws).
    iteration: u64,
    keyframes: u64,
    snapshot_due: bool,
}

impl TrainerStage {
    pub fn new(cfg: &TrainerConfig) -> Result<TrainerStage> {
        let train = cfg.train_config();
        train.validate().map_err(|e| DataflowError::Config(format!("stages.trainer: {e}")))?;
        Ok(TrainerStage {
            cfg: cfg.clone(),
            train,
            frames: VecDeque::new(),
            book: KeyframeBook::default(),
            models: BTreeMap::new(),
            latest: Vec::new(),
            iteration: 0,
            keyframes: 0,
            snapshot_due: false,
        })
    }

    pub fn models(&self) -> &BTreeMap<u64, Model> {
        &self.models
    }

    fn on_keyframe(&mut self, kf: pb::Keyframe) -> Result<()> {
        self.keyframes += 1;
        if self.keyframes.is_multiple_of(self.cfg.snapshot_every_keyframes) {
            self.snapshot_due = true;
        }
        let pose = pose_from_pb(kf.pose.as_ref());
        self.book.poses.insert(kf.keyframe_id, pose);
        let Some(frame) = self.frames.iter().find(|e| e.seq == kf.frame_seq) else {
            log::warn!("trainer: keyframe {} refers to ingest/frames seq {} which is not held", kf.keyframe_id, kf.frame_seq);
            return Ok(());
        };
        let f: pb::RgbdFrame = newton_msgs::decode(&frame.topic.name(), &frame.payload)?;
        let view = KeyframeView {
            frame_index: f.frame_index,
            camera: f.camera.unwrap_or_default().to_camera(),
            pose,
            depth: newton_msgs::codec::depth_from_bytes(&f.depth),
            rgb: f.rgb,
        };
        self.book.views.insert(kf.keyframe_id, view);
        Ok(())
    }

    fn on_poses(&mut self, snap: pb::PoseSnapshot) {
        for kp in &snap.poses {
            let pose = pose_from_pb(kp.pose.as_ref());
            self.book.poses.insert(kp.keyframe_id, pose);
            if let Some(v) = self.book.views.get_mut(&kp.keyframe_id) {
                v.pose = pose;
            }
        }
        if snap.cause == pb::PoseUpdateCause::LoopClosure as i32 {
            self.snapshot_due = true;
        }
    }

    fn on_model(&mut self, m: pb::ModelCreated) -> Result<()> {
        let mut model = Model::new(m.model_id, m.anchor_keyframe_id, &self.train, self.cfg.seed)
            .map_err(|e| DataflowError::stage(NAME, format!("model {}: {e}", m.model_id)))?;
        if m.has_propagation_source {
            // Feature propagation: the new model starts from its covisible
            // predecessor's coarse levels and MLPs, seen through both anchors.
            let src = self.models.get(&m.propagation_source);
            match (src, src.and_then(|s| self.book.pose(s.anchor_keyframe)), self.book.pose(m.anchor_keyframe_id)) {
                (Some(src), Some(src_pose), Some(dst_pose)) => propagate(&src.field, &src_pose, &mut model.field, &dst_pose)
                    .map_err(|e| DataflowError::stage(NAME, format!("propagating model {} into {}: {e}", src.id, m.model_id)))?,
                _ => log::warn!("trainer: model {} starts fresh: its source model {} is unknown here", m.model_id, m.propagation_source),
            }
        }
        log::info!("trainer: model {} anchored at keyframe {}", m.model_id, m.anchor_keyframe_id);
        self.models.insert(m.model_id, model);
        Ok(())
    }

    fn on_assignment(&mut self, a: pb::Assignment) {
        if a.role == pb::ViewRole::Test as i32 {
            // Held out: never trained on, so its data is not kept.
            self.book.views.remove(&a.keyframe_id);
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

    /// Runs this step's iterations; returns (iterations, loss sum) per model.
    fn train(&mut self) -> Result<BTreeMap<u64, (u64, f64)>> {
        let mut trained: BTreeMap<u64, (u64, f64)> = BTreeMap::new();
        let all: Vec<u64> = self.models.keys().copied().collect();
        if all.is_empty() {
            return Ok(trained);
        }
        for _ in 0..self.cfg.iterations_per_step {
            for id in schedule::models_to_train(&self.latest, &all, self.cfg.seed, self.iteration) {
                let Some(model) = self.models.get_mut(&id) else { continue };
                let stats = model
                    .step(&self.book, &self.train)
                    .map_err(|e| DataflowError::stage(NAME, format!("model {id}, iteration {}: {e}", model.iteration)))?;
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

    fn emit_snapshots(&self, out: &mut Outbox) -> Result<()> {
        for model in self.models.values() {
            let training_views = model
                .views
                .iter()
                .filter_map(|&k| self.book.pose(k).map(|p| (k, p)))
                .map(|(k, p)| pb::TrainingView { keyframe_id: k, x: p.translation.x, y: p.translation.y, z: p.translation.z })
                .collect();
            out.emit(topics::TRAINER_SNAPSHOT, |header| pb::TrainerSnapshot {
                header: Some(header),
                model_id: model.id,
                iteration: model.iteration,
                parameters: model.field.to_bytes(),
                occupancy: model.occupancy().to_bytes(),
                training_views,
            })?;
        }
        Ok(())
    }
}

impl Stage for TrainerStage {
    fn name(&self) -> &str {
        NAME
    }

    fn inputs(&self) -> Vec<Topic> {
        vec![
            topics::INGEST_FRAMES,
            topics::TRACKER_KEYFRAME,
            topics::TRACKER_POSES,
            topics::ALLOCATOR_MODELS,
            topics::ALLOCATOR_ASSIGNMENT,
        ]
    }

    fn outputs(&self) -> Vec<Topic> {
        vec![topics::TRAINER_SNAPSHOT, topics::TRAINER_PROGRESS]
    }

    fn on_message(&mut self, msg: &Envelope, _out: &mut Outbox) -> Result<()> {
        let name = msg.topic.name();
        match msg.topic {
            t if t == topics::INGEST_FRAMES => {
                self.frames.push_back(msg.clone());
                while self.frames.len() > FRAME_RING {
                    self.frames.pop_front();
                }
            }
            t if t == topics::TRACKER_KEYFRAME => self.on_keyframe(newton_msgs::decode(&name, &msg.payload)?)?,
            t if t == topics::TRACKER_POSES => self.on_poses(newton_msgs::decode(&name, &msg.payload)?),
            t if t == topics::ALLOCATOR_MODELS => self.on_model(newton_msgs::decode(&name, &msg.payload)?)?,
            t if t == topics::ALLOCATOR_ASSIGNMENT => self.on_assignment(newton_msgs::decode(&name, &msg.payload)?),
            _ => {}
        }
        Ok(())
    }

    fn end_step(&mut self, out: &mut Outbox) -> Result<()> {
        let trained = self.train()?;
        if std::mem::take(&mut self.snapshot_due) {
            self.emit_snapshots(out)?;
        }
        for (id, (n, loss_sum)) in trained {
            let iteration = self.models.get(&id).map_or(0, |m| m.iteration);
            out.emit(topics::TRAINER_PROGRESS, |header| pb::TrainerProgress {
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
            "trainer: {} models, {} iterations ({})",
            self.models.len(),
            self.iteration,
            self.models.values().map(|m| format!("{}: {}", m.id, m.iteration)).collect::<Vec<_>>().join(", ")
        );
        self.emit_snapshots(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        env(topics::INGEST_FRAMES, i, i, &f)
    }

    fn keyframe(id: u64, x: f64) -> Envelope {
        env(topics::TRACKER_KEYFRAME, id, id, &pb::Keyframe { header: header(id), keyframe_id: id, frame_index: id, frame_seq: id, pose: Some(pose(x)), covisible: vec![] })
    }

    fn assignment(seq: u64, kf: u64, role: pb::ViewRole) -> Envelope {
        env(topics::ALLOCATOR_ASSIGNMENT, seq, kf, &pb::Assignment { header: header(seq), keyframe_id: kf, primary_model: 0, extra_models: vec![], role: role as i32 })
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
        outs.iter().filter(|e| e.topic == topics::TRAINER_SNAPSHOT).map(|e| newton_msgs::decode(&e.topic.name(), &e.payload).unwrap()).collect()
    }

    #[test]
    fn trains_on_training_keyframes_and_a_loop_closure_moves_poses_not_fields() {
        let cfg: TrainerConfig = toml::from_str(
            "kind = \"standard\"\nprofile = \"small\"\niterations_per_step = 2\nrays_per_batch = 64\nsamples = 8\nsnapshot_every_keyframes = 100",
        )
        .unwrap();
        let mut t = TrainerStage::new(&cfg).unwrap();
        let mut out = Outbox::new(NAME, t.outputs());
        let model = pb::ModelCreated { header: header(0), model_id: 0, anchor_keyframe_id: 0, anchor_pose: Some(pose(0.0)), ..Default::default() };
        let outs = step(&mut t, &mut out, &[frame(0), keyframe(0, 0.0), env(topics::ALLOCATOR_MODELS, 0, 0, &model), assignment(0, 0, pb::ViewRole::Train)]);
        let progress: Vec<pb::TrainerProgress> = outs.iter().filter(|e| e.topic == topics::TRAINER_PROGRESS).map(|e| newton_msgs::decode(&e.topic.name(), &e.payload).unwrap()).collect();
        assert_eq!((progress.len(), progress[0].iteration), (1, 2));
        assert!(snapshots(&outs).is_empty(), "no snapshot before it is due");
        step(&mut t, &mut out, &[frame(1), keyframe(1, 0.5), assignment(1, 1, pb::ViewRole::Test)]);
        assert_eq!(t.models()[&0].views, vec![0], "the test view is not trained on");

        // A loop closure moves keyframe 0; the field is not touched by it.
        let before = t.models()[&0].field.table.clone();
        let closure = pb::PoseSnapshot {
            header: header(0),
            cause: pb::PoseUpdateCause::LoopClosure as i32,
            poses: vec![pb::KeyframePose { keyframe_id: 0, pose: Some(pose(0.25)) }],
        };
        let msg = env(topics::TRACKER_POSES, 0, 2, &closure);
        out.consume(&msg);
        t.on_message(&msg, &mut out).unwrap();
        assert_eq!(t.models()[&0].field.table, before);
        assert_eq!(t.book.pose(0).unwrap().translation.x, 0.25);
        t.end_step(&mut out).unwrap();
        let snaps = snapshots(&out.take());
        assert_eq!(snaps.len(), 1, "a loop closure brings a snapshot round");
        assert_eq!((snaps[0].iteration, snaps[0].training_views.len(), snaps[0].training_views[0].x), (6, 1, 0.25));
        assert_eq!(snaps[0].occupancy.len(), 512);
        let field = newton_field::Field::from_bytes(&snaps[0].parameters).unwrap();
        assert_eq!(field.table, t.models()[&0].field.table);
    }

    #[test]
    fn bad_settings_name_their_key() {
        let cfg: TrainerConfig = toml::from_str("kind = \"standard\"\nfar = 0.1").unwrap();
        assert_eq!(cfg.validate().unwrap_err().0, "stages.trainer.far");
        assert!(toml::from_str::<TrainerConfig>("kind = \"standard\"\nworkers = 2").is_err());
    }
}
