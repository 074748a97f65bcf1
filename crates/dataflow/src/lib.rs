//! The runtime every NEWTON stage runs on: the [`Stage`] trait and the
//! [`Outbox`] it publishes through, the zenoh [`Bus`], the MCAP
//! [`Recorder`] with its [`McapWriter`] and reader ([`mcap_read`]), the
//! lockstep merge of inputs, the [`runtime`] that drives stages over the
//! bus, checkpoints ([`checkpoint`]) and the [`replay`] engine.
//!
//! It knows topics and messages only through `newton-msgs`, and stages only
//! through the [`Stage`] trait: no tracker, field or metric lives here.
//!
//! The determinism contract (DESIGN.md section 3) is implemented by
//! watermarks: after each step a stage publishes `<stage>/watermark`, a
//! promise that it will publish nothing stamped at or before that time,
//! carrying the causal cut of what it consumed. In lockstep mode a stage
//! processes the messages of one stamp at a time, in (stamp, topic order,
//! seq) order, once every upstream stage's watermark has passed that stamp;
//! the recorder writes in the same order. Replay re-creates each step from
//! the recorded cuts, so live runs replay exactly too.
//!
//! The modules are private; what other crates use is re-exported here.
//! Four stay public as namespaces of functions named by what they do
//! there (`replay::check`, `runtime::run_stage`, `mcap_read::read`,
//! `checkpoint::pipeline_fingerprint`).

mod bus;
pub mod checkpoint;
mod config;
mod envelope;
mod frames;
pub mod mcap_read;
mod mcap_write;
mod merge;
mod queue;
mod recorder;
mod rejoin;
pub mod replay;
pub mod runtime;
mod security;
mod stage;
mod watch;

pub use bus::{Bus, Heartbeat, Presence, Publisher, Queries, Roster, Subscription};
pub use config::{
    apply_overrides, invalid, key_at, line_at, line_of_key, parse_toml, BusConfig, BusMode, InvalidKey, RecordConfig,
    RunConfig, RunMode,
};
pub use envelope::{Envelope, Payload};
pub use frames::{PendingFrames, SavedFrames};
pub use mcap_write::{McapWriter, WriterOptions};
pub use recorder::{
    Held, Interrupted, McapSink, MetricsJson, Recorder, RunInfo, RunSummary, TopicStats, RECORDING_FILE, RUN_METADATA,
    STATUS_METADATA, SUMMARY_FILE,
};
pub use security::{router_config, AccessRule, AuthConfig, TlsConfig};
pub use stage::{
    Answers, Ask, Blobs, Consumer, Outbox, Ports, Position, Produced, Publish, Source, Stage, StageRole, Stateful,
};

/// Everything that can go wrong in the runtime, each with what to do.
#[derive(Debug, thiserror::Error)]
pub enum DataflowError {
    #[error("configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Decode(#[from] newton_msgs::DecodeError),
    #[error("bus: {0}")]
    Bus(String),
    #[error("recording {path}: {reason}")]
    Recording { path: String, reason: String },
    #[error("stage {stage}: {reason}")]
    Stage { stage: String, reason: String },
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("stopped before the end of the input")]
    Interrupted,
    /// Another participant's fault: it left the bus, or the run stalled.
    #[error("{0}")]
    Fault(String),
}

impl DataflowError {
    pub fn stage(stage: &str, reason: impl std::fmt::Display) -> Self {
        DataflowError::Stage { stage: stage.to_string(), reason: reason.to_string() }
    }
}

pub type Result<T, E = DataflowError> = std::result::Result<T, E>;
