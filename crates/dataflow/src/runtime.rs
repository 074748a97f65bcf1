//! Drives stages and the recorder over the bus, in one process (threads
//! sharing one zenoh session) or one participant per process.
//!
//! Every participant subscribes first, then announces itself, then waits
//! until every participant of the pipeline is present, so nothing is
//! published before its consumers listen. A source in lockstep mode keeps
//! at most `run.window` steps ahead of the slowest stage; in live mode it
//! paces its steps by their stamps, and a stage that works while idle (the
//! trainer) takes empty steps whenever no input is waiting. A stage that finishes waits for the
//! recorder to close the file before it leaves, so nothing in flight is lost.
//! While it waits, every participant watches (`watch.rs`) the others:
//! one that left before finishing, or a run that stalled, stops it with an
//! error, so a fault anywhere ends the run everywhere with a non-zero exit.

use crate::bus::{Bus, Roster};
use crate::checkpoint::{pipeline_fingerprint, Resume, Schedule};
use crate::merge::Merger;
use crate::recorder::{Recorder, RunSummary};
use crate::watch::Watch;
use crate::{
    BusConfig, Consumer, DataflowError, Envelope, Outbox, Produced, Result, RunConfig, RunMode, Source, Stage,
};
use newton_msgs::{pb, topics, Topic};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Name under which the recorder joins the bus.
pub const RECORDER: &str = "recorder";

/// What every participant of a run shares.
#[derive(Clone)]
pub struct RunContext {
    pub run: RunConfig,
    pub bus: BusConfig,
    /// Everyone who must be on the bus before data flows: the stages and,
    /// when recording, the recorder.
    pub participants: Vec<String>,
    /// Set to stop every participant (Ctrl-C, or a stage that failed).
    pub stop: Arc<AtomicBool>,
    /// Source steps published so far (for progress bars).
    pub progress: Arc<AtomicU64>,
    /// Why the run stopped, when a participant of this process failed.
    failure: Arc<Mutex<Option<String>>>,
    /// Lockstep runs: the run folder checkpoints go into, every how many
    /// seconds of stream, and the pipeline's fingerprint ([`crate::checkpoint`]).
    checkpoints: Option<(PathBuf, f64, u32)>,
    /// A resumed run: where each participant goes on from.
    resume: Option<Arc<Resume>>,
    /// One participant of a multi-process run: whether it may rejoin the
    /// run if it finds it under way (a restart, `rejoin.rs`), or why not.
    rejoin: Option<std::result::Result<(), String>>,
}

impl RunContext {
    pub fn new(run: RunConfig, bus: BusConfig, participants: Vec<String>, stop: Arc<AtomicBool>) -> RunContext {
        RunContext {
            run,
            bus,
            participants,
            stop,
            progress: Arc::default(),
            failure: Arc::default(),
            checkpoints: None,
            resume: None,
            rejoin: None,
        }
    }

    /// A participant started on its own (`newton stage`): if it finds the
    /// run under way, it is a restart and rejoins, or, when `may` says why
    /// it cannot, stops with that reason.
    pub fn rejoining(mut self, may: std::result::Result<(), String>) -> RunContext {
        self.rejoin = Some(may);
        self
    }

    /// Each stage saves a checkpoint into `run_dir` every `every_s`
    /// seconds of stream (lockstep only; 0 = never), marked as the run of
    /// the effective pipeline text `pipeline_toml`.
    pub fn with_checkpoints(mut self, run_dir: &std::path::Path, every_s: f64, pipeline_toml: &str) -> RunContext {
        if self.run.mode == RunMode::Lockstep && every_s > 0.0 {
            self.checkpoints = Some((run_dir.to_path_buf(), every_s, pipeline_fingerprint(pipeline_toml)));
        }
        self
    }

    /// Every participant goes on from its checkpoint in `resume`.
    pub fn resuming(mut self, resume: Resume) -> RunContext {
        self.resume = Some(Arc::new(resume));
        self
    }

    /// `participant`'s checkpoint schedule, if the run keeps them.
    fn schedule(&self, participant: &str) -> Option<Schedule> {
        let (dir, every_s, pipeline) = self.checkpoints.as_ref()?;
        Schedule::new(dir, *every_s, *pipeline, self.resume.as_ref().and_then(|r| r.head(participant)))
    }

    /// Stops every participant of this process, remembering the first
    /// failure for the recording's status.
    pub fn fail(&self, who: &str, why: &DataflowError) {
        if let Ok(mut f) = self.failure.lock() {
            f.get_or_insert_with(|| format!("{who} failed: {why}"));
        }
        self.stop.store(true, Ordering::Relaxed);
    }

    fn failure(&self) -> Option<String> {
        self.failure.lock().ok().and_then(|f| f.clone())
    }

    /// How long a participant waits for the others. A resumed run's stages
    /// restore their checkpoints before they join (a long run's trainer
    /// state is gigabytes), so they get at least ten minutes.
    fn join_timeout(&self) -> Duration {
        let least = if self.resume.is_some() { 600.0 } else { 0.1 };
        Duration::from_secs_f64(self.bus.join_timeout_s.max(least))
    }

    fn stages(&self) -> impl Iterator<Item = &String> {
        self.participants.iter().filter(|p| p.as_str() != RECORDER)
    }
}

/// Runs one step: feeds the messages in order, then closes it with a
/// watermark. Shared by the runtime and by replay, so both do the same.
pub fn process_step(stage: &mut dyn Consumer, out: &mut Outbox, step: &[Envelope]) -> Result<()> {
    for msg in step {
        out.consume(msg);
        if !msg.topic.is_watermark() {
            stage.on_message(msg, out)?;
        }
    }
    stage.end_step(out)?;
    out.emit_watermark(false)
}

/// Ends a stage: consumes `finals` (what its peer workers published in its
/// last step, then the upstream finished watermarks), then publishes its
/// final outputs and its own finished watermark.
///
/// The final outputs are stamped 1 ns after the stage's last step: its
/// last watermark promised nothing more at or before that step's stamp, so
/// a consumer holds them until the finished watermark, and takes them as
/// one step whatever their arrival timing.
pub fn finish_stage(stage: &mut dyn Consumer, out: &mut Outbox, finals: &[Envelope]) -> Result<()> {
    for m in finals {
        out.consume(m);
        if !m.topic.is_watermark() {
            stage.on_message(m, out)?;
        }
    }
    out.set_clock(out.clock().saturating_add(1));
    stage.finish(out)?;
    finish_watermarks(out)
}

/// The finished watermark, after a plain one if the stage closed no step:
/// consumers refuse a finished watermark that counts none before it (what
/// a forger who does not know the stream would send).
pub(crate) fn finish_watermarks(out: &mut Outbox) -> Result<()> {
    let own = newton_msgs::topics::watermark_of(out.stage()).map(|t| t.name());
    if !out.produced().iter().any(|p| Some(&p.topic) == own.as_ref()) {
        out.emit_watermark(false)?;
    }
    out.emit_watermark(true)
}

/// Ends a source: its final outputs, if any, and its finished watermark
/// (a source has no consumer-side step to protect, so no clock step).
pub fn finish_source(stage: &mut dyn Source, out: &mut Outbox) -> Result<()> {
    stage.finish(out)?;
    finish_watermarks(out)
}

fn wait_for_everyone(roster: &Roster, ctx: &RunContext, me: &str) -> Result<()> {
    wait_for_everyone_while(roster, ctx, me, || {})
}

/// [`wait_for_everyone`], doing `meanwhile` every slice of the wait.
fn wait_for_everyone_while(roster: &Roster, ctx: &RunContext, me: &str, mut meanwhile: impl FnMut()) -> Result<()> {
    let deadline = Instant::now() + ctx.join_timeout();
    let everyone = |present: &std::collections::BTreeSet<String>| ctx.participants.iter().all(|p| present.contains(p));
    // In slices, so a stop (Ctrl-C, a participant of this process that
    // failed to start) is noticed while waiting.
    while !roster.wait_for(Duration::from_millis(200), everyone) {
        meanwhile();
        if ctx.stop.load(Ordering::Relaxed) {
            return Err(DataflowError::Interrupted);
        }
        if Instant::now() >= deadline {
            return Err(missing(roster, ctx, me));
        }
    }
    Ok(())
}

fn missing(roster: &Roster, ctx: &RunContext, me: &str) -> DataflowError {
    let present = roster.present();
    let missing: Vec<&str> = ctx.participants.iter().filter(|p| !present.contains(*p)).map(String::as_str).collect();
    DataflowError::Bus(format!(
        "{me}: waited {:.0} s for {} to join run `{}`; start each with `newton stage NAME --pipeline ...` on the same bus",
        ctx.join_timeout().as_secs_f64(),
        missing.join(", "),
        ctx.run.name
    ))
}

/// A finished participant stays until the recorder has closed the file;
/// then the run was incomplete if a stage is gone without finishing.
/// The recorder closes once every stage has finished, so its 120 s count
/// from then: a stage still at work (a long last render round) is watched
/// for death and stalls instead.
fn wait_for_recorder_to_close(roster: &Roster, watch: &mut Watch, ctx: &RunContext, me: &str) -> Result<()> {
    if !ctx.participants.iter().any(|p| p == RECORDER) {
        return Ok(());
    }
    let grace = Duration::from_secs(120);
    let mut deadline = Instant::now() + grace;
    while !roster.wait_for(Duration::from_millis(100), |present| !present.contains(RECORDER)) {
        let present = roster.present();
        if ctx.stages().any(|s| s != me && present.contains(s) && !watch.finished(s)) {
            deadline = Instant::now() + grace;
        } else if Instant::now() >= deadline {
            log::warn!(
                "{me}: every stage finished 120 s ago, but the recorder has not closed its file; leaving anyway"
            );
            return Ok(());
        }
        watch.check(roster)?;
    }
    let present = roster.present();
    let lost: Vec<&str> =
        ctx.stages().filter(|s| !present.contains(*s) && !watch.finished(s)).map(String::as_str).collect();
    if lost.is_empty() {
        Ok(())
    } else {
        Err(DataflowError::Fault(format!(
            "{me} finished, but the run is incomplete: {} left before finishing (see the recording's status)",
            lost.join(", ")
        )))
    }
}

struct Publishers(BTreeMap<newton_msgs::Topic, crate::bus::Publisher>);

impl Publishers {
    fn new(bus: &Bus, stage: &dyn Stage) -> Result<Publishers> {
        let mut map = BTreeMap::new();
        let wm = topics::watermark_of(stage.name())
            .ok_or_else(|| DataflowError::stage(stage.name(), "is not a known stage name"))?;
        for t in stage.outputs().into_iter().chain([wm]) {
            map.insert(t, bus.publisher(t)?);
        }
        Ok(Publishers(map))
    }

    fn publish(&self, msgs: Vec<Envelope>) -> Result<()> {
        for m in &msgs {
            let p = self
                .0
                .get(&m.topic)
                .ok_or_else(|| DataflowError::Bus(format!("no publisher for {}", m.topic.name())))?;
            p.put(m)?;
        }
        Ok(())
    }
}

/// Watermarks of every stage, updated from bus callbacks without blocking.
#[derive(Default)]
struct Board {
    through: Mutex<BTreeMap<String, (u64, bool)>>,
    changed: Condvar,
}

/// Runs a stage until its inputs end. Sources (no inputs) produce steps.
pub fn run_stage(bus: &Bus, mut stage: Box<dyn Stage>, ctx: &RunContext) -> Result<()> {
    let name = stage.name().to_string();
    let publishers = Arc::new(Publishers::new(bus, stage.as_ref())?);
    let early = Arc::clone(&publishers);
    let mut out = Outbox::new(&name, stage.outputs()).publishing_with(Box::new(move |msgs| early.publish(msgs)));
    let roster = bus.roster()?;
    let mut watch = Watch::new(bus, &ctx.bus, &name, &ctx.participants)?;
    let mut merger = Merger::new(&stage.inputs()).consumed_by(&name);
    let mut schedule = ctx.schedule(&name);
    // A restarted participant's missed inputs: every message after these.
    let mut missed = None;
    let (mut presence, mut repeat_steps) = (None, 0);
    if let Some(resume) = &ctx.resume {
        let consumed = resume.restore(&name, stage.as_mut(), &mut out)?;
        merger = merger.resume_after(&consumed, resume.stamp_ns);
        log::info!("{name}: resumed after the step at {:.3} s", resume.stamp_ns as f64 * 1e-9);
    } else if let Some(may) = &ctx.rejoin {
        let own_watermark = topics::watermark_of(&name);
        let own: Vec<_> = merger.subscriptions().into_iter().chain(stage.outputs()).chain(own_watermark).collect();
        if let Some(held) = crate::rejoin::under_way(bus, &roster, &own, ctx.join_timeout())? {
            if let Err(why) = may {
                return Err(DataflowError::stage(
                    &name,
                    format!(
                        "run `{}` is under way, and this stage cannot rejoin it: {why}; start the whole run again",
                        ctx.run.name
                    ),
                ));
            }
            wait_for_the_old_one_to_leave(&roster, ctx, &name)?;
            // Present at once, and busy while restoring: the others wait
            // for a participant that is back, however long its state takes.
            presence = Some(bus.announce(&name)?);
            watch.set_busy(true);
            let rejoined = restore_own_checkpoint(ctx, &name, stage.as_mut(), &mut out, merger, &held)?;
            watch.set_busy(false);
            (merger, schedule, missed) = (rejoined.merger, rejoined.schedule, Some(rejoined.missed_after));
            // The steps it takes again until it is where it died.
            let next = |t: Topic| out.position().next_seq.iter().find(|(n, _)| *n == t.name()).map_or(0, |(_, s)| *s);
            repeat_steps = own_watermark.and_then(|w| Some((held.get(&w)? + 1).saturating_sub(next(w)))).unwrap_or(0);
        } else if let Some((dir, _, _)) = &ctx.checkpoints {
            crate::checkpoint::forget(dir, &name)?;
        }
    }
    if stage.is_source() {
        return run_source(
            bus,
            stage.as_mut(),
            &mut out,
            &publishers,
            (&roster, &mut watch, &mut schedule),
            ctx,
            Rejoining { presence, repeat_steps },
        );
    }
    let (tx, rx) = ctx.bus.receive_queue(1);
    let _subs = merger.subscriptions().into_iter().map(|t| bus.subscribe(t, tx.clone())).collect::<Result<Vec<_>>>()?;
    drop(tx);
    let queries = if stage.queries().is_some() { Some(bus.queryable(&name)?) } else { None };
    let _presence = presence.map_or_else(|| bus.announce(&name), Ok)?;
    wait_for_everyone(&roster, ctx, &name)?;
    watch.start();
    if let Some(after) = &missed {
        watch.set_busy(true);
        catch_up(bus, &rx, &mut merger, after, &name)?;
        watch.set_busy(false);
    }
    log::info!("{name}: running ({})", ctx.run.mode.as_str());
    loop {
        if ctx.stop.load(Ordering::Relaxed) {
            return Err(DataflowError::Interrupted);
        }
        let idle_work = ctx.run.mode == RunMode::Live && stage.consumer()?.works_while_idle();
        let wait = Duration::from_millis(if idle_work { 0 } else { 100 });
        let push = |merger: &mut Merger, msg: Envelope| match missed {
            Some(_) => push_filling_gaps(bus, merger, msg),
            None => merger.push(msg),
        };
        match rx.recv_timeout(wait) {
            Ok(msg) => push(&mut merger, msg)?,
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => return Err(DataflowError::Bus(format!("{name}: the bus closed"))),
        }
        // In live mode take what arrived so far as one batch; in lockstep
        // drain everything so the window, not the queue, bounds memory.
        let limit = match ctx.run.mode {
            RunMode::Lockstep => usize::MAX,
            RunMode::Live => ctx.bus.queue.max(1),
        };
        for msg in rx.try_iter().take(limit) {
            push(&mut merger, msg)?;
        }
        for g in merger.take_gaps() {
            log::warn!("{name}: gap on {}: expected seq {}, got {}", g.topic, g.expected, g.got);
        }
        let mut stepped = false;
        loop {
            let step = match ctx.run.mode {
                RunMode::Lockstep => merger.next_lockstep(),
                RunMode::Live => merger.next_live(),
            };
            let Some(step) = step else { break };
            watch.set_busy(true);
            process_step(stage.consumer()?, &mut out, &step)?;
            publishers.publish(out.take())?;
            if let Some(s) = schedule.as_mut() {
                s.after_step(&name, &out, stage.as_mut());
            }
            watch.set_busy(false);
            stepped = true;
        }
        if let (Some(q), Some(answers)) = (&queries, stage.queries()) {
            q.answer_waiting(|request| answers.answer(request, bus).map_err(|e| e.to_string()));
        }
        if !stepped {
            watch.check(&roster)?;
        }
        if idle_work && !stepped && !merger.done() {
            process_step(stage.consumer()?, &mut out, &[])?;
            publishers.publish(out.take())?;
        }
        if merger.done() {
            watch.set_busy(true);
            finish_stage(stage.consumer()?, &mut out, &merger.take_finals())?;
            watch.set_busy(false);
            publishers.publish(out.take())?;
            break;
        }
    }
    log::info!("{name}: finished");
    // What the stage holds (a trainer's models, a renderer's copies) is
    // not needed while the others finish and the recorder closes.
    drop(stage);
    wait_for_recorder_to_close(&roster, &mut watch, ctx, &name)
}

/// A restarted participant, restored: what it goes on from.
struct Rejoined {
    /// Per input, the last seq its checkpoint had consumed (None: all missed).
    missed_after: BTreeMap<Topic, Option<u64>>,
    merger: Merger,
    schedule: Option<Schedule>,
}

/// Restores a restarted participant into `stage`, `out` and `merger` from
/// its newest checkpoint of this run after which the recorder, holding
/// `held` (the last seq per topic), lacks none of its outputs: it publishes
/// again only from there on, so nothing can be missing (a killed recorder
/// loses the chunk it was filling). From nothing when none qualifies.
fn restore_own_checkpoint(
    ctx: &RunContext,
    name: &str,
    stage: &mut dyn Stage,
    out: &mut Outbox,
    merger: Merger,
    held: &BTreeMap<Topic, u64>,
) -> Result<Rejoined> {
    let covered = |r: &Resume| {
        r.head(name).is_some_and(|h| {
            h.position.next_seq.iter().all(|(topic, next)| {
                *next == 0 || topics::by_name(topic).and_then(|t| held.get(&t)).is_some_and(|&last| *next <= last + 1)
            })
        })
    };
    let found = match &ctx.checkpoints {
        Some((dir, _, pipeline)) => {
            Resume::candidates(dir, &[name.to_string()], *pipeline)?.into_iter().find(|r| covered(r))
        }
        None => None,
    };
    let inputs = merger.subscriptions();
    let Some(resume) = found else {
        log::info!(
            "{name}: run `{}` is under way: rejoining from its start (no checkpoint of this stage)",
            ctx.run.name
        );
        let missed_after = inputs.into_iter().map(|t| (t, None)).collect();
        return Ok(Rejoined { missed_after, merger, schedule: ctx.schedule(name) });
    };
    let consumed = resume.restore(name, stage, out)?;
    log::info!(
        "{name}: run `{}` is under way: rejoining after the step at {:.3} s (its checkpoint)",
        ctx.run.name,
        resume.stamp_ns as f64 * 1e-9
    );
    let schedule = ctx
        .checkpoints
        .as_ref()
        .and_then(|(dir, every_s, pipeline)| Schedule::new(dir, *every_s, *pipeline, resume.head(name)));
    Ok(Rejoined {
        missed_after: inputs.into_iter().map(|t| (t, consumed.get(&t).copied())).collect(),
        merger: merger.resume_after(&consumed, resume.stamp_ns),
        schedule,
    })
}

/// Feeds a restarted stage what it missed: asks the recorder for every
/// message after `after` while taking what arrives on the bus meanwhile
/// (zenoh's callbacks must never wait on a full queue), until the two
/// meet, then pushes both in order (the merger drops the overlap).
fn catch_up(
    bus: &Bus,
    rx: &crate::queue::Receiver,
    merger: &mut Merger,
    after: &BTreeMap<Topic, Option<u64>>,
    name: &str,
) -> Result<()> {
    const TRIES: usize = 40;
    let mut live = Vec::new();
    // Takes what arrives until `done`.
    let take_live = |live: &mut Vec<Envelope>, done: &dyn Fn() -> bool| {
        while !done() {
            match rx.recv_timeout(Duration::from_millis(20)) {
                Ok(m) => live.push(m),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    };
    let mut attempt = 0;
    loop {
        attempt += 1;
        let asked = std::thread::scope(|s| {
            let h = s.spawn(|| crate::rejoin::since(bus, after));
            take_live(&mut live, &|| h.is_finished());
            h.join()
        });
        let history = asked.map_err(|_| DataflowError::stage(name, "asking the recorder failed"))??;
        live.extend(rx.try_iter());
        let Some((topic, seq)) = crate::rejoin::hole(after, &history, &live) else {
            log::info!("{name}: caught up with {} recorded messages", history.len());
            for m in history.into_iter().chain(live) {
                merger.push(m)?;
            }
            return Ok(());
        };
        if attempt == TRIES {
            let range = |ms: &[Envelope]| {
                let seqs = ms.iter().filter(|m| m.topic == topic).map(|m| m.seq);
                match (seqs.clone().min(), seqs.max()) {
                    (Some(a), Some(b)) => format!("{a}..={b}"),
                    _ => "none".into(),
                }
            };
            return Err(DataflowError::stage(
                name,
                format!(
                    "cannot rejoin: neither the recorder nor the bus has seq {seq} of {} (the recorder sent seqs {}, the bus {})",
                    topic.name(),
                    range(&history),
                    range(&live)
                ),
            ));
        }
        // A message still on its way to the recorder: wait, taking the bus's.
        let until = Instant::now() + Duration::from_millis(250);
        take_live(&mut live, &|| Instant::now() >= until);
    }
}

/// A rejoined stage's input: a message past a hole in its topic's seqs
/// (sent before the stage subscribed, and not yet with the recorder when it
/// caught up) waits until the recorder has the missing ones, which go first.
fn push_filling_gaps(bus: &Bus, merger: &mut Merger, msg: Envelope) -> Result<()> {
    let expected = merger.last_seq(&msg.topic).map_or(0, |s| s + 1);
    if msg.seq > expected {
        let after = BTreeMap::from([(msg.topic, expected.checked_sub(1))]);
        for _ in 0..40 {
            let found: Vec<Envelope> =
                crate::rejoin::since(bus, &after)?.into_iter().filter(|m| m.seq < msg.seq).collect();
            if found.len() as u64 == msg.seq - expected {
                log::info!("{}: {} missed messages fetched from the recorder", msg.topic.name(), found.len());
                for m in found {
                    merger.push(m)?;
                }
                break;
            }
            std::thread::sleep(Duration::from_millis(250));
        }
    }
    // Still a hole: the merger reports it as a gap.
    merger.push(msg)
}

/// A restarted participant waits for its dead process to be gone from the
/// bus (a machine that lost power is noticed only when its lease ends); a
/// second live one is refused.
fn wait_for_the_old_one_to_leave(roster: &Roster, ctx: &RunContext, name: &str) -> Result<()> {
    let patience = Duration::from_secs_f64(ctx.bus.lease_s + ctx.bus.presence_timeout_s);
    if roster.present().contains(name) {
        log::info!("{name}: waiting up to {:.0} s for its earlier process to leave the bus", patience.as_secs_f64());
    }
    if roster.wait_for(patience, |p| !p.contains(name)) {
        Ok(())
    } else {
        Err(DataflowError::stage(
            name,
            format!("another `{name}` is in run `{}`: a stage cannot run twice", ctx.run.name),
        ))
    }
}

/// A restarted source: its presence, announced early, and how many steps it
/// takes again before it is where it died (its consumers took them once, so
/// the window does not wait on them).
struct Rejoining {
    presence: Option<crate::bus::Presence>,
    repeat_steps: u64,
}

fn run_source(
    bus: &Bus,
    stage: &mut dyn Stage,
    out: &mut Outbox,
    publishers: &Publishers,
    (roster, watch, schedule): (&Roster, &mut Watch, &mut Option<Schedule>),
    ctx: &RunContext,
    Rejoining { presence, mut repeat_steps }: Rejoining,
) -> Result<()> {
    let name = stage.name().to_string();
    // Pacing: the latest watermark of every other stage.
    let board = Arc::new(Board::default());
    let mut pacing = Vec::new();
    for other in ctx.stages().filter(|s| **s != name) {
        let Some(topic) = topics::watermark_of(other) else { continue };
        let b = board.clone();
        let (tx, rx) = ctx.bus.receive_queue(1);
        pacing.push(bus.subscribe(topic, tx)?);
        let stage_name = other.clone();
        std::thread::spawn(move || {
            while let Ok(msg) = rx.recv() {
                if let Ok(w) = newton_msgs::decode::<pb::Watermark>(&msg.topic.name(), &msg.payload) {
                    if let Ok(mut t) = b.through.lock() {
                        let e = t.entry(stage_name.clone()).or_insert((0, false));
                        *e = (e.0.max(w.through_stamp_ns), e.1 || w.finished);
                    }
                    b.changed.notify_all();
                }
            }
        });
    }
    let _presence = presence.map_or_else(|| bus.announce(&name), Ok)?;
    wait_for_everyone(roster, ctx, &name)?;
    watch.start();
    log::info!("{name}: producing ({})", ctx.run.mode.as_str());
    let others: Vec<String> = ctx.stages().filter(|s| **s != name).cloned().collect();
    let mut stamps: Vec<u64> = Vec::new();
    let started = Instant::now();
    let mut first_stamp = None;
    loop {
        if ctx.stop.load(Ordering::Relaxed) {
            return Err(DataflowError::Interrupted);
        }
        let repeat = repeat_steps > 0;
        if ctx.run.mode == RunMode::Lockstep && stamps.len() >= ctx.run.window && !repeat {
            let need = stamps[stamps.len() - ctx.run.window];
            wait_until_caught_up(&board, &others, need, (roster, watch), ctx)?;
        }
        watch.set_busy(true);
        let source = stage.source()?;
        let own_watermarks = source.emits_own_watermarks();
        let produced = source.produce(out);
        watch.set_busy(false);
        let produced = produced?;
        if produced == Produced::Idle {
            watch.check(roster)?;
            continue;
        }
        if produced == Produced::Exhausted {
            if own_watermarks {
                stage.source()?.finish(out)?;
            } else {
                finish_source(stage.source()?, out)?;
            }
            publishers.publish(out.take())?;
            break;
        }
        if !own_watermarks {
            out.emit_watermark(false)?;
        }
        let stamp = out.clock();
        if ctx.run.mode == RunMode::Lockstep && stamps.last().is_some_and(|&last| stamp <= last) && !own_watermarks {
            return Err(DataflowError::stage(&name, format!("step stamps must increase in lockstep mode, but {stamp} ns follows {} ns (duplicate or out-of-order timestamps in the input)", stamps.last().copied().unwrap_or(0))));
        }
        if ctx.run.mode == RunMode::Live && ctx.run.live_speed > 0.0 {
            let t0 = *first_stamp.get_or_insert(stamp);
            let due = Duration::from_secs_f64((stamp.saturating_sub(t0)) as f64 * 1e-9 / ctx.run.live_speed);
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        publishers.publish(out.take())?;
        if let Some(s) = schedule.as_mut() {
            s.after_step(&name, out, stage);
        }
        if repeat {
            // Taken again: its consumers' watermarks for it came long ago.
            repeat_steps -= 1;
        } else {
            stamps.push(stamp);
        }
        ctx.progress.fetch_add(1, Ordering::Relaxed);
        // A live source never waits for the others: look at them as it goes.
        watch.check(roster)?;
    }
    log::info!("{name}: input exhausted after {} steps", stamps.len());
    drop(pacing);
    wait_for_recorder_to_close(roster, watch, ctx, &name)
}

fn wait_until_caught_up(
    board: &Board,
    others: &[String],
    need: u64,
    (roster, watch): (&Roster, &mut Watch),
    ctx: &RunContext,
) -> Result<()> {
    let Ok(mut through) = board.through.lock() else { return Ok(()) };
    loop {
        let behind = others.iter().any(|s| through.get(s).is_none_or(|&(t, fin)| !fin && t < need));
        if !behind {
            return Ok(());
        }
        if ctx.stop.load(Ordering::Relaxed) {
            return Err(DataflowError::Interrupted);
        }
        watch.check(roster)?;
        match board.changed.wait_timeout(through, Duration::from_millis(100)) {
            Ok((t, _)) => through = t,
            Err(_) => return Ok(()),
        }
    }
}

fn wall_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Where the recorder writes.
pub struct RecorderSetup {
    pub recorder: Recorder,
    pub summary_path: PathBuf,
}

/// Records the run until every stage has finished (or a stage vanished, or
/// the run was stopped), then closes the file and writes the summary.
pub fn run_recorder(bus: &Bus, setup: RecorderSetup, ctx: &RunContext) -> Result<RunSummary> {
    let RecorderSetup { mut recorder, summary_path } = setup;
    let (tx, rx) = ctx.bus.receive_queue(4);
    let _subs =
        recorder.subscriptions().into_iter().map(|t| bus.subscribe(t, tx.clone())).collect::<Result<Vec<_>>>()?;
    drop(tx);
    let roster = bus.roster()?;
    let mut watch = Watch::new(bus, &ctx.bus, RECORDER, &ctx.participants)?;
    let questions = bus.queryable(RECORDER)?;
    let presence = bus.announce(RECORDER)?;
    // A stage starting asks whether the run is under way (it is not yet).
    let joined = wait_for_everyone_while(&roster, ctx, RECORDER, || {
        questions.answer_waiting(|request| crate::rejoin::answer(&mut recorder, request));
    });
    if let Err(e) = joined {
        // Close what it holds (a resumed run's copy up to its checkpoint).
        let reason = ctx.failure().unwrap_or_else(|| e.to_string());
        recorder.finish(&summary_path, false, &reason, wall_ns())?;
        return Err(e);
    }
    watch.start();
    log::info!("recorder: recording run `{}`", ctx.run.name);
    let mut complete = true;
    let mut reason = String::new();
    let mut failure = None;
    while !recorder.done() {
        if ctx.stop.load(Ordering::Relaxed) {
            complete = false;
            reason = ctx.failure().unwrap_or_else(|| "stopped by Ctrl-C".into());
            break;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(msg) => {
                if let Err(e) = std::iter::once(msg).chain(rx.try_iter()).try_for_each(|m| recorder.push(m, wall_ns()))
                {
                    reason = format!("the recorder failed: {e}");
                    failure = Some(e);
                    complete = false;
                    break;
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        questions.answer_waiting(|request| crate::rejoin::answer(&mut recorder, request));
        if let Err(fault) = watch.check(&roster) {
            // Let in-flight messages land, then close what we have.
            std::thread::sleep(Duration::from_millis(500));
            for msg in rx.try_iter() {
                recorder.push(msg, wall_ns())?;
            }
            if !recorder.done() {
                log::error!("recorder: {fault}; closing the recording");
                reason = fault.to_string();
                complete = false;
                break;
            }
        }
    }
    let summary = recorder.finish(&summary_path, complete, &reason, wall_ns())?;
    drop(presence);
    log::info!("recorder: closed ({})", if complete { "complete" } else { "incomplete" });
    match failure {
        Some(e) => Err(e),
        None => Ok(summary),
    }
}

/// Runs every stage and the recorder as threads of this process, over one
/// zenoh session. Returns the summary (when recording).
pub fn run_embedded(
    stages: Vec<Box<dyn Stage>>,
    recorder: Option<RecorderSetup>,
    ctx: &RunContext,
) -> Result<Option<RunSummary>> {
    run_embedded_with(stages, recorder, ctx, |_| Ok(()))
}

/// [`run_embedded`], with `attach` given the run's bus before any stage
/// starts (a live view subscribing to it); what it returns is dropped when
/// every stage and the recorder have ended.
pub fn run_embedded_with<T>(
    stages: Vec<Box<dyn Stage>>,
    recorder: Option<RecorderSetup>,
    ctx: &RunContext,
    attach: impl FnOnce(&Bus) -> Result<T>,
) -> Result<Option<RunSummary>> {
    let bus = Bus::open(&ctx.bus, &ctx.run.name)?;
    let attached = attach(&bus)?;
    let mut handles = Vec::new();
    for stage in stages {
        let (bus, ctx) = (bus.clone(), ctx.clone());
        let name = stage.name().to_string();
        let name_in_thread = name.clone();
        handles.push((
            name.clone(),
            std::thread::Builder::new().name(name).spawn(move || {
                let r = run_stage(&bus, stage, &ctx);
                match &r {
                    Ok(()) | Err(DataflowError::Interrupted) => {}
                    Err(e) => ctx.fail(&name_in_thread, e),
                }
                r
            })?,
        ));
    }
    let rec = recorder.map(|setup| {
        let (bus, ctx) = (bus.clone(), ctx.clone());
        std::thread::Builder::new().name(RECORDER.into()).spawn(move || run_recorder(&bus, setup, &ctx))
    });
    let mut first_error = None;
    for (name, h) in handles {
        match h.join() {
            Ok(Ok(())) => {}
            Ok(Err(DataflowError::Interrupted)) => {
                first_error.get_or_insert(DataflowError::Interrupted);
            }
            Ok(Err(e)) => {
                log::error!("{name}: {e}");
                if matches!(first_error, None | Some(DataflowError::Interrupted)) {
                    first_error = Some(e);
                }
            }
            Err(_) => {
                first_error.get_or_insert(DataflowError::stage(&name, "panicked"));
            }
        }
    }
    let summary = match rec {
        Some(h) => match h?.join() {
            // A stage's own failure says more than what it made the recorder
            // see (a stage that never joined).
            Ok(Err(_)) if first_error.as_ref().is_some_and(|e| !matches!(e, DataflowError::Interrupted)) => None,
            Ok(r) => Some(r?),
            Err(_) => return Err(DataflowError::stage(RECORDER, "panicked")),
        },
        None => None,
    };
    drop(attached);
    bus.close();
    match first_error {
        Some(e) => Err(e),
        None => Ok(summary),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::StageRole;
    use newton_msgs::topics::INGEST_FRAMES;
    use std::sync::atomic::AtomicUsize;

    /// A source of `left` steps, 20 ms of stamps apart.
    struct Ticks {
        left: u64,
        stamp: u64,
    }

    impl Stage for Ticks {
        fn name(&self) -> &str {
            "ingest"
        }
        fn inputs(&self) -> Vec<newton_msgs::Topic> {
            vec![]
        }
        fn outputs(&self) -> Vec<newton_msgs::Topic> {
            vec![INGEST_FRAMES.topic()]
        }
        fn role(&mut self) -> StageRole<'_> {
            StageRole::Source(self)
        }
    }

    impl Source for Ticks {
        fn produce(&mut self, out: &mut Outbox) -> Result<Produced> {
            if self.left == 0 {
                return Ok(Produced::Exhausted);
            }
            self.left -= 1;
            self.stamp += 20_000_000;
            out.set_clock(self.stamp);
            out.emit(INGEST_FRAMES, |h| pb::RgbdFrame { header: Some(h), ..Default::default() })?;
            Ok(Produced::Step)
        }
    }

    /// Counts its steps without input.
    struct Idler {
        inputs: usize,
        idle_steps: Arc<AtomicUsize>,
    }

    impl Stage for Idler {
        fn name(&self) -> &str {
            "tracker"
        }
        fn inputs(&self) -> Vec<newton_msgs::Topic> {
            vec![INGEST_FRAMES.topic()]
        }
        fn outputs(&self) -> Vec<newton_msgs::Topic> {
            vec![]
        }
        fn role(&mut self) -> StageRole<'_> {
            StageRole::Consumer(self)
        }
    }

    impl Consumer for Idler {
        fn on_message(&mut self, _msg: &Envelope, _out: &mut Outbox) -> Result<()> {
            self.inputs += 1;
            Ok(())
        }
        fn end_step(&mut self, _out: &mut Outbox) -> Result<()> {
            if std::mem::take(&mut self.inputs) == 0 {
                self.idle_steps.fetch_add(1, Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(1));
            }
            Ok(())
        }
        fn works_while_idle(&self) -> bool {
            true
        }
    }

    fn idle_steps(mode: RunMode) -> usize {
        let idle = Arc::new(AtomicUsize::new(0));
        let ctx = RunContext::new(
            RunConfig { name: format!("idle-{}", mode.as_str()), mode, seed: 0, window: 4, live_speed: 1.0 },
            BusConfig::default(),
            vec!["ingest".into(), "tracker".into()],
            Arc::new(AtomicBool::new(false)),
        );
        let stages: Vec<Box<dyn Stage>> =
            vec![Box::new(Ticks { left: 10, stamp: 0 }), Box::new(Idler { inputs: 0, idle_steps: idle.clone() })];
        run_embedded(stages, None, &ctx).expect("the run completes");
        idle.load(Ordering::Relaxed)
    }

    /// Consumes the frames and an external tracker's keyframes, whose
    /// producer never joins this run: the lockstep merge waits for it.
    struct WaitsForExternal;

    impl Stage for WaitsForExternal {
        fn name(&self) -> &str {
            "tracker"
        }
        fn inputs(&self) -> Vec<newton_msgs::Topic> {
            vec![INGEST_FRAMES.topic(), newton_msgs::topics::EXTERNAL_KEYFRAME.topic()]
        }
        fn outputs(&self) -> Vec<newton_msgs::Topic> {
            vec![]
        }
        fn role(&mut self) -> StageRole<'_> {
            StageRole::Consumer(self)
        }
    }

    impl Consumer for WaitsForExternal {
        fn on_message(&mut self, msg: &Envelope, _out: &mut Outbox) -> Result<()> {
            Err(msg.not_an_input("tracker"))
        }
    }

    #[test]
    fn a_stalled_run_stops_every_stage_with_an_error_that_says_so() {
        let bus = BusConfig { stall_timeout_s: 0.5, join_timeout_s: 5.0, ..BusConfig::default() };
        let ctx = RunContext::new(
            RunConfig { name: "stall".into(), mode: RunMode::Lockstep, seed: 0, window: 2, live_speed: 0.0 },
            bus,
            vec!["ingest".into(), "tracker".into()],
            Arc::new(AtomicBool::new(false)),
        );
        let stages: Vec<Box<dyn Stage>> = vec![Box::new(Ticks { left: 10, stamp: 0 }), Box::new(WaitsForExternal)];
        let started = Instant::now();
        let err = run_embedded(stages, None, &ctx).expect_err("nothing can progress");
        assert!(started.elapsed() < Duration::from_secs(10), "took {:?}", started.elapsed());
        let text = err.to_string();
        assert!(matches!(err, DataflowError::Fault(_)), "{text}");
        assert!(text.contains("made no progress for 0.5 s") && text.contains("stall_timeout_s"), "{text}");
    }

    #[test]
    fn a_stage_that_works_while_idle_takes_empty_steps_in_live_mode_only() {
        assert!(idle_steps(RunMode::Live) > 10, "the 200 ms of a paced live stream leave time for idle steps");
        assert_eq!(idle_steps(RunMode::Lockstep), 0);
    }
}
