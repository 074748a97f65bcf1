//! The paper's on-the-fly experiment: view-centric against world-centric
//! mapping on the same tracker output, through loop closures.
//!
//! For each sequence it runs the pipeline once with the view-centric
//! allocator (ground-truth tracking with simulated drift and loop
//! closure), then `newton replay --from allocator` with the world-centric
//! allocator, so both methods see byte-identical ingest and tracker
//! messages. It prints, per sequence and method, the mean and standard
//! deviation over the evaluation rounds (the time series) of PSNR, SSIM
//! and L1 depth, and the PSNR of the rounds just before and just after
//! each loop closure. The runs stay in `--out` (reports included).
//!
//! `cargo run --release -p newton-tools --bin experiment -- --out runs/experiment`

use anyhow::{bail, Context, Result};
use clap::Parser;
use newton_dataflow::replay::LoadedRecording;
use newton_metrics::series::Series;
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Parser)]
#[command(about = "View-centric vs world-centric mapping on the same tracker output (the paper's on-the-fly table)")]
struct Args {
    /// Where the recordings, runs and reports go.
    #[arg(long, default_value = "runs/experiment")]
    out: PathBuf,
    /// Sequences: room (the embedded recordings/room.mcap) and building
    /// (generated into --out on first use: a 70 m corridor loop).
    #[arg(long, value_delimiter = ',', default_value = "room,building")]
    sequences: Vec<String>,
    /// Simulated tracker drift: translation error std after 1 m (m).
    #[arg(long, default_value_t = 0.02)]
    drift_translation: f64,
    /// Simulated tracker drift: rotation error std after 1 m (degrees).
    #[arg(long, default_value_t = 0.5)]
    drift_rotation_deg: f64,
    /// Evaluation rounds every this many keyframes (and at each closure).
    #[arg(long, default_value_t = 10)]
    eval_every_keyframes: u64,
    /// Extra `--set KEY=VALUE` for both runs (e.g. stages.trainer.profile=small).
    #[arg(long = "set")]
    sets: Vec<String>,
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
    let status = cmd.status().with_context(|| format!("starting {cmd:?}"))?;
    if !status.success() {
        bail!("{cmd:?} failed with {status}");
    }
    Ok(())
}

/// The recording of a sequence (generating the building loop if needed)
/// and the tracker settings its loop needs.
fn sequence_input(newton: &Path, name: &str, out: &Path) -> Result<(PathBuf, Vec<String>)> {
    match name {
        "room" => Ok((PathBuf::from("recordings/room.mcap"), vec![])),
        "building" => {
            let path = out.join("building.mcap");
            if !path.exists() {
                std::fs::create_dir_all(out)?;
                run(Command::new(newton)
                    .args([
                        "generate", "--scene", "building", "--seed", "2", "--width", "128", "--height", "96", "--rate",
                        "10", "--out",
                    ])
                    .arg(&path))?;
            }
            // 70 m of corridor: a keyframe every 0.3 m keeps ~240 of them,
            // and a new model every 5 m spreads the paper's 12 over the loop
            // (its d_th = 0.3 is in units of the scene's bounding box; the
            // room's 0.5 m default would spend the cap on the first 12 m).
            Ok((path, vec!["stages.tracker.keyframe_translation=0.3".into(), "stages.allocator.d_th=5.0".into()]))
        }
        other => bail!("unknown sequence `{other}` (room, building)"),
    }
}

struct Method {
    name: &'static str,
    series: Series,
    models: u64,
}

fn load(dir: &Path, name: &'static str) -> Result<Method> {
    let rec = LoadedRecording::load(&dir.join("run.mcap"))?;
    let series = Series::from_recording(&rec)?;
    let models = rec.topics.get(&newton_msgs::topics::ALLOCATOR_MODELS).map_or(0, |m| m.len() as u64);
    Ok(Method { name, series, models })
}

fn fmt(v: Option<(f64, f64)>, digits: usize) -> String {
    v.map_or("absent".into(), |(m, s)| format!("{m:.digits$} ± {s:.digits$}"))
}

fn main() -> Result<()> {
    let a = Args::parse();
    let newton = newton_binary()?;
    let mut table = Vec::new();
    for seq in &a.sequences {
        let (input, tracker) = sequence_input(&newton, seq, &a.out)?;
        let view_dir = a.out.join(seq).join("view-centric");
        let world_dir = a.out.join(seq).join("world-centric");
        let mut sets: Vec<String> = vec![
            format!("stages.ingest.path={}", input.display()),
            "stages.tracker.kind=groundtruth".into(),
            format!("stages.tracker.drift_translation={}", a.drift_translation),
            format!("stages.tracker.drift_rotation_deg={}", a.drift_rotation_deg),
            "stages.tracker.loop_closure=true".into(),
            "stages.allocator.kind=view-centric".into(),
            format!("stages.trainer.snapshot_every_keyframes={}", a.eval_every_keyframes),
            format!("run.name={seq}"),
        ];
        sets.extend(tracker);
        sets.extend(a.sets.iter().cloned());
        let mut cmd = Command::new(&newton);
        cmd.arg("run").arg("--out").arg(&view_dir);
        for s in &sets {
            cmd.args(["--set", s]);
        }
        run(&mut cmd)?;
        run(Command::new(&newton)
            .arg("replay")
            .arg(view_dir.join("run.mcap"))
            .args(["--from", "allocator", "--set", "stages.allocator.kind=world-centric", "--out"])
            .arg(&world_dir))?;
        table.push((seq.clone(), [load(&view_dir, "view-centric")?, load(&world_dir, "world-centric")?]));
    }

    println!(
        "\nOn-the-fly mapping: mean ± std over the evaluation rounds (every {} keyframes and at each loop closure)",
        a.eval_every_keyframes
    );
    println!(
        "{:<10} {:<14} {:>6} {:>7} {:>16} {:>18} {:>18}",
        "sequence", "method", "models", "rounds", "PSNR (dB)", "SSIM", "L1 depth (m)"
    );
    for (seq, methods) in &table {
        for m in methods {
            println!(
                "{:<10} {:<14} {:>6} {:>7} {:>16} {:>18} {:>18}",
                seq,
                m.name,
                m.models,
                m.series.rounds.len(),
                fmt(m.series.stat(|r| Some(r.psnr)), 2),
                fmt(m.series.stat(|r| Some(r.ssim)), 4),
                fmt(m.series.stat(|r| r.l1_depth), 4)
            );
        }
    }
    println!("\nPSNR (dB) of the rounds just before and just after each loop closure");
    for (seq, methods) in &table {
        let closures = &methods[0].series.loop_closures;
        if closures.is_empty() {
            println!("{seq}: no loop closure");
        }
        for &t in closures {
            let cells: Vec<String> = methods
                .iter()
                .map(|m| match m.series.around(t) {
                    (Some(b), Some(a)) => {
                        format!("{}: {:.2} -> {:.2} ({:+.2})", m.name, b.psnr, a.psnr, a.psnr - b.psnr)
                    }
                    _ => format!("{}: no round on both sides", m.name),
                })
                .collect();
            println!("{seq} at {:.1} s: {}", t as f64 * 1e-9, cells.join("; "));
        }
    }
    println!("\nreports: {}", a.out.join("*/*/report.html").display());
    Ok(())
}
