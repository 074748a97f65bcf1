//! The paper's tables, re-derived on generated sequences over several
//! seeds: view-centric against world-centric mapping on the fly (at the
//! paper's schedule and at equal training compute, with simulated drift
//! and with the built-in `rgbd` tracker), and its two ablations, depth
//! supervision (Table 3) and feature propagation (Table 4).
//!
//! For each sequence and seed it runs the pipeline once with the
//! view-centric allocator, then re-runs from the changed stage with
//! `newton replay --from`, so every method of a table sees byte-identical
//! upstream messages. A run whose recording and arguments are already in
//! `--out` is reused, so the same command re-derives the tables (and, with
//! `--docs`, its page in docs/experiment/) from the recordings without
//! training again.
//! The statistics are in `newton_tools::experiment`.
//!
//! `cargo build --release && cargo run --release -p newton-tools --bin experiment -- --out runs/experiment`

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};
use newton_dataflow::replay::LoadedRecording;
use newton_geom::trajectory::{ate, read_tum, Trajectory};
use newton_geom::Pose;
use newton_msgs::{pb, topics};
use newton_tools::experiment::{Row, RunResult, Table, METRICS};
use newton_trainer::TrainerConfig;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(Parser)]
#[command(
    about = "The paper's tables re-derived over several generated seeds: view-centric vs world-centric on the fly \
             (paper's schedule and equal compute), and the depth-supervision and feature-propagation ablations",
    after_help = "Runs already in --out with the same arguments are reused: rerunning the command re-derives the \
                  tables from the recordings. Every run keeps its report (OUT/<sequence>/seed<S>/<tracker>/<method>/report.html)."
)]
struct Args {
    /// Where the generated sequences, runs and reports go.
    #[arg(long, default_value = "runs/experiment")]
    out: PathBuf,
    /// Tables: onthefly (view- vs world-centric), depth (RGB-D vs RGB only,
    /// the paper's Table 3), propagation (with and without, its Table 4).
    #[arg(long, value_delimiter = ',', default_value = "onthefly,depth,propagation")]
    tables: Vec<TableKind>,
    /// Sequences: room (a 20 s loop in a furnished room) and building (a
    /// 70 m corridor loop), both generated at 128x96, 10 Hz.
    #[arg(long, value_delimiter = ',', default_value = "room,building")]
    sequences: Vec<Sequence>,
    /// Generator seeds of each sequence (room seed 1 is the embedded
    /// recordings/room.mcap; the others are generated into --out on first use).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    /// Trackers of the on-the-fly table: drift (ground truth with simulated
    /// drift, and loop closure) and rgbd (the built-in RGB-D odometry and
    /// loop closure). The ablations use drift.
    #[arg(long, value_delimiter = ',', default_value = "drift,rgbd")]
    trackers: Vec<Tracker>,
    /// Simulated drift: translation error std after 1 m (m).
    #[arg(long, default_value_t = 0.02)]
    drift_translation: f64,
    /// Simulated drift: rotation error std after 1 m (degrees).
    #[arg(long, default_value_t = 0.5)]
    drift_rotation_deg: f64,
    /// Evaluation rounds every this many keyframes, and at each loop
    /// closure and the end (default: 10 on the room, 20 on the building).
    #[arg(long)]
    eval_every_keyframes: Option<u64>,
    /// Extra `--set KEY=VALUE` for every run (e.g. stages.trainer.workers=2).
    #[arg(long = "set")]
    sets: Vec<String>,
    /// Also write this Markdown page: the tables, the command, seeds and
    /// wall times, with the first seed's figures beside it (e.g.
    /// docs/experiment/README.md).
    #[arg(long, value_name = "FILE")]
    docs: Option<PathBuf>,
    /// Run everything again, even runs already in --out.
    #[arg(long)]
    fresh: bool,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum TableKind {
    Onthefly,
    Depth,
    Propagation,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum Sequence {
    Room,
    Building,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum Tracker {
    Drift,
    Rgbd,
}

impl Sequence {
    fn name(self) -> &'static str {
        match self {
            Sequence::Room => "room",
            Sequence::Building => "building",
        }
    }

    fn eval_every(self) -> u64 {
        match self {
            Sequence::Room => 10,
            Sequence::Building => 20,
        }
    }

    /// What the sequence's scale needs. The building's 70 m: a keyframe
    /// every 0.3 m keeps ~240 of them, and a new model every 5 m spreads
    /// the paper's 12 over the loop (its d_th = 0.3 is in units of the
    /// scene's bounding box; the room's 0.5 m default would spend the cap
    /// on the first 12 m).
    fn sets(self) -> Vec<String> {
        match self {
            Sequence::Room => vec![],
            Sequence::Building => {
                vec!["stages.tracker.keyframe_translation=0.3".into(), "stages.allocator.d_th=5.0".into()]
            }
        }
    }
}

impl Tracker {
    fn name(self) -> &'static str {
        match self {
            Tracker::Drift => "drift",
            Tracker::Rgbd => "rgbd",
        }
    }

    fn sets(self, a: &Args) -> Vec<String> {
        match self {
            Tracker::Drift => vec![
                "stages.tracker.kind=groundtruth".into(),
                format!("stages.tracker.drift_translation={}", a.drift_translation),
                format!("stages.tracker.drift_rotation_deg={}", a.drift_rotation_deg),
                "stages.tracker.loop_closure=true".into(),
            ],
            Tracker::Rgbd => vec!["stages.tracker.kind=rgbd".into(), "stages.tracker.loop_closure=true".into()],
        }
    }
}

fn newton_binary() -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let bin = exe.with_file_name(format!("newton{}", std::env::consts::EXE_SUFFIX));
    if !bin.exists() {
        bail!("{} not found: build it first with `cargo build --release`", bin.display());
    }
    Ok(bin)
}

fn run(cmd: &mut Command) -> Result<()> {
    eprintln!("$ {cmd:?}");
    // Their output (a run prints its summary's path) goes with the log, so
    // standard output is the tables alone.
    let status = cmd.stdout(std::io::stderr()).status().with_context(|| format!("starting {cmd:?}"))?;
    if !status.success() {
        bail!("{cmd:?} failed with {status}");
    }
    Ok(())
}

/// The recording of a sequence and seed, generated on first use.
fn sequence_input(newton: &Path, seq: Sequence, seed: u64, out: &Path) -> Result<PathBuf> {
    if seq == Sequence::Room && seed == 1 {
        return Ok(PathBuf::from("recordings/room.mcap"));
    }
    let path = out.join("inputs").join(format!("{}-seed{seed}.mcap", seq.name()));
    if !path.exists() {
        std::fs::create_dir_all(out.join("inputs"))?;
        let mut cmd = Command::new(newton);
        cmd.args(["generate", "--scene", seq.name(), "--seed", &seed.to_string()]);
        cmd.args(["--width", "128", "--height", "96", "--rate", "10"]);
        if seq == Sequence::Room {
            cmd.args(["--color-noise", "0"]); // as recordings/room.mcap
        }
        run(cmd.arg("--out").arg(&path))?;
    }
    Ok(path)
}

/// What `experiment.json` beside a run says: how it was made and how long
/// it took, so a later invocation can reuse it.
#[derive(Serialize, Deserialize)]
struct RunRecord {
    args: Vec<String>,
    wall_s: f64,
}

#[derive(Clone)]
struct Done {
    result: RunResult,
    wall_s: f64,
}

/// The topics a [`RunResult`] reads, by MCAP topic (`newton/<run>/<producer>/<output>`,
/// any worker of the producer); the rest, snapshots and frames above all,
/// stays on disk.
fn wanted(key: &str) -> bool {
    let mut parts = key.rsplit('/');
    let (Some(output), Some(producer)) = (parts.next(), parts.next()) else { return false };
    let stage = producer.split('.').next().unwrap_or(producer);
    let read = [
        topics::METRICS_VIEW.topic(),
        topics::TRACKER_POSES.topic(),
        topics::TRACKER_KEYFRAME.topic(),
        topics::ALLOCATOR_MODELS.topic(),
        topics::TRAINER_PROGRESS.topic(),
    ];
    read.iter().any(|t| t.stage == stage && t.output == output)
}

/// Each keyframe's pose as the tracker first published it.
fn published_keyframes(rec: &LoadedRecording) -> Result<Vec<(f64, Pose)>> {
    let mut poses = Vec::new();
    for m in rec.topics.get(&topics::TRACKER_KEYFRAME).map(Vec::as_slice).unwrap_or(&[]) {
        let k: pb::Keyframe = newton_msgs::decode(&m.topic.name(), &m.payload)?;
        if let Some(p) = k.pose.and_then(|p| Pose::from_tum(p.to_array())) {
            poses.push((m.stamp_ns as f64 * 1e-9, p));
        }
    }
    Ok(poses)
}

fn load(dir: &Path) -> Result<RunResult> {
    let path = dir.join("run.mcap");
    let rec = LoadedRecording::load_with(&path, |t, d| wanted(t).then_some(d))
        .with_context(|| format!("reading {}", path.display()))?;
    let mut result = RunResult::from_recording(&rec)?;
    let truth = read_tum(&dir.join("keyframes_groundtruth.tum"));
    let estimate = read_tum(&dir.join("keyframes.tum"));
    if let (Ok(truth), Ok(estimate)) = (truth, estimate) {
        result.ate = ate(&truth, &estimate, 0.02).ok().map(|a| a.rmse);
        let published = published_keyframes(&rec)?;
        result.ate_published = Trajectory::new(published).ok().and_then(|p| ate(&truth, &p, 0.02).ok()).map(|a| a.rmse);
    }
    Ok(result)
}

/// Makes each run once per invocation (the view-centric runs serve every
/// table), or reuses it from an earlier invocation, and counts them.
struct Runner {
    newton: PathBuf,
    fresh: bool,
    done: BTreeMap<PathBuf, Done>,
    total: usize,
}

impl Runner {
    /// Runs `newton ARGS --out DIR`, or reuses DIR when it holds a run
    /// made with the same arguments.
    fn execute(&mut self, args: Vec<String>, dir: &Path, label: &str) -> Result<Done> {
        if let Some(done) = self.done.get(dir) {
            return Ok(done.clone());
        }
        let label = format!("[{}/{}] {label}", self.done.len() + 1, self.total);
        let record_path = dir.join("experiment.json");
        let recorded: Option<RunRecord> =
            std::fs::read_to_string(&record_path).ok().and_then(|t| serde_json::from_str(&t).ok());
        let done = match recorded.filter(|r| !self.fresh && r.args == args && dir.join("run.mcap").exists()) {
            Some(r) => {
                eprintln!("{label}: reusing {} (made in {:.0} s)", dir.display(), r.wall_s);
                Done { result: load(dir)?, wall_s: r.wall_s }
            }
            None => {
                eprintln!("{label}: running");
                let start = Instant::now();
                run(Command::new(&self.newton).args(&args).arg("--out").arg(dir))?;
                let wall_s = start.elapsed().as_secs_f64();
                std::fs::write(&record_path, serde_json::to_string_pretty(&RunRecord { args, wall_s })?)
                    .with_context(|| format!("writing {}", record_path.display()))?;
                eprintln!("{label}: {wall_s:.0} s");
                Done { result: load(dir)?, wall_s }
            }
        };
        self.done.insert(dir.to_path_buf(), done.clone());
        Ok(done)
    }
}

/// The folder of a run: `OUT/<sequence>/seed<S>/<tracker>/<method>`.
fn run_dir(a: &Args, seq: Sequence, seed: u64, tracker: Tracker, method: &str) -> PathBuf {
    a.out.join(seq.name()).join(format!("seed{seed}")).join(tracker.name()).join(method)
}

fn trackers_of(a: &Args, kind: TableKind) -> Vec<Tracker> {
    if kind == TableKind::Onthefly {
        a.trackers.clone()
    } else {
        vec![Tracker::Drift]
    }
}

/// How many distinct runs the invocation needs.
fn planned_runs(a: &Args) -> usize {
    let mut dirs = std::collections::BTreeSet::new();
    for &kind in &a.tables {
        for tracker in trackers_of(a, kind) {
            for &seq in &a.sequences {
                for &seed in &a.seeds {
                    for m in variants(kind) {
                        dirs.insert(run_dir(a, seq, seed, tracker, m.1));
                    }
                }
            }
        }
    }
    dirs.len()
}

fn replay_args(base: &Path, from: &str, sets: &[String]) -> Vec<String> {
    let mut v = vec!["replay".into(), base.join("run.mcap").display().to_string(), "--from".into(), from.into()];
    for s in sets {
        v.extend(["--set".into(), s.clone()]);
    }
    v
}

/// Rays per batch that give the world-centric model the view-centric
/// map's training compute: its rays scaled by the ratio of the two runs'
/// model iterations (the view-centric map trains up to three models an
/// iteration, the world-centric one).
fn equal_compute_rays(base: &Path, view: &RunResult, world: &RunResult) -> Result<usize> {
    let rec = LoadedRecording::load_with(&base.join("run.mcap"), |_, _| None)?;
    let table: toml::Table = toml::from_str(&rec.pipeline_toml).context("the recorded pipeline.toml")?;
    let trainer =
        table.get("stages").and_then(|s| s.get("trainer")).cloned().unwrap_or(toml::Value::Table(Default::default()));
    let cfg: TrainerConfig = trainer.try_into().context("the recorded [stages.trainer]")?;
    if world.model_iterations == 0 {
        bail!("the world-centric run in {} trained nothing", base.display());
    }
    Ok((cfg.rays_per_batch as f64 * view.model_iterations as f64 / world.model_iterations as f64).round() as usize)
}

/// The methods of one table (row label, run directory name, how to make
/// it from the view-centric base run), in order; the first is the
/// paper's method.
fn variants(kind: TableKind) -> Vec<(&'static str, &'static str, &'static str, Vec<String>)> {
    match kind {
        TableKind::Onthefly => vec![
            ("view-centric", "view-centric", "", vec![]),
            ("world-centric", "world-centric", "allocator", vec!["stages.allocator.kind=world-centric".into()]),
            ("world-centric, equal compute", "world-centric-equal-compute", "allocator", vec![]),
        ],
        TableKind::Depth => vec![
            ("RGB-D (λ_depth 0.5)", "view-centric", "", vec![]),
            ("RGB only (λ_depth 0)", "rgb-only", "trainer", vec!["stages.trainer.depth_weight=0".into()]),
        ],
        TableKind::Propagation => vec![
            ("with propagation", "view-centric", "", vec![]),
            ("without propagation", "no-propagation", "allocator", vec!["stages.allocator.propagation=false".into()]),
        ],
    }
}

fn title(kind: TableKind) -> &'static str {
    match kind {
        TableKind::Onthefly => "On-the-fly mapping: view-centric vs world-centric",
        TableKind::Depth => "Depth supervision (the paper's Table 3)",
        TableKind::Propagation => "Feature propagation (the paper's Table 4)",
    }
}

/// A finished table: its blocks (one per sequence and tracker) and the
/// wall time of the runs it needed beyond the shared view-centric ones.
struct Finished {
    kind: TableKind,
    blocks: Vec<(Table, f64)>,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let newton = newton_binary()?;
    let mut runner = Runner { newton: newton.clone(), fresh: a.fresh, done: BTreeMap::new(), total: planned_runs(&a) };
    let mut finished: Vec<Finished> = Vec::new();
    let mut base_wall: Vec<(String, f64)> = Vec::new();
    for &kind in &a.tables {
        let mut blocks = Vec::new();
        for tracker in trackers_of(&a, kind) {
            for &seq in &a.sequences {
                let methods = variants(kind);
                let mut rows: Vec<Row> =
                    methods.iter().map(|m| Row { label: m.0.to_string(), runs: Vec::new() }).collect();
                let mut wall = 0.0;
                for &seed in &a.seeds {
                    let base = run_dir(&a, seq, seed, tracker, "view-centric");
                    let label = format!("{} seed {seed} {}", seq.name(), tracker.name());
                    let input = sequence_input(&newton, seq, seed, &a.out)?;
                    let mut sets = vec![
                        format!("stages.ingest.path={}", input.display()),
                        "stages.allocator.kind=view-centric".into(),
                        format!(
                            "stages.trainer.snapshot_every_keyframes={}",
                            a.eval_every_keyframes.unwrap_or(seq.eval_every())
                        ),
                        format!("run.name={}-seed{seed}-{}", seq.name(), tracker.name()),
                        format!("run.seed={seed}"),
                    ];
                    sets.extend(seq.sets());
                    sets.extend(tracker.sets(&a));
                    sets.extend(a.sets.iter().cloned());
                    let mut args = vec!["run".to_string()];
                    for s in &sets {
                        args.extend(["--set".into(), s.clone()]);
                    }
                    let view = runner.execute(args, &base, &format!("{label} view-centric"))?;
                    if !base_wall.iter().any(|(d, _)| *d == base.display().to_string()) {
                        base_wall.push((base.display().to_string(), view.wall_s));
                    }
                    let mut results = vec![view.result];
                    for (_, name, from, extra) in methods.iter().skip(1) {
                        let mut extra = extra.clone();
                        if *name == "world-centric-equal-compute" {
                            let world = &results[1];
                            let rays = equal_compute_rays(&base, &results[0], world)?;
                            extra = vec![
                                "stages.allocator.kind=world-centric".into(),
                                format!("stages.trainer.rays_per_batch={rays}"),
                            ];
                        }
                        let done = runner.execute(
                            replay_args(&base, from, &extra),
                            &run_dir(&a, seq, seed, tracker, name),
                            &format!("{label} {name}"),
                        )?;
                        wall += done.wall_s;
                        results.push(done.result);
                    }
                    for (row, r) in rows.iter_mut().zip(results) {
                        row.runs.push(r);
                    }
                }
                let differences = (1..rows.len()).map(|b| (0, b)).collect();
                let title = format!("{}, tracker {}", seq.name(), tracker.name());
                blocks.push((Table { title, seeds: a.seeds.clone(), rows, differences }, wall));
            }
        }
        finished.push(Finished { kind, blocks });
    }
    let md = markdown(&a, &finished, &base_wall);
    println!("\n{md}");
    if let Some(page) = &a.docs {
        write_docs(&a, page, md)?;
    }
    Ok(())
}

/// Whether the paper's direction (the first row above the other) holds in
/// PSNR, by how much, and against what spread.
fn verdict(t: &Table, a: usize, b: usize) -> String {
    let psnr = &METRICS[0];
    match t.difference(a, b, psnr) {
        None => format!("{} vs {}: no PSNR on both", t.rows[a].label, t.rows[b].label),
        Some(d) => {
            let s = d.spread;
            let direction = if s.mean > 0.0 { "holds" } else { "is reversed" };
            let spread = match s.sd {
                None => "one seed, so no spread to weigh it against".to_string(),
                Some(sd) if d.significant => format!("beyond the spread of the per-seed differences ({sd:.2} dB)"),
                Some(sd) => format!("within the spread of the per-seed differences ({sd:.2} dB)"),
            };
            format!(
                "{} − {}: {:+.2} dB over {}, the paper's direction {direction}, {spread}",
                t.rows[a].label,
                t.rows[b].label,
                s.mean,
                seeds(s.n)
            )
        }
    }
}

fn markdown(a: &Args, finished: &[Finished], base_wall: &[(String, f64)]) -> String {
    let mut s = String::new();
    for f in finished {
        let _ = writeln!(s, "## {}\n", title(f.kind));
        for (t, _) in &f.blocks {
            let _ = writeln!(s, "{}", t.markdown());
            for &(x, y) in &t.differences {
                let _ = writeln!(s, "- {}: {}.", t.title, verdict(t, x, y));
            }
            s.push('\n');
        }
    }
    let _ = writeln!(s, "## Wall time\n\n| runs | wall time (s) |\n|---|---|");
    let _ = writeln!(
        s,
        "| the view-centric runs every table starts from ({}) | {:.0} |",
        base_wall.len(),
        base_wall.iter().map(|w| w.1).sum::<f64>()
    );
    for f in finished {
        for (t, wall) in &f.blocks {
            let _ = writeln!(
                s,
                "| {}, {}: the other methods over {} | {:.0} |",
                title(f.kind),
                t.title,
                seeds(a.seeds.len()),
                wall
            );
        }
    }
    s
}

fn seeds(n: usize) -> String {
    if n == 1 {
        "1 seed".into()
    } else {
        format!("{n} seeds")
    }
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| {
            c.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores")
}

/// The page `page` and, beside it, the first seed's figures.
fn write_docs(a: &Args, page: &Path, tables: String) -> Result<()> {
    let dir = page.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let command: Vec<String> = std::env::args().skip(1).collect();
    let mut s = String::new();
    let names: Vec<&str> = a.sequences.iter().map(|q| q.name()).collect();
    let _ = writeln!(s, "# The paper's tables, re-derived: {}\n", names.join(", "));
    let _ = writeln!(
        s,
        "Written by\n\n    cargo build --release && cargo run --release -p newton-tools --bin experiment -- {}\n",
        command.join(" ")
    );
    let _ = writeln!(s, "on {} (the wall times below are this machine's, shared with other work).", machine());
    let _ = writeln!(
        s,
        "Each sequence is generated at 128x96, 10 Hz, for seeds {} (room seed 1 is the embedded \
         `recordings/room.mcap`); the runs and their reports stay in `{}`, and the same command \
         re-derives this page from those recordings without training again.\n",
        a.seeds.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", "),
        a.out.display()
    );
    let _ = writeln!(
        s,
        "How the runs are made: `newton run` with the view-centric allocator (tracker `drift`: ground \
         truth with simulated drift {} m and {} deg per metre, and loop closure; tracker `rgbd`: the \
         built-in RGB-D odometry and loop closure at its defaults), then `newton replay --from allocator` \
         (world-centric, no propagation) or `--from trainer` (RGB only), so the methods of a table see \
         byte-identical upstream messages. Evaluation rounds every {} keyframes, at each loop closure \
         (the fields of the round before, at the corrected poses: the PSNR change at a closure is over \
         the views both rounds rendered) and at the end; each renders every test view seen so far. *World-centric, equal compute* gives \
         the single model as many rays per batch as make its training iterations times rays equal the \
         view-centric map's (which trains up to three models an iteration).\n",
        a.drift_translation,
        a.drift_rotation_deg,
        a.eval_every_keyframes.map_or("10 (room) / 20 (building)".to_string(), |e| e.to_string())
    );
    let _ = writeln!(
        s,
        "A cell is the mean ± sample standard deviation across seeds of the per-run means over the \
         evaluation rounds. A difference row is taken seed by seed (the same scene and tracker output \
         for both methods) and marked **beyond spread** only when its mean exceeds the standard \
         deviation of the per-seed differences; with one seed nothing is marked.\n"
    );
    s.push_str(&tables);
    let mut figures = String::new();
    let first_seed = a.seeds.first().copied().unwrap_or(1);
    for seq in &a.sequences {
        // The trajectory is the tracker's, the same for both methods.
        for (method, figs) in [
            ("view-centric", &["psnr.png", "renders.png", "trajectory.png"][..]),
            ("world-centric", &["psnr.png", "renders.png"][..]),
        ] {
            let run = a.out.join(seq.name()).join(format!("seed{first_seed}")).join("drift").join(method);
            for fig in figs {
                let from = run.join(fig);
                if !from.exists() {
                    continue;
                }
                let name = format!("{}_{}_{}", seq.name(), method.replace('-', "_"), fig);
                std::fs::copy(&from, dir.join(&name)).with_context(|| format!("copying {}", from.display()))?;
                let what = match *fig {
                    "psnr.png" => "mean PSNR of each evaluation round over time, loop closures in red",
                    "renders.png" => "the last round's test views: ground truth, render, rendered depth (0-6 m)",
                    _ => "top view: keyframes corrected (blue) and as first published (orange), ground truth (grey), model anchors (red), test views (green)",
                };
                let _ = writeln!(figures, "{} seed {first_seed}, {method}: {what}\n\n![]({name})\n", seq.name());
            }
        }
    }
    if !figures.is_empty() {
        let _ = writeln!(s, "\n## Figures (tracker drift, seed {first_seed})\n\n{figures}");
    }
    std::fs::write(page, s).with_context(|| format!("writing {}", page.display()))?;
    eprintln!("wrote {}", page.display());
    Ok(())
}
