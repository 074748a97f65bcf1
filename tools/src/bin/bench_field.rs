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
//!
//! Then a profile of one training iteration of the `cpu` profile by phase
//! (`Trainer::step_timed`, 2 threads): each phase's share of the
//! iteration and, where one applies, the fraction of its own ceiling it
//! reaches: MLP phases against the FMA peak, the encoding against the
//! measured rate of random table-row gathers, the table backward against
//! random row read-modify-writes, Adam against memory bandwidth. The
//! ceilings are measured here: AVX2 and (where the CPU has it) AVX-512
//! FMA peaks, random 8-byte row gathers and scatter-adds over a level's
//! table (256 KB) and over a whole `cpu` table (4 MB), and copy
//! bandwidth over 256 MB. AVX-512-bf16 and AMX-bf16 are reported present
//! or absent; no bf16 kernel exists yet, so their peaks are not measured.

use anyhow::Result;
use clap::Parser;
use newton_field::{reference::Mlp, reference::MlpActs};
use newton_field::{with_threads, Field, Phase, PhaseTimes, TrainConfig, TrainView, Trainer};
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
    /// Only the ceilings and the phase profile (no throughput tables).
    #[arg(long)]
    profile_only: bool,
    /// Rays per work chunk in the phase profile (default: the profile's).
    #[arg(long)]
    chunk_rays: Option<usize>,
    /// Rays per batch in the phase profile (default: the profile's).
    #[arg(long)]
    rays: Option<usize>,
    /// Field samples per ray in the phase profile (default: the profile's).
    #[arg(long)]
    samples: Option<usize>,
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma512_loop(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let a = _mm512_set1_ps(0.999_999);
    let b = _mm512_set1_ps(1e-7);
    let mut acc = [_mm512_set1_ps(1.0); CHAINS];
    for (k, v) in acc.iter_mut().enumerate() {
        *v = _mm512_set1_ps(1.0 + k as f32 * 1e-3);
    }
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm512_setzero_ps();
    for v in acc {
        s = _mm512_add_ps(s, v);
    }
    _mm512_reduce_add_ps(s)
}

/// Peak f32 GFLOP/s of `threads` threads of AVX-512 FMAs, or `None` where
/// the CPU has no AVX-512F.
fn fma512_peak(threads: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        let iters: u64 = 200_000_000 / CHAINS as u64;
        // SAFETY: the CPU has AVX-512F (checked above).
        let run = || black_box(unsafe { fma512_loop(black_box(iters)) });
        run();
        let mut best = 0.0f64;
        for _ in 0..3 {
            let t0 = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    s.spawn(run);
                }
            });
            best =
                best.max((threads as u64 * iters * CHAINS as u64 * 16 * 2) as f64 / t0.elapsed().as_secs_f64() / 1e9);
        }
        return Some(best);
    }
    let _ = threads;
    None
}

/// Whether the CPU has `feature`, as a word for the table.
fn has(feature: &str) -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        let yes = match feature {
            "avx512bf16" => std::is_x86_feature_detected!("avx512bf16"),
            // CPUID leaf 7, EDX bit 22 (std's detection of AMX is unstable).
            "amx-bf16" => std::arch::x86_64::__cpuid_count(7, 0).edx & (1 << 22) != 0,
            "avx512fp16" => std::is_x86_feature_detected!("avx512fp16"),
            _ => false,
        };
        if yes {
            return "present (peak not measured: no kernel uses it yet)";
        }
    }
    let _ = feature;
    "absent on this CPU"
}

/// Random 8-byte rows per second, gathered (`scatter` false: summed) or
/// read-modify-written (`scatter` true), by `threads` threads each over
/// its own table of `bytes`.
fn row_rate(bytes: usize, threads: usize, scatter: bool) -> f64 {
    let rows = bytes / 8;
    let n = 1 << 22;
    let run = |seed: u64| {
        let mut table = vec![[1e-3f32; 2]; rows];
        let mut x = seed | 1;
        let idx: Vec<u32> = (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x % rows as u64) as u32
            })
            .collect();
        let t0 = Instant::now();
        let mut acc = [0f32; 2];
        for &i in &idx {
            let r = &mut table[i as usize];
            if scatter {
                r[0] += 1e-7;
                r[1] += 1e-7;
            } else {
                acc[0] += r[0];
                acc[1] += r[1];
            }
        }
        black_box((&acc, &table));
        t0.elapsed().as_secs_f64()
    };
    let secs = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads).map(|t| s.spawn(move || run(t as u64 + 7))).collect();
        hs.into_iter().map(|h| h.join().unwrap_or(f64::INFINITY)).fold(0.0f64, f64::max)
    });
    (threads * n) as f64 / secs
}

/// Copy bandwidth (bytes read + written per second) over 256 MB with
/// `threads` threads, best of 3.
fn bandwidth(threads: usize) -> f64 {
    let len = (256 << 20) / 4 / 2 / threads;
    let mut best = 0.0f64;
    let mut bufs: Vec<(Vec<f32>, Vec<f32>)> = (0..threads).map(|_| (vec![1.0f32; len], vec![0.0f32; len])).collect();
    for _ in 0..3 {
        let t0 = Instant::now();
        std::thread::scope(|s| {
            for (a, b) in bufs.iter_mut() {
                s.spawn(move || {
                    b.copy_from_slice(a);
                    black_box(&b);
                });
            }
        });
        best = best.max((threads * len * 8) as f64 / t0.elapsed().as_secs_f64());
    }
    best
}

/// Phase times of `iters` iterations of one field (2 threads) and the
/// field samples and touched table rows they processed.
fn phase_profile(
    cfg: &TrainConfig,
    gen: &Generator,
    views: &[TrainView],
    iters: u64,
) -> Result<(PhaseTimes, usize, usize)> {
    let mut trainer = Trainer::new(cfg.clone(), gen.pose(0)?, views.to_vec())?;
    let r: Result<(PhaseTimes, usize, usize)> = with_threads(2, || {
        let mut warm = PhaseTimes::default();
        for _ in 0..2 {
            trainer.step_timed(&mut warm)?;
        }
        let mut times = PhaseTimes::default();
        let mut samples = 0;
        for _ in 0..iters {
            samples += trainer.step_timed(&mut times)?.samples;
        }
        let f = trainer.field()?;
        let rows = f.grid.total_rows + f.proposal.as_ref().map_or(0, |p| p.grid.total_rows);
        Ok((times, samples, rows))
    })?;
    r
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
    let mut trainer = Trainer::new(cfg.clone(), gen.pose(0)?, views.to_vec())?;
    let cam = gen.camera();
    let pose = gen.pose(1)?;
    with_threads(threads, || {
        black_box(trainer.render_view(&cam, &pose)?);
        let t0 = Instant::now();
        let reps = 2;
        for _ in 0..reps {
            black_box(trainer.render_view(&cam, &pose)?);
        }
        Ok((reps * cam.width as usize * cam.height as usize) as f64 / t0.elapsed().as_secs_f64())
    })?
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
    Ok((params, moments, field.snapshot(0, newton_field::SnapshotBase::Initial).len()))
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
    for name in args.profiles.split(',').filter(|_| !args.profile_only) {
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
        throughput.push(format!(
            "| {name} | {t1:.3e} | {t2:.3e} | {:.2} | {r1:.3e} | {r2:.3e} |",
            t2 * (train.mlp + train.encoding) / 1e9
        ));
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

    // Where one iteration of the cpu profile goes, against each phase's ceiling.
    let mut cfg = TrainConfig::cpu();
    if let Some(c) = args.chunk_rays {
        cfg.pass.chunk_rays = c;
    }
    if let Some(r) = args.rays {
        cfg.rays_per_batch = r;
    }
    if let Some(n) = args.samples {
        cfg.pass.sampler.samples = n;
    }
    let p512 = fma512_peak(2);
    let gather_level = row_rate(256 << 10, 2, false);
    let gather_table = row_rate(4 << 20, 2, false);
    let scatter_level = row_rate(256 << 10, 2, true);
    let bw = bandwidth(2);
    println!(
        "ceilings (2 threads): AVX2 FMA {peak2:.1} GFLOP/s; AVX-512 FMA {}; AVX-512-bf16 {}; AMX-bf16 {}",
        p512.map_or("absent on this CPU".to_string(), |p| format!("{p:.1} GFLOP/s")),
        has("avx512bf16"),
        has("amx-bf16")
    );
    println!(
        "random 8-byte rows: gathers {:.2e}/s over 256 KB, {:.2e}/s over 4 MB; read-modify-writes {:.2e}/s over 256 KB; copy bandwidth {:.1} GB/s",
        gather_level,
        gather_table,
        scatter_level,
        bw / 1e9
    );
    let (times, samples, rows) = phase_profile(&cfg, &gen, &views, args.iters)?;
    let total = times.total();
    let macs = (cfg.field.density_layout().macs() + cfg.field.color_layout().macs()) as f64;
    let levels = cfg.field.grid.levels as f64;
    let prop_samples = cfg
        .field
        .proposal
        .as_ref()
        .map_or(0.0, |_| cfg.pass.sampler.proposal_samples as f64 / cfg.pass.sampler.samples as f64);
    let prop_levels = cfg.field.proposal.as_ref().map_or(0.0, |p| p.grid.levels as f64);
    let s = samples as f64;
    println!();
    println!("one training iteration of the cpu profile by phase ({} rays x {} samples, 2 threads, {} iterations): {:.1} ms per iteration, {:.3e} samples/s", cfg.rays_per_batch, cfg.pass.sampler.samples, args.iters, 1e3 * total / args.iters as f64, s / total);
    println!("| phase | ms / iteration | share | achieved | ceiling | of ceiling |");
    println!("|---|---|---|---|---|---|");
    for phase in Phase::ALL {
        let t = times.get(phase);
        let (achieved, ceiling, unit) = match phase {
            Phase::MlpForward => (2.0 * macs * s / t / 1e9, peak2, "GFLOP/s"),
            Phase::MlpBackward => (4.0 * macs * s / t / 1e9, peak2, "GFLOP/s"),
            Phase::EncodingForward => (levels * 8.0 * s / t, gather_level, "rows/s"),
            Phase::TableBackward => ((levels + prop_levels * prop_samples) * 8.0 * s / t, scatter_level, "rows/s"),
            // Parameter, gradient and two moments read, three written: 28 bytes a value.
            Phase::Adam => (rows as f64 * 2.0 * 28.0 * args.iters as f64 / t / 1e9, bw / 1e9, "GB/s (at most)"),
            _ => (f64::NAN, f64::NAN, ""),
        };
        let of = if achieved.is_finite() && ceiling > 0.0 {
            format!("{:.0}%", 100.0 * achieved / ceiling)
        } else {
            "-".into()
        };
        let fmt = |v: f64| if v.is_finite() { format!("{v:.3e} {unit}") } else { "-".into() };
        println!(
            "| {} | {:.2} | {:.1}% | {} | {} | {of} |",
            phase.name(),
            1e3 * t / args.iters as f64,
            100.0 * t / total,
            fmt(achieved),
            fmt(ceiling)
        );
    }
    println!("(Adam's figure counts every table row as touched: an upper bound on its bytes.)");
    println!(
        "paper (instant-NGP, nerfstudio): ~67 MB per model (16 levels x 2^19 rows x 2 f32, every level a full table);"
    );
    println!("here the coarse levels whose (res+1)^3 corners fit in 2^T rows are stored densely with exactly that many rows, hence fewer parameters");
    println!(
        "rays: {} per batch, {} samples per ray; render: 160x120 views",
        TrainConfig::cpu().rays_per_batch,
        TrainConfig::cpu().pass.sampler.samples
    );
    Ok(())
}
