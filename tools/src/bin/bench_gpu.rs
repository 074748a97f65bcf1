//! One-shot GPU benchmark of the wgpu field backend, beside the CPU
//! reference measured in the same run: the adapter, its measured memory
//! bandwidth (a copy kernel) and f32 FMA throughput (independent FMA
//! chains), then for each profile the GPU path supports: training
//! samples/s and render rays/s on the GPU and on the CPU, and the fraction
//! of the measured ceilings the GPU figures reach.
//!
//! `cargo run --release -p newton-tools --bin bench-gpu [-- --seconds 3 --profiles small,cpu,paper]`
//!
//! `NEWTON_WGPU_ADAPTER=<part of a name>` picks the adapter.
//!
//! Profiles: `small` as defined; `cpu` and `paper` are measured without
//! their proposal network (same grid and MLP sizes, the field's 48 samples
//! per ray at the sampler's even bins), on both backends, and labelled
//! `-np`: the figures are the field kernels' own. The GPU path runs the
//! proposal network too (its resampling on the host); it is not timed here.
//!
//! Training is measured three ways: the GPU with parameters kept on the
//! device (`WgpuField::train_step`: host-side sampling, one upload of the
//! samples and one read-back of the losses per step), the GPU through
//! `newton_field::Backend` (`WgpuBackend` in a `Trainer`: also reads the
//! parameters back every step, as the trait asks), and the CPU reference
//! (`Trainer` on `CpuBackend`, the current rayon pool). The host-side
//! sampling alone (one thread) is timed too: it bounds the GPU's training
//! rate until training samples are drawn on the device. Rays come from
//! 160x120 views of the generated room. Rendering: the trained field,
//! 4 views' rays on the GPU (1 on a CPU adapter), 1 view's on the CPU, no
//! occupancy skipping.
//!
//! Ceilings: FLOPs per sample are counted as in `bench-field` (the MLPs'
//! multiply-adds, 2 FLOPs each, 3x for training: forward, input gradient,
//! weight gradient; the encoding's interpolation and scatter); bytes per
//! sample are modelled from what these kernels read and write in global
//! memory (activations, the hash table's 8 corners per level, the sort's
//! keys and values per radix pass), ignoring caches, so the bandwidth
//! fraction is an estimate.

use anyhow::{Context, Result};
use clap::Parser;
use newton_field::{Field, Rays, TrainConfig, TrainView, Trainer};
use newton_field_wgpu::kernels::{count, Count};
use newton_field_wgpu::{kernel_params, sample_rays, Gpu, Kernel, WgpuBackend, WgpuField};
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};
use std::hint::black_box;
use std::time::Instant;

#[derive(Parser)]
#[command(about = "GPU (wgpu) field throughput beside the CPU's, and the GPU's measured bandwidth and FMA ceilings")]
struct Args {
    /// Seconds per measurement (at least 2 timed iterations after 1
    /// warm-up one).
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Profiles (comma-separated: small, cpu, paper; cpu and paper timed
    /// without their proposal network).
    #[arg(long, default_value = "small,cpu,paper")]
    profiles: String,
    /// Skip the CPU figures.
    #[arg(long)]
    no_cpu: bool,
}

const COPY_WGSL: &str = "
struct Params { n: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;
@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, 256u);
    if i < p.n { dst[i] = src[i]; }
}
";

kernel_params! {
    /// `FMA_WGSL`'s parameters.
    struct Fma { n: u32, iters: u32, a: f32, b: f32 }
}

/// 8 independent chains per invocation (latency hiding), `iters` rounds.
const FMA_WGSL: &str = "
struct Params { n: u32, iters: u32, a: f32, b: f32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, 256u);
    if i >= p.n { return; }
    let s = f32(i) * 1e-9;
    var x0 = 1.0 + s; var x1 = 1.1 + s; var x2 = 1.2 + s; var x3 = 1.3 + s;
    var x4 = 1.4 + s; var x5 = 1.5 + s; var x6 = 1.6 + s; var x7 = 1.7 + s;
    for (var k = 0u; k < p.iters; k++) {
        x0 = fma(x0, p.a, p.b); x1 = fma(x1, p.a, p.b); x2 = fma(x2, p.a, p.b); x3 = fma(x3, p.a, p.b);
        x4 = fma(x4, p.a, p.b); x5 = fma(x5, p.a, p.b); x6 = fma(x6, p.a, p.b); x7 = fma(x7, p.a, p.b);
    }
    out[i] = x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7;
}
";

/// Runs `record` `reps` times in one submission and returns seconds per
/// repetition (after one warm-up submission).
fn time_kernel(
    gpu: &Gpu,
    reps: usize,
    record: &dyn Fn(&mut newton_field_wgpu::wgpu::CommandEncoder) -> Result<()>,
) -> Result<f64> {
    let mut enc = gpu.encoder();
    record(&mut enc)?;
    gpu.submit(enc)?;
    gpu.wait()?;
    let t0 = Instant::now();
    let mut enc = gpu.encoder();
    for _ in 0..reps {
        record(&mut enc)?;
    }
    gpu.submit(enc)?;
    gpu.wait()?;
    Ok(t0.elapsed().as_secs_f64() / reps as f64)
}

/// Measured copy bandwidth (GB/s, read + write) and FMA throughput
/// (GFLOP/s).
fn ceilings(gpu: &Gpu) -> Result<(f64, f64)> {
    let limit = gpu.limits.max_storage_buffer_binding_size.min(gpu.limits.max_buffer_size);
    let want: u64 = if gpu.is_cpu() { 64 << 20 } else { 512 << 20 };
    let bytes = want.min(limit / 16 * 16);
    let n = (bytes / 16) as usize;
    let copy = Kernel::new(gpu, "copy", COPY_WGSL, "main", 256)?;
    let src = gpu.zeros("copy src", 4 * n);
    let dst = gpu.zeros("copy dst", 4 * n);
    let p = Count { n: count(n)? };
    let reps = if gpu.is_cpu() { 4 } else { 20 };
    let t = time_kernel(gpu, reps, &|enc| Ok(copy.record(gpu, enc, &p, &[&src, &dst], n as u64)?))?;
    let bw = 2.0 * bytes as f64 / t / 1e9;
    let fma = Kernel::new(gpu, "fma", FMA_WGSL, "main", 256)?;
    let (inv, iters) = if gpu.is_cpu() { (1usize << 15, 4096u32) } else { (1usize << 22, 4096u32) };
    let out = gpu.zeros("fma out", inv);
    let p = Fma { n: count(inv)?, iters, a: 0.999_999, b: 1e-7 };
    let t = time_kernel(gpu, if gpu.is_cpu() { 2 } else { 10 }, &|enc| {
        Ok(fma.record(gpu, enc, &p, &[&out], inv as u64)?)
    })?;
    let flops = 2.0 * 8.0 * iters as f64 * inv as f64 / t / 1e9;
    black_box(gpu.read_f32(&out, 1)?);
    Ok((bw, flops))
}

struct PerSample {
    /// FLOPs per training sample and per rendered sample.
    train_flops: f64,
    render_flops: f64,
    /// Modelled global-memory bytes per training and rendered sample.
    train_bytes: f64,
    render_bytes: f64,
}

fn per_sample(cfg: &TrainConfig) -> PerSample {
    let (dl, cl) = (cfg.field.density_layout(), cfg.field.color_layout());
    let macs = (dl.macs() + cl.macs()) as f64;
    let (l, f) = (cfg.field.grid.levels as f64, cfg.field.grid.features as f64);
    let weights = 22.0;
    let train_flops = 2.0 * macs * 3.0 + l * (2.0 * weights + 2.0 * 8.0 * f * 2.0);
    let render_flops = 2.0 * macs + l * (weights + 8.0 * f * 2.0);
    // Forward: coordinates, 8 corners per level, the encoding written and
    // read, each layer's output written and read, σ and the colour input,
    // the renderer's σ, colour, t, δ and weight.
    let outs = |m: &newton_field::reference::MlpLayout| m.layers.iter().map(|x| x.outputs as f64).sum::<f64>();
    let g = cfg.field.geo_features as f64;
    let cin = g + 16.0;
    let fwd =
        4.0 * (3.0 + 8.0 * l * f + 2.0 * l * f + 2.0 * outs(&dl) + (1.0 + g) + 1.0 + 2.0 * cin + 2.0 * outs(&cl) + 7.0);
    // Backward: about twice the forward's activations, plus per level the
    // sort (key and value read and written per pair per 4-bit pass, pairs
    // generated, runs found, weights and encoding gradient read).
    let rows = 1u64 << cfg.field.grid.log2_table;
    let passes = (64 - (rows.max(2) - 1).leading_zeros()).div_ceil(4) as f64;
    let sort = l * 8.0 * (4.0 * passes * 16.0 + 12.0 + 8.0 + 4.0 * f * 2.0);
    PerSample { train_flops, render_flops, train_bytes: 3.0 * fwd + sort, render_bytes: fwd }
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

/// Iterations of `step` for about `seconds` (1 warm-up, at least 2 timed);
/// returns work units per second, `step` returning its units.
fn rate(seconds: f64, mut step: impl FnMut() -> Result<usize>) -> Result<f64> {
    step()?;
    let t0 = Instant::now();
    let (mut units, mut it) = (0usize, 0);
    while it < 2 || t0.elapsed().as_secs_f64() < seconds {
        units += step()?;
        it += 1;
    }
    Ok(units as f64 / t0.elapsed().as_secs_f64())
}

struct Row {
    name: String,
    samples_per_ray: usize,
    gpu_train: f64,
    gpu_train_backend: f64,
    /// Samples/s of the host-side sampling alone (one thread): a ceiling on
    /// the GPU training figures until sampling moves to the device.
    host_sampling: f64,
    cpu_train: Option<f64>,
    /// The fused ray march (the default).
    gpu_render: f64,
    /// The unfused kernels (encoding, MLPs and compositing apart), side by side.
    gpu_render_unfused: f64,
    cpu_render: Option<f64>,
    per: PerSample,
}

fn profile(name: &str) -> Result<(String, TrainConfig)> {
    let (label, mut cfg) = match name {
        "small" => ("small".to_string(), TrainConfig::small()),
        "cpu" => ("cpu-np".to_string(), TrainConfig::cpu()),
        "paper" => ("paper-np".to_string(), TrainConfig::paper()),
        other => anyhow::bail!("unknown profile {other:?} (small, cpu, paper)"),
    };
    cfg.field.proposal = None;
    Ok((label, cfg))
}

fn bench(args: &Args, gpu: &Gpu, name: &str, gen: &Generator, views: &[TrainView]) -> Result<Row> {
    let (label, cfg) = profile(name)?;
    eprintln!("{label}: measuring ...");
    let secs = args.seconds;
    // The GPU, parameters on the device.
    let trainer = Trainer::new(cfg.clone(), gen.pose(0)?, views.to_vec())?;
    let mut wf = WgpuField::new(gpu.clone(), trainer.field()?, cfg.adam.clone())?;
    let mut it = 0u64;
    let gpu_train = rate(secs, || {
        let rays = trainer.sample_rays(it);
        let samples = sample_rays(&rays, &cfg.pass.sampler, Some((cfg.seed, it)))?;
        it += 1;
        Ok(wf.train_step(&rays, &samples, &cfg.pass.loss, cfg.pass.chunk_rays)?.samples)
    })?;
    let mut it = 0u64;
    let host_sampling = rate(secs.min(1.0), || {
        let rays = trainer.sample_rays(it);
        it += 1;
        Ok(black_box(sample_rays(&rays, &cfg.pass.sampler, Some((cfg.seed, it)))?).t.len())
    })?;
    // The GPU through the Backend trait (parameters read back every step).
    let mut bt = Trainer::with_backend(cfg.clone(), gen.pose(0)?, views.to_vec(), WgpuBackend::with_gpu(gpu.clone()))?;
    let gpu_train_backend = rate(secs, || Ok(bt.step()?.samples))?;
    let cpu_train = if args.no_cpu {
        None
    } else {
        let mut ct = Trainer::new(cfg.clone(), gen.pose(0)?, views.to_vec())?;
        Some(rate(secs, || Ok(ct.step()?.samples))?)
    };
    // Rendering the device-trained field.
    let field: Field<f32> = wf.download()?;
    let cam = gen.camera();
    let anchor_from_camera = gen.pose(0)?.inverse().compose(&gen.pose(1)?);
    let mut one = Rays::default();
    for py in 0..cam.height {
        for px in 0..cam.width {
            let (o, d, _) = newton_field::pixel_ray(&cam, &anchor_from_camera, px as f64, py as f64);
            one.push(o, d, [0.0; 3], 0.0);
        }
    }
    let (mut origins, mut dirs) = (Vec::new(), Vec::new());
    // A real GPU needs a larger batch to fill; a CPU adapter is slow enough with one view.
    for _ in 0..if gpu.is_cpu() { 1 } else { 4 } {
        origins.extend_from_slice(&one.origins);
        dirs.extend_from_slice(&one.dirs);
    }
    let bg = cfg.pass.loss.background.map(|v| v as f32);
    let gpu_render = rate(secs, || Ok(wf.render(&origins, &dirs, &cfg.pass.sampler, bg, None)?.rays.len()))?;
    wf.set_fused_march(false);
    let gpu_render_unfused = rate(secs, || Ok(wf.render(&origins, &dirs, &cfg.pass.sampler, bg, None)?.rays.len()))?;
    wf.set_fused_march(true);
    let cpu_render = if args.no_cpu {
        None
    } else {
        Some(rate(secs, || {
            Ok(black_box(field.render(&one.origins, &one.dirs, &cfg.pass.sampler, bg, cfg.pass.chunk_rays)).len())
        })?)
    };
    Ok(Row {
        name: label,
        samples_per_ray: cfg.pass.sampler.samples,
        gpu_train,
        gpu_train_backend,
        host_sampling,
        cpu_train,
        gpu_render,
        gpu_render_unfused,
        cpu_render,
        per: per_sample(&cfg),
    })
}

fn main() -> Result<()> {
    let args = Args::parse();
    let gpu = Gpu::new().context("opening the wgpu adapter")?;
    let info = &gpu.info;
    println!(
        "adapter: {} ({:?}, {:?}); driver {} {}",
        info.name, info.backend, info.device_type, info.driver, info.driver_info
    );
    let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!("host: {cpus} logical CPUs (the CPU figures use them all; the GPU figures include host-side sampling)");
    let (bw, flops) = ceilings(&gpu)?;
    println!("measured ceilings: copy bandwidth {bw:.1} GB/s (read + write), f32 FMA {flops:.1} GFLOP/s");
    println!();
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
    let mut rows = Vec::new();
    for name in args.profiles.split(',') {
        rows.push(bench(&args, &gpu, name.trim(), &gen, &views)?);
    }
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3e}"));
    let ratio = |a: f64, b: Option<f64>| b.map_or("-".to_string(), |b| format!("{:.2}x", a / b));
    println!("| profile | samples/ray | GPU train samples/s (device-resident) | GPU train samples/s (Backend, host sync) | host sampling alone, samples/s | CPU train samples/s | GPU/CPU train | GPU render rays/s | GPU render rays/s, unfused | CPU render rays/s | GPU/CPU render |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {:.3e} | {:.3e} | {:.3e} | {} | {} | {:.3e} | {:.3e} | {} | {} |",
            r.name,
            r.samples_per_ray,
            r.gpu_train,
            r.gpu_train_backend,
            r.host_sampling,
            opt(r.cpu_train),
            ratio(r.gpu_train, r.cpu_train),
            r.gpu_render,
            r.gpu_render_unfused,
            opt(r.cpu_render),
            ratio(r.gpu_render, r.cpu_render)
        );
    }
    println!();
    println!("| profile | train FLOP/sample | train GFLOP/s | % of FMA ceiling | modelled train B/sample | modelled GB/s | % of bandwidth | render GFLOP/s | % of FMA ceiling | render modelled GB/s | % of bandwidth |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        let p = &r.per;
        let (tf, tb) = (r.gpu_train * p.train_flops / 1e9, r.gpu_train * p.train_bytes / 1e9);
        let rs = r.gpu_render * r.samples_per_ray as f64;
        let (rf, rb) = (rs * p.render_flops / 1e9, rs * p.render_bytes / 1e9);
        println!(
            "| {} | {:.0} | {tf:.2} | {:.2}% | {:.0} | {tb:.2} | {:.2}% | {rf:.2} | {:.2}% | {rb:.2} | {:.2}% |",
            r.name,
            p.train_flops,
            100.0 * tf / flops,
            p.train_bytes,
            100.0 * tb / bw,
            100.0 * rf / flops,
            100.0 * rb / bw
        );
    }
    println!();
    println!("cpu-np / paper-np: the cpu / paper profiles without their proposal network (the field kernels alone); the CPU figures use the same models.");
    Ok(())
}
