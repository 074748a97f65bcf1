//! newton-metrics: the metric sink stage of the NEWTON dataflow and the
//! image metrics it computes (DESIGN.md section 7).
//!
//! It owns [`MetricsStage`], which reads the ingested frames, the tracker's
//! keyframes and the allocator's models and train/test assignments, keeps
//! the ground truth (RGB and depth) of every test view (within a memory
//! budget, the rest in a temporary file: [`newton_viewstore`]), compares each
//! rendered test view against it and publishes `metrics/view` per rendered
//! view and one `metrics/summary` at the end; and `image_metrics.rs`: PSNR,
//! SSIM as scikit-image computes them, and L1 depth over valid ground truth;
//! and `series.rs`: the evaluation rounds of a recorded run, over time.
//! It sees the bus only through the [`Stage`] trait and the messages of
//! `newton-msgs`, and knows nothing about the neural field or how views are
//! rendered: it only compares images. LPIPS (AlexNet) is never computed
//! here: it is reported as absent, never as a number.

mod image_metrics;
mod series;

pub use image_metrics::{l1_depth, psnr, ssim};
pub use series::{mean_std, AroundClosure, Series};

use newton_dataflow::{
    Consumer, DataflowError, Envelope, InvalidKey, Outbox, Ports, Result, Stage, StageRole, Stateful,
};
use newton_msgs::{pb, topics, Topic};
use newton_viewstore::{Pixels, ViewStore};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

/// Name of the stage, as in `[stages.metrics]` and in topic keys.
pub const NAME: &str = "metrics";

/// How many of the latest ingested frames (by frame index) are kept, so
/// that a keyframe announced by the tracker can find its ground truth; and
/// how many announced keyframes at most wait for the allocator's train/test
/// assignment with their ground truth held.
pub const FRAME_RING: usize = 64;

/// A keyframe's role, from `allocator/assignment`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
enum Role {
    Train,
    Test,
}

/// Which implementation of the metric sink runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MetricsKind {
    /// PSNR, SSIM and L1 depth of every rendered test view.
    Standard,
}

/// `[stages.metrics]` of `pipeline.toml`.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsConfig {
    pub kind: MetricsKind,
    /// LPIPS (AlexNet, v0.1) weights. LPIPS is not implemented yet: setting
    /// this is a configuration error rather than a silently missing number.
    #[serde(default)]
    pub lpips_weights: Option<PathBuf>,
    /// Megabytes of test views' ground truth kept in memory (2.15 MB each
    /// at 640x480); the others wait in a temporary file until rendered.
    /// The metrics do not depend on it.
    #[serde(default = "default_test_view_cache_mb")]
    pub test_view_cache_mb: f64,
}

fn default_test_view_cache_mb() -> f64 {
    256.0
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig {
            kind: MetricsKind::Standard,
            lpips_weights: None,
            test_view_cache_mb: default_test_view_cache_mb(),
        }
    }
}

impl MetricsConfig {
    pub fn validate(&self) -> std::result::Result<(), InvalidKey> {
        if let Some(path) = &self.lpips_weights {
            return Err(InvalidKey::new(
                "stages.metrics.lpips_weights",
                format!(
                    "{}: LPIPS (AlexNet) is not implemented yet; remove the setting (LPIPS is then reported as absent)",
                    path.display()
                ),
            ));
        }
        if !(self.test_view_cache_mb.is_finite() && (0.0..=1e9).contains(&self.test_view_cache_mb)) {
            return Err(InvalidKey::new(
                "stages.metrics.test_view_cache_mb",
                "must be megabytes from 0 (every test view in a temporary file) to 1e9",
            ));
        }
        Ok(())
    }
}

/// One frame's ground truth: RGB8 and depth, `width` x `height`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct GroundTruth {
    frame_index: u64,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    depth: Depth,
}

/// Depth as the frame carried it, until it is compared: 16-bit units are
/// half the bytes of metres, and most frames held never become test views.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
enum Depth {
    /// Little-endian u16 units of `scale` metres (0: unmeasured).
    Units {
        plane: Vec<u8>,
        scale: f64,
    },
    Metres(Vec<f32>),
}

impl Depth {
    fn of(frame: &mut pb::RgbdFrame) -> Depth {
        if frame.depth_u16.is_empty() {
            Depth::Metres(newton_msgs::codec::frame_depth(frame))
        } else {
            Depth::Units { plane: std::mem::take(&mut frame.depth_u16), scale: frame.depth_scale }
        }
    }

    /// Metres, as `newton_msgs::codec::frame_depth` reads them.
    fn metres(self) -> Vec<f32> {
        match self {
            Depth::Metres(m) => m,
            Depth::Units { plane, scale } => plane
                .chunks_exact(2)
                .map(|c| newton_msgs::codec::depth_of_unit(u16::from_le_bytes([c[0], c[1]]), scale))
                .collect(),
        }
    }
}

/// A held test view's frame and size; its pixels are in the store.
#[derive(Debug, Clone, Copy)]
struct TestView {
    frame_index: u64,
    width: u32,
    height: u32,
}

impl GroundTruth {
    fn split(self) -> (TestView, Pixels) {
        let view = TestView { frame_index: self.frame_index, width: self.width, height: self.height };
        (view, Pixels { rgb: self.rgb, depth: self.depth.metres() })
    }
}

/// The metrics of the latest evaluation of one test view.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
struct Evaluation {
    psnr: f64,
    ssim: f64,
    l1_depth: Option<f64>,
}

/// The metric sink (see the crate documentation).
///
/// Inputs: `ingest/frames`, `tracker/keyframe`, `allocator/models`,
/// `allocator/assignment` and, when built with a renderer, `renderer/view`.
/// Outputs: `metrics/view` (one per rendered test view) and
/// `metrics/summary` (one, from [`Consumer::finish`]).
///
/// The summary counts ingested frames, distinct keyframes, distinct models
/// and distinct keyframes assigned as test views; its means are taken over
/// the evaluated test views, each counted once with its latest evaluation
/// (test views are rendered again as the map improves, and the summary
/// describes the final map), in keyframe-id order. `has_l1_depth` is set
/// when at least one of them had valid ground-truth depth, and the mean L1
/// depth is taken over those only. Outputs depend only on the inputs and
/// their order: no clock, no randomness.
pub struct MetricsStage {
    with_renderer: bool,
    held: Held,
    /// Ground truth of the test views, by keyframe id.
    test_views: ViewStore<TestView>,
    test_view_cache_bytes: usize,
}

/// First bytes of a saved state; the last is its format.
const STATE_MAGIC: &[u8; 8] = b"NWTMETR\x02";

/// What the stage has seen so far: its whole state between steps but the
/// test views, as [`Stateful::snapshot`] saves it (bincode, followed by the
/// test views).
#[derive(Default, serde::Serialize, serde::Deserialize)]
struct Held {
    frames: u64,
    /// keyframe id -> frame index, from `tracker/keyframe`.
    keyframe_frames: BTreeMap<u64, u64>,
    /// frame index -> keyframe id, the same pairs.
    frame_keyframes: BTreeMap<u64, u64>,
    models: BTreeSet<u64>,
    /// The latest [`FRAME_RING`] frames, by frame index.
    ring: BTreeMap<u64, GroundTruth>,
    /// Roles of the assigned keyframes.
    roles: BTreeMap<u64, Role>,
    /// Keyframes assigned as test views.
    test_assigned: BTreeSet<u64>,
    /// Ground truth of announced keyframes whose role is not known yet, by
    /// keyframe id. In live mode the allocator's assignment can come many
    /// frames after the keyframe (its stage lags behind ingest) or before
    /// the tracker's announcement (topics are not ordered with each other).
    awaiting: BTreeMap<u64, GroundTruth>,
    /// Latest evaluation of each test view, by keyframe id.
    evaluated: BTreeMap<u64, Evaluation>,
}

impl MetricsStage {
    /// Builds the stage. `with_renderer` says whether the pipeline has a
    /// renderer (whether `renderer/view` is an input).
    pub fn new(cfg: &MetricsConfig, with_renderer: bool) -> Result<Self, DataflowError> {
        match cfg.kind {
            MetricsKind::Standard => {}
        }
        cfg.validate().map_err(|e| DataflowError::Config(e.to_string()))?;
        let test_view_cache_bytes = (cfg.test_view_cache_mb * 1e6) as usize;
        Ok(MetricsStage {
            with_renderer,
            held: Held::default(),
            test_views: ViewStore::new(test_view_cache_bytes),
            test_view_cache_bytes,
        })
    }

    fn on_frame(&mut self, mut frame: pb::RgbdFrame) -> Result<()> {
        self.held.frames += 1;
        // Strict decoding guarantees a camera and matching buffer sizes.
        let (width, height) = frame.camera.as_ref().map_or((0, 0), |c| (c.width, c.height));
        let gt =
            GroundTruth { frame_index: frame.frame_index, width, height, depth: Depth::of(&mut frame), rgb: frame.rgb };
        let index = frame.frame_index;
        self.held.ring.insert(index, gt);
        while self.held.ring.len() > FRAME_RING {
            self.held.ring.pop_first();
        }
        // The tracker may have announced this frame's keyframe first.
        match self.held.frame_keyframes.get(&index) {
            Some(&kf) => self.settle(kf),
            None => Ok(()),
        }
    }

    fn on_keyframe(&mut self, kf: &pb::Keyframe) -> Result<()> {
        self.held.keyframe_frames.insert(kf.keyframe_id, kf.frame_index);
        self.held.frame_keyframes.insert(kf.frame_index, kf.keyframe_id);
        self.settle(kf.keyframe_id)
    }

    fn on_assignment(&mut self, a: &pb::Assignment) -> Result<()> {
        let role = if a.role == pb::ViewRole::Test as i32 { Role::Test } else { Role::Train };
        let kf = a.keyframe_id;
        self.held.roles.insert(kf, role);
        if role == Role::Test {
            self.held.test_assigned.insert(kf);
        }
        self.settle(kf)
    }

    /// Keeps keyframe `kf`'s ground truth as far as its frame, its
    /// announcement and its role are known: a test view's for good, an
    /// unassigned one's until its role arrives, a training view's not at all.
    fn settle(&mut self, kf: u64) -> Result<()> {
        if self.test_views.contains(kf) {
            return Ok(());
        }
        let role = self.held.roles.get(&kf).copied();
        if role == Some(Role::Train) {
            self.held.awaiting.remove(&kf);
            return Ok(());
        }
        let Some(frame_index) = self.held.keyframe_frames.get(&kf) else { return Ok(()) };
        let Some(gt) = self.held.awaiting.remove(&kf).or_else(|| self.held.ring.get(frame_index).cloned()) else {
            return Ok(());
        };
        if role == Some(Role::Test) {
            let (view, pixels) = gt.split();
            self.test_views.insert(kf, view, pixels);
            // Within the budget: the newest stays in memory, the oldest go to the file.
            return self.test_views.make_resident(&[kf]).map_err(|e| self.store_error(&e));
        }
        self.held.awaiting.insert(kf, gt);
        if self.held.awaiting.len() > FRAME_RING {
            if let Some((old, _)) = self.held.awaiting.pop_first() {
                log::warn!("metrics: keyframe {old} got no train/test assignment while {FRAME_RING} newer keyframes came; its ground truth is dropped");
            }
        }
        Ok(())
    }

    fn store_error(&self, e: &std::io::Error) -> DataflowError {
        DataflowError::stage(
            NAME,
            format!("the temporary file of test views beyond stages.metrics.test_view_cache_mb failed: {e}"),
        )
    }

    /// Warns about each test view whose ground truth was never held.
    fn warn_unheld(&self) {
        for kf in self.held.test_assigned.iter().filter(|&&kf| !self.test_views.contains(kf)) {
            match self.held.keyframe_frames.get(kf) {
                Some(frame) => log::warn!(
                    "metrics: test view keyframe {kf} was not evaluated: its frame {frame} had left the latest {FRAME_RING} \
                     frames before the tracker announced it"
                ),
                None => log::warn!("metrics: test view keyframe {kf} was not evaluated: the tracker never announced it"),
            }
        }
    }

    fn on_view(&mut self, view: &pb::RenderedView, out: &mut Outbox) -> Result<()> {
        let kf = view.keyframe_id;
        let Some(&gt) = self.test_views.meta(kf) else {
            if self.held.test_assigned.contains(&kf) {
                log::warn!("metrics: rendered view of test keyframe {kf} skipped: its ground truth is not held");
            } else if self.held.keyframe_frames.contains_key(&kf) {
                log::warn!("metrics: rendered view of keyframe {kf} skipped: it is not a test view");
            } else {
                log::warn!("metrics: rendered view of unknown keyframe {kf} skipped");
            }
            return Ok(());
        };
        let (width, height) = view.camera.as_ref().map_or((0, 0), |c| (c.width, c.height));
        if (width, height) != (gt.width, gt.height) {
            return Err(DataflowError::stage(
                NAME,
                format!(
                    "rendered view of keyframe {kf} is {width}x{height} but its ground truth (frame {}) is {}x{}",
                    gt.frame_index, gt.width, gt.height
                ),
            ));
        }
        let depth = newton_msgs::codec::depth_from_bytes(&view.depth);
        self.test_views.make_resident(&[kf]).map_err(|e| self.store_error(&e))?;
        let truth = self.test_views.pixels(kf).map_err(|e| self.store_error(&e))?;
        let eval = Evaluation {
            psnr: psnr(&truth.rgb, &view.rgb),
            ssim: ssim(&truth.rgb, &view.rgb, width as usize, height as usize),
            l1_depth: l1_depth(&truth.depth, &depth),
        };
        if eval.ssim.is_nan() {
            log::warn!(
                "metrics: keyframe {kf}: SSIM is undefined for a {width}x{height} image (smaller than its 11x11 window)"
            );
        }
        let frame_index = gt.frame_index;
        self.held.evaluated.insert(kf, eval);
        out.emit(topics::METRICS_VIEW, |header| pb::ViewMetrics {
            header: Some(header),
            keyframe_id: kf,
            frame_index,
            psnr: eval.psnr,
            ssim: eval.ssim,
            has_lpips: false,
            lpips: 0.0,
            has_l1_depth: eval.l1_depth.is_some(),
            l1_depth: eval.l1_depth.unwrap_or(0.0),
            round: view.round,
        })
    }

    /// Why nothing was evaluated (empty when something was).
    fn note(&self) -> String {
        let note = if !self.held.evaluated.is_empty() {
            ""
        } else if !self.with_renderer {
            "no renderer in the pipeline: nothing to evaluate yet"
        } else if self.held.test_assigned.is_empty() {
            "no keyframe was assigned as a test view: nothing to evaluate"
        } else if self.test_views.is_empty() {
            "the ground-truth frames of the test views were not available: nothing was evaluated"
        } else {
            "no test view was rendered"
        };
        note.to_string()
    }
}

/// What the metrics stage consumes (the renders only when the pipeline
/// has a renderer) and publishes.
pub fn ports(with_renderer: bool) -> Ports {
    let mut inputs = vec![
        topics::INGEST_FRAMES.topic(),
        topics::TRACKER_KEYFRAME.topic(),
        topics::ALLOCATOR_MODELS.topic(),
        topics::ALLOCATOR_ASSIGNMENT.topic(),
    ];
    if with_renderer {
        inputs.push(topics::RENDERER_VIEW.topic());
    }
    Ports { inputs, outputs: vec![topics::METRICS_VIEW.topic(), topics::METRICS_SUMMARY.topic()] }
}

impl Stage for MetricsStage {
    fn name(&self) -> &str {
        NAME
    }

    fn inputs(&self) -> Vec<Topic> {
        ports(self.with_renderer).inputs
    }

    fn outputs(&self) -> Vec<Topic> {
        ports(self.with_renderer).outputs
    }

    fn role(&mut self) -> StageRole<'_> {
        StageRole::Consumer(self)
    }

    fn state(&mut self) -> Option<&mut dyn Stateful> {
        Some(self)
    }
}

impl Consumer for MetricsStage {
    fn on_message(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()> {
        if let Some(frame) = msg.read(topics::INGEST_FRAMES)? {
            return self.on_frame(frame);
        }
        if let Some(kf) = msg.read(topics::TRACKER_KEYFRAME)? {
            return self.on_keyframe(&kf);
        }
        if let Some(m) = msg.read(topics::ALLOCATOR_MODELS)? {
            self.held.models.insert(m.model_id);
            return Ok(());
        }
        if let Some(a) = msg.read(topics::ALLOCATOR_ASSIGNMENT)? {
            return self.on_assignment(&a);
        }
        if self.with_renderer {
            if let Some(view) = msg.read(topics::RENDERER_VIEW)? {
                return self.on_view(&view, out);
            }
        }
        Err(msg.not_an_input(NAME))
    }

    fn finish(&mut self, out: &mut Outbox) -> Result<()> {
        self.warn_unheld();
        let n = self.held.evaluated.len();
        let mean = |f: &dyn Fn(&Evaluation) -> f64| -> f64 {
            if n == 0 {
                0.0
            } else {
                self.held.evaluated.values().map(f).sum::<f64>() / n as f64
            }
        };
        let mean_psnr = mean(&|e| e.psnr);
        let mean_ssim = mean(&|e| e.ssim);
        let depths: Vec<f64> = self.held.evaluated.values().filter_map(|e| e.l1_depth).collect();
        let mean_l1_depth = if depths.is_empty() { 0.0 } else { depths.iter().sum::<f64>() / depths.len() as f64 };
        let summary = pb::MetricsSummary {
            header: None,
            frames: self.held.frames,
            keyframes: self.held.keyframe_frames.len() as u64,
            test_views: self.held.test_assigned.len() as u64,
            models: self.held.models.len() as u64,
            views_evaluated: n as u64,
            mean_psnr,
            mean_ssim,
            has_l1_depth: !depths.is_empty(),
            mean_l1_depth,
            has_lpips: false,
            mean_lpips: 0.0,
            note: self.note(),
        };
        out.emit(topics::METRICS_SUMMARY, |header| pb::MetricsSummary { header: Some(header), ..summary })
    }
}

impl Stateful for MetricsStage {
    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<()> {
        let fail = |e: bincode::Error| DataflowError::stage(NAME, format!("cannot save its state: {e}"));
        into.write_all(STATE_MAGIC).map_err(|e| fail(e.into()))?;
        bincode::serialize_into(&mut *into, &self.held).map_err(fail)?;
        bincode::serialize_into(&mut *into, &(self.test_views.len() as u64)).map_err(fail)?;
        for kf in self.test_views.ids() {
            let (Some(view), pixels) = (self.test_views.meta(kf), self.test_views.pixels(kf)) else { continue };
            let pixels = pixels.map_err(|e| self.store_error(&e))?;
            let gt = GroundTruth {
                frame_index: view.frame_index,
                width: view.width,
                height: view.height,
                rgb: pixels.rgb.clone(),
                depth: Depth::Metres(pixels.depth.clone()),
            };
            bincode::serialize_into(&mut *into, &(kf, gt)).map_err(fail)?;
        }
        Ok(())
    }

    fn restore_from(&mut self, from: &mut dyn std::io::Read) -> Result<()> {
        let damaged =
            |e: bincode::Error| DataflowError::stage(NAME, format!("cannot restore: the saved state is damaged ({e})"));
        let mut magic = [0u8; 8];
        if from.read_exact(&mut magic).is_err() || &magic != STATE_MAGIC {
            return Err(DataflowError::stage(
                NAME,
                "cannot restore: this is not a saved metric sink state of this newton's format (an older newton's?)",
            ));
        }
        let held: Held = bincode::deserialize_from(&mut *from).map_err(damaged)?;
        let n: u64 = bincode::deserialize_from(&mut *from).map_err(damaged)?;
        let mut test_views = ViewStore::new(self.test_view_cache_bytes);
        for _ in 0..n {
            let (kf, gt): (u64, GroundTruth) = bincode::deserialize_from(&mut *from).map_err(damaged)?;
            let (view, pixels) = gt.split();
            test_views.insert(kf, view, pixels);
            // Within the budget as they come.
            test_views.make_resident(&[]).map_err(|e| self.store_error(&e))?;
        }
        (self.held, self.test_views) = (held, test_views);
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use newton_msgs::codec::depth_to_bytes;

    const W: u32 = 16;
    const H: u32 = 12;

    fn header(stage: &str, seq: u64, stamp_ns: u64) -> pb::Header {
        pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, stage: stage.into(), seq, stamp_ns, consumed: vec![] }
    }

    fn camera() -> pb::Camera {
        pb::Camera { width: W, height: H, fx: 20.0, fy: 20.0, cx: 8.0, cy: 6.0 }
    }

    /// A deterministic test pattern for frame `i`, RGB values in 0..=200.
    fn rgb(i: u64) -> Vec<u8> {
        (0..(W * H * 3) as u64).map(|k| ((k * 7 + i * 13 + (k / 5) * (k % 11)) % 201) as u8).collect()
    }

    /// Depth with a hole in the first pixel.
    fn depth(i: u64) -> Vec<f32> {
        (0..(W * H) as u64).map(|k| if k == 0 { 0.0 } else { 1.0 + (k + i) as f32 * 0.01 }).collect()
    }

    /// Builds envelopes with per-topic sequence numbers, as a bus would.
    #[derive(Default)]
    struct Feed {
        seqs: BTreeMap<Topic, u64>,
    }

    impl Feed {
        fn env<M: newton_msgs::Message>(
            &mut self,
            topic: Topic,
            stamp_ns: u64,
            build: impl FnOnce(pb::Header) -> M,
        ) -> Envelope {
            let seq = self.seqs.entry(topic).or_insert(0);
            let s = *seq;
            *seq += 1;
            let msg = build(header(topic.stage, s, stamp_ns));
            Envelope { topic, seq: s, stamp_ns, payload: newton_msgs::encode(&msg).into() }
        }

        fn frame(&mut self, i: u64) -> Envelope {
            self.env(topics::INGEST_FRAMES.topic(), i * 100, |h| pb::RgbdFrame {
                header: Some(h),
                frame_index: i,
                camera: Some(camera()),
                rgb: rgb(i),
                depth: depth_to_bytes(&depth(i)),
                gt_pose: None,
                source: format!("frame{i}"),
                ..Default::default()
            })
        }

        /// Frame `i` with 16-bit depth (millimetres) instead of f32 metres.
        fn frame_u16(&mut self, i: u64) -> Envelope {
            let units: Vec<u8> = (0..(W * H) as u64).flat_map(|k| ((k * 7 + i) as u16).to_le_bytes()).collect();
            self.env(topics::INGEST_FRAMES.topic(), i * 100, |h| pb::RgbdFrame {
                header: Some(h),
                frame_index: i,
                camera: Some(camera()),
                rgb: rgb(i),
                depth_u16: units,
                depth_scale: 0.001,
                ..Default::default()
            })
        }

        fn keyframe(&mut self, id: u64, frame_index: u64) -> Envelope {
            self.env(topics::TRACKER_KEYFRAME.topic(), frame_index * 100, |h| pb::Keyframe {
                header: Some(h),
                keyframe_id: id,
                frame_index,
                frame_seq: frame_index,
                ..Default::default()
            })
        }

        fn model(&mut self, id: u64, anchor: u64, stamp: u64) -> Envelope {
            self.env(topics::ALLOCATOR_MODELS.topic(), stamp, |h| pb::ModelCreated {
                header: Some(h),
                model_id: id,
                anchor_keyframe_id: anchor,
                ..Default::default()
            })
        }

        fn assignment(&mut self, kf: u64, role: pb::ViewRole, stamp: u64) -> Envelope {
            self.env(topics::ALLOCATOR_ASSIGNMENT.topic(), stamp, |h| pb::Assignment {
                header: Some(h),
                keyframe_id: kf,
                primary_model: 0,
                extra_models: vec![],
                role: role as i32,
            })
        }

        fn view(
            &mut self,
            kf: u64,
            frame_index: u64,
            stamp: u64,
            rgb: Vec<u8>,
            depth: &[f32],
            camera: pb::Camera,
        ) -> Envelope {
            self.env(topics::RENDERER_VIEW.topic(), stamp, |h| pb::RenderedView {
                header: Some(h),
                keyframe_id: kf,
                frame_index,
                camera: Some(camera),
                rgb,
                depth: depth_to_bytes(depth),
                ..Default::default()
            })
        }
    }

    fn stage(with_renderer: bool) -> (MetricsStage, Outbox) {
        let s = MetricsStage::new(&MetricsConfig::default(), with_renderer).unwrap();
        let out = Outbox::new(s.name(), s.outputs());
        (s, out)
    }

    fn run(s: &mut MetricsStage, out: &mut Outbox, inputs: &[Envelope]) -> Vec<Envelope> {
        for env in inputs {
            out.consume(env);
            s.on_message(env, out).unwrap();
        }
        s.finish(out).unwrap();
        out.take()
    }

    fn views(outs: &[Envelope]) -> Vec<pb::ViewMetrics> {
        outs.iter()
            .filter(|e| e.topic == topics::METRICS_VIEW)
            .map(|e| newton_msgs::decode::<pb::ViewMetrics>(&e.topic.name(), &e.payload).unwrap())
            .collect()
    }

    fn summary(outs: &[Envelope]) -> pb::MetricsSummary {
        let s: Vec<_> = outs.iter().filter(|e| e.topic == topics::METRICS_SUMMARY).collect();
        assert_eq!(s.len(), 1);
        newton_msgs::decode::<pb::MetricsSummary>(&s[0].topic.name(), &s[0].payload).unwrap()
    }

    /// Frames 0..4, keyframes 0 (frame 0, train) and 1 (frame 2, test), one model.
    fn upstream(feed: &mut Feed) -> Vec<Envelope> {
        vec![
            feed.frame(0),
            feed.keyframe(0, 0),
            feed.model(0, 0, 0),
            feed.assignment(0, pb::ViewRole::Train, 0),
            feed.frame(1),
            feed.frame(2),
            feed.keyframe(1, 2),
            feed.assignment(1, pb::ViewRole::Test, 200),
            feed.frame(3),
        ]
    }

    #[test]
    fn config_parses_and_rejects_lpips_and_unknown_fields() {
        let cfg: MetricsConfig = serde_json::from_str(r#"{"kind": "standard"}"#).unwrap();
        assert_eq!(cfg.kind, MetricsKind::Standard);
        assert!(cfg.lpips_weights.is_none());
        assert!(MetricsStage::new(&cfg, true).is_ok());
        assert!(serde_json::from_str::<MetricsConfig>(r#"{"kind": "standard", "extra": 1}"#).is_err());
        assert!(serde_json::from_str::<MetricsConfig>(r#"{"kind": "Standard"}"#).is_err());

        let cfg: MetricsConfig = serde_json::from_str(r#"{"kind": "standard", "lpips_weights": "alex.pth"}"#).unwrap();
        match MetricsStage::new(&cfg, true) {
            Err(DataflowError::Config(m)) => assert!(m.contains("LPIPS (AlexNet) is not implemented yet"), "{m}"),
            Err(e) => panic!("wrong error {e}"),
            Ok(_) => panic!("LPIPS weights accepted"),
        }
    }

    #[test]
    fn topics_depend_on_the_renderer() {
        let (s, _) = stage(false);
        assert_eq!(s.name(), "metrics");
        assert_eq!(
            s.inputs(),
            vec![
                topics::INGEST_FRAMES.topic(),
                topics::TRACKER_KEYFRAME.topic(),
                topics::ALLOCATOR_MODELS.topic(),
                topics::ALLOCATOR_ASSIGNMENT.topic()
            ]
        );
        assert_eq!(s.outputs(), vec![topics::METRICS_VIEW.topic(), topics::METRICS_SUMMARY.topic()]);
        let (s, _) = stage(true);
        assert_eq!(s.inputs().last(), Some(&topics::RENDERER_VIEW.topic()));
        let inputs = s.inputs();
        assert!(inputs.windows(2).all(|w| w[0].order < w[1].order), "inputs in topic order");
    }

    #[test]
    fn without_renderer_only_counts() {
        let (mut s, mut out) = stage(false);
        let mut feed = Feed::default();
        let mut inputs = upstream(&mut feed);
        inputs.push(feed.model(1, 1, 300));
        let outs = run(&mut s, &mut out, &inputs);
        assert!(views(&outs).is_empty());
        let m = summary(&outs);
        assert_eq!((m.frames, m.keyframes, m.test_views, m.models, m.views_evaluated), (4, 2, 1, 2, 0));
        assert!(!m.has_lpips && !m.has_l1_depth);
        assert_eq!(m.note, "no renderer in the pipeline: nothing to evaluate yet");
        let h = m.header.unwrap();
        assert_eq!((h.stage.as_str(), h.seq, h.stamp_ns), ("metrics", 0, 300));
        // A rendered view is not an input of this stage.
        let env = feed.view(1, 2, 400, rgb(2), &depth(2), camera());
        assert!(s.on_message(&env, &mut out).is_err());
    }

    #[test]
    fn rendered_views_are_compared_with_their_ground_truth() {
        let (mut s, mut out) = stage(true);
        let mut feed = Feed::default();
        let mut inputs = upstream(&mut feed);
        // Exactly the ground truth.
        inputs.push(feed.view(1, 2, 400, rgb(2), &depth(2), camera()));
        // Views of a training keyframe and of an unknown one are skipped.
        inputs.push(feed.view(0, 0, 400, rgb(0), &depth(0), camera()));
        inputs.push(feed.view(99, 0, 400, rgb(0), &depth(0), camera()));
        // Every colour sample 5 brighter, every depth 0.5 m further.
        let brighter: Vec<u8> = rgb(2).iter().map(|v| v + 5).collect();
        let further: Vec<f32> = depth(2).iter().map(|d| d + 0.5).collect();
        inputs.push(feed.view(1, 2, 500, brighter.clone(), &further, camera()));
        let outs = run(&mut s, &mut out, &inputs);

        let v = views(&outs);
        assert_eq!(v.len(), 2);
        assert_eq!((v[0].keyframe_id, v[0].frame_index), (1, 2));
        assert_eq!(v[0].psnr, f64::INFINITY);
        assert!((v[0].ssim - 1.0).abs() < 1e-12);
        assert!(v[0].has_l1_depth && v[0].l1_depth == 0.0);
        assert!(!v[0].has_lpips);
        let h = v[0].header.as_ref().unwrap();
        assert_eq!((h.seq, h.stamp_ns), (0, 400));
        assert!(h.consumed.iter().any(|c| c.topic == "renderer/view" && c.seq == 0), "{:?}", h.consumed);

        let expected_psnr = 20.0 * (255.0f64 / 5.0).log10();
        assert!((v[1].psnr - expected_psnr).abs() < 1e-12, "{}", v[1].psnr);
        let expected_ssim = ssim(&rgb(2), &brighter, W as usize, H as usize);
        assert!(expected_ssim < 1.0);
        assert_eq!(v[1].ssim, expected_ssim);
        assert!((v[1].l1_depth - 0.5).abs() < 1e-6, "{}", v[1].l1_depth);
        assert_eq!(v[1].header.as_ref().unwrap().seq, 1);

        // The summary describes the latest evaluation of each test view.
        let m = summary(&outs);
        assert_eq!((m.frames, m.keyframes, m.test_views, m.models, m.views_evaluated), (4, 2, 1, 1, 1));
        assert_eq!(m.mean_psnr, v[1].psnr);
        assert_eq!(m.mean_ssim, v[1].ssim);
        assert!(m.has_l1_depth && m.mean_l1_depth == v[1].l1_depth);
        assert!(!m.has_lpips);
        assert_eq!(m.note, "");
        assert_eq!(m.header.unwrap().stamp_ns, 500);
    }

    #[test]
    fn means_over_several_views_and_missing_depth() {
        let (mut s, mut out) = stage(true);
        let mut feed = Feed::default();
        let mut inputs = upstream(&mut feed);
        inputs.push(feed.keyframe(2, 3));
        inputs.push(feed.assignment(2, pb::ViewRole::Test, 300));
        inputs.push(feed.view(1, 2, 400, rgb(2), &depth(2), camera()));
        // Keyframe 2 rendered 3 off everywhere.
        let off: Vec<u8> = rgb(3).iter().map(|v| v + 3).collect();
        inputs.push(feed.view(2, 3, 400, off, &depth(3), camera()));
        let outs = run(&mut s, &mut out, &inputs);
        let m = summary(&outs);
        assert_eq!((m.test_views, m.views_evaluated), (2, 2));
        assert_eq!(m.mean_psnr, f64::INFINITY);
        assert_eq!(m.mean_l1_depth, 0.0);

        // A ground truth without any valid depth: no L1 depth anywhere.
        let (mut s, mut out) = stage(true);
        let mut feed = Feed::default();
        let frame = feed.env(topics::INGEST_FRAMES.topic(), 0, |h| pb::RgbdFrame {
            header: Some(h),
            frame_index: 0,
            camera: Some(camera()),
            rgb: rgb(0),
            depth: depth_to_bytes(&vec![0.0; (W * H) as usize]),
            ..Default::default()
        });
        let off: Vec<u8> = rgb(0).iter().map(|v| v + 5).collect();
        let inputs = vec![
            frame,
            feed.keyframe(0, 0),
            feed.assignment(0, pb::ViewRole::Test, 0),
            feed.view(0, 0, 0, off, &depth(0), camera()),
        ];
        let outs = run(&mut s, &mut out, &inputs);
        let v = views(&outs);
        assert_eq!(v.len(), 1);
        assert!(!v[0].has_l1_depth);
        let m = summary(&outs);
        assert_eq!(m.views_evaluated, 1);
        assert!(!m.has_l1_depth);
        assert!((m.mean_psnr - 20.0 * 51f64.log10()).abs() < 1e-12);
    }

    #[test]
    fn size_mismatch_is_an_error_naming_the_keyframe() {
        let (mut s, mut out) = stage(true);
        let mut feed = Feed::default();
        for env in upstream(&mut feed) {
            out.consume(&env);
            s.on_message(&env, &mut out).unwrap();
        }
        let small = pb::Camera { width: W - 1, ..camera() };
        let n = ((W - 1) * H) as usize;
        let env = feed.view(1, 2, 400, vec![0; n * 3], &vec![1.0; n], small);
        out.consume(&env);
        let e = s.on_message(&env, &mut out).unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, DataflowError::Stage { .. }), "{e:?}");
        assert!(text.contains("metrics") && text.contains("keyframe 1") && text.contains("15x12"), "{text}");
    }

    #[test]
    fn malformed_input_is_a_decode_error() {
        let (mut s, mut out) = stage(true);
        let mut feed = Feed::default();
        let mut env = feed.frame(0);
        let mut bytes = env.payload.to_vec();
        bytes.extend_from_slice(&[0x98, 0x06, 0x01]);
        env.payload = bytes.into();
        out.consume(&env);
        match s.on_message(&env, &mut out) {
            Err(DataflowError::Decode(e)) => assert_eq!((e.topic.as_str(), e.seq), ("ingest/frames", Some(0))),
            other => panic!("expected a decode error, got {other:?}"),
        }
    }

    #[test]
    fn ground_truth_outside_the_ring_is_skipped() {
        let (mut s, mut out) = stage(true);
        let mut feed = Feed::default();
        let mut inputs = vec![feed.frame(0)];
        for i in 1..=FRAME_RING as u64 {
            inputs.push(feed.frame(i));
        }
        // Frame 0 has left the ring by the time the tracker announces it.
        inputs.push(feed.keyframe(0, 0));
        inputs.push(feed.assignment(0, pb::ViewRole::Test, 6400));
        inputs.push(feed.view(0, 0, 6400, rgb(0), &depth(0), camera()));
        let outs = run(&mut s, &mut out, &inputs);
        assert!(views(&outs).is_empty());
        let m = summary(&outs);
        assert_eq!((m.frames, m.test_views, m.views_evaluated), (65, 1, 0));
        assert!(m.note.contains("not available"), "{}", m.note);

        let (mut s, mut out) = stage(true);
        let mut inputs = upstream(&mut Feed::default());
        inputs.truncate(inputs.len() - 1);
        let outs = run(&mut s, &mut out, &inputs);
        assert_eq!(summary(&outs).note, "no test view was rendered");

        let (mut s, mut out) = stage(true);
        let mut feed = Feed::default();
        let outs = run(&mut s, &mut out, &[feed.frame(0), feed.keyframe(0, 0)]);
        assert!(summary(&outs).note.contains("no keyframe was assigned as a test view"));
    }

    /// Live mode's orders: the assignment many frames after the keyframe,
    /// or before the tracker's announcement, or the announcement before
    /// the frame itself. Every test view is still evaluated, and training
    /// views' ground truth is not kept.
    #[test]
    fn test_views_are_held_whatever_the_order_of_topics() {
        let mut feed = Feed::default();
        let mut inputs = vec![feed.frame(0), feed.keyframe(0, 0), feed.frame(1), feed.keyframe(1, 1)];
        // Keyframe 2 is assigned before the tracker announces it.
        inputs.push(feed.assignment(2, pb::ViewRole::Test, 200));
        inputs.push(feed.frame(2));
        inputs.push(feed.keyframe(2, 2));
        // Keyframe 3 is announced before its frame arrives.
        inputs.push(feed.keyframe(3, 3));
        inputs.push(feed.frame(3));
        for i in 4..=2 * FRAME_RING as u64 {
            inputs.push(feed.frame(i));
        }
        // Keyframes 0 and 3 are assigned long after their frames left the ring.
        inputs.push(feed.assignment(0, pb::ViewRole::Test, 9000));
        inputs.push(feed.assignment(1, pb::ViewRole::Train, 9000));
        inputs.push(feed.assignment(3, pb::ViewRole::Test, 9000));
        for (kf, frame) in [(0, 0), (1, 1), (2, 2), (3, 3)] {
            inputs.push(feed.view(kf, frame, 9100, rgb(frame), &depth(frame), camera()));
        }
        let (mut s, mut out) = stage(true);
        let outs = run(&mut s, &mut out, &inputs);
        let evaluated: Vec<u64> = views(&outs).iter().map(|v| v.keyframe_id).collect();
        assert_eq!(evaluated, [0, 2, 3]);
        assert!(!s.test_views.contains(1) && s.held.awaiting.is_empty());
        let m = summary(&outs);
        assert_eq!((m.test_views, m.views_evaluated), (3, 3));
    }

    /// Three test views, each rendered twice (exactly, then darker).
    fn three_test_views(feed: &mut Feed) -> Vec<Envelope> {
        let mut inputs = vec![];
        for i in 0..6 {
            inputs.push(feed.frame(i));
            inputs.push(feed.keyframe(i, i));
            let role = if i % 2 == 0 { pb::ViewRole::Test } else { pb::ViewRole::Train };
            inputs.push(feed.assignment(i, role, i * 100));
        }
        for (round, stamp) in [(0, 700), (1, 800)] {
            for i in [0, 2, 4] {
                let rgb: Vec<u8> = rgb(i).iter().map(|v| v / (1 + round)).collect();
                inputs.push(feed.view(i, i, stamp, rgb, &depth(i), camera()));
            }
        }
        inputs
    }

    #[test]
    fn the_metrics_do_not_depend_on_the_test_view_cache_nor_on_a_restore_between() {
        let inputs = three_test_views(&mut Feed::default());
        let (mut all_in_memory, mut out) = stage(true);
        let want = run(&mut all_in_memory, &mut out, &inputs);
        assert_eq!(views(&want).len(), 6);
        assert_eq!(all_in_memory.test_views.stats().written, 0);

        let in_file = MetricsConfig { test_view_cache_mb: 0.0, ..MetricsConfig::default() };
        let mut s = MetricsStage::new(&in_file, true).unwrap();
        let mut out = Outbox::new(s.name(), s.outputs());
        assert_eq!(run(&mut s, &mut out, &inputs), want);
        let stats = s.test_views.stats();
        assert_eq!((stats.written, stats.read_back), (3, 0), "every test view waited in the file: {stats:?}");

        // Saved after the first round, with the test views in the file,
        // and restored into a new stage: the same outputs.
        let half = inputs.len() - 3;
        let mut s = MetricsStage::new(&in_file, true).unwrap();
        let mut out = Outbox::new(s.name(), s.outputs());
        for env in &inputs[..half] {
            out.consume(env);
            s.on_message(env, &mut out).unwrap();
        }
        let mut saved = Vec::new();
        s.snapshot(&mut saved).unwrap();
        let mut restored = MetricsStage::new(&in_file, true).unwrap();
        restored.restore_from(&mut saved.as_slice()).unwrap();
        let mut outs = out.take();
        outs.extend(run(&mut restored, &mut out, &inputs[half..]));
        assert_eq!(outs, want);

        assert!(restored.restore_from(&mut &saved[1..]).is_err(), "a damaged state is refused");
        let bad = MetricsConfig { test_view_cache_mb: -1.0, ..MetricsConfig::default() };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("stages.metrics.test_view_cache_mb"), "{err}");
    }

    #[test]
    fn sixteen_bit_depth_is_compared_in_metres() {
        let mut feed = Feed::default();
        let truth: Vec<f32> =
            (0..(W * H) as u64).map(|k| newton_msgs::codec::depth_of_unit((k * 7 + 1) as u16, 0.001)).collect();
        let further: Vec<f32> = truth.iter().map(|&d| if d > 0.0 { d + 0.25 } else { 0.5 }).collect();
        let inputs = vec![
            feed.frame_u16(1),
            feed.keyframe(0, 1),
            feed.assignment(0, pb::ViewRole::Test, 100),
            feed.view(0, 1, 200, rgb(1), &truth, camera()),
            feed.view(0, 1, 300, rgb(1), &further, camera()),
        ];
        let (mut s, mut out) = stage(true);
        let v = views(&run(&mut s, &mut out, &inputs));
        assert_eq!(v.len(), 2);
        assert!(v[0].has_l1_depth && v[0].l1_depth == 0.0, "{}", v[0].l1_depth);
        // Pixel 0 (unit 1 = 1 mm) is measured too; only 0 units are not.
        assert!((v[1].l1_depth - 0.25).abs() < 1e-6, "{}", v[1].l1_depth);
    }

    #[test]
    fn outputs_depend_only_on_inputs() {
        let make = || {
            let mut feed = Feed::default();
            let mut inputs = upstream(&mut feed);
            let off: Vec<u8> = rgb(2).iter().map(|v| v / 2).collect();
            inputs.push(feed.view(1, 2, 400, off, &depth(1), camera()));
            inputs
        };
        let (mut a, mut out_a) = stage(true);
        let (mut b, mut out_b) = stage(true);
        let outs_a = run(&mut a, &mut out_a, &make());
        let outs_b = run(&mut b, &mut out_b, &make());
        assert_eq!(outs_a.len(), 2);
        assert_eq!(outs_a, outs_b);
    }
}
