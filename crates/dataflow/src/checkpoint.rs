//! Checkpoints of a lockstep run: each participant's state at the end of
//! one step, in files beside the recording, so a killed run goes on from
//! the last one (`newton run --resume`) instead of from the start.
//!
//! Every `record.checkpoint_every_s` seconds of stream (counted from the
//! first step's stamp), each stage writes
//! `<run>/checkpoints/<stamp_ns>/<participant>.state` after its first step
//! stamped at or past the next multiple: in lockstep every participant
//! takes a step at every source stamp, so all of them pick the same step
//! without talking to each other. A file holds a head (the run's pipeline
//! fingerprint, the stage's outbox numbering) and the stage's own state
//! ([`Stateful::snapshot`](crate::Stateful::snapshot), streamed; nothing for a stage without one); it is
//! written whole and renamed into place, so a kill leaves the previous
//! checkpoints intact. What never changes once saved (a keyframe's pixels)
//! a stage may store once, in `checkpoints/blobs/` ([`Blobs`]), and refer
//! to from every later checkpoint. Each participant keeps its last [`KEEP`]. A
//! checkpoint that cannot be written (a full disk) is warned about and
//! skipped: it never ends the run.
//!
//! A checkpoint is usable when every participant wrote it for the same
//! pipeline and the recording holds every message they had published by
//! then ([`Resume::cut`]): resuming restores each stage, copies those
//! messages into a new recording and goes on from the next source step.
//! What follows is, by determinism, what the uninterrupted run would have
//! produced.

use crate::stage::Position;
use crate::{Blobs, DataflowError, Outbox, Result, Stage};
use bincode::Options;
use newton_msgs::{topics, Topic};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::{BufRead, Read, Write};
use std::path::{Path, PathBuf};

/// The folder of a run's checkpoints, beside its recording.
pub const DIR: &str = "checkpoints";
/// Checkpoints each participant keeps (older ones are deleted): one more
/// than the last, for a recorder that had not written that far.
pub const KEEP: usize = 3;
const EXTENSION: &str = "state";
const MAGIC: &[u8; 8] = b"NTCHKPT\0";
/// Bumped whenever [`Head`] changes.
const FORMAT: u32 = 2;
/// A head is the outbox's numbering: kilobytes. More is a damaged file.
const HEAD_LIMIT: u64 = 1 << 24;

/// The fingerprint of a pipeline's effective text: a checkpoint of one
/// run is never taken for another's.
pub fn pipeline_fingerprint(pipeline_toml: &str) -> u32 {
    crc32fast::hash(pipeline_toml.as_bytes())
}

/// What a checkpoint file holds before the stage's state (after the magic
/// word and the format number).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Head {
    pub participant: String,
    /// The step it was taken after.
    pub stamp_ns: u64,
    /// The first step's stamp: checkpoints fall at multiples after it.
    pub origin_ns: u64,
    /// [`pipeline_fingerprint`] of the run.
    pub pipeline: u32,
    pub position: Position,
}

fn path(run_dir: &Path, stamp_ns: u64, participant: &str) -> PathBuf {
    run_dir.join(DIR).join(stamp_ns.to_string()).join(format!("{participant}.{EXTENSION}"))
}

/// Opens `participant`'s checkpoint after `stamp_ns` and reads its head;
/// the state follows in the reader.
fn open(run_dir: &Path, stamp_ns: u64, participant: &str) -> Result<(Head, impl BufRead)> {
    let path = path(run_dir, stamp_ns, participant);
    let bad = |why: String| DataflowError::Config(format!("checkpoint {}: {why}", path.display()));
    let file = std::fs::File::open(&path).map_err(|e| bad(format!("cannot read it: {e}")))?;
    let mut r = std::io::BufReader::new(file);
    let mut magic = [0u8; 12];
    r.read_exact(&mut magic).map_err(|_| bad("not a NEWTON checkpoint".into()))?;
    if &magic[..8] != MAGIC {
        return Err(bad("not a NEWTON checkpoint".into()));
    }
    let format = u32::from_le_bytes([magic[8], magic[9], magic[10], magic[11]]);
    if format != FORMAT {
        return Err(bad(format!("format {format}, this newton reads format {FORMAT}")));
    }
    // A damaged length in the head must not ask for gigabytes.
    let head: Head = bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .allow_trailing_bytes()
        .with_limit(HEAD_LIMIT)
        .deserialize_from(&mut r)
        .map_err(|e| bad(format!("damaged ({e})")))?;
    if head.participant != participant || head.stamp_ns != stamp_ns {
        return Err(bad(format!("it is {}'s after {} ns", head.participant, head.stamp_ns)));
    }
    Ok((head, r))
}

/// Removes `participant`'s checkpoints and blobs under `run_dir`: an
/// earlier run's, when it starts afresh beside other participants' files.
pub fn forget(run_dir: &Path, participant: &str) -> Result<()> {
    let dir = run_dir.join(DIR);
    let entries = match std::fs::read_dir(&dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(DataflowError::Config(format!("cannot read {}: {e}", dir.display()))),
    };
    for e in entries.flatten() {
        let file = e.path().join(format!("{participant}.{EXTENSION}"));
        match std::fs::remove_file(&file) {
            Ok(()) => {
                // The folder goes with its last file.
                let _ = std::fs::remove_dir(e.path());
            }
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => {}
            Err(err) => return Err(DataflowError::Config(format!("cannot remove {}: {err}", file.display()))),
        }
    }
    match std::fs::remove_dir_all(dir.join(BLOBS).join(participant)) {
        Err(err) if err.kind() != std::io::ErrorKind::NotFound => {
            Err(DataflowError::Config(format!("cannot remove the old checkpoint blobs of {participant}: {err}")))
        }
        _ => Ok(()),
    }
}

/// The folder, under [`DIR`], of what checkpoints share ([`Blobs`]).
const BLOBS: &str = "blobs";

/// A participant's [`Blobs`]: files under `checkpoints/blobs/<participant>/`,
/// each written once (to a temporary name, then renamed).
struct FileBlobs {
    dir: PathBuf,
}

impl FileBlobs {
    fn of(run_dir: &Path, participant: &str) -> FileBlobs {
        FileBlobs { dir: run_dir.join(DIR).join(BLOBS).join(participant) }
    }

    fn path(&self, name: &str) -> std::io::Result<PathBuf> {
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(std::io::Error::other(format!("`{name}` is not a blob name")));
        }
        Ok(self.dir.join(name))
    }
}

impl Blobs for FileBlobs {
    fn has(&self, name: &str) -> bool {
        self.path(name).is_ok_and(|p| p.exists())
    }

    fn put(&self, name: &str, bytes: &[u8]) -> std::io::Result<()> {
        let path = self.path(name)?;
        if path.exists() {
            return Ok(());
        }
        std::fs::create_dir_all(&self.dir)?;
        // On disk for good before it has its name: every later checkpoint
        // refers to it without writing it again.
        let partial = path.with_extension("partial");
        let written = std::fs::File::create(&partial).and_then(|mut f| {
            f.write_all(bytes)?;
            f.sync_all()
        });
        if let Err(e) = written.and_then(|()| std::fs::rename(&partial, &path)) {
            let _ = std::fs::remove_file(&partial);
            return Err(e);
        }
        Ok(())
    }

    fn get(&self, name: &str) -> std::io::Result<Vec<u8>> {
        std::fs::read(self.path(name)?)
    }
}

/// [`Blobs`] in memory (tests; a stage's saved state without files).
#[derive(Debug, Default)]
pub struct MemoryBlobs(std::cell::RefCell<BTreeMap<String, Vec<u8>>>);

impl MemoryBlobs {
    /// How many are stored, and their bytes in all.
    pub fn sizes(&self) -> (usize, usize) {
        let m = self.0.borrow();
        (m.len(), m.values().map(Vec::len).sum())
    }
}

impl Blobs for MemoryBlobs {
    fn has(&self, name: &str) -> bool {
        self.0.borrow().contains_key(name)
    }

    fn put(&self, name: &str, bytes: &[u8]) -> std::io::Result<()> {
        self.0.borrow_mut().entry(name.to_string()).or_insert_with(|| bytes.to_vec());
        Ok(())
    }

    fn get(&self, name: &str) -> std::io::Result<Vec<u8>> {
        self.0.borrow().get(name).cloned().ok_or_else(|| std::io::Error::other(format!("no blob {name}")))
    }
}

/// When a participant saves, and where.
pub struct Schedule {
    run_dir: PathBuf,
    every_ns: u64,
    pipeline: u32,
    /// The first step's stamp, once seen.
    origin_ns: Option<u64>,
    next_due: u64,
    written: Vec<u64>,
}

impl Schedule {
    /// Checkpoints every `every_s` seconds of stream under `run_dir`
    /// (None when `every_s` is 0) for the pipeline of fingerprint
    /// `pipeline`; a resumed run's schedule goes on after `resumed`'s step.
    pub fn new(run_dir: &Path, every_s: f64, pipeline: u32, resumed: Option<&Head>) -> Option<Schedule> {
        let every_ns = (every_s * 1e9).round() as u64;
        (every_ns > 0).then(|| {
            let mut s = Schedule {
                run_dir: run_dir.to_path_buf(),
                every_ns,
                pipeline,
                origin_ns: None,
                next_due: 0,
                written: Vec::new(),
            };
            if let Some(h) = resumed {
                s.start(h.origin_ns);
                s.advance(h.stamp_ns);
                s.written.push(h.stamp_ns);
            }
            s
        })
    }

    fn start(&mut self, origin_ns: u64) {
        self.origin_ns = Some(origin_ns);
        self.next_due = origin_ns.saturating_add(self.every_ns);
    }

    /// The next multiple after `stamp_ns`.
    fn advance(&mut self, stamp_ns: u64) {
        let origin = self.origin_ns.unwrap_or(0);
        let k = stamp_ns.saturating_sub(origin) / self.every_ns + 1;
        self.next_due = origin.saturating_add(k.saturating_mul(self.every_ns));
    }

    /// After each step: saves `stage` and `out` when a checkpoint is due.
    /// A checkpoint that cannot be written is warned about and skipped.
    pub fn after_step(&mut self, participant: &str, out: &Outbox, stage: &mut dyn Stage) {
        let stamp_ns = out.clock();
        if self.origin_ns.is_none() {
            self.start(stamp_ns);
        }
        if stamp_ns < self.next_due {
            return;
        }
        self.advance(stamp_ns);
        let path = path(&self.run_dir, stamp_ns, participant);
        let partial = path.with_extension("partial");
        match self.write(participant, stamp_ns, out, stage, &path, &partial) {
            Ok(bytes) => {
                log::debug!("{participant}: checkpoint after {:.3} s ({bytes} bytes)", stamp_ns as f64 * 1e-9);
                self.written.push(stamp_ns);
            }
            Err(e) => {
                let _ = std::fs::remove_file(&partial);
                log::warn!(
                    "{participant}: no checkpoint after {:.3} s ({e}); the run goes on (record.checkpoint_every_s = 0 turns them off)",
                    stamp_ns as f64 * 1e-9
                );
            }
        }
        while self.written.len() > KEEP {
            let old = self.written.remove(0);
            let _ = std::fs::remove_file(self::path(&self.run_dir, old, participant));
            // The last participant out removes the folder.
            let _ = std::fs::remove_dir(self.run_dir.join(DIR).join(old.to_string()));
        }
    }

    fn write(
        &self,
        participant: &str,
        stamp_ns: u64,
        out: &Outbox,
        stage: &mut dyn Stage,
        path: &Path,
        partial: &Path,
    ) -> Result<u64> {
        let fail = |e: &dyn std::fmt::Display| DataflowError::stage(participant, format!("{}: {e}", path.display()));
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| fail(&e))?;
        }
        let head = Head {
            participant: participant.to_string(),
            stamp_ns,
            origin_ns: self.origin_ns.unwrap_or(0),
            pipeline: self.pipeline,
            position: out.position(),
        };
        let mut file = std::io::BufWriter::new(std::fs::File::create(partial).map_err(|e| fail(&e))?);
        file.write_all(MAGIC).and_then(|()| file.write_all(&FORMAT.to_le_bytes())).map_err(|e| fail(&e))?;
        bincode::serialize_into(&mut file, &head).map_err(|e| fail(&e))?;
        // Streamed: a large state (the trainer's) is never held in memory.
        if let Some(state) = stage.state() {
            state.snapshot_with(&mut file, &FileBlobs::of(&self.run_dir, participant))?;
        }
        let file = file.into_inner().map_err(|e| fail(&e.error()))?;
        file.sync_all().map_err(|e| fail(&e))?;
        let bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
        std::fs::rename(partial, path).map_err(|e| fail(&e))?;
        Ok(bytes)
    }
}

/// Where a killed run goes on from: every participant's checkpoint head
/// after the same step (the states are read when each stage restores).
#[derive(Debug, Clone)]
pub struct Resume {
    run_dir: PathBuf,
    pub stamp_ns: u64,
    pub heads: BTreeMap<String, Head>,
}

impl Resume {
    /// The checkpoints under `run_dir` that every one of `participants`
    /// wrote for the pipeline of fingerprint `pipeline`, newest first
    /// (only their heads are read). A damaged one is warned about and
    /// passed over.
    pub fn candidates(run_dir: &Path, participants: &[String], pipeline: u32) -> Result<Vec<Resume>> {
        let dir = run_dir.join(DIR);
        let mut stamps: Vec<u64> = match std::fs::read_dir(&dir) {
            Ok(entries) => entries.flatten().filter_map(|e| e.file_name().to_str()?.parse().ok()).collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(DataflowError::Config(format!("cannot read {}: {e}", dir.display()))),
        };
        stamps.sort_unstable_by(|a, b| b.cmp(a));
        let mut found = Vec::new();
        'stamps: for stamp_ns in stamps {
            let mut heads = BTreeMap::new();
            for p in participants {
                if !path(run_dir, stamp_ns, p).exists() {
                    continue 'stamps;
                }
                match open(run_dir, stamp_ns, p) {
                    Ok((head, _)) if head.pipeline == pipeline => {
                        heads.insert(p.clone(), head);
                    }
                    Ok(_) => {
                        log::warn!("the checkpoint of {p} after {stamp_ns} ns is another run's (another pipeline); passed over");
                        continue 'stamps;
                    }
                    Err(e) => {
                        log::warn!("{e}; passed over");
                        continue 'stamps;
                    }
                }
            }
            found.push(Resume { run_dir: run_dir.to_path_buf(), stamp_ns, heads });
        }
        Ok(found)
    }

    /// The last seq every topic had been published at by then: what the
    /// recording must hold, and what a resumed recorder copies.
    pub fn cut(&self) -> Result<BTreeMap<Topic, u64>> {
        let mut cut = BTreeMap::new();
        for h in self.heads.values() {
            for (name, next) in h.position.next_seq.iter().filter(|(_, n)| *n > 0) {
                let topic = topics::by_name(name).ok_or_else(|| {
                    DataflowError::Config(format!(
                        "{}'s checkpoint names topic {name}, which no stage publishes",
                        h.participant
                    ))
                })?;
                cut.insert(topic, next - 1);
            }
        }
        Ok(cut)
    }

    /// How far into the stream its step is (seconds after the first step).
    pub fn stream_s(&self) -> f64 {
        self.heads.values().next().map_or(0.0, |h| h.stamp_ns.saturating_sub(h.origin_ns) as f64 * 1e-9)
    }

    /// `participant`'s checkpoint head.
    pub fn head(&self, participant: &str) -> Option<&Head> {
        self.heads.get(participant)
    }

    /// Restores `stage` and `out` from `participant`'s checkpoint (its
    /// state read now, and let go once restored); returns the last seq it
    /// had consumed per input topic. A stage that keeps a state and a
    /// checkpoint without one (or the reverse) are refused: another kind
    /// of stage wrote it.
    pub fn restore(&self, participant: &str, stage: &mut dyn Stage, out: &mut Outbox) -> Result<BTreeMap<Topic, u64>> {
        let refuse = |why: &str| DataflowError::stage(participant, format!("cannot resume: {why}"));
        let head = self.head(participant).ok_or_else(|| refuse("it has no checkpoint"))?;
        let consumed = head
            .position
            .consumed
            .iter()
            .map(|(name, seq)| {
                topics::by_name(name)
                    .map(|t| (t, *seq))
                    .ok_or_else(|| refuse(&format!("its checkpoint names topic {name}, which no stage publishes")))
            })
            .collect::<Result<BTreeMap<_, _>>>()?;
        // A stage that keeps a state writes some bytes of it.
        let (_, mut r) = open(&self.run_dir, self.stamp_ns, participant)?;
        let has_state = !r.fill_buf()?.is_empty();
        let state = stage.state();
        let keeps_state = state.is_some();
        if keeps_state != has_state {
            let (stage_says, file_says) = if keeps_state { ("keeps", "none") } else { ("keeps none", "one") };
            return Err(refuse(&format!(
                "this stage {stage_says} state but its checkpoint holds {file_says} (written by another kind of stage, or by a replay)"
            )));
        }
        if let Some(state) = state {
            state.restore_with(&mut r, &FileBlobs::of(&self.run_dir, participant))?;
        }
        out.resume_at(&head.position)?;
        Ok(consumed)
    }
}
