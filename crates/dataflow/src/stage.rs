//! The Stage trait, its roles, and the Outbox a stage publishes through.
//!
//! A stage is constructed from its typed config; by its role it then
//! produces steps ([`Source`]) or consumes its inputs one message at a time
//! in the order the runtime gives it ([`Consumer`]), then finishes. Apart
//! from that it may keep a state for checkpoints ([`Stateful`]) and answer
//! queries ([`Answers`]): each role is its own trait, so a stage implements
//! what it does and nothing it does not. It never reads the wall clock:
//! the outbox stamps outputs with the stage clock, the latest input stamp.

use crate::{DataflowError, Envelope, Result};
use newton_msgs::topics::Typed;
use newton_msgs::{pb, Topic};
use std::collections::BTreeMap;

/// What a stage answering a query may ask of the other participants.
pub trait Ask {
    /// Queries `participant` (`topics::query_key`) with `request`; its replies.
    fn ask(&self, participant: &str, request: &[u8]) -> Result<Vec<Vec<u8>>>;
}

/// Immutable named byte strings beside a stage's checkpoints
/// ([`Stateful::snapshot_with`]): a name, once stored, always holds the same
/// bytes, so checkpoints share them.
pub trait Blobs {
    /// Whether `name` is stored.
    fn has(&self, name: &str) -> bool;
    /// Stores `bytes` as `name` (names are letters, digits, `-` and `_`).
    fn put(&self, name: &str, bytes: &[u8]) -> std::io::Result<()>;
    /// The bytes stored as `name`.
    fn get(&self, name: &str) -> std::io::Result<Vec<u8>>;
}

/// What a source did on one call of [`Source::produce`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Produced {
    /// Emitted one step (all messages share the outbox clock).
    Step,
    /// No more input.
    Exhausted,
    /// Nothing yet (a live source waiting for its next frame): the runtime
    /// checks whether the run was stopped and asks again.
    Idle,
}

/// What a stage consumes and publishes, known from its configuration
/// alone: each stage crate's `ports` function says it without building
/// the stage (no data set or device is opened), and the stage's
/// [`Stage::inputs`] and [`Stage::outputs`] return the same.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Ports {
    pub inputs: Vec<Topic>,
    pub outputs: Vec<Topic>,
}

/// A participant of the dataflow: its name and ports, and what it does
/// by role. Every stage is a [`Source`] (produces steps from outside the
/// dataflow) or a [`Consumer`] (takes its inputs step by step), given by
/// [`Stage::role`]; it may also keep a state between steps for
/// checkpoints ([`Stateful`], from [`Stage::state`]) and answer queries
/// from outside the dataflow ([`Answers`], from [`Stage::queries`]).
pub trait Stage: Send {
    /// Stage name, as in `[stages.<name>]` and in topic keys.
    fn name(&self) -> &str;

    /// Data topics this stage reads, in topic order. Empty for a source.
    fn inputs(&self) -> Vec<Topic>;

    /// Topics this stage publishes (its watermark is added by the runtime).
    fn outputs(&self) -> Vec<Topic>;

    /// What it does with the run's steps: `StageRole::Source(self)` or
    /// `StageRole::Consumer(self)`.
    fn role(&mut self) -> StageRole<'_>;

    /// The state it keeps between steps, which checkpoints save and a
    /// resumed run restores; `None` (the default) for a stage that keeps
    /// none.
    fn state(&mut self) -> Option<&mut dyn Stateful> {
        None
    }

    /// Its answers to queries from outside the dataflow (zenoh `get` on
    /// `topics::query_key`); `None` (the default) for a stage that answers
    /// none.
    fn queries(&mut self) -> Option<&mut dyn Answers> {
        None
    }
}

/// A stage's part in the run's steps ([`Stage::role`]).
pub enum StageRole<'a> {
    Source(&'a mut dyn Source),
    Consumer(&'a mut dyn Consumer),
}

impl dyn Stage + '_ {
    /// Its [`Consumer`] role, or an error saying it is a source.
    pub fn consumer(&mut self) -> Result<&mut dyn Consumer> {
        // Asked first so that the error can name the stage: the borrow of
        // `role`'s answer lasts as long as the role it returns.
        if self.is_source() {
            return Err(DataflowError::stage(self.name(), "is a source: it consumes no messages"));
        }
        match self.role() {
            StageRole::Consumer(c) => Ok(c),
            StageRole::Source(_) => Err(DataflowError::stage("a stage", "changed its role")),
        }
    }

    /// Its [`Source`] role, or an error saying it consumes its inputs.
    pub fn source(&mut self) -> Result<&mut dyn Source> {
        if !self.is_source() {
            return Err(DataflowError::stage(self.name(), "consumes its inputs: it is not a source"));
        }
        match self.role() {
            StageRole::Source(s) => Ok(s),
            StageRole::Consumer(_) => Err(DataflowError::stage("a stage", "changed its role")),
        }
    }

    /// Whether it is a [`Source`].
    pub fn is_source(&mut self) -> bool {
        matches!(self.role(), StageRole::Source(_))
    }
}

/// A stage that brings data into the dataflow (ingest, a replayed stage):
/// it produces one step per call, stamping it with [`Outbox::set_clock`].
pub trait Source {
    /// Emits the next step (set the clock with [`Outbox::set_clock`] first).
    fn produce(&mut self, out: &mut Outbox) -> Result<Produced>;

    /// Called once after the last step; may publish final outputs.
    fn finish(&mut self, out: &mut Outbox) -> Result<()> {
        let _ = out;
        Ok(())
    }

    /// Number of steps it will produce, when known (progress bars).
    fn expected_steps(&self) -> Option<u64> {
        None
    }

    /// Whether it publishes its watermarks itself (a replayed stage, whose
    /// recorded watermarks are part of what it plays back).
    fn emits_own_watermarks(&self) -> bool {
        false
    }
}

/// A stage that consumes its inputs, in the order the runtime gives them,
/// one step of virtual time at a time.
pub trait Consumer {
    /// Handles one input message: reads it with one [`Envelope::read`] per
    /// input and refuses anything else ([`Envelope::not_an_input`]).
    fn on_message(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()>;

    /// Called after the last message of each step (before its watermark):
    /// stages that act once per step of virtual time (the trainer's
    /// iterations, the renderer's evaluation rounds) do it here, when
    /// everything stamped at this step has been seen.
    fn end_step(&mut self, out: &mut Outbox) -> Result<()> {
        let _ = out;
        Ok(())
    }

    /// Called once after the last input; may publish final outputs.
    fn finish(&mut self, out: &mut Outbox) -> Result<()> {
        let _ = out;
        Ok(())
    }

    /// Live mode: whether the stage has work to do between inputs (the
    /// trainer keeps training). While it does, the runtime runs an empty
    /// step (just [`Consumer::end_step`] and a watermark) whenever no input
    /// is waiting; the recorded watermarks let replay take the same steps.
    fn works_while_idle(&self) -> bool {
        false
    }
}

/// A stage's state between two steps, for checkpoints: written streaming,
/// so a large state (the trainer's) is never held twice.
pub trait Stateful {
    /// Writes the state into `into` (restore with [`Stateful::restore_from`]).
    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<()>;

    /// Takes the state [`Stateful::snapshot`] wrote, read from `from` as it
    /// goes (a large state is never held whole beside what it rebuilds).
    fn restore_from(&mut self, from: &mut dyn std::io::Read) -> Result<()>;

    /// [`Stateful::snapshot`], with `blobs` to keep what never changes once
    /// written (a keyframe's pixels) out of each checkpoint: stored once,
    /// referred to after. By default the same as `snapshot`.
    fn snapshot_with(&self, into: &mut dyn std::io::Write, blobs: &dyn Blobs) -> Result<()> {
        let _ = blobs;
        self.snapshot(into)
    }

    /// [`Stateful::restore_from`] a state [`Stateful::snapshot_with`] wrote.
    fn restore_with(&mut self, from: &mut dyn std::io::Read, blobs: &dyn Blobs) -> Result<()> {
        let _ = blobs;
        self.restore_from(from)
    }

    /// [`Stateful::snapshot`] into memory.
    fn snapshot_bytes(&self) -> Result<Vec<u8>> {
        let mut bytes = Vec::new();
        self.snapshot(&mut bytes)?;
        Ok(bytes)
    }

    /// [`Stateful::restore_from`] a state in memory.
    fn restore(&mut self, state: &[u8]) -> Result<()> {
        self.restore_from(&mut &state[..])
    }
}

/// A stage that answers queries from outside the dataflow (a render of a
/// pose, a model's parameters), between steps.
pub trait Answers {
    /// Answers one query (its payload) with one or more replies, possibly
    /// asking other participants first (`ask`). It may fill caches (a
    /// device's copy of a field) but must never change what the stage
    /// publishes; an error becomes an error reply.
    fn answer(&mut self, request: &[u8], ask: &dyn Ask) -> Result<Vec<Vec<u8>>>;
}

/// Publishes messages on the bus, in the order given (the runtime's).
pub type Publish = Box<dyn FnMut(Vec<Envelope>) -> Result<()> + Send>;

/// Collects what a stage publishes during one step, filling each Header.
pub struct Outbox {
    stage: String,
    outputs: Vec<Topic>,
    clock: u64,
    consumed: BTreeMap<Topic, u64>,
    next_seq: BTreeMap<Topic, u64>,
    pending: Vec<Envelope>,
    /// Where [`Outbox::close_part`] hands messages (None: they wait to be taken).
    publish: Option<Publish>,
}

impl Outbox {
    pub fn new(stage: &str, outputs: Vec<Topic>) -> Self {
        Outbox {
            stage: stage.to_string(),
            outputs,
            clock: 0,
            consumed: BTreeMap::new(),
            next_seq: BTreeMap::new(),
            pending: Vec::new(),
            publish: None,
        }
    }

    /// An outbox whose [`Outbox::close_part`] publishes with `publish`
    /// (the runtime's; replay and tests take every message at the step's end).
    pub fn publishing_with(mut self, publish: Publish) -> Self {
        self.publish = Some(publish);
        self
    }

    /// Ends a part of a long step: a partial watermark through the clock,
    /// so consumers can take what was published so far, and, where the
    /// runtime runs the stage, everything published at once, so a long
    /// step's messages need not all wait in memory for its end (replay and
    /// tests take them at the step's end). What follows must be stamped
    /// later ([`Outbox::set_clock`]).
    pub fn close_part(&mut self) -> Result<()> {
        self.emit_watermark_of(false, true)?;
        if let Some(publish) = self.publish.as_mut() {
            publish(std::mem::take(&mut self.pending))?;
        }
        Ok(())
    }

    pub fn stage(&self) -> &str {
        &self.stage
    }

    /// Stamp of the latest input (or, for a source, of the current step).
    pub fn clock(&self) -> u64 {
        self.clock
    }

    /// The stamp of what is published next: for a source, the step being
    /// produced; for a stage, a stamp past its input's (a step published in
    /// parts, see the renderer). Never moves back.
    pub fn set_clock(&mut self, stamp_ns: u64) {
        self.clock = self.clock.max(stamp_ns);
    }

    /// Records that `msg` is being consumed (before the stage sees it).
    pub fn consume(&mut self, msg: &Envelope) {
        self.consumed.insert(msg.topic, msg.seq);
        self.clock = self.clock.max(msg.stamp_ns);
    }

    /// The causal cut so far, in topic order.
    pub fn cut(&self) -> Vec<pb::TopicSeq> {
        self.consumed.iter().map(|(t, &seq)| pb::TopicSeq { topic: t.name(), seq }).collect()
    }

    /// Last sequence number published per output topic, in topic order.
    pub fn produced(&self) -> Vec<pb::TopicSeq> {
        self.next_seq
            .iter()
            .filter(|(_, &n)| n > 0)
            .map(|(t, &n)| pb::TopicSeq { topic: t.name(), seq: n - 1 })
            .collect()
    }

    fn allocate(&mut self, topic: Topic) -> Result<u64> {
        if !topic.is_watermark() && !self.outputs.contains(&topic) {
            return Err(DataflowError::stage(
                &self.stage,
                format!("publishes {} which it does not declare", topic.name()),
            ));
        }
        let n = self.next_seq.entry(topic).or_insert(0);
        let seq = *n;
        *n += 1;
        Ok(seq)
    }

    /// Publishes a NEWTON message, of the topic's type: `build` gets the
    /// filled Header.
    pub fn emit<M: prost::Message>(&mut self, topic: Typed<M>, build: impl FnOnce(pb::Header) -> M) -> Result<()> {
        self.emit_on(topic.topic(), build)
    }

    /// [`Outbox::emit`] on a topic looked up at run time (the watermarks).
    fn emit_on<M: prost::Message>(&mut self, topic: Topic, build: impl FnOnce(pb::Header) -> M) -> Result<()> {
        let seq = self.allocate(topic)?;
        let header = pb::Header {
            schema_version: newton_msgs::SCHEMA_VERSION,
            stage: self.stage.clone(),
            seq,
            stamp_ns: self.clock,
            consumed: self.cut(),
        };
        let payload = newton_msgs::encode(&build(header));
        self.pending.push(Envelope { topic, seq, stamp_ns: self.clock, payload: payload.into() });
        Ok(())
    }

    /// Publishes a message without a NEWTON header (the Foxglove mirrors).
    pub fn emit_plain<M: prost::Message>(&mut self, topic: Typed<M>, msg: &M) -> Result<()> {
        let topic = topic.topic();
        let seq = self.allocate(topic)?;
        let payload: crate::envelope::Payload = newton_msgs::encode(msg).into();
        self.pending.push(Envelope { topic, seq, stamp_ns: self.clock, payload });
        Ok(())
    }

    /// Re-publishes a recorded message as it was (replay sources).
    pub fn emit_recorded(&mut self, msg: Envelope) {
        let n = self.next_seq.entry(msg.topic).or_insert(0);
        *n = (*n).max(msg.seq + 1);
        self.clock = self.clock.max(msg.stamp_ns);
        self.pending.push(msg);
    }

    /// The watermark closing the current step.
    pub fn emit_watermark(&mut self, finished: bool) -> Result<()> {
        self.emit_watermark_of(finished, false)
    }

    fn emit_watermark_of(&mut self, finished: bool, partial: bool) -> Result<()> {
        let topic = newton_msgs::topics::watermark_of(&self.stage)
            .ok_or_else(|| DataflowError::stage(&self.stage, "is not a known stage name"))?;
        let produced = self.produced();
        let through = self.clock;
        self.emit_on(topic, |header| pb::Watermark {
            header: Some(header),
            through_stamp_ns: through,
            finished,
            produced,
            partial,
        })
    }

    /// Takes what was published since the last call.
    pub fn take(&mut self) -> Vec<Envelope> {
        std::mem::take(&mut self.pending)
    }

    /// Where the stage stands between steps (a checkpoint): its clock, the
    /// last seq it consumed per input topic and the next seq per output.
    pub fn position(&self) -> Position {
        let names = |m: &BTreeMap<Topic, u64>| m.iter().map(|(t, &s)| (t.name(), s)).collect();
        Position { clock: self.clock, consumed: names(&self.consumed), next_seq: names(&self.next_seq) }
    }

    /// Goes on from `position` (a resumed run): what it publishes next is
    /// numbered after what was published before it.
    pub fn resume_at(&mut self, position: &Position) -> Result<()> {
        let topics = |list: &[(String, u64)]| -> Result<BTreeMap<Topic, u64>> {
            list.iter()
                .map(|(name, seq)| {
                    newton_msgs::topics::by_name(name).map(|t| (t, *seq)).ok_or_else(|| {
                        DataflowError::stage(
                            &self.stage,
                            format!("a checkpoint names topic {name}, which no stage publishes"),
                        )
                    })
                })
                .collect()
        };
        self.consumed = topics(&position.consumed)?;
        self.next_seq = topics(&position.next_seq)?;
        self.clock = position.clock;
        Ok(())
    }
}

/// An [`Outbox`]'s numbering between steps ([`Outbox::position`]).
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Position {
    pub clock: u64,
    /// (topic name, last seq consumed), in topic order.
    pub consumed: Vec<(String, u64)>,
    /// (topic name, next seq to publish), in topic order.
    pub next_seq: Vec<(String, u64)>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use newton_msgs::topics::{RENDERER_VIEW, RENDERER_WATERMARK};
    use std::sync::{Arc, Mutex};

    fn watermark(e: &Envelope) -> pb::Watermark {
        newton_msgs::decode(&e.topic.name(), &e.payload).unwrap()
    }

    /// A consumer that keeps no state and answers no queries.
    struct Counter(usize);

    impl Stage for Counter {
        fn name(&self) -> &str {
            "metrics"
        }
        fn inputs(&self) -> Vec<Topic> {
            vec![RENDERER_VIEW.topic()]
        }
        fn outputs(&self) -> Vec<Topic> {
            vec![]
        }
        fn role(&mut self) -> StageRole<'_> {
            StageRole::Consumer(self)
        }
    }

    impl Consumer for Counter {
        fn on_message(&mut self, msg: &Envelope, _out: &mut Outbox) -> Result<()> {
            if msg.topic != RENDERER_VIEW {
                return Err(msg.not_an_input("metrics"));
            }
            self.0 += 1;
            Ok(())
        }
    }

    #[test]
    fn a_stage_is_reached_by_its_role_and_refuses_the_other() {
        let mut counter = Counter(0);
        let stage: &mut dyn Stage = &mut counter;
        assert!(!stage.is_source());
        let e = stage.source().err().expect("a consumer is not a source").to_string();
        assert_eq!(e, "stage metrics: consumes its inputs: it is not a source");
        assert!(stage.state().is_none() && stage.queries().is_none(), "the defaults: no state, no queries");
        let mut out = Outbox::new("metrics", vec![]);
        let view = Envelope { topic: RENDERER_VIEW.topic(), seq: 0, stamp_ns: 1, payload: Vec::new().into() };
        stage.consumer().unwrap().on_message(&view, &mut out).unwrap();
        assert_eq!(counter.0, 1);
    }

    #[test]
    fn a_closed_part_is_published_at_once_with_a_partial_watermark() {
        let published = Arc::new(Mutex::new(Vec::new()));
        let sink = Arc::clone(&published);
        let mut out = Outbox::new("renderer", vec![RENDERER_VIEW.topic()]).publishing_with(Box::new(move |msgs| {
            sink.lock().unwrap().extend(msgs);
            Ok(())
        }));
        out.set_clock(100);
        out.emit(RENDERER_VIEW, |header| pb::RenderedView { header: Some(header), ..Default::default() }).unwrap();
        out.close_part().unwrap();
        {
            let first = published.lock().unwrap();
            assert_eq!(
                first.iter().map(|m| (m.topic, m.seq)).collect::<Vec<_>>(),
                [(RENDERER_VIEW.topic(), 0), (RENDERER_WATERMARK.topic(), 0)]
            );
            let w = watermark(&first[1]);
            assert!(w.partial && !w.finished && w.through_stamp_ns == 100, "{w:?}");
        }
        out.set_clock(101);
        out.emit(RENDERER_VIEW, |header| pb::RenderedView { header: Some(header), ..Default::default() }).unwrap();
        assert_eq!(
            out.take().iter().map(|m| (m.topic, m.seq, m.stamp_ns)).collect::<Vec<_>>(),
            [(RENDERER_VIEW.topic(), 1, 101)]
        );
        assert_eq!(published.lock().unwrap().len(), 2, "the rest waits for the step's end");

        // Without the runtime's publisher (replay), everything waits to be taken.
        let mut out = Outbox::new("renderer", vec![RENDERER_VIEW.topic()]);
        out.emit(RENDERER_VIEW, |header| pb::RenderedView { header: Some(header), ..Default::default() }).unwrap();
        out.close_part().unwrap();
        assert_eq!(out.take().len(), 2);
    }
}
