//! The topic table: every key of the dataflow is built here and nowhere else.
//!
//! A topic is `newton/<run>/<stage>/<output>`. The order of [`ALL`] is the
//! "topic order" of the determinism contract: messages with equal stamps are
//! merged, recorded and replayed in this order.
//!
//! Each table entry is a [`Typed`] topic: it knows the Rust type of its
//! message, so a stage publishes only that type on it
//! (`Outbox::emit(topics::TRACKER_KEYFRAME, ..)` takes a `pb::Keyframe`)
//! and reads it back with [`Typed::decode`] (or the dataflow's
//! `Envelope::read`) without naming the type again. [`ALL`] and every
//! lookup hold the untyped [`Topic`] the wire and the recorder need.
//!
//! A stage split into workers (the trainer) runs one instance per worker,
//! named `<stage>.<k>` (k = 1..=n): each publishes the stage's outputs under
//! its own name (`trainer.2/snapshot`), with its own sequence numbers and
//! watermark. Instance 0 is the stage itself, unsplit.

use crate::codec::{DecodeError, Message};
use crate::{foxglove as fg, pb};
use std::marker::PhantomData;

/// One output of one stage, with the protobuf message it carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Topic {
    /// Position in [`ALL`]; the tie-breaker after the stamp.
    pub order: u16,
    /// Worker of a split stage (1..=n), or 0; the tie-breaker after `order`.
    pub instance: u16,
    pub stage: &'static str,
    pub output: &'static str,
    /// Fully qualified protobuf message name (the MCAP schema name).
    pub schema: &'static str,
    /// Whether the message starts with a NEWTON `Header` (false for the
    /// Foxglove mirrors, which exist for viewers only).
    pub has_header: bool,
}

impl Topic {
    /// The same output, published by worker `k` of its stage (0: unsplit).
    pub const fn of_instance(self, k: u16) -> Topic {
        Topic { instance: k, ..self }
    }

    /// Whether this is `output`, published by any worker of its stage.
    pub fn is(&self, output: impl Into<Topic>) -> bool {
        self.order == output.into().order
    }

    /// The participant that publishes it: `trainer`, or `trainer.2`.
    pub fn producer(&self) -> String {
        instance_name(self.stage, self.instance)
    }

    /// The producer's watermark topic.
    pub fn producer_watermark(&self) -> Option<Topic> {
        watermark_of(self.stage).map(|w| w.of_instance(self.instance))
    }

    /// The part after `newton/<run>/`, as written in causal cuts.
    pub fn name(&self) -> String {
        format!("{}/{}", self.producer(), self.output)
    }

    /// The full zenoh key / MCAP topic for run `run`.
    pub fn key(&self, run: &str) -> String {
        format!("{}/{}", run_prefix(run), self.name())
    }

    pub fn is_watermark(&self) -> bool {
        self.output == WATERMARK_OUTPUT
    }
}

const WATERMARK_OUTPUT: &str = "watermark";

/// A [`Topic`] and the message it carries: the constants of the table. It
/// dereferences to its [`Topic`] and compares equal to it.
pub struct Typed<M> {
    topic: Topic,
    message: PhantomData<fn() -> M>,
}

impl<M> Typed<M> {
    const fn new(topic: Topic) -> Self {
        Typed { topic, message: PhantomData }
    }

    /// The untyped topic (what envelopes, lookups and [`ALL`] hold).
    pub const fn topic(self) -> Topic {
        self.topic
    }

    /// The same output, published by worker `k` of its stage (0: unsplit).
    pub const fn of_instance(self, k: u16) -> Self {
        Typed::new(self.topic.of_instance(k))
    }
}

impl<M: Message> Typed<M> {
    /// Decodes `payload`, received on `topic`, as this topic's message
    /// (strictly, [`crate::decode`]); an error if `topic` is another output
    /// (any worker of this one's stage is this output).
    pub fn decode(self, topic: Topic, payload: &[u8]) -> Result<M, DecodeError> {
        if !topic.is(self) {
            return Err(DecodeError {
                topic: topic.name(),
                seq: None,
                reason: format!("read as {} ({}), which it is not", self.name(), self.schema),
            });
        }
        crate::decode(&topic.name(), payload)
    }
}

// By hand: derives would ask `M` for the same traits, and M is only a marker.
impl<M> Clone for Typed<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M> Copy for Typed<M> {}

impl<M> std::fmt::Debug for Typed<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.topic.fmt(f)
    }
}

impl<M> std::ops::Deref for Typed<M> {
    type Target = Topic;
    fn deref(&self) -> &Topic {
        &self.topic
    }
}

impl<M> From<Typed<M>> for Topic {
    fn from(t: Typed<M>) -> Topic {
        t.topic
    }
}

impl<M> PartialEq<Typed<M>> for Topic {
    fn eq(&self, other: &Typed<M>) -> bool {
        *self == other.topic
    }
}

impl<M> PartialEq<Topic> for Typed<M> {
    fn eq(&self, other: &Topic) -> bool {
        self.topic == *other
    }
}

/// Makes one [`Typed`] constant per line and [`ALL`], in the order
/// written: a topic's `order` is its line's position, so the table is never
/// numbered by hand. `schema_names` (tests) pairs each topic with its
/// type's protobuf name, which must be the schema the line spells.
macro_rules! topics {
    ($( $id:ident = $stage:literal, $output:literal, $msg:ty, $schema:literal, $hdr:literal; )*) => {
        /// Positions in the table.
        #[allow(non_camel_case_types, clippy::upper_case_acronyms)]
        #[repr(u16)]
        enum Position { $( $id ),* }
        $( pub const $id: Typed<$msg> = Typed::new(Topic { order: Position::$id as u16, instance: 0, stage: $stage, output: $output, schema: $schema, has_header: $hdr }); )*
        /// Every topic, in topic order.
        pub const ALL: &[Topic] = &[ $( $id.topic() ),* ];
        #[cfg(test)]
        fn schema_names() -> Vec<(Topic, String)> {
            vec![ $( ($id.topic(), <$msg as prost::Name>::full_name()) ),* ]
        }
    };
}

// The wire table: each stage's outputs, its watermark last. A new topic
// goes with its stage's lines; its position is its place in the order.
topics! {
    INGEST_FRAMES = "ingest", "frames", pb::RgbdFrame, "newton.RgbdFrame", true;
    INGEST_STATUS = "ingest", "status", pb::IngestStatus, "newton.IngestStatus", true;
    INGEST_IMAGE = "ingest", "image", fg::RawImage, "foxglove.RawImage", false;
    INGEST_DEPTH = "ingest", "depth", fg::RawImage, "foxglove.RawImage", false;
    INGEST_CALIBRATION = "ingest", "calibration", fg::CameraCalibration, "foxglove.CameraCalibration", false;
    INGEST_GT_POSE = "ingest", "gt_pose", fg::FrameTransform, "foxglove.FrameTransform", false;
    INGEST_WATERMARK = "ingest", "watermark", pb::Watermark, "newton.Watermark", true;
    TRACKER_KEYFRAME = "tracker", "keyframe", pb::Keyframe, "newton.Keyframe", true;
    TRACKER_POSES = "tracker", "poses", pb::PoseSnapshot, "newton.PoseSnapshot", true;
    TRACKER_STATUS = "tracker", "status", pb::TrackerStatus, "newton.TrackerStatus", true;
    TRACKER_CAMERA = "tracker", "camera", fg::PoseInFrame, "foxglove.PoseInFrame", false;
    TRACKER_WATERMARK = "tracker", "watermark", pb::Watermark, "newton.Watermark", true;
    ALLOCATOR_MODELS = "allocator", "models", pb::ModelCreated, "newton.ModelCreated", true;
    ALLOCATOR_ASSIGNMENT = "allocator", "assignment", pb::Assignment, "newton.Assignment", true;
    ALLOCATOR_WATERMARK = "allocator", "watermark", pb::Watermark, "newton.Watermark", true;
    TRAINER_SNAPSHOT = "trainer", "snapshot", pb::TrainerSnapshot, "newton.TrainerSnapshot", true;
    TRAINER_PROGRESS = "trainer", "progress", pb::TrainerProgress, "newton.TrainerProgress", true;
    TRAINER_HANDOFF = "trainer", "handoff", pb::TrainerSnapshot, "newton.TrainerSnapshot", true;
    TRAINER_WATERMARK = "trainer", "watermark", pb::Watermark, "newton.Watermark", true;
    RENDERER_VIEW = "renderer", "view", pb::RenderedView, "newton.RenderedView", true;
    RENDERER_WATERMARK = "renderer", "watermark", pb::Watermark, "newton.Watermark", true;
    METRICS_VIEW = "metrics", "view", pb::ViewMetrics, "newton.ViewMetrics", true;
    METRICS_SUMMARY = "metrics", "summary", pb::MetricsSummary, "newton.MetricsSummary", true;
    METRICS_WATERMARK = "metrics", "watermark", pb::Watermark, "newton.Watermark", true;
    EXTERNAL_KEYFRAME = "external", "keyframe", pb::Keyframe, "newton.Keyframe", true;
    EXTERNAL_POSES = "external", "poses", pb::PoseSnapshot, "newton.PoseSnapshot", true;
    EXTERNAL_WATERMARK = "external", "watermark", pb::Watermark, "newton.Watermark", true;
}

/// Topics only a viewer's copy carries (`newton export RUN.mcap --foxglove
/// VIEW.mcap`): the renders and the keyframe poses in Foxglove schemas, so
/// Foxglove and Rerun show them. No stage publishes them, so they are not
/// in [`ALL`]; their order follows it.
pub const VIEW_RENDER_IMAGE: Topic = Topic {
    order: ALL.len() as u16,
    instance: 0,
    stage: "renderer",
    output: "image",
    schema: "foxglove.RawImage",
    has_header: false,
};
/// See [`VIEW_RENDER_IMAGE`]: the render's depth.
pub const VIEW_RENDER_DEPTH: Topic = Topic { order: ALL.len() as u16 + 1, output: "depth", ..VIEW_RENDER_IMAGE };
/// See [`VIEW_RENDER_IMAGE`]: every keyframe's pose (`world` to
/// `keyframe_<id>`) when it is made and after each pose update.
pub const VIEW_KEYFRAMES: Topic = Topic {
    order: ALL.len() as u16 + 2,
    stage: "tracker",
    output: "keyframes",
    schema: "foxglove.FrameTransform",
    ..VIEW_RENDER_IMAGE
};
/// See [`VIEW_RENDER_IMAGE`]: the tracked camera (`world` to `camera`, the
/// frame of the ingested images), at every frame.
pub const VIEW_CAMERA: Topic = Topic { order: ALL.len() as u16 + 3, output: "camera_frame", ..VIEW_KEYFRAMES };
/// See [`VIEW_RENDER_IMAGE`]: the held-out frame a render is compared with,
/// published beside each render with the same stamp.
pub const VIEW_RENDER_TRUTH: Topic = Topic { order: ALL.len() as u16 + 4, output: "truth", ..VIEW_RENDER_IMAGE };
/// See [`VIEW_RENDER_IMAGE`]: every model so far as a scene entity, at
/// each model's creation. Its schema's descriptor is Foxglove's own, not
/// in [`crate::file_descriptor_set`].
pub const VIEW_SCENE: Topic = Topic {
    order: ALL.len() as u16 + 5,
    stage: "allocator",
    output: "scene",
    schema: "foxglove.SceneUpdate",
    ..VIEW_RENDER_IMAGE
};
/// Every topic a viewer's copy adds, in topic order.
pub const VIEW_TOPICS: &[Topic] =
    &[VIEW_RENDER_IMAGE, VIEW_RENDER_DEPTH, VIEW_KEYFRAMES, VIEW_CAMERA, VIEW_RENDER_TRUTH, VIEW_SCENE];

/// Stages that may be split into workers (`<stage>.<k>` instances).
pub const SPLITTABLE: &[&str] = &["trainer"];

/// At most this many workers per split stage.
pub const MAX_INSTANCES: u16 = 64;

/// `trainer` for instance 0, `trainer.2` for worker 2.
pub fn instance_name(stage: &str, instance: u16) -> String {
    if instance == 0 {
        stage.to_string()
    } else {
        format!("{stage}.{instance}")
    }
}

/// The instances of a stage run as `workers` workers: 0 alone when it is
/// not split (`workers` <= 1), else 1..=workers.
pub fn instances(workers: u16) -> std::ops::RangeInclusive<u16> {
    if workers <= 1 {
        0..=0
    } else {
        1..=workers
    }
}

/// Splits a participant name into its stage and instance: `trainer.2` is
/// (`trainer`, 2), `tracker` is (`tracker`, 0). None for a malformed
/// instance, or one of a stage that is not split.
pub fn split_instance(name: &str) -> Option<(&str, u16)> {
    match name.split_once('.') {
        None => Some((name, 0)),
        Some((stage, k)) => {
            let k: u16 = k.parse().ok()?;
            (SPLITTABLE.contains(&stage) && (1..=MAX_INSTANCES).contains(&k)).then_some((stage, k))
        }
    }
}

/// A tracker in another process (any language) publishes on `external/*`
/// (Keyframe, PoseSnapshot and a Watermark after each ingest step, with the
/// same headers and (seq, stamp) attachments as our stages); the tracker
/// stage of kind `external` validates and forwards it.
pub const EXTERNAL: &str = "external";

/// `newton/<run>`: everything a run publishes lives under it.
pub fn run_prefix(run: &str) -> String {
    format!("newton/{run}")
}

/// Key expression matching every topic of a run (what the recorder records).
pub fn run_wildcard(run: &str) -> String {
    format!("{}/**", run_prefix(run))
}

/// Liveliness token a participant declares once its subscribers are up.
pub fn presence_key(run: &str, participant: &str) -> String {
    format!("newton-presence/{run}/{participant}")
}

/// Where a participant says it is busy inside a long step (outside the
/// run's topics: never recorded).
pub fn heartbeat_key(run: &str, participant: &str) -> String {
    format!("newton-heartbeat/{run}/{participant}")
}

/// Key expression matching every participant's heartbeat of a run.
pub fn heartbeat_wildcard(run: &str) -> String {
    format!("newton-heartbeat/{run}/*")
}

/// Where a participant answers queries (zenoh `get`; the renderer renders
/// any pose). Outside `newton/<run>/**`, so never recorded.
pub fn query_key(run: &str, participant: &str) -> String {
    format!("newton-query/{run}/{participant}")
}

/// Key expression matching every participant's presence token of a run.
pub fn presence_wildcard(run: &str) -> String {
    format!("newton-presence/{run}/*")
}

/// Every topic a stage (or a worker, `trainer.2`) publishes, in topic order.
pub fn outputs_of(participant: &str) -> Vec<Topic> {
    let Some((stage, k)) = split_instance(participant) else { return Vec::new() };
    ALL.iter().copied().filter(|t| t.stage == stage).map(|t| t.of_instance(k)).collect()
}

/// The watermark topic of a stage or worker, if it exists.
pub fn watermark_of(participant: &str) -> Option<Topic> {
    outputs_of(participant).into_iter().find(|t| t.is_watermark())
}

/// Looks a topic up by its short name (`ingest/frames`, `trainer.2/snapshot`).
pub fn by_name(name: &str) -> Option<Topic> {
    let (producer, output) = name.split_once('/')?;
    outputs_of(producer).into_iter().find(|t| t.output == output)
}

/// Looks a topic up by its full key for run `run`.
pub fn by_key(run: &str, key: &str) -> Option<Topic> {
    let rest = key.strip_prefix(&run_prefix(run))?.strip_prefix('/')?;
    by_name(rest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_is_position_and_names_are_unique() {
        for (i, t) in ALL.iter().enumerate() {
            assert_eq!(t.order as usize, i);
            assert_eq!(by_name(&t.name()), Some(*t));
            assert_eq!(by_key("r1", &t.key("r1")), Some(*t));
        }
        for t in ALL {
            assert!(watermark_of(t.stage).is_some(), "{} has no watermark", t.stage);
        }
        assert_eq!(INGEST_FRAMES.key("default"), "newton/default/ingest/frames");
        assert_eq!(by_key("other", &INGEST_FRAMES.key("default")), None);
    }

    #[test]
    fn workers_publish_under_their_own_names() {
        let t = TRAINER_SNAPSHOT.of_instance(2).topic();
        assert_eq!(t.name(), "trainer.2/snapshot");
        assert_eq!(by_name("trainer.2/snapshot"), Some(t));
        assert_eq!(by_key("r", &t.key("r")), Some(t));
        assert_eq!(watermark_of("trainer.2"), Some(TRAINER_WATERMARK.of_instance(2).topic()));
        assert_eq!(t.producer_watermark(), watermark_of("trainer.2"));
        assert!(
            TRAINER_SNAPSHOT.topic() < t && t < TRAINER_PROGRESS.topic(),
            "instances sort right after their output"
        );
        for bad in ["trainer.0", "trainer.x", "tracker.2", "trainer.65"] {
            assert_eq!(watermark_of(bad), None, "{bad}");
        }
    }

    #[test]
    fn each_topics_schema_is_its_message_types_protobuf_name() {
        let names = schema_names();
        assert_eq!(names.len(), ALL.len());
        for (topic, name) in names {
            assert_eq!(topic.schema, name, "{}", topic.name());
        }
    }

    #[test]
    fn a_typed_topic_decodes_its_own_message_and_refuses_another_topics() {
        let header = pb::Header { schema_version: crate::SCHEMA_VERSION, seq: 3, ..Default::default() };
        let kf = pb::Keyframe { header: Some(header), keyframe_id: 7, ..Default::default() };
        let bytes = crate::encode(&kf);
        assert_eq!(TRACKER_KEYFRAME.decode(TRACKER_KEYFRAME.topic(), &bytes), Ok(kf.clone()));
        // The same bytes are a valid Keyframe, but not what ALLOCATOR_MODELS carries.
        let e = ALLOCATOR_MODELS.decode(TRACKER_KEYFRAME.topic(), &bytes).unwrap_err();
        assert!(e.to_string().contains("read as allocator/models"), "{e}");
        // Any worker's copy of an output is that output.
        let snap = pb::TrainerSnapshot { header: kf.header, ..Default::default() };
        let got = TRAINER_SNAPSHOT.decode(TRAINER_SNAPSHOT.of_instance(2).topic(), &crate::encode(&snap));
        assert_eq!(got, Ok(snap));
    }
}
