//! newton-renderer: the renderer stage of the NEWTON dataflow (DESIGN.md
//! section 5). It holds the latest snapshot of every model, the current
//! pose of every keyframe and the list of held-out test views, and after
//! each step that brought snapshots (the trainer sends them every
//! `snapshot_every_keyframes` keyframes and at the end) or a loop closure
//! renders every test view seen so far: the three models nearest to the
//! view's nearest training keyframe, blended per pixel (`blend.rs`). A
//! closure's round renders the fields it holds at the anchors' corrected
//! poses, so it shows what the closure alone did to the map.
//! Each model renders in its anchor's frame at the anchor's current pose,
//! sampling rays as its snapshot says the field was trained (so the
//! renderer needs nothing of the trainer's configuration).
//!
//! Output: `renderer/view`, one per test view per round, with the models
//! and weights used and the round's number. A round is published view by
//! view (`render_round`) and each view renders a tile
//! of rows at a time, so its memory does not grow with the test views or
//! the image size.
//!
//! Query API: any caller on the bus can ask for a render of any camera and
//! pose with a zenoh `get` on `newton-query/<run>/renderer` carrying a
//! `RenderRequest`; the reply is a `RenderedView` from the snapshots held
//! at that moment, or (`fresh`) from the snapshots every trainer worker
//! sends when asked at once, or an error reply saying what was wrong.
//! Queries are answered between steps, change nothing the stage publishes
//! and are not recorded.

mod blend;
mod checkpoint;

use std::collections::BTreeMap;

use glam::DVec3;
use newton_dataflow::PendingFrames;
use newton_dataflow::{
    Answers, Ask, Consumer, DataflowError, Envelope, InvalidKey, Outbox, Ports, Result, Stage, StageRole, Stateful,
};
use newton_field::delta_base;
use newton_field::OccupancyGrid;
use newton_field::{
    render_rows_with, Backend, BackendFactory, BackendKind, Field, PassConfig, SamplerConfig, Spacing, TrainConfig,
};
use newton_geom::{Camera, Pose};
use newton_msgs::{pb, topics, Topic};
use serde::Deserialize;

use crate::blend::{Candidate, Layer};

/// Name of the stage, as in `[stages.renderer]` and in topic keys.
pub const NAME: &str = "renderer";
/// Ingested frames kept at most until the tracker says whether they are keyframes.
const PENDING_FRAMES: usize = 256;
/// Pixels a view renders at once (whole rows): each model's rays and
/// renders of one tile, not of the whole view, are held while blending
/// (about 1 MB a model where a 640x480 view took 17).
const TILE_PIXELS: u32 = 1 << 15;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RendererKind {
    /// The paper's nearest-models inverse-distance blend.
    Blend,
}

/// `[stages.renderer]` of `pipeline.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RendererConfig {
    pub kind: RendererKind,
    /// Models blended per view (paper: 3).
    #[serde(default = "default_models_per_view")]
    pub models_per_view: usize,
    /// Exponent of the inverse-distance weights (paper: 4).
    #[serde(default = "default_power")]
    pub power: f64,
    /// Where the fields render: `cpu` (the reference) or `wgpu` (any GPU).
    #[serde(default)]
    pub backend: BackendKind,
}

fn default_models_per_view() -> usize {
    3
}
fn default_power() -> f64 {
    4.0
}

impl RendererConfig {
    pub fn validate(&self) -> std::result::Result<(), InvalidKey> {
        let bad = |k: &str, why: &str| Err(InvalidKey::new(format!("stages.renderer.{k}"), why));
        if self.models_per_view == 0 {
            return bad("models_per_view", "must be at least 1");
        }
        if !(self.power.is_finite() && self.power >= 0.0) {
            return bad("power", "must be a finite exponent >= 0");
        }
        Ok(())
    }
}

/// A blended render: RGB, z-depth, and the models used with their weights.
struct Blended {
    rgb: Vec<f32>,
    depth: Vec<f32>,
    models: Vec<(u64, f64)>,
}

/// The latest snapshot of one model.
struct Snapshot {
    /// The model's iteration when it was taken (what a delta builds on).
    iteration: u64,
    /// Holds the model's field (loaded to render only).
    model: Box<dyn Backend + Send>,
    /// Cells to skip; None when the trainer sent no grid.
    occupancy: Option<OccupancyGrid>,
    /// Training keyframes.
    views: Vec<u64>,
    /// The sampling along rays the field was trained with.
    sampler: SamplerConfig,
}

/// The sampling a snapshot says its field was trained with.
fn sampler_of(s: Option<&pb::Sampler>) -> std::result::Result<SamplerConfig, String> {
    let s = s.ok_or(
        "it says nothing of the sampling it was trained with (written by a newton before snapshots carried it): replay from the trainer, `--from trainer`",
    )?;
    let spacing = match pb::Spacing::try_from(s.spacing) {
        Ok(pb::Spacing::Disparity) => Spacing::Disparity,
        Ok(pb::Spacing::Linear) => Spacing::Linear,
        Err(_) => return Err(format!("unknown ray spacing {}", s.spacing)),
    };
    let sampler = SamplerConfig {
        near: s.near,
        far: s.far,
        samples: s.samples as usize,
        spacing,
        proposal_samples: s.proposal_samples as usize,
        histogram_padding: s.histogram_padding,
    };
    sampler.validate().map_err(|e| format!("its sampling is unusable: {e}"))?;
    Ok(sampler)
}

impl Snapshot {
    /// Takes in a `TrainerSnapshot`: rebuilds the field (over `held`, the
    /// model's previous snapshot, for a delta) into `held`'s backend, or
    /// into a new one from `backends`; returns the model's id and snapshot.
    fn from_message(
        s: pb::TrainerSnapshot,
        held: Option<Snapshot>,
        backends: &dyn BackendFactory,
    ) -> Result<(u64, Snapshot)> {
        let fail = |e: &dyn std::fmt::Display| {
            DataflowError::stage(
                NAME,
                format!("trainer/snapshot seq {} (model {}): {e}", s.header.as_ref().map_or(0, |h| h.seq), s.model_id),
            )
        };
        let sampler = sampler_of(s.sampler.as_ref()).map_err(|e| fail(&e))?;
        let field = match delta_base(&s.parameters).map_err(|e| fail(&e))? {
            None => Field::from_snapshot(&s.parameters, None),
            Some(it) => match &held {
                Some(b) if b.iteration == it => Field::from_snapshot(&s.parameters, Some(b.model.field().map_err(|e| fail(&e))?)),
                other => {
                    let holds = other.as_ref().map_or("no snapshot of it".to_string(), |b| format!("iteration {}", b.iteration));
                    return Err(fail(&format!(
                        "a delta over iteration {it}, but the renderer holds {holds}: the stream lacks the snapshots it builds on (replay from the start of the recording)"
                    )));
                }
            },
        }
        .map_err(|e| fail(&e))?;
        let occupancy = if s.occupancy.is_empty() {
            None
        } else {
            Some(
                OccupancyGrid::from_bytes(&s.occupancy)
                    .map_err(|e| DataflowError::stage(NAME, format!("model {} occupancy: {e}", s.model_id)))?,
            )
        };
        let mut model = held.map_or_else(|| backends.make(), |h| h.model);
        model.load(field, None).map_err(|e| fail(&e))?;
        let views = s.training_views.iter().map(|v| v.keyframe_id).collect();
        Ok((s.model_id, Snapshot { iteration: s.iteration, model, occupancy, views, sampler }))
    }
}

pub struct RendererStage {
    cfg: RendererConfig,
    pass: PassConfig,
    /// Makes the backend each model renders on.
    backends: Box<dyn BackendFactory>,
    trainer_workers: u16,
    frames: PendingFrames,
    /// Camera and frame index of each keyframe.
    cameras: BTreeMap<u64, (Camera, u64)>,
    poses: BTreeMap<u64, Pose>,
    anchors: BTreeMap<u64, u64>,
    models: BTreeMap<u64, Snapshot>,
    test_views: Vec<u64>,
    round_due: bool,
    rounds: u64,
    /// Live mode: a due round waits for a step without input.
    rounds_in_gaps: bool,
    inputs_this_step: usize,
}

/// The message of one blended render (RGB quantised to 8 bits).
#[allow(clippy::too_many_arguments)]
fn rendered_view(
    header: pb::Header,
    keyframe_id: u64,
    frame_index: u64,
    pose: &Pose,
    camera: &Camera,
    rgb: &[f32],
    depth: &[f32],
    models: &[(u64, f64)],
) -> pb::RenderedView {
    pb::RenderedView {
        header: Some(header),
        keyframe_id,
        frame_index,
        pose: Some(pb::Pose::from_pose(pose)),
        camera: Some(pb::Camera::from_camera(camera)),
        rgb: rgb.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect(),
        depth: newton_msgs::codec::depth_to_bytes(depth),
        models: models.iter().map(|&(model_id, weight)| pb::ModelWeight { model_id, weight }).collect(),
        round: 0,
    }
}

fn pose_from_pb(p: Option<&pb::Pose>) -> Pose {
    p.and_then(pb::Pose::to_pose).unwrap_or_default()
}

impl RendererStage {
    /// `trainer_workers`: how many workers the trainer is split into (1:
    /// not split); the renderer reads the snapshots of each.
    /// `backends`: of `cfg.backend`'s kind, one per model.
    pub fn new(cfg: &RendererConfig, trainer_workers: u16, backends: Box<dyn BackendFactory>) -> Result<RendererStage> {
        let pass = TrainConfig::cpu().pass;
        log::info!("renderer: rendering on {}", backends.describe());
        Ok(RendererStage {
            cfg: cfg.clone(),
            pass,
            backends,
            trainer_workers,
            frames: PendingFrames::new(PENDING_FRAMES),
            cameras: BTreeMap::new(),
            poses: BTreeMap::new(),
            anchors: BTreeMap::new(),
            models: BTreeMap::new(),
            test_views: Vec::new(),
            round_due: false,
            rounds: 0,
            rounds_in_gaps: false,
            inputs_this_step: 0,
        })
    }

    /// Live mode: render a due round in the next step without input, so a
    /// round (every test view seen so far) never holds up the frames
    /// behind it; which steps had input is recorded, so replay renders the
    /// same rounds.
    pub fn rounds_in_gaps(mut self, yes: bool) -> RendererStage {
        self.rounds_in_gaps = yes;
        self
    }

    fn on_keyframe(&mut self, kf: pb::Keyframe) -> Result<()> {
        self.poses.insert(kf.keyframe_id, pose_from_pb(kf.pose.as_ref()));
        match self.frames.claim(kf.frame_seq, kf.keyframe_id) {
            Some(frame) => self.attach_frame(kf.keyframe_id, &frame),
            None => Ok(()), // dropped (logged), or handed over when it comes
        }
    }

    /// Keeps keyframe `keyframe`'s camera and frame index.
    fn attach_frame(&mut self, keyframe: u64, frame: &Envelope) -> Result<()> {
        let f = topics::INGEST_FRAMES.decode(frame.topic, &frame.payload)?;
        self.cameras.insert(keyframe, (f.camera.unwrap_or_default().to_camera(), f.frame_index));
        Ok(())
    }

    fn on_snapshot(&mut self, s: pb::TrainerSnapshot) -> Result<()> {
        let held = self.models.remove(&s.model_id);
        let (id, snapshot) = Snapshot::from_message(s, held, self.backends.as_ref())?;
        self.models.insert(id, snapshot);
        self.round_due = true;
        Ok(())
    }

    /// Renders test view `kf` from the current models.
    fn render(&mut self, kf: u64) -> Result<Option<Blended>> {
        let Some(((camera, _), pose)) = self.cameras.get(&kf).zip(self.poses.get(&kf)) else { return Ok(None) };
        let (camera, pose) = (*camera, *pose);
        self.render_pose(&mut BTreeMap::new(), &camera, pose)
    }

    /// Renders `camera` at world_from_camera `pose` from the models
    /// nearest to it (each from `fresh` where it has the model, else from
    /// the snapshots held); None while none has a snapshot.
    fn render_pose(
        &mut self,
        fresh: &mut BTreeMap<u64, Snapshot>,
        camera: &Camera,
        pose: Pose,
    ) -> Result<Option<Blended>> {
        let centre = |k: &u64| self.poses.get(k).map(|p| p.translation);
        let ids: Vec<u64> = self
            .models
            .keys()
            .chain(fresh.keys())
            .copied()
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        let centres: BTreeMap<u64, Vec<DVec3>> = ids
            .iter()
            .filter_map(|id| {
                fresh
                    .get(id)
                    .or_else(|| self.models.get(id))
                    .map(|s| (*id, s.views.iter().filter_map(centre).collect()))
            })
            .collect();
        let candidates: Vec<Candidate> = centres
            .iter()
            .filter_map(|(&id, v)| Some(Candidate { id, anchor: centre(self.anchors.get(&id)?)?, views: v }))
            .collect();
        let chosen = blend::select(&candidates, pose.translation, self.cfg.models_per_view, self.cfg.power);
        // Each chosen model with its weight, anchor and render settings
        // (made once for all the tiles).
        let mut models = Vec::new();
        for &(id, w) in &chosen {
            let Some(&anchor) = self.anchors.get(&id).and_then(|k| self.poses.get(k)) else { continue };
            if let Some(snap) = fresh.get(&id).or_else(|| self.models.get(&id)) {
                models.push((id, w, anchor, PassConfig { sampler: snap.sampler.clone(), ..self.pass.clone() }));
            }
        }
        if models.is_empty() {
            return Ok(None);
        }
        let pixels = (camera.width * camera.height) as usize;
        let (mut rgb, mut depth) = (Vec::with_capacity(3 * pixels), Vec::with_capacity(pixels));
        let tile_rows = (TILE_PIXELS / camera.width.max(1)).max(1);
        for top in (0..camera.height).step_by(tile_rows as usize) {
            let rows = top..(top + tile_rows).min(camera.height);
            let mut renders = Vec::with_capacity(models.len());
            for (id, w, anchor, pass) in &models {
                let snap = fresh.get_mut(id).or_else(|| self.models.get_mut(id)).ok_or_else(|| {
                    DataflowError::stage(NAME, format!("model {id} went away while rendering a view"))
                })?;
                let occupancy = snap.occupancy.as_ref();
                let r = render_rows_with(snap.model.as_mut(), occupancy, anchor, pass, camera, &pose, rows.clone())
                    .map_err(|e| DataflowError::stage(NAME, format!("rendering model {id}: {e}")))?;
                renders.push((*w, r));
            }
            let layers: Vec<Layer> =
                renders.iter().map(|(w, r)| Layer { weight: *w, rgb: &r.rgb, depth: &r.depth, acc: &r.acc }).collect();
            let (tile_rgb, tile_depth) = blend::blend(&layers, (camera.width * rows.len() as u32) as usize);
            rgb.extend_from_slice(&tile_rgb);
            depth.extend_from_slice(&tile_depth);
        }
        let used = models.iter().map(|(id, w, _, _)| (*id, *w)).collect();
        Ok(Some(Blended { rgb, depth, models: used }))
    }

    /// The query API: a `RenderRequest` rendered into a `RenderedView`.
    fn answer_request(&mut self, request: &[u8], ask: &dyn Ask) -> Result<Vec<u8>> {
        let bad = |why: String| DataflowError::stage(NAME, format!("render request: {why}"));
        let r: pb::RenderRequest = newton_msgs::decode("renderer query", request)?;
        let camera = r.camera.ok_or_else(|| bad("no camera".into()))?;
        if camera.width == 0 || camera.height == 0 || camera.width > 4096 || camera.height > 4096 {
            return Err(bad(format!("the camera is {}x{}; give 1..=4096 pixels a side", camera.width, camera.height)));
        }
        if ![camera.fx, camera.fy].iter().all(|f| f.is_finite() && *f > 0.0)
            || ![camera.cx, camera.cy].iter().all(|c| c.is_finite())
        {
            return Err(bad("the intrinsics must be finite with fx, fy > 0".into()));
        }
        let pose = r
            .pose
            .as_ref()
            .and_then(pb::Pose::to_pose)
            .ok_or_else(|| bad("no valid pose (a finite translation and a unit quaternion)".into()))?;
        let camera = camera.to_camera();
        let mut fresh = if r.fresh { self.ask_for_snapshots(ask)? } else { BTreeMap::new() };
        let Blended { rgb, depth, models } =
            self.render_pose(&mut fresh, &camera, pose)?.ok_or_else(|| bad("no model has a snapshot yet".into()))?;
        let header =
            pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, stage: NAME.into(), ..Default::default() };
        Ok(newton_msgs::encode(&rendered_view(header, 0, 0, &pose, &camera, &rgb, &depth, &models)))
    }

    /// What every trainer worker has now (full snapshots).
    fn ask_for_snapshots(&self, ask: &dyn Ask) -> Result<BTreeMap<u64, Snapshot>> {
        let mut models = BTreeMap::new();
        for k in topics::instances(self.trainer_workers) {
            let trainer = topics::instance_name("trainer", k);
            for reply in ask.ask(&trainer, &[])? {
                let s = newton_msgs::decode(&format!("{trainer} query reply"), &reply)?;
                let (id, snapshot) = Snapshot::from_message(s, None, self.backends.as_ref())?;
                models.insert(id, snapshot);
            }
        }
        Ok(models)
    }

    /// Renders every test view seen so far. Each view is a part of the
    /// step of its own, 1 ns after the one before, closed by a partial
    /// watermark and published at once: a round's views (megabytes each at
    /// 640x480, as many as the test views so far) never wait in memory,
    /// here or in their consumers, for the round's end.
    fn render_round(&mut self, out: &mut Outbox) -> Result<()> {
        self.rounds += 1;
        let (round, start) = (self.rounds, out.clock());
        let mut rendered = 0;
        let test_views = self.test_views.clone();
        for (k, &kf) in test_views.iter().enumerate() {
            let Some(Blended { rgb, depth, models }) = self.render(kf)? else { continue };
            let (camera, frame_index) = self.cameras[&kf];
            let pose = self.poses[&kf];
            out.emit(topics::RENDERER_VIEW, |header| pb::RenderedView {
                round,
                ..rendered_view(header, kf, frame_index, &pose, &camera, &rgb, &depth, &models)
            })?;
            rendered += 1;
            if k + 1 < test_views.len() {
                out.close_part()?;
                out.set_clock(start + rendered);
            }
        }
        log::info!("renderer: round {round}: {rendered} test views from {} models", self.models.len());
        Ok(())
    }
}

/// What the renderer consumes (the snapshots of each of `trainer_workers`
/// workers) and publishes.
pub fn ports(trainer_workers: u16) -> Ports {
    let inputs = [
        topics::INGEST_FRAMES.topic(),
        topics::TRACKER_KEYFRAME.topic(),
        topics::TRACKER_POSES.topic(),
        topics::ALLOCATOR_MODELS.topic(),
        topics::ALLOCATOR_ASSIGNMENT.topic(),
    ]
    .into_iter()
    .chain(topics::instances(trainer_workers).map(|k| topics::TRAINER_SNAPSHOT.of_instance(k).topic()))
    .collect();
    Ports { inputs, outputs: vec![topics::RENDERER_VIEW.topic()] }
}

impl Stage for RendererStage {
    fn name(&self) -> &str {
        NAME
    }

    fn inputs(&self) -> Vec<Topic> {
        ports(self.trainer_workers).inputs
    }

    fn outputs(&self) -> Vec<Topic> {
        ports(self.trainer_workers).outputs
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

impl Consumer for RendererStage {
    fn on_message(&mut self, msg: &Envelope, _out: &mut Outbox) -> Result<()> {
        self.inputs_this_step += 1;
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
            for kp in &snap.poses {
                self.poses.insert(kp.keyframe_id, pose_from_pb(kp.pose.as_ref()));
            }
            // The same fields at the moved anchors: what the closure did to the map.
            if snap.cause == pb::PoseUpdateCause::LoopClosure as i32 && !self.models.is_empty() {
                self.round_due = true;
            }
            return Ok(());
        }
        if let Some(m) = msg.read(topics::ALLOCATOR_MODELS)? {
            self.anchors.insert(m.model_id, m.anchor_keyframe_id);
            return Ok(());
        }
        if let Some(a) = msg.read(topics::ALLOCATOR_ASSIGNMENT)? {
            if a.role == pb::ViewRole::Test as i32 && !self.test_views.contains(&a.keyframe_id) {
                self.test_views.push(a.keyframe_id);
            }
            return Ok(());
        }
        // Snapshots of the configured trainer workers only.
        if topics::instances(self.trainer_workers).contains(&msg.topic.instance) {
            if let Some(snapshot) = msg.read(topics::TRAINER_SNAPSHOT)? {
                return self.on_snapshot(snapshot);
            }
        }
        Err(msg.not_an_input(NAME))
    }

    fn works_while_idle(&self) -> bool {
        self.rounds_in_gaps && self.round_due
    }

    fn end_step(&mut self, out: &mut Outbox) -> Result<()> {
        let idle = std::mem::take(&mut self.inputs_this_step) == 0;
        if self.round_due && (idle || !self.rounds_in_gaps) {
            self.round_due = false;
            self.render_round(out)?;
        }
        Ok(())
    }

    /// Live mode: a round still waiting for a gap when the stream ends (the
    /// trainer's final snapshots) is rendered now, so the run's last
    /// evaluation is of the final map. In lockstep nothing is due by then.
    fn finish(&mut self, out: &mut Outbox) -> Result<()> {
        if std::mem::take(&mut self.round_due) {
            self.render_round(out)?;
        }
        Ok(())
    }
}

impl Stateful for RendererStage {
    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<()> {
        self.save_state(into)
    }

    fn restore_from(&mut self, from: &mut dyn std::io::Read) -> Result<()> {
        self.restore_state(from)
    }
}

impl Answers for RendererStage {
    fn answer(&mut self, request: &[u8], ask: &dyn Ask) -> Result<Vec<Vec<u8>>> {
        Ok(vec![self.answer_request(request, ask)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_snapshot_says_how_its_field_samples_rays() {
        let pb = pb::Sampler {
            near: 0.1,
            far: 8.0,
            samples: 24,
            spacing: pb::Spacing::Linear as i32,
            proposal_samples: 32,
            histogram_padding: 0.01,
        };
        let s = sampler_of(Some(&pb)).unwrap();
        assert_eq!((s.near, s.far, s.samples, s.spacing, s.proposal_samples), (0.1, 8.0, 24, Spacing::Linear, 32));
        assert!(sampler_of(None).unwrap_err().contains("--from trainer"), "an old recording says what to do");
        assert!(sampler_of(Some(&pb::Sampler { spacing: 7, ..pb })).unwrap_err().contains("spacing 7"));
        assert!(sampler_of(Some(&pb::Sampler { samples: 0, ..pb })).is_err(), "no samples per ray is refused");
    }
}
