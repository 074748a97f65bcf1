//! `newton replay`: check a stage against a recording, re-run from a stage
//! with other settings, or republish a recording on the bus.

use crate::launch;
use crate::live_view::LiveView;
use crate::pipeline::Pipeline;
use anyhow::{bail, Result};
use newton_dataflow::replay::{self, LoadedRecording, ReplaySource};
use newton_dataflow::Bus;
use newton_dataflow::{Ports, Stage};
use newton_msgs::topics;
use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

#[derive(clap::Args)]
pub struct ReplayArgs {
    /// A recording written by `newton run` (OUT/run.mcap).
    recording: PathBuf,
    /// With --check: the stage to re-run on exactly the inputs it consumed.
    #[arg(long)]
    stage: Option<String>,
    /// Compare the re-run's outputs with the recorded ones, message by
    /// message; exit 1 at the first difference.
    #[arg(long, requires = "stage")]
    check: bool,
    /// Keep what upstream of this stage recorded; re-run it and everything
    /// downstream (with --set changes) into a new recording in --out.
    #[arg(long, conflicts_with_all = ["stage", "publish"], requires = "out")]
    from: Option<String>,
    /// Republish every message on the bus, for external consumers.
    #[arg(long, conflicts_with = "stage")]
    publish: bool,
    /// With --publish: speed factor against the recorded stamps (0 = as fast as possible).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// With --publish: serve a live Foxglove view of what is republished on
    /// ADDR:PORT (default 127.0.0.1:8765), as `newton run --view` does.
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = crate::live_view::DEFAULT_ADDR, requires = "publish")]
    view: Option<String>,
    /// Override pipeline keys of the recorded pipeline.toml. Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// With --from: folder of the new recording.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn replay(a: ReplayArgs) -> Result<i32> {
    let rec = LoadedRecording::load(&a.recording)?;
    for d in &rec.damage {
        log::warn!("{}: damaged at byte {}: {} {:?}", a.recording.display(), d.offset, d.reason, d.topics);
    }
    let origin = format!("pipeline.toml recorded in {}", a.recording.display());
    let p = Pipeline::from_text(&rec.pipeline_toml, &origin, &a.set)?;
    if let (Some(stage), true) = (&a.stage, a.check) {
        let mut s = p.build(stage)?;
        let report = replay::check(&rec, s.as_mut())?;
        if report.cut {
            eprintln!(
                "the recording ends before {stage} finished: checked its {} messages up to its last complete step ({} after it not checked)",
                report.recorded, report.unchecked
            );
        }
        match &report.first_difference {
            None if report.ok() => {
                println!("{}/{} identical", report.identical, report.recorded);
                Ok(0)
            }
            diff => {
                println!("{}/{} identical", report.identical, report.recorded);
                println!("first difference: {}", diff.as_deref().unwrap_or("counts differ"));
                Ok(1)
            }
        }
    } else if let Some(from) = &a.from {
        if !p.has_stage(from) {
            bail!("the recorded pipeline has no stage `{from}` (it has {})", p.stage_names().join(", "));
        }
        // The re-run is one process: the recorded run's router (a
        // multi-process run) is not needed, unless `--set bus.*` asks for it.
        let p = if a.set.iter().any(|s| s.trim_start().starts_with("bus.")) {
            p
        } else {
            let local = ["bus.mode=peer", "bus.connect=[]", "bus.listen=[]"].map(String::from);
            Pipeline::from_text(&rec.pipeline_toml, &origin, &[local.to_vec(), a.set.clone()].concat())?
        };
        let out = a.out.unwrap_or_else(|| p.file.run.default_out());
        let stages = stages_from(&p, &rec, from)?;
        // A replay's upstream stages are its recording: nothing to resume.
        launch::run_stages(&p, stages, &out, Arc::new(AtomicBool::new(false)), None, false)
    } else if a.publish {
        let bus = Bus::open(&p.file.bus, &rec.run)?;
        let mut view =
            a.view.as_deref().map(|addr| LiveView::serve(addr, &rec.run, launch::view_config(&p))).transpose()?;
        if let Some(v) = view.as_mut() {
            v.watch(&bus)?;
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
        let n = replay::publish(&rec, &bus, a.speed, |_| {})?;
        // A put returns once zenoh has queued the message: closing at once
        // lost the last ones (a CI run's subscriber missed the final two
        // watermarks). Give the queue a moment to reach the router.
        std::thread::sleep(std::time::Duration::from_secs(1));
        drop(view);
        bus.close();
        println!("published {n} messages of run `{}`", rec.run);
        Ok(0)
    } else {
        bail!("say what to do: --stage S --check, --from S --out DIR, or --publish")
    }
}

/// The stages of a `--from` run: recorded sources for everything upstream
/// of `from`, fresh instances of `from` and what depends on it.
fn stages_from(p: &Pipeline, rec: &LoadedRecording, from: &str) -> Result<Vec<Box<dyn Stage>>> {
    // Stages downstream of `from` (including it): consumers of their outputs.
    // `--from trainer` re-runs every trainer worker.
    let names = p.stage_names();
    let mut rerun: BTreeSet<String> = names
        .iter()
        .filter(|n| topics::split_instance(n).is_some_and(|(s, _)| s == from) || *n == from)
        .cloned()
        .collect();
    // Which stages re-run follows from their ports: only those are built.
    let ports: Vec<(String, Ports)> = names.iter().map(|n| Ok((n.clone(), p.ports(n)?))).collect::<Result<_>>()?;
    loop {
        let before = rerun.len();
        for (n, ports) in &ports {
            let source = n == "ingest" && n != from; // sources are never downstream
            if !source && ports.inputs.iter().any(|t| rerun.contains(&t.producer())) {
                rerun.insert(n.clone());
            }
        }
        if rerun.len() == before {
            break;
        }
    }
    let mut stages: Vec<Box<dyn Stage>> = Vec::new();
    for n in &names {
        if rerun.contains(n) {
            stages.push(p.build(n)?);
        } else {
            stages.push(Box::new(ReplaySource::new(rec, n)?));
        }
    }
    log::info!("replay: re-running {:?}, replaying the rest as recorded", rerun);
    Ok(stages)
}
