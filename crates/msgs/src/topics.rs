//! The topic table: every key of the dataflow is built here and nowhere else.
//!
//! A topic is `newton/<run>/<stage>/<output>`. The order of [`ALL`] is the
//! "topic order" of the determinism contract: messages with equal stamps are
//! merged, recorded and replayed in this order.

/// One output of one stage, with the protobuf message it carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Topic {
    /// Position in [`ALL`]; the tie-breaker after the stamp.
    pub order: u16,
    pub stage: &'static str,
    pub output: &'static str,
    /// Fully qualified protobuf message name (the MCAP schema name).
    pub schema: &'static str,
    /// Whether the message starts with a NEWTON `Header` (false for the
    /// Foxglove mirrors, which exist for viewers only).
    pub has_header: bool,
}

impl Topic {
    /// The part after `newton/<run>/`, as written in causal cuts.
    pub fn name(&self) -> String {
        format!("{}/{}", self.stage, self.output)
    }

    /// The full zenoh key / MCAP topic for run `run`.
    pub fn key(&self, run: &str) -> String {
        format!("{}/{}/{}", run_prefix(run), self.stage, self.output)
    }

    pub fn is_watermark(&self) -> bool {
        self.output == WATERMARK_OUTPUT
    }
}

const WATERMARK_OUTPUT: &str = "watermark";

macro_rules! topics {
    ($( $id:ident = $order:literal, $stage:literal, $output:literal, $schema:literal, $hdr:literal; )*) => {
        $( pub const $id: Topic = Topic { order: $order, stage: $stage, output: $output, schema: $schema, has_header: $hdr }; )*
        /// Every topic, in topic order.
        pub const ALL: &[Topic] = &[ $( $id ),* ];
    };
}

topics! {
    INGEST_FRAMES = 0, "ingest", "frames", "newton.RgbdFrame", true;
    INGEST_STATUS = 1, "ingest", "status", "newton.IngestStatus", true;
    INGEST_IMAGE = 2, "ingest", "image", "foxglove.RawImage", false;
    INGEST_DEPTH = 3, "ingest", "depth", "foxglove.RawImage", false;
    INGEST_CALIBRATION = 4, "ingest", "calibration", "foxglove.CameraCalibration", false;
    INGEST_GT_POSE = 5, "ingest", "gt_pose", "foxglove.FrameTransform", false;
    INGEST_WATERMARK = 6, "ingest", "watermark", "newton.Watermark", true;
    TRACKER_KEYFRAME = 7, "tracker", "keyframe", "newton.Keyframe", true;
    TRACKER_POSES = 8, "tracker", "poses", "newton.PoseSnapshot", true;
    TRACKER_STATUS = 9, "tracker", "status", "newton.TrackerStatus", true;
    TRACKER_CAMERA = 10, "tracker", "camera", "foxglove.PoseInFrame", false;
    TRACKER_WATERMARK = 11, "tracker", "watermark", "newton.Watermark", true;
    ALLOCATOR_MODELS = 12, "allocator", "models", "newton.ModelCreated", true;
    ALLOCATOR_ASSIGNMENT = 13, "allocator", "assignment", "newton.Assignment", true;
    ALLOCATOR_WATERMARK = 14, "allocator", "watermark", "newton.Watermark", true;
    TRAINER_SNAPSHOT = 15, "trainer", "snapshot", "newton.TrainerSnapshot", true;
    TRAINER_PROGRESS = 16, "trainer", "progress", "newton.TrainerProgress", true;
    TRAINER_WATERMARK = 17, "trainer", "watermark", "newton.Watermark", true;
    RENDERER_VIEW = 18, "renderer", "view", "newton.RenderedView", true;
    RENDERER_WATERMARK = 19, "renderer", "watermark", "newton.Watermark", true;
    METRICS_VIEW = 20, "metrics", "view", "newton.ViewMetrics", true;
    METRICS_SUMMARY = 21, "metrics", "summary", "newton.MetricsSummary", true;
    METRICS_WATERMARK = 22, "metrics", "watermark", "newton.Watermark", true;
    EXTERNAL_KEYFRAME = 23, "external", "keyframe", "newton.Keyframe", true;
    EXTERNAL_POSES = 24, "external", "poses", "newton.PoseSnapshot", true;
    EXTERNAL_WATERMARK = 25, "external", "watermark", "newton.Watermark", true;
}

/// The stages of the dataflow, in pipeline order.
pub const STAGES: &[&str] = &["ingest", "tracker", "allocator", "trainer", "renderer", "metrics"];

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

/// Key expression matching every participant's presence token of a run.
pub fn presence_wildcard(run: &str) -> String {
    format!("newton-presence/{run}/*")
}

/// Every topic a stage publishes, in topic order.
pub fn outputs_of(stage: &str) -> impl Iterator<Item = Topic> + '_ {
    ALL.iter().copied().filter(move |t| t.stage == stage)
}

/// The watermark topic of a stage, if the stage exists.
pub fn watermark_of(stage: &str) -> Option<Topic> {
    outputs_of(stage).find(|t| t.is_watermark())
}

/// Looks a topic up by its short name (`ingest/frames`).
pub fn by_name(name: &str) -> Option<Topic> {
    let (stage, output) = name.split_once('/')?;
    ALL.iter().copied().find(|t| t.stage == stage && t.output == output)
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
        for s in STAGES.iter().chain([&EXTERNAL]) {
            assert!(watermark_of(s).is_some(), "{s} has no watermark");
        }
        assert_eq!(INGEST_FRAMES.key("default"), "newton/default/ingest/frames");
        assert_eq!(by_key("other", &INGEST_FRAMES.key("default")), None);
    }
}
