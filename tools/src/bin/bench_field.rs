//! Neural-field throughput on the CPU, for the `cpu` and `paper` profiles:
//! training samples/s (forward + backward + Adam) with 1 and 2 threads,
//! rendering rays/s, FLOPs per sample counted analytically, the machine's
//! f32 FMA peak measured by a micro-benchmark, the fraction of peak the
//! MLP part reaches, and memory per model.
//!
//! `cargo run --release -p newton-tools --bin bench-field [-- --iters 5]`
//!
//! FLOPs per sample (2 per multiply-add): the MLPs' forward is
//! `2 · (M_density + M_colour)` with `M` the multiply-adds of the layers'
//! weights; their backward computes both the weight gradient and the
//! input gradient (both networks need `∂L/∂x`: the colour net's feeds the
//! geometry feature, the density net's feeds the hash table), `2×` the
//! forward. The encoding per level: trilinear weights of 8 corners (3
//! subtractions and 2 multiplies each: ~22 FLOPs counting the fractions),
//! done in forward and backward, plus `8 · F` multiply-adds of
//! interpolation forward and `8 · F` of scatter backward. Sampling,
//! spherical mapping, SH, activations and rendering are not counted.
//! Training figures are measured on 160x120 frames of the generated room;
//! the MLP-only figure runs the two networks' forward and backward on
//! 768-sample chunks (16 rays x 48 samples, the training chunk) and is
//! compared with the peak of the same number of cores.

use anyhow::Result;
use clap::Parser;
use newton_field::mlp::{Mlp, MlpActs};
use newton_field::{with_threads, Field, TrainConfig, TrainView, Trainer};
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};
use std::hint::black_box;
use std::time::Instant;

#[derive(Parser)]
#[command(about = "Neural-field training/rendering throughput, FLOPs and fraction of the FMA peak")]
struct Args {
    /// Timed training iterations per measurement (after 2 warm-up ones).
    #[arg(long, default_value_t = 5)]
    iters: u64,
    /// Only these profiles (comma-separated: cpu, paper).
    #[arg(long, default_value = "cpu,paper")]
    profiles: String,
}

/// Independent accumulator chains: enough to cover FMA latency (4-5
/// cycles) times two FMA ports.
const CHAINS: usize = 12;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_loop(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let a = _mm256_set1_ps(0.999_999);
    let b = _mm256_set1_ps(1e-7);
    let mut acc = [_mm256_set1_ps(1.0); CHAINS];
    for (k, v) in acc.iter_mut().enumerate() {
        *v = _mm256_set1_ps(1.0 + k as f32 * 1e-3);
    }
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm256_setzero_ps();
    for v in acc {
        s = _mm256_add_ps(s, v);
    }
    let mut out = [0f32; 8];
    _mm256_storeu_ps(out.as_mut_ptr(), s);
    out.iter().sum()
}

/// Peak f32 GFLOP/s of `threads` threads running the FMA loop (0 when the
/// CPU has no AVX2+FMA).
fn fma_peak(threads: usize) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        let iters: u64 = 200_000_000 / CHAINS as u64;
        let run = || {
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            black_box(unsafe { fma_loop(black_box(iters)) })
        };
        run(); // warm up (clock ramp)
        let mut best = 0.0f64;
        for _ in 0..3 {
            let t0 = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    s.spawn(run);
                }
            });
            let secs = t0.elapsed().as_secs_f64();
            let flops = (threads as u64 * iters * CHAINS as u64 * 8 * 2) as f64;
            best = best.max(flops / secs / 1e9);
        }
        return best;
    }
    let _ = threads;
    0.0
}

struct Flops {
    mlp: f64,
    encoding: f64,
}

fn flops_per_sample(cfg: &TrainConfig) -> (Flops, Flops) {
    let macs = (cfg.field.density_layout().macs() + cfg.field.color_layout().macs()) as f64;
    let (l, f) = (cfg.field.grid.levels as f64, cfg.field.grid.features as f64);
    let weights = 22.0;
    let train = Flops { mlp: 2.0 * macs * 3.0, encoding: l * (2.0 * weights + 2.0 * 8.0 * f * 2.0) };
    let render = Flops { mlp: 2.0 * macs, encoding: l * (weights + 8.0 * f * 2.0) };
    (train, render)
}

fn views(gen: &Generator) -> Result<Vec<TrainView>> {
    let cam = gen.camera();
    let mut out = Vec::new();
    for i in 0..gen.frame_count() {
        let f = gen.render(i)?;
        out.push(TrainView::from_rgb8(cam, f.pose, &f.rgb, &f.depth)?);
    }
    Ok(out)
}

/// Samples/s of training with `threads` threads.
fn train_rate(cfg: &TrainConfig, gen: &Generator, views: &[TrainView], threads: usize, iters: u64) -> Result<f64> {
    let mut trainer = Trainer::new(cfg.clone(), gen.pose(0)?, views.to_vec())?;
    let r: Result<f64> = with_threads(threads, || {
        for _ in 0..2 {
            trainer.step()?;
        }
        let t0 = Instant::now();
        let mut samples = 0;
        for _ in 0..iters {
            samples += trainer.step()?.samples;
        }
        Ok(samples as f64 / t0.elapsed().as_secs_f64())
    })?;
    r
}

/// Rays/s of rendering a whole view with `threads` threads.
fn render_rate(cfg: &TrainConfig, gen: &Generator, views: &[TrainView], threads: usize) -> Result<f64> {
    let trainer = Trainer::new(cfg.clone(), gen.pose(0)?, views.to_vec())?;
    let cam = gen.camera();
    let pose = gen.pose(1)?;
    with_threads(threads, || {
        black_box(trainer.render_view(&cam, &pose));
        let t0 = Instant::now();
        let reps = 2;
        for _ in 0..reps {
            black_box(trainer.render_view(&cam, &pose));
        }
        (reps * cam.width as usize * cam.height as usize) as f64 / t0.elapsed().as_secs_f64()
    })
    .map_err(Into::into)
}

/// Samples/s of the two MLPs alone (forward, backward with input
/// gradients), chunks of `chunk` samples, `threads` threads each on its own
/// chunks.
fn mlp_rate(cfg: &TrainConfig, threads: usize) -> f64 {
    let chunk = 768;
    let dl = cfg.field.density_layout();
    let cl = cfg.field.color_layout();
    let density: Mlp<f32> = Mlp::init(dl.clone(), 1, 1);
    let color: Mlp<f32> = Mlp::init(cl.clone(), 1, 2);
    let reps = 200usize;
    let work = || {
        let x: Vec<f32> = (0..chunk * dl.inputs()).map(|i| ((i * 7919 % 1000) as f32 - 500.0) * 1e-3).collect();
        let xc: Vec<f32> = (0..chunk * cl.inputs()).map(|i| ((i * 104_729 % 1000) as f32 - 500.0) * 1e-3).collect();
        let d_out_d = vec![1e-3f32; chunk * dl.outputs()];
        let d_out_c = vec![1e-3f32; chunk * cl.outputs()];
        let mut dx = vec![0f32; chunk * dl.inputs()];
        let mut dxc = vec![0f32; chunk * cl.inputs()];
        let mut gd = vec![0f32; density.params.len()];
        let mut gc = vec![0f32; color.params.len()];
        let (mut ad, mut ac) = (MlpActs::default(), MlpActs::default());
        for _ in 0..reps {
            density.forward(&x, chunk, &mut ad);
            color.forward(&xc, chunk, &mut ac);
            color.backward(&xc, chunk, &mut ac, &d_out_c, Some(&mut dxc), &mut gc);
            density.backward(&x, chunk, &mut ad, &d_out_d, Some(&mut dx), &mut gd);
        }
        black_box((&gd, &gc, &dx, &dxc));
    };
    work();
    let t0 = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(work);
        }
    });
    (threads * reps * chunk) as f64 / t0.elapsed().as_secs_f64()
}

/// Bytes of the parameters, of Adam's two moments plus its per-row step
/// counts, and of a snapshot.
fn memory(cfg: &TrainConfig) -> Result<(usize, usize, usize)> {
    let field: Field<f32> = Field::new(cfg.field.clone(), 0)?;
    let params = 4 * field.param_count();
    let moments = 2 * params + 4 * field.grid.total_rows;
    Ok((params, moments, field.to_bytes().len()))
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
    let views = views(&gen)?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let peak1 = fma_peak(1);
    let peak2 = fma_peak(2);
    println!("machine: {cores} logical CPUs; f32 FMA peak (AVX2, {CHAINS} chains x 8 lanes): 1 thread {peak1:.1} GFLOP/s, 2 threads {peak2:.1} GFLOP/s");
    println!();
    let mut throughput = vec![
        "| profile | train samples/s, 1 thread | train samples/s, 2 threads | train GFLOP/s (2 thr) | render rays/s, 1 thread | render rays/s, 2 threads |".to_string(),
        "|---|---|---|---|---|---|".to_string(),
    ];
    let mut flops = vec![
        "| profile | MLP FLOP/sample train (render) | encoding FLOP/sample train (render) | MLP-only samples/s 1 / 2 thr | MLP-only % of peak 1 / 2 thr | MLP part within training, % of peak 1 / 2 thr |".to_string(),
        "|---|---|---|---|---|---|".to_string(),
    ];
    let mut mem = vec![
        "| profile | parameters | params MB | params + Adam moments MB | snapshot bytes |".to_string(),
        "|---|---|---|---|---|".to_string(),
    ];
    for name in args.profiles.split(',') {
        let cfg = match name.trim() {
            "cpu" => TrainConfig::cpu(),
            "paper" => TrainConfig::paper(),
            other => anyhow::bail!("unknown profile {other:?} (cpu, paper)"),
        };
        let (train, render) = flops_per_sample(&cfg);
        let t1 = train_rate(&cfg, &gen, &views, 1, args.iters)?;
        let t2 = train_rate(&cfg, &gen, &views, 2, args.iters)?;
        let r1 = render_rate(&cfg, &gen, &views, 1)?;
        let r2 = render_rate(&cfg, &gen, &views, 2)?;
        let m1 = mlp_rate(&cfg, 1);
        let m2 = mlp_rate(&cfg, 2);
        let frac = |rate: f64, peak: f64| if peak > 0.0 { 100.0 * rate * train.mlp / 1e9 / peak } else { f64::NAN };
        let (params, moments, snap) = memory(&cfg)?;
        let mb = |b: usize| b as f64 / 1e6;
        throughput.push(format!("| {name} | {t1:.3e} | {t2:.3e} | {:.2} | {r1:.3e} | {r2:.3e} |", t2 * (train.mlp + train.encoding) / 1e9));
        flops.push(format!(
            "| {name} | {:.0} ({:.0}) | {:.0} ({:.0}) | {m1:.3e} / {m2:.3e} | {:.1}% / {:.1}% | {:.1}% / {:.1}% |",
            train.mlp,
            render.mlp,
            train.encoding,
            render.encoding,
            frac(m1, peak1),
            frac(m2, peak2),
            frac(t1, peak1),
            frac(t2, peak2)
        ));
        mem.push(format!("| {name} | {} | {:.2} | {:.2} | {snap} |", params / 4, mb(params), mb(params + moments)));
    }
    for t in [throughput, flops, mem] {
        println!("{}", t.join("\n"));
        println!();
    }
    println!("paper (instant-NGP, nerfstudio): ~67 MB per model (16 levels x 2^19 rows x 2 f32, every level a full table);");
    println!("here the coarse levels whose (res+1)^3 corners fit in 2^T rows are stored densely with exactly that many rows, hence fewer parameters");
    println!("rays: {} per batch, {} samples per ray; render: 160x120 views", TrainConfig::cpu().rays_per_batch, TrainConfig::cpu().pass.sampler.samples);
    Ok(())
}
