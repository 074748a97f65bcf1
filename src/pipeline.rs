//! `pipeline.toml`: the typed pipeline (run, bus, record and one section per
//! stage), validated into stages whose topics resolve. Every error names the
//! key and its line.

use anyhow::{bail, Context, Result};
use newton_allocator::{AllocatorConfig, AllocatorStage};
use newton_dataflow::config::{apply_overrides, invalid, parse_toml};
use newton_dataflow::recorder::RunInfo;
use newton_dataflow::runtime::{RunContext, RECORDER};
use newton_dataflow::{BusConfig, RecordConfig, RunConfig, Stage};
use newton_ingest::{IngestConfig, IngestStage};
use newton_metrics::{MetricsConfig, MetricsStage};
use newton_msgs::topics;
use newton_renderer::{RendererConfig, RendererStage};
use newton_tracker::{TrackerConfig, TrackerStage};
use newton_trainer::{TrainerConfig, TrainerStage};
use serde::Deserialize;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineFile {
    pub run: RunConfig,
    #[serde(default)]
    pub bus: BusConfig,
    #[serde(default)]
    pub record: RecordConfig,
    pub stages: StagesConfig,
}

/// One optional section per stage.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StagesConfig {
    pub ingest: Option<IngestConfig>,
    pub tracker: Option<TrackerConfig>,
    pub allocator: Option<AllocatorConfig>,
    pub trainer: Option<TrainerConfig>,
    pub renderer: Option<RendererConfig>,
    pub metrics: Option<MetricsConfig>,
}

/// A validated pipeline and the exact text it came from.
#[derive(Debug, Clone)]
pub struct Pipeline {
    pub file: PipelineFile,
    /// The effective TOML (after `--set` overrides), stored in recordings.
    pub text: String,
}

impl Pipeline {
    pub fn load(path: &Path, overrides: &[String]) -> Result<Pipeline> {
        let text = std::fs::read_to_string(path).with_context(|| {
            format!("cannot read {} (pass a pipeline file, or run from the repository root)", path.display())
        })?;
        Pipeline::from_text(&text, &path.display().to_string(), overrides)
    }

    pub fn from_text(original: &str, origin: &str, overrides: &[String]) -> Result<Pipeline> {
        let text = apply_overrides(original, overrides).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        let origin = if overrides.is_empty() { origin.to_string() } else { format!("{origin} (with --set overrides)") };
        let file: PipelineFile = parse_toml(&text, &origin)?;
        file.run.validate(&text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        file.bus.validate(&text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        file.record.validate(&text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        let check = |r: Result<(), (String, String)>| {
            r.map_err(|(k, why)| anyhow::anyhow!("{origin}: {}", invalid(&text, &k, &why)))
        };
        if let Some(t) = &file.stages.tracker {
            check(t.validate())?;
        }
        if let Some(a) = &file.stages.allocator {
            check(a.validate())?;
        }
        if let Some(t) = &file.stages.trainer {
            check(t.validate())?;
            if t.gpu_path == newton_trainer::GpuPath::Fast && file.run.mode == newton_dataflow::RunMode::Lockstep {
                let why = "\"fast\" needs run.mode = \"live\": lockstep promises byte-identical recordings";
                check(Err(("stages.trainer.gpu_path".into(), why.into())))?;
            }
        }
        if let Some(r) = &file.stages.renderer {
            check(r.validate())?;
        }
        if let Some(i) = &file.stages.ingest {
            i.validate().map_err(|why| anyhow::anyhow!("{origin}: {why}"))?;
        }
        let p = Pipeline { file, text };
        if p.stage_names().is_empty() {
            bail!("{origin}: no [stages.*] section: a pipeline needs at least an ingest stage");
        }
        Ok(p)
    }

    /// The participants that run stages, in pipeline order: a stage's name,
    /// or its workers' (`trainer.1`, `trainer.2`) when it is split.
    pub fn stage_names(&self) -> Vec<String> {
        let workers = self.trainer_workers();
        self.stages_present()
            .into_iter()
            .flat_map(|n| match n.as_str() {
                "trainer" => topics::instances(workers).map(|k| topics::instance_name("trainer", k)).collect(),
                _ => vec![n],
            })
            .collect()
    }

    /// How many workers the trainer runs as (1: not split).
    pub fn trainer_workers(&self) -> u16 {
        self.file.stages.trainer.as_ref().map_or(1, |t| t.workers)
    }

    /// Stages present (`[stages.*]` sections), in pipeline order.
    pub fn stages_present(&self) -> Vec<String> {
        let s = &self.file.stages;
        let present = [
            ("ingest", s.ingest.is_some()),
            ("tracker", s.tracker.is_some()),
            ("allocator", s.allocator.is_some()),
            ("trainer", s.trainer.is_some()),
            ("renderer", s.renderer.is_some()),
            ("metrics", s.metrics.is_some()),
        ];
        present.iter().filter(|(_, p)| *p).map(|(n, _)| n.to_string()).collect()
    }

    /// Whether the pipeline has the stage `name` (a section).
    pub fn has_stage(&self, name: &str) -> bool {
        self.stages_present().iter().any(|s| s == name)
    }

    /// Builds the participant `name` (a stage, or a worker `trainer.2`).
    pub fn build(&self, name: &str) -> Result<Box<dyn Stage>> {
        let s = &self.file.stages;
        let missing = || anyhow::anyhow!("the pipeline has no [stages.{name}] section");
        let (stage, instance) = topics::split_instance(name).ok_or_else(|| {
            anyhow::anyhow!(
                "`{name}` is not a stage name (stages: {}; trainer workers are trainer.1, trainer.2, ...)",
                topics::STAGES.join(", ")
            )
        })?;
        if instance > 0 || stage == "trainer" {
            let trainer = s.trainer.as_ref().ok_or_else(missing)?;
            if !topics::instances(trainer.workers).contains(&instance) {
                let line = newton_dataflow::config::line_of_key(&self.text, "stages.trainer.workers")
                    .or_else(|| newton_dataflow::config::line_of_key(&self.text, "stages.trainer"));
                let runs_as = match trainer.workers {
                    1 => "one unsplit stage, `trainer`".to_string(),
                    n => format!("{n} workers, `trainer --worker K/{n}` (trainer.1 to trainer.{n})"),
                };
                bail!(
                    "{}stages.trainer.workers = {}: the trainer runs as {runs_as}, so there is no `{name}`",
                    line.map(|l| format!("line {l}: ")).unwrap_or_default(),
                    trainer.workers
                );
            }
            return Ok(Box::new(TrainerStage::worker(trainer, instance)?));
        }
        Ok(match stage {
            "ingest" => Box::new(IngestStage::new(s.ingest.as_ref().ok_or_else(missing)?)?),
            "tracker" => Box::new(TrackerStage::new(s.tracker.as_ref().ok_or_else(missing)?)),
            "allocator" => Box::new(AllocatorStage::new(s.allocator.as_ref().ok_or_else(missing)?)),
            "metrics" => {
                Box::new(MetricsStage::new(s.metrics.as_ref().ok_or_else(missing)?, self.has_stage("renderer"))?)
            }
            "renderer" => {
                // The renderer samples rays as the fields were trained.
                let trainer = s.trainer.as_ref().ok_or_else(|| {
                    anyhow::anyhow!(
                        "the renderer needs a [stages.trainer] section (it samples rays as the trainer does)"
                    )
                })?;
                Box::new(RendererStage::new(
                    s.renderer.as_ref().ok_or_else(missing)?,
                    trainer.train_config().pass.sampler,
                    trainer.workers,
                )?)
            }
            other => bail!("unknown stage `{other}` (stages: {})", topics::STAGES.join(", ")),
        })
    }

    /// Checks that every input of `stage` is produced by a stage present.
    /// Whether another process publishes on `external/*` (tracker kind `external`).
    pub fn uses_external(&self) -> bool {
        self.file.stages.tracker.as_ref().is_some_and(|t| t.kind == newton_tracker::TrackerKind::External)
    }

    pub fn check_edges(&self, stage: &dyn Stage) -> Result<()> {
        for t in stage.inputs() {
            let external = t.stage == topics::EXTERNAL && self.uses_external();
            if !self.has_stage(t.stage) && !external {
                let line = newton_dataflow::config::line_of_key(&self.text, &format!("stages.{}", stage.name()));
                bail!(
                    "{}stage `{}` consumes {} but the pipeline has no `{}` stage",
                    line.map(|l| format!("line {l}: ")).unwrap_or_default(),
                    stage.name(),
                    t.name(),
                    t.stage
                );
            }
        }
        Ok(())
    }

    pub fn participants(&self) -> Vec<String> {
        let mut p = self.stage_names();
        if self.uses_external() {
            p.push(topics::EXTERNAL.to_string());
        }
        if self.file.record.enabled {
            p.push(RECORDER.to_string());
        }
        p
    }

    pub fn context(&self, stop: Arc<AtomicBool>) -> RunContext {
        RunContext::new(self.file.run.clone(), self.file.bus.clone(), self.participants(), stop)
    }

    pub fn run_info(&self) -> RunInfo {
        RunInfo {
            run: self.file.run.name.clone(),
            mode: self.file.run.mode,
            seed: self.file.run.seed,
            pipeline_toml: self.text.clone(),
            stages: self.stage_names(),
        }
    }
}
