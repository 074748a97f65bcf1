//! Field training beside the JAX anchor (`../shared/anchors/ref_field_jax.py`),
//! in one run on one machine, with the ratio.
//!
//! `cargo run --release -p newton-tools --bin bench-anchor [-- --python jax-env/bin/python]`
//!
//! Ours: whole training iterations (sampling, proposal network, encoding,
//! both MLPs, volume rendering, RGB + depth + distortion + proposal losses,
//! backward, lazy Adam, occupancy update) of one field on 160x120 views of
//! the generated room, at the anchor's sizes (`--rays`, `--samples`), for
//! the full profile and for the same profile without the proposal network
//! (the anchor has none, nor depth or distortion losses). The median of
//! `--steps` timed steps after two warm-up steps, like the anchor's.
//!
//! The anchor runs when `--python` can import jax (`python3 -m venv
//! jax-env && jax-env/bin/pip install jax==0.10.2 numpy`); otherwise its
//! column says why it is absent. Sizes differ in two ways, both giving the
//! anchor less work: its finest level is 512 cells (our `cpu` profile's is
//! 1024), and its points are drawn uniformly in the unit cube, where ours
//! lie along real rays.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Parser;
use newton_field::{with_threads, TrainConfig, TrainView, Trainer};
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};

#[derive(Parser)]
#[command(about = "Field training samples/s beside the JAX anchor at the same sizes, with the ratio")]
struct Args {
    /// Profiles to measure (comma-separated: cpu, paper).
    #[arg(long, default_value = "cpu")]
    profiles: String,
    /// Rays per training step.
    #[arg(long, default_value_t = 4096)]
    rays: usize,
    /// Field samples per ray.
    #[arg(long, default_value_t = 48)]
    samples: usize,
    /// Timed steps (the median is reported).
    #[arg(long, default_value_t = 7)]
    steps: usize,
    /// Rays per work chunk (default: the profile's).
    #[arg(long)]
    chunk_rays: Option<usize>,
    /// Threads for our kernel (the anchor uses what XLA takes).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Python interpreter with jax installed.
    #[arg(long, default_value = "python3")]
    python: String,
    /// The anchor program.
    #[arg(long, default_value = "../shared/anchors/ref_field_jax.py")]
    anchor: PathBuf,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median samples/s of our training steps.
fn ours(cfg: &TrainConfig, views: &[TrainView], pose: newton_geom::Pose, steps: usize, threads: usize) -> Result<f64> {
    let mut trainer = Trainer::new(cfg.clone(), pose, views.to_vec())?;
    let rates: Result<Vec<f64>> = with_threads(threads, || {
        for _ in 0..2 {
            trainer.step()?;
        }
        let mut rates = Vec::with_capacity(steps);
        for _ in 0..steps {
            let t0 = Instant::now();
            let stats = trainer.step()?;
            rates.push(stats.samples as f64 / t0.elapsed().as_secs_f64());
        }
        Ok(rates)
    })?;
    Ok(median(rates?))
}

/// The anchor's samples/s, or why there is none.
fn anchor(args: &Args, profile: &str) -> std::result::Result<f64, String> {
    if !args.anchor.exists() {
        return Err(format!("no anchor at {} (--anchor)", args.anchor.display()));
    }
    let out = Command::new(&args.python)
        .arg(&args.anchor)
        .args([
            "--profile",
            profile,
            "--rays",
            &args.rays.to_string(),
            "--samples",
            &args.samples.to_string(),
            "--steps",
            &args.steps.max(3).to_string(),
        ])
        .output()
        .map_err(|e| format!("{} did not start: {e} (--python)", args.python))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no output");
        return Err(format!("anchor failed ({last}); install jax: python3 -m venv jax-env && jax-env/bin/pip install jax==0.10.2 numpy, then --python jax-env/bin/python"));
    }
    // "... median step 1290.3 ms, 1.524e+05 samples/s (fwd+bwd+adam)"
    text.split(',')
        .find_map(|part| {
            part.trim()
                .strip_suffix("(fwd+bwd+adam)")
                .and_then(|p| p.trim().strip_suffix("samples/s"))
                .and_then(|v| v.trim().parse::<f64>().ok())
        })
        .ok_or_else(|| format!("could not read samples/s from the anchor's output: {text:?}"))
}

fn main() -> Result<()> {
    let args = Args::parse();
    let gen = Generator::new(SceneConfig {
        scene: SceneKind::Room,
        width: 160,
        height: 120,
        frames: Some(6),
        rate_hz: 10.0,
        noise: NoiseConfig::off(),
        ..Default::default()
    })?;
    let cam = gen.camera();
    let mut views = Vec::new();
    for i in 0..gen.frame_count() {
        let f = gen.render(i)?;
        views.push(TrainView::from_rgb8(cam, f.pose, &f.rgb, &f.depth)?);
    }
    let pose = gen.pose(0)?;
    println!("| profile | ours, full (samples/s) | ours, no proposal | anchor (JAX) | full / anchor | no proposal / anchor |");
    println!("|---|---|---|---|---|---|");
    for name in args.profiles.split(',').map(str::trim) {
        let mut cfg = match name {
            "cpu" => TrainConfig::cpu(),
            "paper" => TrainConfig::paper(),
            other => bail!("unknown profile {other:?} (cpu, paper)"),
        };
        cfg.rays_per_batch = args.rays;
        cfg.pass.sampler.samples = args.samples;
        if let Some(c) = args.chunk_rays {
            cfg.pass.chunk_rays = c;
        }
        let full = ours(&cfg, &views, pose, args.steps, args.threads).with_context(|| format!("profile {name}"))?;
        cfg.field.proposal = None;
        let plain = ours(&cfg, &views, pose, args.steps, args.threads)
            .with_context(|| format!("profile {name} without proposal"))?;
        match anchor(&args, name) {
            Ok(a) => println!("| {name} | {full:.3e} | {plain:.3e} | {a:.3e} | {:.2}x | {:.2}x |", full / a, plain / a),
            Err(why) => println!("| {name} | {full:.3e} | {plain:.3e} | absent: {why} | - | - |"),
        }
    }
    println!();
    println!(
        "{} rays x {} samples per step, {} threads for ours; median of {} steps each",
        args.rays, args.samples, args.threads, args.steps
    );
    Ok(())
}
