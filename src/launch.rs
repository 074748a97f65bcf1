//! `newton run` and `newton stage`: build the stages, open the bus, record.

use crate::live_view::{LiveView, ViewConfig};
use crate::pipeline::Pipeline;
use anyhow::{bail, Context, Result};
use newton_dataflow::checkpoint::{self, Resume};
use newton_dataflow::runtime::{self, RecorderSetup, RunContext, RECORDER};
use newton_dataflow::Bus;
use newton_dataflow::{DataflowError, Ports, RecordConfig, Stage};
use newton_dataflow::{
    Held, Interrupted, Recorder, RunInfo, RECORDING_FILE, RUN_METADATA, STATUS_METADATA, SUMMARY_FILE,
};
use newton_msgs::topics;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Sets `stop` on Ctrl-C (a tokio signal task on its own thread, since the
/// stages themselves are blocking threads).
fn stop_on_ctrl_c() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread().enable_all().build() else { return };
        rt.block_on(async {
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("\ninterrupted: closing the recording");
                s.store(true, Ordering::Relaxed);
            }
        });
    });
    stop
}

/// Where a run writes: the recording and its summary, and whether the
/// keyframe trajectories and the report go beside them.
pub struct Outputs {
    pub recording: PathBuf,
    pub summary: PathBuf,
    pub report: bool,
}

impl Outputs {
    /// `DIR/run.mcap`, `DIR/summary.json` and the report in `DIR`.
    pub fn in_dir(dir: &Path) -> Outputs {
        Outputs { recording: dir.join(RECORDING_FILE), summary: dir.join(SUMMARY_FILE), report: true }
    }
}

/// Every topic the recorder registers: all outputs of the participants
/// (name and ports), and the inputs they take from producers outside the
/// pipeline (an external tracker).
pub fn recorded_topics(participants: &[(String, Ports)]) -> Vec<newton_msgs::Topic> {
    let names: Vec<&str> = participants.iter().map(|(n, _)| n.as_str()).collect();
    let mut v: Vec<newton_msgs::Topic> =
        participants.iter().flat_map(|(n, p)| p.outputs.iter().copied().chain(topics::watermark_of(n))).collect();
    for (_, p) in participants {
        for t in p.inputs.iter().filter(|t| !names.contains(&t.producer().as_str())) {
            v.extend([*t].into_iter().chain(t.producer_watermark()));
        }
    }
    v.sort();
    v.dedup();
    v
}

/// The name and ports of each stage (built already).
pub fn ports_of(stages: &[Box<dyn Stage>]) -> Vec<(String, Ports)> {
    stages.iter().map(|s| (s.name().to_string(), Ports { inputs: s.inputs(), outputs: s.outputs() })).collect()
}

pub fn recorder_setup(
    info: RunInfo,
    record: &RecordConfig,
    participants: &[(String, Ports)],
    out: &Outputs,
) -> Result<RecorderSetup> {
    if let Some(dir) = out.recording.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create output folder {}", dir.display()))?;
    }
    let recorder = Recorder::new(&out.recording, record, info, &recorded_topics(participants))?;
    Ok(RecorderSetup { recorder, summary_path: out.summary.clone() })
}

/// Runs the pipeline's `stages` embedded, with a live view on `view`
/// (ADDR:PORT) when given, saving checkpoints when `checkpoints` and the
/// pipeline can be resumed; see [`run_embedded_with_progress`].
pub fn run_stages(
    p: &Pipeline,
    stages: Vec<Box<dyn Stage>>,
    out: &Path,
    stop: Arc<AtomicBool>,
    view: Option<&str>,
    checkpoints: bool,
) -> Result<i32> {
    let outputs = Outputs::in_dir(out);
    let mut ctx = p.context(stop);
    let setup = if p.file.record.enabled {
        // Checkpoints of an earlier run into this folder are not this run's.
        remove_checkpoints(out)?;
        if checkpoints && p.resumable().is_ok() {
            ctx = ctx.with_checkpoints(out, p.file.record.checkpoint_every_s, &p.text);
        }
        Some(recorder_setup(p.run_info(), &p.file.record, &ports_of(&stages), &outputs)?)
    } else {
        None
    };
    let view = view.map(|addr| LiveView::serve(addr, &p.file.run.name, view_config(p))).transpose()?;
    run_embedded_with_progress(p.run_info(), ctx, setup, stages, &outputs, view)
}

/// Removes the checkpoints in `run_dir`: an earlier run's, never this one's.
fn remove_checkpoints(run_dir: &Path) -> Result<()> {
    let dir = run_dir.join(checkpoint::DIR);
    match std::fs::remove_dir_all(&dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("cannot remove the old checkpoints {}", dir.display()))
        }
        _ => Ok(()),
    }
}

/// `run.interrupted.mcap`, then `run.interrupted-2.mcap` ... in `dir`: where
/// a killed recording goes aside when its run goes on.
fn interrupted_name(dir: &Path, k: u32) -> PathBuf {
    dir.join(if k == 1 { "run.interrupted.mcap".to_string() } else { format!("run.interrupted-{k}.mcap") })
}

/// Moves `dir`'s run.mcap aside to the next free [`interrupted_name`].
fn move_aside(dir: &Path) -> Result<PathBuf> {
    let recording = dir.join(RECORDING_FILE);
    let aside = (1..)
        .map(|k| interrupted_name(dir, k))
        .find(|path| !path.exists())
        .context("no free name for the interrupted recording")?;
    std::fs::rename(&recording, &aside)
        .with_context(|| format!("cannot move {} to {}", recording.display(), aside.display()))?;
    Ok(aside)
}

/// `newton run --resume DIR`: goes on with the killed lockstep run in DIR
/// from its newest checkpoint that every stage wrote and a recording of the
/// run covers, with the pipeline the recording holds. The killed recording
/// is kept beside as `run.interrupted.mcap` (`-2`, `-3` ... after further
/// tries); the new `run.mcap` starts with its messages up to the
/// checkpoint. A try that fails or is killed leaves every checkpoint and
/// recording in place, so the next one finds them.
pub fn resume(dir: &Path, view: Option<&str>) -> Result<i32> {
    let recording = dir.join(RECORDING_FILE);
    let interrupted_name = |k: u32| interrupted_name(dir, k);
    // The recordings that may hold the run up to a checkpoint: this one,
    // then those of earlier tries, newest first.
    let earlier: Vec<PathBuf> = (1..).map(interrupted_name).take_while(|p| p.exists()).collect();
    let sources: Vec<PathBuf> =
        recording.exists().then(|| recording.clone()).into_iter().chain(earlier.iter().rev().cloned()).collect();
    let first = sources
        .first()
        .with_context(|| format!("{} has no run.mcap (is {} a run folder?)", dir.display(), dir.display()))?;
    let contents = newton_dataflow::mcap_read::read(first, |_, _| {})
        .with_context(|| format!("cannot read {} (is {} a run folder?)", first.display(), dir.display()))?;
    let meta = |name: &str| contents.metadata.iter().find(|(n, _)| n == name).map(|(_, m)| m);
    if meta(STATUS_METADATA).is_some_and(|m| m.get("complete").is_some_and(|c| c == "true")) {
        eprintln!("{} is complete: nothing to resume", first.display());
        return Ok(0);
    }
    let toml = meta(RUN_METADATA).and_then(|m| m.get("pipeline.toml")).with_context(|| {
        format!("{} has no `{RUN_METADATA}` record: not a recording of `newton run`", first.display())
    })?;
    let p = Pipeline::from_text(toml, &format!("the pipeline recorded in {}", first.display()), &[])?;
    p.resumable().map_err(|why| anyhow::anyhow!("{}: {why}; run it again", dir.display()))?;
    let names = p.stage_names();
    let candidates = Resume::candidates(dir, &names, checkpoint::pipeline_fingerprint(&p.text))?;
    if candidates.is_empty() {
        bail!(
            "{}: no checkpoint that every stage wrote (one every record.checkpoint_every_s = {} s of stream); run it again from the start",
            dir.display(),
            p.file.record.checkpoint_every_s
        );
    }
    let held = sources.iter().map(|s| Held::scan(s, &p.file.run.name)).collect::<Result<Vec<_>, _>>()?;
    let mut why_not = Vec::new();
    let mut chosen = None;
    'candidates: for c in candidates {
        let cut = c.cut()?;
        for (source, held) in sources.iter().zip(&held) {
            match held.lacks(&cut) {
                None => {
                    chosen = Some((c, source.clone()));
                    break 'candidates;
                }
                Some(why) => {
                    why_not.push(format!("after {:.3} s: {} lacks messages ({why})", c.stream_s(), source.display()))
                }
            }
        }
    }
    let Some((resume, source)) = chosen else {
        bail!(
            "{}: no checkpoint a recording covers ({}); run it again from the start",
            dir.display(),
            why_not.join("; ")
        );
    };
    // Everything that can fail before a file is moved.
    let stages = names.iter().map(|n| p.build(n)).collect::<Result<Vec<_>>>()?;
    let outputs = Outputs::in_dir(dir);
    let topics = recorded_topics(&ports_of(&stages));
    let view = view.map(|addr| LiveView::serve(addr, &p.file.run.name, view_config(&p))).transpose()?;
    let moved = if recording.exists() { Some(move_aside(dir)?) } else { None };
    let source = if source == recording { moved.clone().unwrap_or(source) } else { source };
    let recorder = match Recorder::resume(&outputs.recording, &p.file.record, p.run_info(), &topics, &source, &resume) {
        Ok(r) => r,
        Err(e) => {
            // Put the killed recording back where the next try looks.
            let _ = std::fs::remove_file(&recording);
            if let Some(aside) = &moved {
                let _ = std::fs::rename(aside, &recording);
            }
            return Err(e.into());
        }
    };
    eprintln!(
        "resuming run `{}` after the step at {:.3} s of stream, from {} (kept beside)",
        p.file.run.name,
        resume.stream_s(),
        source.display()
    );
    let setup = RecorderSetup { recorder, summary_path: outputs.summary.clone() };
    let ctx =
        p.context(stop_on_ctrl_c()).with_checkpoints(dir, p.file.record.checkpoint_every_s, &p.text).resuming(resume);
    run_embedded_with_progress(p.run_info(), ctx, Some(setup), stages, &outputs, view)
}

/// What the live view needs of the pipeline.
pub fn view_config(p: &Pipeline) -> ViewConfig {
    ViewConfig {
        frame_images: !p.file.stages.ingest.as_ref().is_some_and(|i| i.foxglove && i.foxglove_images),
        model_radius_m: p.file.stages.allocator.as_ref().map_or(0.5, |a| a.d_th),
    }
}

/// Runs `stages` in this process with a progress bar, recording when
/// `record` is given and serving a live view when `view` is; prints the
/// summary path last.
pub fn run_embedded_with_progress(
    info: RunInfo,
    ctx: RunContext,
    setup: Option<RecorderSetup>,
    mut stages: Vec<Box<dyn Stage>>,
    out: &Outputs,
    view: Option<LiveView>,
) -> Result<i32> {
    let total = stages.iter_mut().filter_map(|s| s.source().ok()?.expected_steps()).max();
    log::info!(
        "run `{}` ({}): {} -> {}",
        info.run,
        info.mode.as_str(),
        info.stages.join(" -> "),
        out.recording.display()
    );
    let bar = indicatif::ProgressBar::new(total.unwrap_or(0));
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {msg} [{bar:30}] {pos}/{len} frames ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message("ingesting");
    let progress = ctx.progress.clone();
    let worker = {
        let ctx = ctx.clone();
        std::thread::spawn(move || {
            runtime::run_embedded_with(stages, setup, &ctx, |bus| {
                let mut view = view;
                if let Some(v) = view.as_mut() {
                    v.watch(bus).map_err(|e| DataflowError::stage("view", format!("{e:#}")))?;
                }
                Ok(view)
            })
        })
    };
    while !worker.is_finished() {
        bar.set_position(progress.load(Ordering::Relaxed));
        std::thread::sleep(Duration::from_millis(100));
    }
    bar.finish_and_clear();
    let result = worker.join().map_err(|_| anyhow::anyhow!("the run panicked"))?;
    let summary_path = &out.summary;
    match result {
        Ok(summary) => {
            if let Some(s) = summary {
                let frames = s.topics.get("ingest/frames").map_or(0, |t| t.messages);
                let kfs = s.topics.get("tracker/keyframe").map_or(0, |t| t.messages);
                let models = s.topics.get("allocator/models").map_or(0, |t| t.messages);
                eprintln!("{frames} frames, {kfs} keyframes, {models} models; recording {}", out.recording.display());
                if !s.seq_gaps.is_empty() {
                    eprintln!("warning: {} sequence gaps (see summary.json)", s.seq_gaps.len());
                }
                if let Some(dir) = out.recording.parent().filter(|_| out.report) {
                    let rec = crate::report::load_recording(&out.recording)?;
                    for path in crate::keyframe_trajectory::write(&rec, dir)? {
                        eprintln!("keyframe trajectory: {}", path.display());
                    }
                    if let Err(e) = crate::report::record_resources(dir) {
                        log::warn!("{e:#}");
                    }
                    match newton_metrics::Series::from_recording(&rec)
                        .map_err(anyhow::Error::from)
                        .and_then(|series| crate::report::closure_effects(&rec, &series))
                    {
                        Ok(effects) => effects.iter().for_each(|e| eprintln!("{}", e.line())),
                        Err(e) => log::warn!("the loop closures could not be read back: {e:#}"),
                    }
                    match crate::report::write(&rec, &s, dir) {
                        Ok(path) => eprintln!("report: {}", path.display()),
                        Err(e) => log::warn!("the report could not be written: {e:#}"),
                    }
                }
                println!("{}", summary_path.display());
            }
            Ok(0)
        }
        Err(DataflowError::Interrupted) => {
            eprintln!("stopped early; the recording holds everything up to the stop");
            println!("{}", summary_path.display());
            Ok(130)
        }
        Err(e) => {
            if summary_path.exists() {
                eprintln!("the recording up to the failure is {}", out.recording.display());
            }
            Err(e.into())
        }
    }
}

pub fn run(pipeline: &Path, set: &[String], out: Option<PathBuf>, view: Option<&str>) -> Result<i32> {
    let p = Pipeline::load(pipeline, set)?;
    if p.uses_external() && p.file.bus.listen.is_empty() && p.file.bus.connect.is_empty() {
        bail!("stages.tracker.kind = \"external\" needs the external tracker process on the bus: give it an endpoint (bus.listen or a zenohd router in bus.connect) and start it beside this run");
    }
    let out = out.unwrap_or_else(|| p.file.run.default_out());
    if p.is_live() {
        crate::live_priority::field_threads_below_the_stream();
    }
    let stages = p.stage_names().iter().map(|n| p.build(n)).collect::<Result<Vec<_>>>()?;
    for (name, ports) in ports_of(&stages) {
        p.check_edges(&name, &ports)?;
    }
    run_stages(&p, stages, &out, stop_on_ctrl_c(), view, true)
}

/// `trainer --worker K/N`: the participant `trainer.K`, once N is checked
/// against the pipeline's `stages.trainer.workers`.
fn worker_name(stage: &str, worker: &str, workers: u16) -> Result<String> {
    let Some((k, n)) = worker
        .split_once('/')
        .and_then(|(k, n)| Some((k.parse::<u16>().ok()?, n.parse::<u16>().ok()?)))
        .filter(|&(k, n)| k >= 1 && k <= n)
    else {
        bail!("--worker {worker}: expected K/N with 1 <= K <= N, such as 1/2");
    };
    if stage != "trainer" {
        bail!("--worker applies to the trainer stage only");
    }
    if n != workers {
        bail!("--worker {worker}: the pipeline splits the trainer into {workers} (stages.trainer.workers); every process must agree, so pass --set stages.trainer.workers={n} to all of them");
    }
    Ok(if n == 1 { stage.to_string() } else { topics::instance_name(stage, k) })
}

/// How `newton stage` runs one participant.
pub struct StageArgs<'a> {
    pub worker: Option<&'a str>,
    pub out: Option<PathBuf>,
    pub view: Option<&'a str>,
    /// The recorder goes on with the run's interrupted recording.
    pub resume: bool,
}

/// A multi-process run's recorder after everyone's kill (a power cut), or
/// its own once the stages are stopped too: the recording it goes on from
/// is the one of `out`'s run.mcap and run.interrupted*.mcap (from earlier
/// tries) that holds the most whole steps; run.mcap goes aside as the next
/// `run.interrupted[-N].mcap`, and the new one starts with those steps
/// ([`Recorder::continue_interrupted`]). The stages, started again as
/// usual, find the run under way and rejoin.
fn continue_recording(
    p: &Pipeline,
    participants: &[(String, Ports)],
    out: &Outputs,
    roster: &newton_dataflow::Roster,
) -> Result<RecorderSetup> {
    let dir = out.recording.parent().unwrap_or(Path::new("."));
    p.resumable().map_err(|why| anyhow::anyhow!("the recorder cannot go on with this run: {why}"))?;
    // A stage still running would not publish again what this recorder
    // lost: it rejoins only when started again.
    let running = |present: &std::collections::BTreeSet<String>| present.iter().any(|n| n != RECORDER);
    if roster.wait_for(std::time::Duration::from_secs(1), running) {
        let present: Vec<String> = roster.present().into_iter().filter(|n| n != RECORDER).collect();
        bail!(
            "{} of run `{}` still running: stop every stage, then start the recorder with --resume and the stages again (each rejoins from its checkpoint)",
            present.join(", "),
            p.file.run.name
        );
    }
    let topics = recorded_topics(participants);
    let sources: Vec<PathBuf> = std::iter::once(out.recording.clone())
        .chain((1..).map(|k| interrupted_name(dir, k)).take_while(|path| path.exists()))
        .filter(|path| path.exists())
        .collect();
    let mut best: Option<Interrupted> = None;
    for source in &sources {
        let scanned = Interrupted::scan(source, &p.file.run.name, &topics)?;
        if scanned.pipeline_toml.as_deref() != Some(p.text.as_str()) {
            eprintln!("recorder: {} is of another pipeline (or other --set values): passed over", source.display());
            continue;
        }
        if scanned.complete {
            bail!("{} is complete: there is nothing to go on with", source.display());
        }
        if best.as_ref().is_none_or(|b| scanned.kept > b.kept) {
            best = Some(scanned);
        }
    }
    let Some(mut from) = best else {
        bail!("--resume: {} holds no recording of this pipeline to go on with", dir.display());
    };
    let moved = if out.recording.exists() { Some(move_aside(dir)?) } else { None };
    if from.path == out.recording {
        from.path = moved.clone().unwrap_or(from.path);
    }
    let recorder = match Recorder::continue_interrupted(&out.recording, &p.file.record, p.run_info(), &topics, &from) {
        Ok(r) => r,
        Err(e) => {
            // Put the killed recording back where the next try looks.
            let _ = std::fs::remove_file(&out.recording);
            if let Some(aside) = &moved {
                let _ = std::fs::rename(aside, &out.recording);
            }
            return Err(e.into());
        }
    };
    match from.horizon {
        Some(stamp) => eprintln!(
            "recorder: going on with run `{}` after the step stamped {:.3} s ({} messages), from {} (kept beside)",
            p.file.run.name,
            stamp as f64 * 1e-9,
            from.kept,
            from.path.display()
        ),
        None => eprintln!("recorder: {} holds no whole step; recording afresh", from.path.display()),
    }
    Ok(RecorderSetup { recorder, summary_path: out.summary.clone() })
}

/// A fresh recorder refuses to overwrite a recording its recorder never
/// closed (killed): the stages' checkpoints beside it are for going on with
/// it (`--resume`).
fn refuse_an_unclosed_recording(recording: &Path) -> Result<()> {
    if !recording.exists() {
        return Ok(());
    }
    let contents = newton_dataflow::mcap_read::read(recording, |_, _| {})
        .with_context(|| format!("cannot read {}", recording.display()))?;
    if contents.metadata.iter().any(|(n, _)| n == STATUS_METADATA) {
        return Ok(());
    }
    bail!(
        "{} is the recording of a run whose recorder was killed: `newton stage recorder --resume` goes on with it (start the stages again too); to start afresh, move it away first",
        recording.display()
    )
}

pub fn stage(name: &str, pipeline: &Path, set: &[String], args: StageArgs) -> Result<i32> {
    let StageArgs { worker, out, view, resume } = args;
    if resume && name != RECORDER {
        bail!("--resume applies to the recorder: a stage started again rejoins its run by itself");
    }
    let p = Pipeline::load(pipeline, set)?;
    let name = match worker {
        Some(w) => worker_name(name, w, p.trainer_workers())?,
        None => name.to_string(),
    };
    let name = name.as_str();
    let mut ctx: RunContext = p.context(stop_on_ctrl_c());
    if name != RECORDER {
        // A stage keeps checkpoints in its own folder (on its machine), so
        // that started again after its process died it rejoins the run
        // (from the recorder's messages: none without one).
        ctx = match p.resumable() {
            Ok(()) if !p.file.record.enabled => ctx,
            Ok(()) => {
                let dir = out.clone().unwrap_or_else(|| p.file.run.default_out());
                ctx.with_checkpoints(&dir, p.file.record.checkpoint_every_s, &p.text).rejoining(Ok(()))
            }
            Err(why) => ctx.rejoining(Err(why)),
        };
    }
    let bus = Bus::open(&ctx.bus, &ctx.run.name)?;
    log::info!("{name}: joining run `{}` on the bus ({})", ctx.run.name, bus.endpoints());
    let mut live_view = view.map(|addr| LiveView::serve(addr, &ctx.run.name, view_config(&p))).transpose()?;
    if let Some(v) = live_view.as_mut() {
        v.watch(&bus)?;
    }
    if name == RECORDER {
        if !p.file.record.enabled {
            bail!("record.enabled is false in this pipeline: there is nothing to record");
        }
        let out = out.unwrap_or_else(|| p.file.run.default_out());
        // The stages' checkpoints beside it are theirs: each clears its
        // own stale ones as it starts afresh.
        // The topics come from the configuration: no stage is built, so no
        // data set or device is opened here.
        let participants = p.stage_names().iter().map(|n| Ok((n.clone(), p.ports(n)?))).collect::<Result<Vec<_>>>()?;
        let setup = if resume {
            continue_recording(&p, &participants, &Outputs::in_dir(&out), &bus.roster()?)?
        } else {
            refuse_an_unclosed_recording(&out.join(RECORDING_FILE))?;
            recorder_setup(p.run_info(), &p.file.record, &participants, &Outputs::in_dir(&out))?
        };
        let summary = runtime::run_recorder(&bus, setup, &ctx)?;
        drop(live_view);
        bus.close();
        let rec = crate::report::load_recording(&out.join(RECORDING_FILE))?;
        crate::keyframe_trajectory::write(&rec, &out)?;
        if let Err(e) = crate::report::record_resources(&out) {
            log::warn!("{e:#}");
        }
        if let Err(e) = crate::report::write(&rec, &summary, &out) {
            log::warn!("the report could not be written: {e:#}");
        }
        println!("{}", out.join(SUMMARY_FILE).display());
        if !summary.complete {
            bail!(
                "the run is incomplete: {}; {} holds every message up to the stop",
                summary.reason,
                out.join(RECORDING_FILE).display()
            );
        }
        return Ok(0);
    }
    if !topics::split_instance(name).is_some_and(|(stage, _)| p.has_stage(stage)) {
        bail!("the pipeline has no stage `{name}` (it has: {}, recorder)", p.stage_names().join(", "));
    }
    p.check_edges(name, &p.ports(name)?)?;
    if p.is_live() {
        crate::live_priority::field_threads_below_the_stream();
    }
    let s = p.build(name)?;
    let r = runtime::run_stage(&bus, s, &ctx);
    drop(live_view);
    bus.close();
    match r {
        Ok(()) => Ok(0),
        Err(DataflowError::Interrupted) => Ok(130),
        Err(e) => Err(e.into()),
    }
}
