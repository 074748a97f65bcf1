//! `newton`: the command line and launcher of the NEWTON mapping pipeline.
//!
//! It reads `pipeline.toml`, builds the stages it names, and runs them in one
//! process (`newton run`) or one per process (`newton stage`), records every
//! message to MCAP, and replays, inspects and compares recordings. The stages
//! and the runtime live in their own crates; this binary only wires them.

mod compare;
mod eval_trajectory;
mod export;
mod fit;
mod generate;
mod inspect;
mod keyframe_trajectory;
mod launch;
mod live_priority;
mod live_view;
mod memory;
mod pipeline;
mod replay_cmd;
mod report;
mod viewer;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

/// NEWTON: view-centric neural mapping for on-the-fly SLAM, as a dataflow
/// of stages (ingest, tracker, allocator, trainer, renderer, metrics) over
/// zenoh, every message recorded to MCAP.
#[derive(Parser)]
#[command(version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the whole pipeline in this process and record it.
    ///
    /// Writes OUT/run.mcap and OUT/summary.json; the last line printed is the
    /// path of summary.json. Ctrl-C stops the run and still closes the
    /// recording.
    Run {
        /// Pipeline file.
        #[arg(default_value = "pipeline.toml")]
        pipeline: PathBuf,
        /// Override any key, e.g. `--set run.mode=live` or
        /// `--set stages.ingest.path=../data/x`. Repeatable.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Output folder (default: runs/<run.name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Serve a live Foxglove view of the run (Foxglove WebSocket
        /// protocol) on ADDR:PORT, default 127.0.0.1:8765; open it in
        /// Foxglove with "Open connection" and tools/foxglove-layout.json.
        #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = live_view::DEFAULT_ADDR)]
        view: Option<String>,
        /// Go on with the killed lockstep run in RUN_DIR from its last
        /// checkpoint (`record.checkpoint_every_s`), with the pipeline its
        /// recording holds: the finished recording is the one an
        /// uninterrupted run makes. Takes no pipeline, --set or --out.
        #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["pipeline", "set", "out"])]
        resume: Option<PathBuf>,
    },
    /// Run one stage (or the recorder) in its own process.
    ///
    /// Processes find each other through `[bus]` endpoints, typically a
    /// zenohd router: `--set bus.mode=client --set 'bus.connect=["tcp/127.0.0.1:7447"]'`.
    /// NAME is a stage of the pipeline or `recorder`.
    ///
    /// A stage started again after its process died (lockstep) rejoins the
    /// run: it restores its last checkpoint from its --out folder, fetches
    /// the inputs it missed from the recorder and catches up, while the
    /// others wait up to bus.presence_timeout_s. A killed recorder goes on
    /// with `--resume` once every stage has stopped; start them again too.
    Stage {
        name: String,
        #[arg(long, default_value = "pipeline.toml")]
        pipeline: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Trainer only: run worker K of N (`1/2`), training the models
        /// whose id % N == K - 1; N must equal stages.trainer.workers.
        #[arg(long, value_name = "K/N")]
        worker: Option<String>,
        /// Output folder (default: runs/<run.name>): the recording, for the
        /// recorder; a stage's checkpoints (every record.checkpoint_every_s
        /// seconds of stream), which let it rejoin after a crash.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Serve a live Foxglove view of the run as this participant sees the bus (Foxglove WebSocket
        /// protocol) on ADDR:PORT, default 127.0.0.1:8765; open it in
        /// Foxglove with "Open connection" and tools/foxglove-layout.json.
        #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = live_view::DEFAULT_ADDR)]
        view: Option<String>,
        /// Recorder only: go on with the killed run recorded in --out (its
        /// run.mcap goes aside as run.interrupted.mcap); start the stages
        /// again as usual and each rejoins from its own checkpoint.
        #[arg(long)]
        resume: bool,
    },
    /// Print a zenohd configuration (JSON, which zenohd reads as JSON5) for
    /// the pipeline's `[bus]`: its TLS certificate and key, known users and
    /// access rules for this run, scouting off, and the bus's patience with
    /// slow consumers. `zenohd -c FILE` then serves the run securely.
    RouterConfig {
        #[arg(long, default_value = "pipeline.toml")]
        pipeline: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Endpoint the router listens on (repeatable), such as
        /// `tls/127.0.0.1:7447` (default: `bus.listen`, or tcp/127.0.0.1:7447).
        #[arg(long)]
        listen: Vec<String>,
    },
    /// Replay a recording: check a stage, re-run from a stage, or republish.
    Replay(replay_cmd::ReplayArgs),
    /// List a recording's channels, schemas, counts, time range, sequence
    /// gaps and damaged regions. Works on MCAP files other tools wrote.
    Inspect {
        file: PathBuf,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Put two runs' summaries side by side (run folders or summary.json files).
    Compare { a: PathBuf, b: PathBuf },
    /// Render a procedural RGB-D sequence with exact ground truth into a
    /// recording (and optionally a TUM RGB-D folder). Same seed, same bytes.
    Generate(generate::GenerateArgs),
    /// Train one local field on the frames of a source and evaluate held-out
    /// frames (PSNR, SSIM, L1 depth), writing renders beside ground truth.
    Fit(fit::FitArgs),
    /// Export a run's map: a triangle mesh and a coloured point cloud (PLY),
    /// fused from its renderer's views of every training keyframe at the
    /// final poses.
    Export(export::ExportArgs),
    /// Accuracy and completion of a mesh (or point cloud) EST against the
    /// true surface GT (PLY files), as NICE-SLAM defines them: mean
    /// distances (cm), completion ratio, precision, recall and F-score.
    ///
    /// With --json the last line is one JSON object of those figures.
    EvalMesh {
        gt: PathBuf,
        est: PathBuf,
        #[arg(long)]
        json: bool,
        /// Points sampled on each surface (NICE-SLAM: 200000).
        #[arg(long, default_value_t = 200_000)]
        samples: usize,
        /// Distance (m) within which a point counts as right.
        #[arg(long, default_value_t = 0.05)]
        threshold: f64,
    },
    /// Write the protobuf FileDescriptorSet of every message (for peers in
    /// other languages: load it into a descriptor pool to decode and build
    /// NEWTON messages).
    Schemas {
        #[arg(long)]
        out: PathBuf,
    },
    /// Trajectory error of EST against ground truth GT (TUM format files):
    /// ATE RMSE after Horn alignment and RPE, as the TUM benchmark defines them.
    ///
    /// With --json the last line is {"ate_rmse": m, "pairs": n, "rpe_trans_rmse": m, "rpe_rot_rmse_deg": deg}.
    EvalTrajectory {
        gt: PathBuf,
        est: PathBuf,
        #[arg(long)]
        json: bool,
        /// Largest timestamp difference (s) for associating poses.
        #[arg(long, default_value_t = 0.02)]
        max_dt: f64,
        /// RPE frame delta.
        #[arg(long, default_value_t = 1)]
        delta: usize,
        /// How poses are paired: `tum` (TUM's associate.py: greedy, each
        /// pose once, |dt| < max-dt) or `evo` (evo's nearest time: each pose
        /// of the shorter trajectory takes its nearest, |dt| <= max-dt).
        #[arg(long, value_enum, default_value = "tum")]
        association: AssociationArg,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum AssociationArg {
    Tum,
    Evo,
}

fn router_config(pipeline: &std::path::Path, set: &[String], mut listen: Vec<String>) -> Result<i32> {
    let p = pipeline::Pipeline::load(pipeline, set)?;
    let bus = &p.file.bus;
    if listen.is_empty() {
        listen = if bus.listen.is_empty() { vec!["tcp/127.0.0.1:7447".into()] } else { bus.listen.clone() };
    }
    let config = newton_dataflow::router_config(bus, &p.file.run.name, &listen)?;
    println!("{}", serde_json::to_string_pretty(&config)?);
    Ok(0)
}

fn main() {
    memory::return_large_buffers_to_the_system();
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info,zenoh=warn,zenoh_transport=warn"))
        .init();
    let cli = Cli::parse();
    let result: Result<i32> = match cli.command {
        Command::Run { resume: Some(dir), view, .. } => launch::resume(&dir, view.as_deref()),
        Command::Run { pipeline, set, out, view, resume: None } => launch::run(&pipeline, &set, out, view.as_deref()),
        Command::Stage { name, pipeline, set, worker, out, view, resume } => {
            let args = launch::StageArgs { worker: worker.as_deref(), out, view: view.as_deref(), resume };
            launch::stage(&name, &pipeline, &set, args)
        }
        Command::RouterConfig { pipeline, set, listen } => router_config(&pipeline, &set, listen),
        Command::Replay(args) => replay_cmd::replay(args),
        Command::Inspect { file, json } => inspect::inspect(&file, json),
        Command::Compare { a, b } => compare::compare(&a, &b),
        Command::Generate(args) => generate::generate(args),
        Command::Fit(args) => fit::fit(args),
        Command::Export(args) => export::export(args),
        Command::EvalMesh { gt, est, json, samples, threshold } => {
            export::eval_mesh(&gt, &est, json, samples, threshold)
        }
        Command::Schemas { out } => std::fs::write(&out, newton_msgs::file_descriptor_set())
            .map(|_| 0)
            .map_err(|e| anyhow::anyhow!("{}: {e}", out.display())),
        Command::EvalTrajectory { gt, est, json, max_dt, delta, association } => {
            let association = match association {
                AssociationArg::Tum => newton_geom::trajectory::Association::Tum,
                AssociationArg::Evo => newton_geom::trajectory::Association::Evo,
            };
            eval_trajectory::eval_trajectory(&gt, &est, json, max_dt, delta, association)
        }
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}
