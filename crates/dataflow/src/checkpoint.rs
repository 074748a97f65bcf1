//! Checkpoints of a lockstep run: each participant's state at the end of
//! one step, in files beside the recording, so a killed run goes on from
//! the last one (`newton run --resume`) instead of from the start.
//!
//! Every `record.checkpoint_every_s` seconds of stream, each stage writes
//! `<run>/checkpoints/<stamp_ns>/<participant>.state` after its first step
//! stamped at or past the next multiple: in lockstep every participant
//! takes a step at every source stamp, so all of them pick the same step
//! without talking to each other. A file holds the stage's own state
//! ([`Stage::snapshot`]) and its outbox's numbering ([`Position`]); it is
//! written whole and renamed into place, so a kill leaves the previous
//! checkpoints intact. Each participant keeps its last [`KEEP`].
//!
//! A checkpoint is usable when every participant wrote it and the
//! recording holds every message they had published by then
//! ([`Resume::cut`]): resuming restores each stage, copies those messages
//! into a new recording and goes on from the next source step. What
//! follows is, by determinism, what the uninterrupted run would have
//! produced.

use crate::stage::Position;
use crate::{DataflowError, Outbox, Result, Stage};
use newton_msgs::{topics, Topic};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The folder of a run's checkpoints, beside its recording.
pub const DIR: &str = "checkpoints";
/// Checkpoints each participant keeps (older ones are deleted).
pub const KEEP: usize = 2;
const EXTENSION: &str = "state";
const MAGIC: &[u8; 8] = b"NTCHKPT\0";
/// Bumped whenever [`Checkpoint`] changes.
const FORMAT: u32 = 1;

/// One participant's checkpoint. On disk: a magic word, bincode of this
/// without the state, then the state's bytes (streamed there by
/// [`Stage::snapshot`]).
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub participant: String,
    /// The step it was taken after.
    pub stamp_ns: u64,
    pub position: Position,
    /// [`Stage::snapshot`]'s bytes (None for a stage that keeps no state).
    pub state: Option<Vec<u8>>,
}

/// What precedes the state in a checkpoint file.
#[derive(Serialize, Deserialize)]
struct Head {
    format: u32,
    participant: String,
    stamp_ns: u64,
    position: Position,
}

impl Checkpoint {
    fn path(run_dir: &Path, stamp_ns: u64, participant: &str) -> PathBuf {
        run_dir.join(DIR).join(stamp_ns.to_string()).join(format!("{participant}.{EXTENSION}"))
    }

    /// Reads `participant`'s checkpoint after the step at `stamp_ns`.
    pub fn load(run_dir: &Path, stamp_ns: u64, participant: &str) -> Result<Checkpoint> {
        let path = Checkpoint::path(run_dir, stamp_ns, participant);
        let bad = |why: String| DataflowError::Config(format!("checkpoint {}: {why}", path.display()));
        let bytes = std::fs::read(&path).map_err(|e| bad(format!("cannot read it: {e}")))?;
        let mut body = bytes.strip_prefix(MAGIC.as_slice()).ok_or_else(|| bad("not a NEWTON checkpoint".into()))?;
        let head: Head = bincode::deserialize_from(&mut body).map_err(|e| bad(format!("damaged ({e})")))?;
        if head.format != FORMAT {
            return Err(bad(format!("format {}, this newton reads format {FORMAT}", head.format)));
        }
        if head.participant != participant || head.stamp_ns != stamp_ns {
            return Err(bad(format!("it is {}'s after {} ns", head.participant, head.stamp_ns)));
        }
        Ok(Checkpoint {
            participant: head.participant,
            stamp_ns,
            position: head.position,
            // A stage that keeps a state writes some bytes of it.
            state: (!body.is_empty()).then(|| body.to_vec()),
        })
    }

    /// The last seq published per topic by then.
    pub fn produced(&self) -> impl Iterator<Item = (&str, u64)> {
        self.position.next_seq.iter().filter(|(_, n)| *n > 0).map(|(t, n)| (t.as_str(), n - 1))
    }
}

/// When a participant saves, and where.
pub struct Schedule {
    run_dir: PathBuf,
    every_ns: u64,
    next_due: u64,
    written: Vec<u64>,
}

impl Schedule {
    /// Checkpoints every `every_s` seconds of stream under `run_dir`
    /// (None when `every_s` is 0), the first after `after_ns` (the step a
    /// resumed run went on from).
    pub fn new(run_dir: &Path, every_s: f64, after_ns: Option<u64>) -> Option<Schedule> {
        let every_ns = (every_s * 1e9).round() as u64;
        (every_ns > 0).then(|| Schedule {
            run_dir: run_dir.to_path_buf(),
            every_ns,
            next_due: after_ns.map_or(every_ns, |s| (s / every_ns + 1) * every_ns),
            written: after_ns.into_iter().collect(),
        })
    }

    /// After each step: saves `stage` and `out` when a checkpoint is due.
    pub fn after_step(&mut self, participant: &str, out: &Outbox, stage: &dyn Stage) -> Result<()> {
        let stamp_ns = out.clock();
        if stamp_ns < self.next_due {
            return Ok(());
        }
        self.next_due = (stamp_ns / self.every_ns + 1) * self.every_ns;
        let path = Checkpoint::path(&self.run_dir, stamp_ns, participant);
        let fail = |e: &dyn std::fmt::Display| {
            DataflowError::stage(participant, format!("cannot write its checkpoint {}: {e}", path.display()))
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| fail(&e))?;
        }
        // Streamed: a large state (the trainer's) is never held in memory.
        let partial = path.with_extension("partial");
        let head = Head { format: FORMAT, participant: participant.to_string(), stamp_ns, position: out.position() };
        let mut file = std::io::BufWriter::new(std::fs::File::create(&partial).map_err(|e| fail(&e))?);
        file.write_all(MAGIC).map_err(|e| fail(&e))?;
        bincode::serialize_into(&mut file, &head).map_err(|e| fail(&e))?;
        stage.snapshot(&mut file)?;
        let file = file.into_inner().map_err(|e| fail(&e.error()))?;
        file.sync_all().map_err(|e| fail(&e))?;
        let bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
        std::fs::rename(&partial, &path).map_err(|e| fail(&e))?;
        log::debug!("{participant}: checkpoint after {:.3} s ({bytes} bytes)", stamp_ns as f64 * 1e-9);
        self.written.push(stamp_ns);
        while self.written.len() > KEEP {
            let old = self.written.remove(0);
            let _ = std::fs::remove_file(Checkpoint::path(&self.run_dir, old, participant));
            // The last participant out removes the folder.
            let _ = std::fs::remove_dir(self.run_dir.join(DIR).join(old.to_string()));
        }
        Ok(())
    }
}

/// Where a killed run goes on from: every participant's checkpoint after
/// the same step.
#[derive(Debug, Clone)]
pub struct Resume {
    pub stamp_ns: u64,
    pub checkpoints: BTreeMap<String, Checkpoint>,
}

impl Resume {
    /// The newest checkpoints under `run_dir` that every one of
    /// `participants` wrote, newest first (each loaded and checked).
    pub fn candidates(run_dir: &Path, participants: &[String]) -> Result<Vec<Resume>> {
        let dir = run_dir.join(DIR);
        let mut stamps: Vec<u64> = match std::fs::read_dir(&dir) {
            Ok(entries) => entries.flatten().filter_map(|e| e.file_name().to_str()?.parse().ok()).collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(DataflowError::Config(format!("cannot read {}: {e}", dir.display()))),
        };
        stamps.sort_unstable_by(|a, b| b.cmp(a));
        let mut found = Vec::new();
        for stamp_ns in stamps {
            let all = participants.iter().all(|p| Checkpoint::path(run_dir, stamp_ns, p).exists());
            if !all {
                continue;
            }
            let checkpoints = participants
                .iter()
                .map(|p| Checkpoint::load(run_dir, stamp_ns, p).map(|c| (p.clone(), c)))
                .collect::<Result<BTreeMap<_, _>>>()?;
            found.push(Resume { stamp_ns, checkpoints });
        }
        Ok(found)
    }

    /// The last seq every topic had been published at by then: what the
    /// recording must hold, and what a resumed recorder copies.
    pub fn cut(&self) -> Result<BTreeMap<Topic, u64>> {
        let mut cut = BTreeMap::new();
        for c in self.checkpoints.values() {
            for (name, seq) in c.produced() {
                let topic = topics::by_name(name).ok_or_else(|| {
                    DataflowError::Config(format!(
                        "{}'s checkpoint names topic {name}, which no stage publishes",
                        c.participant
                    ))
                })?;
                cut.insert(topic, seq);
            }
        }
        Ok(cut)
    }

    /// `participant`'s checkpoint.
    pub fn of(&self, participant: &str) -> Option<&Checkpoint> {
        self.checkpoints.get(participant)
    }

    /// Restores `stage` and `out` from `participant`'s checkpoint; returns
    /// the last seq it had consumed per input topic.
    pub fn restore(&self, participant: &str, stage: &mut dyn Stage, out: &mut Outbox) -> Result<BTreeMap<Topic, u64>> {
        let c = self
            .of(participant)
            .ok_or_else(|| DataflowError::stage(participant, "has no checkpoint to resume from"))?;
        if let Some(state) = &c.state {
            stage.restore(state)?;
        }
        out.resume_at(&c.position)?;
        c.position
            .consumed
            .iter()
            .map(|(name, seq)| {
                topics::by_name(name).map(|t| (t, *seq)).ok_or_else(|| {
                    DataflowError::stage(
                        participant,
                        format!("its checkpoint names topic {name}, which no stage publishes"),
                    )
                })
            })
            .collect()
    }
}
