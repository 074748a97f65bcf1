//! `pipeline.toml`: the typed pipeline (run, bus, record and one section per
//! stage), validated into stages whose topics resolve. Every error names the
//! key and its line.

use anyhow::{bail, Context, Result};
use newton_allocator::{AllocatorConfig, AllocatorStage};
use newton_dataflow::runtime::{RunContext, RECORDER};
use newton_dataflow::RunInfo;
use newton_dataflow::{apply_overrides, parse_toml};
use newton_dataflow::{BusConfig, InvalidKey, Ports, RecordConfig, RunConfig, Stage};
use newton_field::{BackendFactory, BackendKind, CpuBackends};
use newton_ingest::{IngestConfig, IngestStage};
use newton_metrics::{MetricsConfig, MetricsStage};
use newton_msgs::topics;
use newton_renderer::{RendererConfig, RendererStage};
use newton_tracker::{TrackerConfig, TrackerStage};
use newton_trainer::{GpuPath, TrainerConfig, TrainerStage};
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

/// A validated pipeline and the exact text it came from.
#[derive(Debug, Clone)]
pub struct Pipeline {
    pub file: PipelineFile,
    /// The effective TOML (after `--set` overrides), stored in recordings.
    pub text: String,
}

/// The pipeline file's default name. Where the current folder has none,
/// the pipeline built into `newton` (this repository's `pipeline.toml`) is
/// used, with its recording found beside the build.
pub const DEFAULT_FILE: &str = "pipeline.toml";
const BUILT_IN: &str = include_str!("../pipeline.toml");
/// The built-in pipeline's recording, relative to the repository root.
const BUILT_IN_RECORDING: &str = "recordings/room.mcap";

impl Pipeline {
    pub fn load(path: &Path, overrides: &[String]) -> Result<Pipeline> {
        if path == Path::new(DEFAULT_FILE) && !path.exists() {
            return Pipeline::built_in(overrides);
        }
        let text = std::fs::read_to_string(path).with_context(|| {
            format!("cannot read {} (pass a pipeline file, or run from the repository root)", path.display())
        })?;
        Pipeline::from_text(&text, &path.display().to_string(), overrides)
    }

    /// The built-in default pipeline (no `pipeline.toml` in the current
    /// folder): its recording is looked for here, then in the repository
    /// `newton` was built from and above the executable; `overrides` win.
    fn built_in(overrides: &[String]) -> Result<Pipeline> {
        let here = Path::new(BUILT_IN_RECORDING);
        let mut sets = Vec::new();
        if !here.exists() {
            let exe = std::env::current_exe().ok();
            let roots = Path::new(env!("CARGO_MANIFEST_DIR")).ancestors().chain(exe.iter().flat_map(|e| e.ancestors()));
            let found = roots.map(|r| r.join(BUILT_IN_RECORDING)).find(|p| p.exists());
            match found {
                Some(path) => sets.push(format!("stages.ingest.path={}", path.display())),
                None => log::warn!(
                    "the built-in pipeline's recording {BUILT_IN_RECORDING} is neither here nor beside the build; set stages.ingest.path"
                ),
            }
        }
        log::info!("no {DEFAULT_FILE} in this folder: running the default pipeline built into newton");
        sets.extend_from_slice(overrides);
        Pipeline::from_text(BUILT_IN, "the default pipeline built into newton (no pipeline.toml in this folder)", &sets)
    }

    pub fn from_text(original: &str, origin: &str, overrides: &[String]) -> Result<Pipeline> {
        let text = apply_overrides(original, overrides).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        let origin = if overrides.is_empty() { origin.to_string() } else { format!("{origin} (with --set overrides)") };
        let file: PipelineFile = parse_toml(&text, &origin)?;
        // Every section refuses a value the same way: the key, its line, why.
        let check = |r: Result<(), InvalidKey>| r.map_err(|e| anyhow::anyhow!("{origin}: {}", e.locate(&text)));
        check(file.run.validate())?;
        check(file.bus.validate())?;
        check(file.record.validate())?;
        for kind in STAGE_KINDS {
            check((kind.validate)(&file.stages))?;
        }
        // The one rule across sections.
        if let Some(t) = &file.stages.trainer {
            if t.gpu_path == GpuPath::Fast && file.run.mode == newton_dataflow::RunMode::Lockstep {
                let why = "\"fast\" needs run.mode = \"live\": lockstep promises byte-identical recordings";
                check(Err(InvalidKey::new("stages.trainer.gpu_path", why)))?;
            }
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

    /// Whether the run is live (stream-rate; the trainer and renderer work
    /// in the gaps between inputs).
    pub fn is_live(&self) -> bool {
        self.file.run.mode == newton_dataflow::RunMode::Live
    }

    /// Whether a killed run of this pipeline can go on from checkpoints
    /// (`newton run --resume`); why not, if not.
    pub fn resumable(&self) -> std::result::Result<(), String> {
        if self.is_live() {
            return Err("a live run's steps follow the clock, not the stream, so it cannot be resumed".into());
        }
        if self.uses_external() {
            return Err("the tracker is another process (kind external), which keeps no checkpoint".into());
        }
        if self.trainer_workers() > 1 {
            return Err(
                "resuming a trainer split into workers is not supported yet (their hand-offs cross the checkpoint)"
                    .into(),
            );
        }
        if self.file.stages.ingest.as_ref().is_some_and(|i| i.kind() == newton_ingest::IngestKind::Ros2) {
            return Err("a live ROS 2 camera cannot be rewound".into());
        }
        Ok(())
    }

    /// How many workers the trainer runs as (1: not split).
    pub fn trainer_workers(&self) -> u16 {
        self.file.stages.trainer.as_ref().map_or(1, |t| t.workers)
    }

    /// Stages present (`[stages.*]` sections), in pipeline order.
    pub fn stages_present(&self) -> Vec<String> {
        STAGE_KINDS.iter().filter(|k| (k.present)(&self.file.stages)).map(|k| k.name.to_string()).collect()
    }

    /// Whether the pipeline has the stage `name` (a section).
    pub fn has_stage(&self, name: &str) -> bool {
        self.stages_present().iter().any(|s| s == name)
    }

    /// The kind and worker of participant `name` (a stage, or a worker
    /// `trainer.2`), checked against the pipeline.
    fn participant(&self, name: &str) -> Result<(&'static StageKind, u16)> {
        let (stage, instance) = topics::split_instance(name).ok_or_else(|| {
            anyhow::anyhow!(
                "`{name}` is not a stage name (stages: {}; trainer workers are trainer.1, trainer.2, ...)",
                stage_kind_names()
            )
        })?;
        let kind = STAGE_KINDS
            .iter()
            .find(|k| k.name == stage)
            .ok_or_else(|| anyhow::anyhow!("unknown stage `{stage}` (stages: {})", stage_kind_names()))?;
        if !(kind.present)(&self.file.stages) {
            bail!("the pipeline has no [stages.{stage}] section");
        }
        if stage != "trainer" && instance != 0 {
            bail!("`{name}`: only the trainer is split into workers; the {stage} runs as one stage, `{stage}`");
        }
        let workers = if stage == "trainer" { self.trainer_workers() } else { 1 };
        if !topics::instances(workers).contains(&instance) {
            let line = newton_dataflow::line_of_key(&self.text, "stages.trainer.workers")
                .or_else(|| newton_dataflow::line_of_key(&self.text, "stages.trainer"));
            let runs_as = match workers {
                1 => "one unsplit stage, `trainer`".to_string(),
                n => format!("{n} workers, `trainer --worker K/{n}` (trainer.1 to trainer.{n})"),
            };
            bail!(
                "{}stages.trainer.workers = {workers}: the trainer runs as {runs_as}, so there is no `{name}`",
                line.map(|l| format!("line {l}: ")).unwrap_or_default(),
            );
        }
        Ok((kind, instance))
    }

    /// What participant `name` consumes and publishes, from the
    /// configuration alone: nothing is built, opened or connected.
    pub fn ports(&self, name: &str) -> Result<Ports> {
        let (kind, instance) = self.participant(name)?;
        (kind.ports)(self, instance)
    }

    /// Builds the participant `name` (a stage, or a worker `trainer.2`).
    pub fn build(&self, name: &str) -> Result<Box<dyn Stage>> {
        let (kind, instance) = self.participant(name)?;
        (kind.build)(self, instance)
    }

    /// Whether another process publishes on `external/*` (tracker kind `external`).
    pub fn uses_external(&self) -> bool {
        self.file.stages.tracker.as_ref().is_some_and(|t| t.kind() == newton_tracker::TrackerKind::External)
    }

    /// Checks that every input of participant `name` is produced by a stage
    /// present.
    pub fn check_edges(&self, name: &str, ports: &Ports) -> Result<()> {
        for t in &ports.inputs {
            let external = t.stage == topics::EXTERNAL && self.uses_external();
            if !self.has_stage(t.stage) && !external {
                let stage = topics::split_instance(name).map_or(name, |(s, _)| s);
                let line = newton_dataflow::line_of_key(&self.text, &format!("stages.{stage}"));
                bail!(
                    "{}stage `{name}` consumes {} but the pipeline has no `{}` stage",
                    line.map(|l| format!("line {l}: ")).unwrap_or_default(),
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

/// One stage kind: whether the pipeline has its section, the checks of its
/// values, what a participant of it consumes and publishes (from the
/// configuration alone), and how it is built. `stage_kinds!` makes them.
pub struct StageKind {
    pub name: &'static str,
    present: fn(&StagesConfig) -> bool,
    validate: fn(&StagesConfig) -> Result<(), InvalidKey>,
    ports: fn(&Pipeline, u16) -> Result<Ports>,
    build: fn(&Pipeline, u16) -> Result<Box<dyn Stage>>,
}

/// Makes [`StagesConfig`] (one optional `[stages.NAME]` section per kind,
/// of the kind's config type) and [`STAGE_KINDS`] from one list. Each
/// entry's `validate`, `ports` and `build` get the kind's typed section;
/// `ports` and `build` also the pipeline and the worker number (0 when
/// the stage is not split).
macro_rules! stage_kinds {
    ($( $name:ident: $config:ty {
        validate: $validate:expr,
        ports: $ports:expr,
        build: $build:expr $(,)?
    } ),* $(,)?) => {
        /// One optional section per stage kind.
        #[derive(Debug, Clone, Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct StagesConfig {
            $( pub $name: Option<$config>, )*
        }

        /// Every stage kind, in pipeline order.
        pub static STAGE_KINDS: &[StageKind] = &[ $(
            StageKind {
                name: stringify!($name),
                present: |s| s.$name.is_some(),
                validate: |s| {
                    let validate: fn(&$config) -> Result<(), InvalidKey> = $validate;
                    s.$name.as_ref().map_or(Ok(()), validate)
                },
                ports: |p, k| {
                    let ports: fn(&Pipeline, &$config, u16) -> Result<Ports> = $ports;
                    ports(p, p.file.stages.$name.as_ref().ok_or_else(|| no_section(stringify!($name)))?, k)
                },
                build: |p, k| {
                    let build: fn(&Pipeline, &$config, u16) -> Result<Box<dyn Stage>> = $build;
                    build(p, p.file.stages.$name.as_ref().ok_or_else(|| no_section(stringify!($name)))?, k)
                },
            },
        )* ];
    };
}

// Adding a stage kind is one entry here and its own crate (plus, if it
// publishes new topics, their lines in the wire table
// `crates/msgs/src/topics.rs`, beside their schemas).
stage_kinds! {
    ingest: IngestConfig {
        validate: |_| Ok(()), // parsed: every value checked, keys of other kinds refused
        ports: |_, cfg, _| Ok(newton_ingest::ports(cfg)),
        build: |_, cfg, _| Ok(Box::new(IngestStage::new(cfg)?)),
    },
    tracker: TrackerConfig {
        validate: |_| Ok(()), // parsed into its kind's settings, every value checked
        ports: |_, cfg, _| Ok(newton_tracker::ports(cfg.kind())),
        build: |_, cfg, _| Ok(Box::new(TrackerStage::new(cfg))),
    },
    allocator: AllocatorConfig {
        validate: AllocatorConfig::validate,
        ports: |_, _, _| Ok(newton_allocator::ports()),
        build: |_, cfg, _| Ok(Box::new(AllocatorStage::new(cfg))),
    },
    trainer: TrainerConfig {
        validate: TrainerConfig::validate,
        ports: |p, _, k| Ok(newton_trainer::ports(p.trainer_workers(), k)),
        build: |p, cfg, k| {
            let backends = open_backends("trainer", cfg.backend, cfg.gpu_path == GpuPath::Deterministic)?;
            Ok(Box::new(TrainerStage::worker(cfg, k, backends)?.train_only_when_idle(p.is_live())))
        },
    },
    renderer: RendererConfig {
        validate: RendererConfig::validate,
        // The renderer reads each trainer worker's snapshots, which say how
        // their fields sample rays.
        ports: |p, _, _| Ok(newton_renderer::ports(p.trainer_workers())),
        build: |p, cfg, _| {
            let backends = open_backends("renderer", cfg.backend, true)?;
            let stage = RendererStage::new(cfg, p.trainer_workers(), backends)?;
            Ok(Box::new(stage.rounds_in_gaps(p.is_live())))
        },
    },
    metrics: MetricsConfig {
        validate: MetricsConfig::validate,
        ports: |p, _, _| Ok(newton_metrics::ports(p.has_stage("renderer"))),
        build: |p, cfg, _| Ok(Box::new(MetricsStage::new(cfg, p.has_stage("renderer"))?)),
    },
}

fn no_section(name: &str) -> anyhow::Error {
    anyhow::anyhow!("the pipeline has no [stages.{name}] section")
}

/// The stage kinds' names, for messages.
fn stage_kind_names() -> String {
    STAGE_KINDS.iter().map(|k| k.name).collect::<Vec<_>>().join(", ")
}

/// The backends of stage `who`'s `kind` (`deterministic`: the GPU sums
/// its table gradients in a fixed order), on a device opened here: the
/// stage crates hold no device code.
fn open_backends(who: &str, kind: BackendKind, deterministic: bool) -> Result<Box<dyn BackendFactory>> {
    match kind {
        BackendKind::Cpu => Ok(Box::new(CpuBackends::default())),
        BackendKind::Wgpu => open_wgpu(who, deterministic),
    }
}

#[cfg(feature = "wgpu")]
fn open_wgpu(who: &str, deterministic: bool) -> Result<Box<dyn BackendFactory>> {
    let mut b = newton_field_wgpu::WgpuBackends::open()
        .map_err(|e| anyhow::anyhow!("stages.{who}.backend = \"wgpu\": {e}; or set backend = \"cpu\""))?;
    b.set_deterministic(deterministic);
    Ok(Box::new(b))
}

#[cfg(not(feature = "wgpu"))]
fn open_wgpu(who: &str, _deterministic: bool) -> Result<Box<dyn BackendFactory>> {
    bail!("stages.{who}.backend = \"wgpu\": this newton was built without its wgpu feature (cargo build --features wgpu); or set backend = \"cpu\"")
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    /// The registry has the topic table's stages (but the external
    /// tracker's, another process), in its order.
    #[test]
    fn the_registry_has_every_stage_of_the_topic_table() {
        let names: Vec<&str> = STAGE_KINDS.iter().map(|k| k.name).collect();
        let mut in_table: Vec<&str> = topics::ALL.iter().map(|t| t.stage).filter(|&s| s != topics::EXTERNAL).collect();
        in_table.dedup();
        assert_eq!(names, in_table);
    }

    /// What a participant's ports say is what the built stage consumes
    /// and publishes: the default pipeline, and two trainer workers.
    #[test]
    fn ports_are_what_the_built_stages_consume_and_publish() {
        // The repository root (this file is compiled into tools/ too).
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
        let root = manifest.ancestors().find(|d| d.join("pipeline.toml").exists()).unwrap();
        let path = root.join("pipeline.toml").display().to_string();
        let data = format!("stages.ingest.path={}", root.join("recordings/room.mcap").display());
        for extra in [vec![], vec!["stages.trainer.workers=2".to_string(), "stages.ingest.foxglove_images=true".into()]]
        {
            let sets: Vec<String> = [data.clone()].into_iter().chain(extra).collect();
            let p = Pipeline::load(Path::new(&path), &sets).unwrap();
            for name in p.stage_names() {
                let s = p.build(&name).unwrap();
                let ports = p.ports(&name).unwrap();
                assert_eq!((ports.inputs, ports.outputs), (s.inputs(), s.outputs()), "{name} with {sets:?}");
            }
        }
    }

    /// Every consumer refuses a message on a topic it does not read, naming
    /// the topic, before decoding it, and takes each topic it declares; a
    /// source has no inputs and no way to be given a message.
    #[test]
    fn every_stage_refuses_a_topic_it_does_not_read() {
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
        let root = manifest.ancestors().find(|d| d.join("pipeline.toml").exists()).unwrap();
        let data = format!("stages.ingest.path={}", root.join("recordings/room.mcap").display());
        let sets = [data, "stages.trainer.workers=2".to_string()];
        let p = Pipeline::load(&root.join("pipeline.toml"), &sets).unwrap();
        let mut refused = 0;
        for name in p.stage_names() {
            let mut stage = p.build(&name).unwrap();
            let inputs = stage.inputs();
            let mut out = newton_dataflow::Outbox::new(&name, stage.outputs());
            if stage.is_source() {
                assert!(inputs.is_empty() && stage.consumer().is_err(), "{name}");
                continue;
            }
            let stage = stage.consumer().unwrap();
            let others = topics::ALL.iter().flat_map(|t| [t.of_instance(0), t.of_instance(1), t.of_instance(2)]);
            for topic in others.filter(|t| !inputs.contains(t) && topics::by_name(&t.name()).is_some()) {
                let msg = newton_dataflow::Envelope { topic, seq: 4, stamp_ns: 0, payload: Vec::new().into() };
                let e = stage.on_message(&msg, &mut out).expect_err(&format!("{name} took {}", topic.name()));
                let want = format!("received {} seq 4, which is not one of its inputs", topic.name());
                assert!(e.to_string().contains(&want), "{name}: {e}");
                refused += 1;
            }
            // What it declares it reads (here empty, so a decode error at most).
            for &topic in &inputs {
                let msg = newton_dataflow::Envelope { topic, seq: 4, stamp_ns: 0, payload: Vec::new().into() };
                if let Err(e) = stage.on_message(&msg, &mut out) {
                    assert!(!e.to_string().contains("not one of its inputs"), "{name}: {e}");
                }
            }
        }
        assert!(refused > 100, "{refused}");
    }
}
