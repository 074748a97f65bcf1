//! Replay: load a recording, re-run one stage on exactly what it consumed
//! and compare ([`check`]), feed recorded upstream stages into a new run
//! ([`ReplaySource`]), or republish a recording on the bus ([`publish`]).

use crate::bus::Bus;
use crate::mcap_read::{self, Damage};
use crate::merge::steps_from_cuts;
use crate::recorder::RUN_METADATA;
use crate::runtime::{finish_source, finish_stage, process_step};
use crate::{DataflowError, Envelope, Outbox, Produced, Result, RunMode, Source, Stage, StageRole};
use newton_msgs::{pb, topics, Topic};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

/// A NEWTON recording in memory, messages grouped by topic in seq order.
pub struct LoadedRecording {
    pub run: String,
    pub mode: RunMode,
    pub seed: u64,
    pub pipeline_toml: String,
    pub stages: Vec<String>,
    pub topics: BTreeMap<Topic, Vec<Envelope>>,
    pub damage: Vec<Damage>,
}

fn rec_err(path: &Path, reason: impl std::fmt::Display) -> DataflowError {
    DataflowError::Recording { path: path.display().to_string(), reason: reason.to_string() }
}

impl LoadedRecording {
    pub fn load(path: &Path) -> Result<LoadedRecording> {
        LoadedRecording::load_with(path, |_, data| Some(data))
    }

    /// [`LoadedRecording::load`], keeping each message's payload as
    /// `keep(channel topic, payload)` returns it (`None` leaves the message
    /// out), so a reader that needs part of a long recording (the report)
    /// never holds all of it.
    pub fn load_with(path: &Path, mut keep: impl FnMut(&str, Vec<u8>) -> Option<Vec<u8>>) -> Result<LoadedRecording> {
        let mut raw = Vec::new();
        let contents = mcap_read::read(path, |c, mut m| {
            if let Some(t) = c.topic_of(m.channel_id) {
                if let Some(data) = keep(t, std::mem::take(&mut m.data)) {
                    m.data = data;
                    raw.push((t.to_string(), m));
                }
            }
        })
        .map_err(|e| rec_err(path, e))?;
        let meta = contents.metadata.iter().find(|(n, _)| n == RUN_METADATA).map(|(_, m)| m).ok_or_else(|| {
            rec_err(
                path,
                format!("not a NEWTON recording (no `{RUN_METADATA}` metadata); `newton inspect` can still list it"),
            )
        })?;
        let get = |k: &str| meta.get(k).cloned().unwrap_or_default();
        let run = get("run");
        let mode = match get("mode").as_str() {
            "live" => RunMode::Live,
            _ => RunMode::Lockstep,
        };
        let mut by_topic: BTreeMap<Topic, Vec<Envelope>> = BTreeMap::new();
        for (key, m) in raw {
            let Some(topic) = topics::by_key(&run, &key) else { continue };
            let seq = if topic.has_header {
                newton_msgs::codec::decode_header(&topic.name(), &m.data)?.seq
            } else {
                m.sequence as u64
            };
            by_topic.entry(topic).or_default().push(Envelope {
                topic,
                seq,
                stamp_ns: m.publish_time,
                payload: m.data.into(),
            });
        }
        for msgs in by_topic.values_mut() {
            msgs.sort_by_key(|m| m.seq);
        }
        Ok(LoadedRecording {
            run,
            mode,
            seed: get("seed").parse().unwrap_or(0),
            pipeline_toml: get("pipeline.toml"),
            stages: get("stages").split(',').filter(|s| !s.is_empty()).map(str::to_string).collect(),
            topics: by_topic,
            damage: contents.damage,
        })
    }

    /// Every recorded message of one output of a stage, over all its
    /// workers, in (stamp, topic order, worker, seq) order.
    pub fn messages_of(&self, output: Topic) -> Vec<&Envelope> {
        let mut v: Vec<&Envelope> = self
            .topics
            .iter()
            .filter(|(t, _)| t.stage == output.stage && t.output == output.output)
            .flat_map(|(_, m)| m.iter())
            .collect();
        v.sort_by_key(|m| m.order_key());
        v
    }

    /// Every recorded message of `participant` (a stage, or a worker such
    /// as `trainer.2`), in (stamp, topic order, seq) order.
    pub fn outputs_of(&self, participant: &str) -> Vec<Envelope> {
        let mut v: Vec<Envelope> = self
            .topics
            .iter()
            .filter(|(t, _)| t.producer() == participant)
            .flat_map(|(_, m)| m.iter().cloned())
            .collect();
        v.sort_by_key(Envelope::order_key);
        v
    }
}

/// Outcome of a replay check.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    pub stage: String,
    pub recorded: usize,
    pub identical: usize,
    /// The first differing (topic, seq) and why.
    pub first_difference: Option<String>,
    /// The recording ends before the stage finished: checked up to its
    /// last complete step.
    pub cut: bool,
    /// Recorded messages after that step (not checked).
    pub unchecked: usize,
}

impl CheckReport {
    pub fn ok(&self) -> bool {
        self.first_difference.is_none() && self.identical == self.recorded
    }
}

/// Re-runs `stage` on exactly the inputs it consumed in the recording, in
/// the recorded steps, and compares every output with the recorded one.
pub fn check(rec: &LoadedRecording, stage: &mut dyn Stage) -> Result<CheckReport> {
    let name = stage.name().to_string();
    let wm_topic =
        topics::watermark_of(&name).ok_or_else(|| DataflowError::stage(&name, "is not a known stage name"))?;
    let mut out = Outbox::new(&name, stage.outputs());
    let mut produced = Vec::new();
    if stage.is_source() {
        let source = stage.source()?;
        loop {
            match source.produce(&mut out)? {
                Produced::Step => {
                    out.emit_watermark(false)?;
                    produced.extend(out.take());
                }
                Produced::Exhausted => {
                    finish_source(source, &mut out)?;
                    produced.extend(out.take());
                    break;
                }
                Produced::Idle => {}
            }
        }
    } else {
        let watermarks: Vec<pb::Watermark> = rec
            .topics
            .get(&wm_topic)
            .map(Vec::as_slice)
            .unwrap_or(&[])
            .iter()
            .map(|m| newton_msgs::decode(&wm_topic.name(), &m.payload))
            .collect::<std::result::Result<_, _>>()?;
        let mut inputs = BTreeMap::new();
        for t in stage.inputs() {
            inputs.insert(t, rec.topics.get(&t).cloned().unwrap_or_default());
            if let Some(w) = t.producer_watermark() {
                inputs.insert(w, rec.topics.get(&w).cloned().unwrap_or_default());
            }
        }
        let consumer = stage.consumer()?;
        for (step, finished) in steps_from_cuts(&watermarks, &inputs)? {
            if finished {
                finish_stage(consumer, &mut out, &step)?;
            } else {
                process_step(consumer, &mut out, &step)?;
            }
            produced.extend(out.take());
        }
    }
    // A recording that ends before the stage finished is checked up to the
    // stage's last complete step; what the re-run makes after it is not
    // something the recording can contradict.
    let mut recorded = rec.outputs_of(&name);
    let last_wm = recorded.iter().rposition(|m| m.topic.is_watermark());
    let finished_recorded = last_wm.is_some_and(|i| {
        newton_msgs::decode::<pb::Watermark>(&recorded[i].topic.name(), &recorded[i].payload).is_ok_and(|w| w.finished)
    });
    let unchecked = if finished_recorded { 0 } else { recorded.len() - last_wm.map_or(0, |i| i + 1) };
    recorded.truncate(recorded.len() - unchecked);
    let mut mine: BTreeMap<(Topic, u64), Envelope> = produced.into_iter().map(|m| ((m.topic, m.seq), m)).collect();
    let mut identical = 0;
    let mut first_difference = None;
    for r in &recorded {
        match mine.remove(&(r.topic, r.seq)) {
            Some(m) if m.payload == r.payload && m.stamp_ns == r.stamp_ns => identical += 1,
            Some(_) => {
                first_difference.get_or_insert(format!("{} seq {}: payload differs", r.topic.name(), r.seq));
            }
            None => {
                first_difference.get_or_insert(format!(
                    "{} seq {}: recorded, but not produced by the re-run",
                    r.topic.name(),
                    r.seq
                ));
            }
        }
    }
    if recorded.is_empty() {
        first_difference =
            Some(format!("the recording holds no output of stage {name} (not in this pipeline, or lost to damage)"));
    } else if first_difference.is_none() && finished_recorded {
        if let Some(((t, seq), _)) = mine.into_iter().next() {
            first_difference = Some(format!("{} seq {}: produced by the re-run, but not recorded", t.name(), seq));
        }
    }
    Ok(CheckReport {
        stage: name,
        recorded: recorded.len(),
        identical,
        first_difference,
        cut: !finished_recorded,
        unchecked,
    })
}

/// Plays a recorded stage back as a source: each step is its recorded
/// messages up to and including the next watermark, published as recorded.
/// A recording that ends before the stage finished (a killed run, a cut
/// file) plays up to the stage's last complete step and then says it is
/// finished, so the stages re-run after it end too.
pub struct ReplaySource {
    name: String,
    outputs: Vec<Topic>,
    steps: std::vec::IntoIter<Vec<Envelope>>,
    count: u64,
    /// Whether the recording holds the stage's finished watermark.
    finished_recorded: bool,
}

impl ReplaySource {
    pub fn new(rec: &LoadedRecording, stage: &str) -> Result<ReplaySource> {
        let msgs = rec.outputs_of(stage);
        if msgs.is_empty() {
            return Err(DataflowError::stage(stage, "has no messages in the recording to replay"));
        }
        let mut outputs: Vec<Topic> = msgs.iter().map(|m| m.topic).filter(|t| !t.is_watermark()).collect();
        outputs.sort();
        outputs.dedup();
        let mut steps = Vec::new();
        let mut cur = Vec::new();
        let mut finished_recorded = false;
        for m in msgs {
            let end = m.topic.is_watermark();
            if end {
                finished_recorded = newton_msgs::decode::<pb::Watermark>(&m.topic.name(), &m.payload)?.finished;
            }
            cur.push(m);
            if end {
                steps.push(std::mem::take(&mut cur));
            }
        }
        if !cur.is_empty() {
            log::warn!(
                "{stage}: the recording ends inside a step; its last {} messages, after the last watermark, are not replayed",
                cur.len()
            );
        }
        if !finished_recorded {
            let last = steps.last().and_then(|s| s.last()).map_or(0, |m| m.stamp_ns);
            log::warn!(
                "{stage}: the recording ends before it finished; replaying its {} complete steps, through {:.3} s",
                steps.len(),
                last as f64 * 1e-9
            );
        }
        let count = steps.len() as u64;
        Ok(ReplaySource { name: stage.to_string(), outputs, steps: steps.into_iter(), count, finished_recorded })
    }
}

impl Stage for ReplaySource {
    fn name(&self) -> &str {
        &self.name
    }
    fn inputs(&self) -> Vec<Topic> {
        vec![]
    }
    fn outputs(&self) -> Vec<Topic> {
        self.outputs.clone()
    }
    fn role(&mut self) -> StageRole<'_> {
        StageRole::Source(self)
    }
}

impl Source for ReplaySource {
    fn produce(&mut self, out: &mut Outbox) -> Result<Produced> {
        match self.steps.next() {
            Some(step) => {
                for m in step {
                    out.emit_recorded(m);
                }
                Ok(Produced::Step)
            }
            None => Ok(Produced::Exhausted),
        }
    }
    /// The finished watermark the recording lacks, if it does.
    fn finish(&mut self, out: &mut Outbox) -> Result<()> {
        if self.finished_recorded {
            return Ok(());
        }
        crate::runtime::finish_watermarks(out)
    }
    fn emits_own_watermarks(&self) -> bool {
        true
    }
    fn expected_steps(&self) -> Option<u64> {
        Some(self.count)
    }
}

/// Republishes every message of a recording on the bus in recorded order,
/// paced by stamps divided by `speed` (0: as fast as possible). Returns the
/// number of messages published.
pub fn publish(rec: &LoadedRecording, bus: &Bus, speed: f64, mut progress: impl FnMut(u64)) -> Result<u64> {
    let mut all: Vec<&Envelope> = rec.topics.values().flatten().collect();
    all.sort_by_key(|m| m.order_key());
    let mut pubs = BTreeMap::new();
    for t in rec.topics.keys() {
        pubs.insert(*t, bus.publisher(*t)?);
    }
    let _presence = bus.announce("replay")?;
    let started = Instant::now();
    let t0 = all.first().map_or(0, |m| m.stamp_ns);
    let mut n = 0;
    for m in all {
        if speed > 0.0 {
            let due = Duration::from_secs_f64(m.stamp_ns.saturating_sub(t0) as f64 * 1e-9 / speed);
            if let Some(w) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(w);
            }
        }
        if let Some(p) = pubs.get(&m.topic) {
            p.put(m)?;
        }
        n += 1;
        progress(n);
    }
    Ok(n)
}
