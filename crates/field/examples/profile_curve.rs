//! The `cpu` profile's quality/speed curve: trains one field on frames of
//! the generated room for a fixed time budget with several table sizes and
//! widths (the rest of the `cpu` profile fixed), and prints, per variant,
//! the iterations reached, training samples/s, held-out PSNR and depth L1,
//! and rendering rays/s. The learning rate decays over the iterations the
//! budget allows (estimated from the first iterations).
//!
//! The budget is CPU time (`/proc/self/stat`, where there is one; wall
//! time elsewhere): `--seconds S` with `K` threads is `S · K` CPU-seconds,
//! what `S` wall-clock seconds give on an idle machine, so a shared,
//! busy machine changes how long a run takes but not what it measures.
//! Speeds are given per CPU-second times `K` for the same reason.
//!
//! `cargo run --release -p newton-field --example profile_curve -- [--seconds S]
//! [--rays B] [--samples S] [--threads K] [--frames N] [--size WxH]
//! [--variants T:W[:off],...]` (default variants
//! `13:32,15:16,15:32,15:64,17:32,15:32:off`: log2 table size, MLP width,
//! `off` without the proposal network; the paper's 19 is far slower here).

use std::time::Instant;

use newton_field::{psnr, TrainConfig, TrainView, Trainer};
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};

/// Iterations timed before the decay schedule is set.
const WARMUP: u64 = 5;

/// The process's CPU time (user + system, all threads) in seconds, where
/// `/proc/self/stat` has it (ticks of 1/100 s, Linux's usual `CLK_TCK`).
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are
    // fields 14 and 15 of the whole line.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// A clock of CPU-seconds divided by `threads` (wall seconds where there
/// is no CPU time).
struct Clock {
    threads: f64,
    cpu0: Option<f64>,
    wall0: Instant,
}

impl Clock {
    fn start(threads: usize) -> Clock {
        Clock { threads: threads.max(1) as f64, cpu0: cpu_seconds(), wall0: Instant::now() }
    }

    fn elapsed(&self) -> f64 {
        match (self.cpu0, cpu_seconds()) {
            (Some(a), Some(b)) => (b - a) / self.threads,
            _ => self.wall0.elapsed().as_secs_f64(),
        }
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let get = |k: &str| args.iter().position(|a| a == k).and_then(|i| args.get(i + 1)).cloned();
    let num = |k: &str, d: f64| get(k).and_then(|v| v.parse::<f64>().ok()).unwrap_or(d);
    let seconds = num("--seconds", 60.0);
    let rays = num("--rays", 4096.0) as usize;
    let samples = num("--samples", 48.0) as usize;
    let threads = num("--threads", 0.0) as usize;
    let frames = num("--frames", 20.0) as usize;
    let (width, height) = get("--size")
        .and_then(|s| s.split_once('x').map(|(a, b)| (a.parse().unwrap_or(128), b.parse().unwrap_or(96))))
        .unwrap_or((128u32, 96u32));
    let variants = get("--variants").unwrap_or_else(|| "13:32,15:16,15:32,15:64,17:32,15:32:off".into());

    let gen = Generator::new(SceneConfig {
        scene: SceneKind::Room,
        width,
        height,
        frames: Some(frames),
        rate_hz: 10.0,
        noise: NoiseConfig::off(),
        ..Default::default()
    })?;
    let cam = gen.camera();
    // Every fifth frame is held out.
    let held: Vec<usize> = (0..frames).filter(|i| i % 5 == 2).collect();
    let mut views = Vec::new();
    for i in (0..frames).filter(|i| !held.contains(i)) {
        let f = gen.render(i)?;
        views.push(TrainView::from_rgb8(cam, f.pose, &f.rgb, &f.depth)?);
    }
    let tests: Vec<_> = held.iter().map(|&i| gen.render(i)).collect::<Result<_, _>>()?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    println!(
        "room {width}x{height}, {} training and {} held-out frames; {seconds} s per variant ({}), {rays} rays x {samples} samples, {} threads",
        views.len(),
        tests.len(),
        if cpu_seconds().is_some() { "CPU time / threads" } else { "wall clock" },
        pool.current_num_threads()
    );
    let nthreads = pool.current_num_threads();
    println!(
        "{:>6} {:>5} {:>8} {:>10} {:>6} {:>11} {:>9} {:>9} {:>10} {:>7}",
        "log2T", "width", "proposal", "params", "iters", "samples/s", "PSNR dB", "depth m", "render r/s", "wall s"
    );
    for v in variants.split(',') {
        let parts: Vec<&str> = v.split(':').collect();
        let mut cfg = TrainConfig::cpu();
        cfg.field.grid.log2_table = parts.first().and_then(|p| p.parse().ok()).unwrap_or(15);
        let w = parts.get(1).and_then(|p| p.parse().ok()).unwrap_or(32);
        cfg.field.density_width = w;
        cfg.field.color_width = w;
        if parts.get(2) == Some(&"off") {
            cfg.field.proposal = None;
        }
        cfg.rays_per_batch = rays;
        cfg.pass.sampler.samples = samples;
        cfg.pass.sampler.near = 0.3;
        cfg.pass.sampler.far = 12.0;
        cfg.adam.lr_final = 1e-3;
        let mut trainer = Trainer::new(cfg.clone(), gen.pose(0)?, views.clone())?;
        let t0 = Clock::start(nthreads);
        let wall0 = Instant::now();
        let mut iters = 0u64;
        let mut n_samples = 0usize;
        pool.install(|| -> Result<(), newton_field::FieldError> {
            loop {
                if iters == WARMUP {
                    let per = t0.elapsed() / WARMUP as f64;
                    trainer.backend_mut().optimizer_mut()?.config.decay_steps =
                        ((seconds / per.max(1e-9)) as u64).max(WARMUP + 1);
                }
                n_samples += trainer.step()?.samples;
                iters += 1;
                if t0.elapsed() >= seconds {
                    return Ok(());
                }
            }
        })?;
        let dt = t0.elapsed();
        let wall = wall0.elapsed().as_secs_f64();
        let t1 = Clock::start(nthreads);
        let (mut p, mut d) = (0.0, 0.0);
        for test in &tests {
            let r = pool.install(|| trainer.render_view(&cam, &test.pose))?;
            let truth: Vec<f32> = test.rgb.iter().map(|&v| v as f32 / 255.0).collect();
            p += psnr(&r.rgb, &truth);
            let valid: Vec<f64> = r
                .depth
                .iter()
                .zip(&test.depth)
                .filter(|(_, &z)| z > 0.0)
                .map(|(&a, &b)| (a - b).abs() as f64)
                .collect();
            d += valid.iter().sum::<f64>() / valid.len().max(1) as f64;
        }
        let render = (tests.len() * (width * height) as usize) as f64 / t1.elapsed().max(1e-3);
        let k = tests.len().max(1) as f64;
        println!(
            "{:>6} {:>5} {:>8} {:>10} {:>6} {:>11.3e} {:>9.2} {:>9.3} {:>10.3e} {:>7.0}",
            cfg.field.grid.log2_table,
            w,
            if cfg.field.proposal.is_some() { "on" } else { "off" },
            trainer.field()?.param_count(),
            iters,
            n_samples as f64 / dt,
            p / k,
            d / k,
            render,
            wall
        );
    }
    Ok(())
}
