//! The recorder: every message of a run into one MCAP file, and the run's
//! `summary.json`.
//!
//! One channel per topic, registered up front in topic order (so channel
//! ids never depend on arrival order), protobuf schemas as one
//! FileDescriptorSet, zstd chunks compressed on `record.threads` threads
//! and written in order ([`crate::mcap_write`]), message indexes and a
//! summary. In lockstep mode messages are written in
//! (stamp, topic order, seq) order as watermarks release them, and
//! `log_time` is the stamp, so two runs give the same bytes; in live mode
//! they are written as they arrive, `log_time` being the arrival time.
//! Each chunk goes to the file whole as soon as it is compressed, so a
//! killed run leaves every written chunk readable.

use crate::checkpoint::Resume;
use crate::mcap_write::{McapWriter, WriterOptions};
use crate::merge::{Gap, Merger};
use crate::{DataflowError, Envelope, RecordConfig, Result, RunMode};
use newton_msgs::{pb, topics, Topic};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// File name of the recording inside a run folder.
pub const RECORDING_FILE: &str = "run.mcap";
/// File name of the summary inside a run folder.
pub const SUMMARY_FILE: &str = "summary.json";
/// Name of the MCAP metadata record describing the run.
pub const RUN_METADATA: &str = "newton.run";
/// Name of the MCAP metadata record the recorder writes as it closes the
/// file: how the run ended (`complete`, `reason`, the stages that
/// `finished` and those `unfinished`, `messages` written and the
/// `last_stamp_ns`). A NEWTON recording without it was not closed by its
/// recorder (killed, or a full disk).
pub const STATUS_METADATA: &str = "newton.status";

/// What the recording's metadata says about the run.
#[derive(Debug, Clone)]
pub struct RunInfo {
    pub run: String,
    pub mode: RunMode,
    pub seed: u64,
    /// The exact effective pipeline.toml (after `--set` overrides).
    pub pipeline_toml: String,
    /// Stages of the pipeline, in pipeline order.
    pub stages: Vec<String>,
}

impl RunInfo {
    pub fn metadata(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("run".to_string(), self.run.clone()),
            ("mode".to_string(), self.mode.as_str().to_string()),
            ("seed".to_string(), self.seed.to_string()),
            ("pipeline.toml".to_string(), self.pipeline_toml.clone()),
            ("stages".to_string(), self.stages.join(",")),
            ("version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
            ("schema_version".to_string(), newton_msgs::SCHEMA_VERSION.to_string()),
        ])
    }
}

/// Per-topic counts for the summary.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct TopicStats {
    pub messages: u64,
    pub bytes: u64,
    pub first_stamp_ns: Option<u64>,
    pub last_stamp_ns: Option<u64>,
}

/// An MCAP file being written.
pub struct McapSink {
    writer: McapWriter<File>,
    channels: BTreeMap<Topic, u16>,
    schemas: BTreeMap<&'static str, u16>,
    /// Descriptors of schemas that are not ours, by name.
    foreign_schemas: BTreeMap<&'static str, Vec<u8>>,
    stats: BTreeMap<String, TopicStats>,
    path: PathBuf,
    run: String,
}

fn rec_err(path: &Path, e: impl std::fmt::Display) -> DataflowError {
    DataflowError::Recording { path: path.display().to_string(), reason: e.to_string() }
}

impl McapSink {
    /// Creates `path`, writes the run metadata and registers `topics`.
    pub fn create(path: &Path, cfg: &RecordConfig, info: &RunInfo, topics: &[Topic]) -> Result<McapSink> {
        McapSink::create_with_schemas(path, cfg, info, topics, BTreeMap::new())
    }

    /// [`McapSink::create`], with the descriptors of schemas that are not
    /// ours (`foxglove.SceneUpdate` in a viewer's copy) by name.
    pub fn create_with_schemas(
        path: &Path,
        cfg: &RecordConfig,
        info: &RunInfo,
        topics: &[Topic],
        foreign_schemas: BTreeMap<&'static str, Vec<u8>>,
    ) -> Result<McapSink> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| rec_err(path, e))?;
        }
        let file = File::create(path).map_err(|e| rec_err(path, format!("cannot create: {e}")))?;
        let options = WriterOptions {
            chunk_size: cfg.chunk_size,
            zstd_level: cfg.zstd_level as i32,
            threads: cfg.compression_threads(),
            library: format!("newton {}", env!("CARGO_PKG_VERSION")),
        };
        let writer = McapWriter::new(file, options).map_err(|e| rec_err(path, e))?;
        let mut sink = McapSink {
            writer,
            channels: BTreeMap::new(),
            schemas: BTreeMap::new(),
            foreign_schemas,
            stats: BTreeMap::new(),
            path: path.to_path_buf(),
            run: info.run.clone(),
        };
        sink.writer.write_metadata(RUN_METADATA, &info.metadata()).map_err(|e| rec_err(path, e))?;
        let mut sorted = topics.to_vec();
        sorted.sort();
        for t in sorted {
            sink.channel(t)?;
        }
        Ok(sink)
    }

    fn channel(&mut self, topic: Topic) -> Result<u16> {
        if let Some(&id) = self.channels.get(&topic) {
            return Ok(id);
        }
        let schema = match self.schemas.get(topic.schema) {
            Some(&id) => id,
            None => {
                let data =
                    self.foreign_schemas.get(topic.schema).map_or(newton_msgs::file_descriptor_set(), Vec::as_slice);
                let id = self.writer.add_schema(topic.schema, "protobuf", data);
                self.schemas.insert(topic.schema, id);
                id
            }
        };
        let id = self.writer.add_channel(schema, &topic.key(&self.run), "protobuf");
        self.channels.insert(topic, id);
        Ok(id)
    }

    pub fn write(&mut self, msg: &Envelope, log_time: u64) -> Result<()> {
        let channel_id = self.channel(msg.topic)?;
        self.writer
            .write_message(channel_id, msg.seq as u32, log_time, msg.stamp_ns, &msg.payload)
            .map_err(|e| rec_err(&self.path, e))?;
        let s = self.stats.entry(msg.topic.name()).or_default();
        s.messages += 1;
        s.bytes += msg.payload.len() as u64;
        s.first_stamp_ns.get_or_insert(msg.stamp_ns);
        s.last_stamp_ns = Some(msg.stamp_ns);
        Ok(())
    }

    /// Writes every message so far to the file (the open chunk sealed early).
    pub fn flush(&mut self) -> Result<()> {
        self.writer.flush().map_err(|e| rec_err(&self.path, e))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn stats(&self) -> &BTreeMap<String, TopicStats> {
        &self.stats
    }

    /// Writes a metadata record (after the messages so far).
    pub fn write_metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<()> {
        self.writer.write_metadata(name, &metadata).map_err(|e| rec_err(&self.path, e))
    }

    /// Writes the summary section and closes the file.
    pub fn finish(self) -> Result<BTreeMap<String, TopicStats>> {
        self.writer.finish().map_err(|e| rec_err(&self.path, e))?;
        Ok(self.stats)
    }
}

/// What a killed multi-process run's recording holds that its recorder can
/// go on from ([`Recorder::continue_interrupted`]).
#[derive(Debug, Clone)]
pub struct Interrupted {
    pub path: PathBuf,
    /// The last step it holds whole: every stage's watermark through it is
    /// in the file, and no topic lacks a message stamped at or before it (a
    /// damaged chunk). A recorder that closed the file itself (a stall,
    /// Ctrl-C) wrote what it held past this as it came. None: no step.
    pub horizon: Option<u64>,
    /// Messages up to the horizon.
    pub kept: u64,
    /// The `pipeline.toml` of its run metadata, and whether its status says complete.
    pub pipeline_toml: Option<String>,
    pub complete: bool,
}

impl Interrupted {
    /// Reads `path` (a recording of run `run` with `topics`).
    pub fn scan(path: &Path, run: &str, topics: &[Topic]) -> Result<Interrupted> {
        // (seq, stamp) of every message per topic; each stage's latest
        // watermark through a step, and whether it finished.
        let mut seen: BTreeMap<Topic, Vec<(u64, u64)>> = BTreeMap::new();
        let mut through: BTreeMap<String, u64> = BTreeMap::new();
        let contents = crate::mcap_read::read(path, |c, m| {
            let Some(topic) = c.topic_of(m.channel_id).and_then(|key| topics::by_key(run, key)) else { return };
            if topic.is_watermark() {
                match newton_msgs::decode::<pb::Watermark>(&topic.name(), &m.data) {
                    Ok(w) if w.finished => return,
                    Ok(w) => {
                        let t = through.entry(topic.producer()).or_default();
                        *t = (*t).max(w.through_stamp_ns);
                    }
                    Err(_) => return,
                }
            }
            seen.entry(topic).or_default().push((m.sequence.into(), m.publish_time));
        })
        .map_err(|e| rec_err(path, e))?;
        let producers: Vec<String> = topics.iter().filter(|t| t.is_watermark()).map(Topic::producer).collect();
        let mut horizon = producers.iter().map(|p| through.get(p).copied()).min().flatten();
        // A hole in a topic's seqs (a damaged chunk): nothing from the first
        // message after it on is whole.
        for msgs in seen.values_mut() {
            msgs.sort_unstable();
            if let Some(i) = msgs.iter().enumerate().position(|(i, &(seq, _))| seq != i as u64) {
                horizon = horizon.min(Some(msgs[i].1.saturating_sub(1)));
            }
        }
        let kept = seen.values().flatten().filter(|&&(_, stamp)| horizon.is_some_and(|h| stamp <= h)).count() as u64;
        let meta = |name: &str| contents.metadata.iter().find(|(n, _)| n == name).map(|(_, m)| m);
        Ok(Interrupted {
            path: path.to_path_buf(),
            horizon,
            kept,
            pipeline_toml: meta(RUN_METADATA).and_then(|m| m.get("pipeline.toml")).cloned(),
            complete: meta(STATUS_METADATA).is_some_and(|m| m.get("complete").is_some_and(|c| c == "true")),
        })
    }
}

/// Orders and writes messages as the run mode requires, and collects what
/// the summary reports.
pub struct Recorder {
    sink: McapSink,
    merger: Merger,
    mode: RunMode,
    gaps: Vec<Gap>,
    metrics: Option<pb::MetricsSummary>,
    info: RunInfo,
}

impl Recorder {
    /// `topics`: every topic of the pipeline's stages.
    pub fn new(path: &Path, cfg: &RecordConfig, info: RunInfo, topics: &[Topic]) -> Result<Recorder> {
        let sink = McapSink::create(path, cfg, &info, topics)?;
        Ok(Recorder { sink, merger: Merger::new(topics), mode: info.mode, gaps: Vec::new(), metrics: None, info })
    }

    /// A recorder that goes on after `resume`'s step: the new file at
    /// `path` starts with every message of `interrupted` (the killed run's
    /// recording) published by then, in its order, and the merger expects
    /// what follows. In lockstep the result is the uninterrupted run's.
    pub fn resume(
        path: &Path,
        cfg: &RecordConfig,
        info: RunInfo,
        topics: &[Topic],
        interrupted: &Path,
        resume: &Resume,
    ) -> Result<Recorder> {
        let cut = resume.cut()?;
        let mut sink = McapSink::create(path, cfg, &info, topics)?;
        let mut failed = None;
        let mut copied = 0u64;
        let run = info.run.clone();
        crate::mcap_read::read(interrupted, |contents, m| {
            let topic = contents.topic_of(m.channel_id).and_then(|key| topics::by_key(&run, key));
            let Some(topic) = topic.filter(|t| cut.get(t).is_some_and(|&last| u64::from(m.sequence) <= last)) else {
                return;
            };
            if failed.is_none() {
                let msg = Envelope { topic, seq: m.sequence.into(), stamp_ns: m.publish_time, payload: m.data.into() };
                failed = sink.write(&msg, m.log_time).err();
                copied += 1;
            }
        })
        .map_err(|e| rec_err(interrupted, e))?;
        if let Some(e) = failed {
            return Err(e);
        }
        log::info!("recorder: {copied} messages up to the checkpoint copied from {}", interrupted.display());
        let merger = Merger::new(topics).resume_after(&cut, resume.stamp_ns);
        Ok(Recorder { sink, merger, mode: info.mode, gaps: Vec::new(), metrics: None, info })
    }

    /// A recorder that goes on with a multi-process run whose recorder was
    /// killed: the new file at `path` starts with the messages of
    /// `interrupted` up to its [`Interrupted::horizon`], and the merger
    /// expects what follows. Each stage, killed too and started again,
    /// rejoins from its own checkpoint (`rejoin.rs`) and publishes the
    /// rest again.
    pub fn continue_interrupted(
        path: &Path,
        cfg: &RecordConfig,
        info: RunInfo,
        topics: &[Topic],
        interrupted: &Interrupted,
    ) -> Result<Recorder> {
        let run = info.run.clone();
        let mut sink = McapSink::create(path, cfg, &info, topics)?;
        let (mut cut, mut failed, mut copied) = (BTreeMap::new(), None, BTreeMap::new());
        let keep = |topic: &Topic, stamp: u64, data: &[u8]| {
            interrupted.horizon.is_some_and(|h| stamp <= h)
                && !(topic.is_watermark()
                    && newton_msgs::decode::<pb::Watermark>(&topic.name(), data).is_ok_and(|w| w.finished))
        };
        crate::mcap_read::read(&interrupted.path, |c, m| {
            let Some(topic) = c.topic_of(m.channel_id).and_then(|key| topics::by_key(&run, key)) else { return };
            if failed.is_some() || !keep(&topic, m.publish_time, &m.data) {
                return;
            }
            let msg = Envelope { topic, seq: m.sequence.into(), stamp_ns: m.publish_time, payload: m.data.into() };
            failed = sink.write(&msg, m.log_time).err();
            cut.insert(topic, msg.seq);
            // What the merger checks repeats against: the last of each topic.
            let last: &mut std::collections::VecDeque<(u64, u32)> = copied.entry(topic).or_default();
            last.push_back((msg.seq, crc32fast::hash(&msg.payload)));
            if last.len() > crate::merge::RECENT_PER_TOPIC {
                last.pop_front();
            }
        })
        .map_err(|e| rec_err(&interrupted.path, e))?;
        if let Some(e) = failed {
            return Err(e);
        }
        let mut merger = match interrupted.horizon {
            Some(stamp) => Merger::new(topics).resume_after(&cut, stamp),
            None => Merger::new(topics),
        };
        // The stages publish these again: a repeat that differs is refused.
        for (topic, last) in copied {
            last.into_iter().for_each(|(seq, digest)| merger.remember(topic, seq, digest));
        }
        Ok(Recorder { sink, merger, mode: info.mode, gaps: Vec::new(), metrics: None, info })
    }

    /// Subscriptions the recorder needs (all topics and their watermarks).
    pub fn subscriptions(&self) -> Vec<Topic> {
        self.merger.subscriptions()
    }

    /// Takes one arrived message; writes whatever is ready.
    /// `now_ns`: arrival time, used as `log_time` in live mode only.
    pub fn push(&mut self, msg: Envelope, now_ns: u64) -> Result<()> {
        self.merger.push(msg)?;
        self.gaps.extend(self.merger.take_gaps());
        self.drain(now_ns, false)
    }

    fn drain(&mut self, now_ns: u64, all: bool) -> Result<()> {
        loop {
            let step = match self.mode {
                RunMode::Lockstep if !all => self.merger.next_lockstep(),
                _ => self.merger.next_live(),
            };
            let step = match step {
                Some(s) => s,
                None if all => self.merger.take_finals(),
                None => return Ok(()),
            };
            if step.is_empty() {
                return Ok(());
            }
            for m in step {
                if m.topic == topics::METRICS_SUMMARY {
                    self.metrics = newton_msgs::decode(&m.topic.name(), &m.payload).ok();
                }
                let log_time = match self.mode {
                    RunMode::Lockstep => m.stamp_ns,
                    RunMode::Live => now_ns,
                };
                self.sink.write(&m, log_time)?;
            }
        }
    }

    /// The last seq received on `topic`, written or still held.
    pub fn last_seq(&self, topic: &Topic) -> Option<u64> {
        self.merger.last_seq(topic)
    }

    /// Every message received on the topics of `after` with a seq past the
    /// one given (all of them for None), in seq order per topic: those in
    /// the file (read back once the open chunk is written out) and those
    /// still waiting for their step. What a restarted stage missed.
    pub fn since(&mut self, after: &BTreeMap<Topic, Option<u64>>) -> Result<Vec<Envelope>> {
        let wanted = |t: &Topic, seq: u64| after.get(t).is_some_and(|a| a.is_none_or(|a| seq > a));
        self.sink.flush()?;
        let mut found = Vec::new();
        let run = self.info.run.clone();
        let path = self.sink.path().to_path_buf();
        crate::mcap_read::read(&path, |contents, m| {
            let Some(topic) = contents.topic_of(m.channel_id).and_then(|key| topics::by_key(&run, key)) else { return };
            if wanted(&topic, m.sequence.into()) {
                found.push(Envelope {
                    topic,
                    seq: m.sequence.into(),
                    stamp_ns: m.publish_time,
                    payload: m.data.into(),
                });
            }
        })
        .map_err(|e| rec_err(&path, e))?;
        found.extend(self.merger.held().filter(|m| wanted(&m.topic, m.seq)).cloned());
        found.sort_by_key(|m| (m.topic, m.seq));
        found.dedup_by_key(|m| (m.topic, m.seq));
        Ok(found)
    }

    /// True once every stage has finished and everything is written.
    pub fn done(&self) -> bool {
        self.merger.done()
    }

    /// Flushes what is buffered, writes the [`STATUS_METADATA`] record,
    /// closes the file and writes `summary.json` beside it. `complete`:
    /// whether every stage finished; `reason`: why not.
    /// Messages lost on the bus (a sequence gap on any recorded topic)
    /// make the run incomplete too: the recording lacks them.
    pub fn finish(mut self, summary_path: &Path, complete: bool, reason: &str, now_ns: u64) -> Result<RunSummary> {
        self.drain(now_ns, true)?;
        let lost;
        let (complete, reason) = match self.gaps.first() {
            Some(g) if complete => {
                let missing: u64 = self.gaps.iter().map(|g| g.got.saturating_sub(g.expected)).sum();
                lost = format!(
                    "{missing} messages were lost on the bus and are not in the recording ({} sequence gaps, the first on {}: expected seq {}, got {})",
                    self.gaps.len(),
                    g.topic,
                    g.expected,
                    g.got
                );
                (false, lost.as_str())
            }
            _ => (complete, reason),
        };
        let (finished, unfinished) = self.merger.finished_producers();
        let stats = self.sink.stats();
        let status = BTreeMap::from([
            ("complete".to_string(), complete.to_string()),
            ("reason".to_string(), if complete { String::new() } else { reason.to_string() }),
            ("finished".to_string(), finished.join(",")),
            ("unfinished".to_string(), unfinished.join(",")),
            ("messages".to_string(), stats.values().map(|s| s.messages).sum::<u64>().to_string()),
            (
                "last_stamp_ns".to_string(),
                stats.values().filter_map(|s| s.last_stamp_ns).max().unwrap_or(0).to_string(),
            ),
        ]);
        self.sink.write_metadata(STATUS_METADATA, status)?;
        let recording = self.sink.path.clone();
        let topics = self.sink.finish()?;
        let summary = RunSummary {
            run: self.info.run.clone(),
            mode: self.info.mode.as_str().to_string(),
            seed: self.info.seed,
            complete,
            reason: reason.to_string(),
            recording: recording.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            stages: self.info.stages.clone(),
            topics,
            seq_gaps: self
                .gaps
                .iter()
                .map(|g| format!("{}: expected seq {}, got {}", g.topic, g.expected, g.got))
                .collect(),
            metrics: self.metrics.as_ref().map(MetricsJson::from),
        };
        summary.write(summary_path)?;
        Ok(summary)
    }
}

/// The seqs a recording holds, per topic: whether a killed run's file
/// still has everything a checkpoint needs.
pub struct Held {
    seqs: BTreeMap<Topic, std::collections::BTreeSet<u64>>,
}

impl Held {
    /// Reads every intact message of `path` (a recording of run `run`).
    pub fn scan(path: &Path, run: &str) -> Result<Held> {
        let mut seqs: BTreeMap<Topic, std::collections::BTreeSet<u64>> = BTreeMap::new();
        crate::mcap_read::read(path, |contents, m| {
            if let Some(t) = contents.topic_of(m.channel_id).and_then(|key| topics::by_key(run, key)) {
                seqs.entry(t).or_default().insert(m.sequence.into());
            }
        })
        .map_err(|e| rec_err(path, e))?;
        Ok(Held { seqs })
    }

    /// What it lacks of `cut` (every seq up to the last one per topic).
    pub fn lacks(&self, cut: &BTreeMap<Topic, u64>) -> Option<String> {
        cut.iter().find_map(|(t, &last)| {
            let held = self.seqs.get(t).map_or(0, |s| s.range(..=last).count() as u64);
            (held < last + 1).then(|| format!("{} has {held} of its first {} messages", t.name(), last + 1))
        })
    }
}

/// `summary.json`: what a run produced. Holds nothing that varies between
/// two lockstep runs (no time, host or absolute path).
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct RunSummary {
    pub run: String,
    pub mode: String,
    pub seed: u64,
    pub complete: bool,
    /// Why the run stopped early (empty when complete).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub reason: String,
    pub recording: String,
    pub stages: Vec<String>,
    pub topics: BTreeMap<String, TopicStats>,
    pub seq_gaps: Vec<String>,
    pub metrics: Option<MetricsJson>,
}

impl<'de> serde::Deserialize<'de> for TopicStats {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(serde::Deserialize)]
        struct T {
            messages: u64,
            bytes: u64,
            first_stamp_ns: Option<u64>,
            last_stamp_ns: Option<u64>,
        }
        let t = T::deserialize(d)?;
        Ok(TopicStats {
            messages: t.messages,
            bytes: t.bytes,
            first_stamp_ns: t.first_stamp_ns,
            last_stamp_ns: t.last_stamp_ns,
        })
    }
}

/// The metric sink's summary, as JSON. Absent values are null, never made up.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct MetricsJson {
    pub frames: u64,
    pub keyframes: u64,
    pub test_views: u64,
    pub models: u64,
    pub views_evaluated: u64,
    pub psnr: Option<f64>,
    pub ssim: Option<f64>,
    pub l1_depth: Option<f64>,
    pub lpips: Option<f64>,
    pub note: String,
}

impl From<&pb::MetricsSummary> for MetricsJson {
    fn from(m: &pb::MetricsSummary) -> Self {
        let evaluated = m.views_evaluated > 0;
        MetricsJson {
            frames: m.frames,
            keyframes: m.keyframes,
            test_views: m.test_views,
            models: m.models,
            views_evaluated: m.views_evaluated,
            psnr: evaluated.then_some(m.mean_psnr),
            ssim: evaluated.then_some(m.mean_ssim),
            l1_depth: (evaluated && m.has_l1_depth).then_some(m.mean_l1_depth),
            lpips: (evaluated && m.has_lpips).then_some(m.mean_lpips),
            note: m.note.clone(),
        }
    }
}

impl RunSummary {
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|e| rec_err(path, e))?;
        std::fs::write(path, text + "\n").map_err(|e| rec_err(path, e))
    }

    pub fn read(path: &Path) -> Result<RunSummary> {
        let text = std::fs::read_to_string(path).map_err(|e| rec_err(path, e))?;
        serde_json::from_str(&text).map_err(|e| rec_err(path, format!("not a NEWTON summary.json: {e}")))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::merge::test_messages::{data, wm};
    use newton_msgs::topics::{TRACKER_KEYFRAME, TRACKER_WATERMARK};

    /// A run whose stages all finished but whose recorder missed a message
    /// (a sequence gap) is incomplete, and says how many were lost.
    #[test]
    fn a_sequence_gap_makes_the_run_incomplete() {
        let dir = tempfile::tempdir().unwrap();
        let info = RunInfo {
            run: "gap".into(),
            mode: RunMode::Lockstep,
            seed: 1,
            pipeline_toml: String::new(),
            stages: vec!["tracker".into()],
        };
        let topics = [TRACKER_KEYFRAME.topic(), TRACKER_WATERMARK.topic()];
        let run = |seqs: &[u64]| {
            let path = dir.path().join(format!("{seqs:?}.mcap"));
            let mut r = Recorder::new(&path, &RecordConfig::default(), info.clone(), &topics).unwrap();
            for &s in seqs {
                r.push(data(TRACKER_KEYFRAME.topic(), s, 10 + s), 0).unwrap();
            }
            let last = *seqs.last().unwrap();
            r.push(wm("tracker", 0, 99, false, vec![(TRACKER_KEYFRAME.topic(), last)]), 0).unwrap();
            r.push(wm("tracker", 1, 100, true, vec![(TRACKER_KEYFRAME.topic(), last)]), 0).unwrap();
            r.finish(&dir.path().join("summary.json"), true, "", 0).unwrap()
        };
        let whole = run(&[0, 1, 2, 3]);
        assert!(whole.complete && whole.seq_gaps.is_empty(), "{whole:?}");
        let cut = run(&[0, 3]);
        assert!(!cut.complete, "{cut:?}");
        assert!(cut.reason.starts_with("2 messages were lost on the bus"), "{}", cut.reason);
        assert!(cut.reason.contains("tracker/keyframe: expected seq 1, got 3"), "{}", cut.reason);
    }
}
