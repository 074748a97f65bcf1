//! `newton fit`: trains one local field on the frames of any ingest source
//! and evaluates held-out frames (PSNR, SSIM, L1 depth), writing rendered
//! and ground-truth images side by side. The anchor is the first training
//! frame; poses are the source's ground truth. `--backend wgpu` trains and
//! renders on the GPU (`newton_field_wgpu::WgpuBackend`) instead of the
//! CPU reference.

use anyhow::{bail, Context, Result};
use newton_field::{Backend, TrainConfig, TrainView, Trainer};
use newton_ingest::{Frame, IngestConfig, IngestKind, Reader};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct FitArgs {
    /// KIND:PATH of any ingest kind, e.g. `mcap:recordings/room.mcap`,
    /// `icl-nuim:DIR`, `folder:DIR` (with --intrinsics), `tum:DIR`.
    #[arg(long)]
    source: String,
    /// Held-out frames, comma-separated frame indices (0-based positions in
    /// the source: slambook's `3.png` is index 2).
    #[arg(long)]
    holdout: String,
    /// Field profile: `cpu` (sized for 2 cores), `paper` (nerfstudio
    /// instant-ngp sizes) or `small`.
    #[arg(long, default_value = "cpu")]
    profile: String,
    /// Training iterations (default 300 unless --seconds is given).
    #[arg(long, conflicts_with = "seconds")]
    iters: Option<u64>,
    /// Train for this many seconds of wall time instead.
    #[arg(long)]
    seconds: Option<f64>,
    /// Only the first N frames of the source.
    #[arg(long)]
    max_frames: Option<usize>,
    /// fx,fy,cx,cy for sources without intrinsics (the folder layout).
    #[arg(long, value_delimiter = ',')]
    intrinsics: Option<Vec<f64>>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Folder for NNNN_render.png, NNNN_gt.png, NNNN_depth_render.png, NNNN_depth_gt.png.
    #[arg(long)]
    out: PathBuf,
    /// Print the means as one JSON object, last.
    #[arg(long)]
    json: bool,
    /// Where training and the held-out renders run: `cpu` (the reference)
    /// or `wgpu` (any Vulkan/Metal/DX12 GPU; lavapipe without one).
    #[arg(long, value_enum, default_value_t = FitBackend::Cpu)]
    backend: FitBackend,
    /// Rays per training batch (default: the profile's).
    #[arg(long)]
    rays_per_batch: Option<usize>,
    /// Field samples per ray (default: the profile's).
    #[arg(long)]
    samples: Option<usize>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FitBackend {
    Cpu,
    Wgpu,
}

#[derive(Serialize)]
struct FitSummary {
    psnr: f64,
    ssim: f64,
    l1_depth: Option<f64>,
    lpips: Option<f64>,
    profile: String,
    backend: String,
    /// The adapter the wgpu backend ran on (absent on the CPU).
    device: Option<String>,
    iterations: u64,
    seconds: f64,
    samples_per_s: f64,
    train_frames: usize,
    holdout_frames: Vec<u64>,
}

fn kind_of(name: &str) -> Result<IngestKind> {
    Ok(match name {
        "mcap" => IngestKind::Mcap,
        "folder" => IngestKind::Folder,
        "tum" => IngestKind::Tum,
        "replica" => IngestKind::Replica,
        "scannet" => IngestKind::Scannet,
        "icl-nuim" => IngestKind::IclNuim,
        other => bail!("--source {other}:...: unknown kind (mcap, folder, tum, replica, scannet, icl-nuim)"),
    })
}

fn to_u8(v: &[f32]) -> Vec<u8> {
    v.iter().map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
}

fn save_rgb(path: &Path, w: u32, h: u32, rgb: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, rgb).context("image size")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

fn save_depth(path: &Path, w: u32, h: u32, depth: &[f32]) -> Result<()> {
    let mm: Vec<u16> = depth.iter().map(|&z| (z as f64 * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, mm).context("image size")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

pub fn fit(a: FitArgs) -> Result<i32> {
    let (kind, path) =
        a.source.split_once(':').context("--source must be KIND:PATH, e.g. mcap:recordings/room.mcap")?;
    let mut cfg = IngestConfig::new(kind_of(kind)?, path);
    if let Some(i) = &a.intrinsics {
        let [fx, fy, cx, cy] = i[..] else { bail!("--intrinsics takes fx,fy,cx,cy") };
        cfg.intrinsics = Some([fx, fy, cx, cy]);
    }
    if let Some(n) = a.max_frames {
        cfg.max_frames = n;
    }
    let holdout: Vec<u64> = a
        .holdout
        .split(',')
        .map(|s| s.trim().parse::<u64>())
        .collect::<Result<_, _>>()
        .context("--holdout: comma-separated frame indices")?;
    let reader = Reader::open(&cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
    let frames: Vec<Frame> = reader.collect::<Result<_, _>>().map_err(|e| anyhow::anyhow!("{e}"))?;
    let (test, train): (Vec<&Frame>, Vec<&Frame>) = frames.iter().partition(|f| holdout.contains(&f.index));
    if test.len() != holdout.len() {
        bail!("--holdout {}: the source has frames 0..{} only", a.holdout, frames.len());
    }
    if train.is_empty() {
        bail!("every frame is held out: nothing to train on");
    }
    let pose_of = |f: &Frame| {
        f.gt_pose.with_context(|| format!("frame {} ({}) has no pose: fit needs posed frames", f.index, f.source))
    };
    let mut config = match a.profile.as_str() {
        "cpu" => TrainConfig::cpu(),
        "paper" => TrainConfig::paper(),
        "small" => TrainConfig::small(),
        other => bail!("--profile {other}: choose cpu, paper or small"),
    };
    config.seed = a.seed;
    // Sample between a little before the nearest and well past the farthest depth.
    let mut depths: Vec<f32> = train.iter().flat_map(|f| f.depth.iter().copied().filter(|d| *d > 0.0)).collect();
    depths.sort_by(f32::total_cmp);
    if let (Some(&lo), Some(&hi)) = (depths.get(depths.len() / 100), depths.get(depths.len() * 99 / 100)) {
        config.pass.sampler.near = (0.5 * lo as f64).max(0.05);
        config.pass.sampler.far = (2.0 * hi as f64).max(config.pass.sampler.near * 2.0);
    }
    let iters_target = a.iters.unwrap_or(if a.seconds.is_some() { u64::MAX } else { 300 });
    if a.seconds.is_none() {
        config.adam.decay_steps = iters_target;
        config.adam.lr_final = 1e-3;
    }
    if let Some(b) = a.rays_per_batch {
        config.rays_per_batch = b;
    }
    if let Some(n) = a.samples {
        config.pass.sampler.samples = n;
    }
    let views = train
        .iter()
        .map(|f| Ok(TrainView::from_rgb8(f.camera, pose_of(f)?, &f.rgb, &f.depth)?))
        .collect::<Result<Vec<_>>>()?;
    let anchor = pose_of(train[0])?;
    let run = Run { a: &a, train: &train, test: &test, holdout: &holdout, iters_target, config: &config };
    match a.backend {
        FitBackend::Cpu => run.go(Trainer::new(config.clone(), anchor, views)?, None),
        FitBackend::Wgpu => fit_on_wgpu(&run, &config, anchor, views),
    }
}

#[cfg(feature = "wgpu")]
fn fit_on_wgpu(run: &Run, config: &TrainConfig, anchor: newton_geom::Pose, views: Vec<TrainView>) -> Result<i32> {
    let backend = newton_field_wgpu::WgpuBackend::new().map_err(|e| anyhow::anyhow!("--backend wgpu: {e}"))?;
    let device = backend.gpu().describe();
    eprintln!("wgpu adapter: {device}");
    run.go(Trainer::with_backend(config.clone(), anchor, views, backend)?, Some(device))
}

#[cfg(not(feature = "wgpu"))]
fn fit_on_wgpu(_: &Run, _: &TrainConfig, _: newton_geom::Pose, _: Vec<TrainView>) -> Result<i32> {
    bail!("--backend wgpu: this newton was built without its wgpu feature (cargo build --features wgpu)")
}

/// What the training and evaluation need besides the trainer.
struct Run<'a> {
    a: &'a FitArgs,
    train: &'a [&'a Frame],
    test: &'a [&'a Frame],
    holdout: &'a [u64],
    iters_target: u64,
    config: &'a TrainConfig,
}

impl Run<'_> {
    /// Trains, renders the held-out frames and reports.
    fn go<B: Backend>(&self, mut trainer: Trainer<B>, device: Option<String>) -> Result<i32> {
        let (a, config) = (self.a, self.config);
        let pose_of = |f: &Frame| {
            f.gt_pose.with_context(|| format!("frame {} ({}) has no pose: fit needs posed frames", f.index, f.source))
        };
        let iters_target = self.iters_target;
        eprintln!(
            "fitting one field ({} profile, {} parameters, {:?} backend) on {} frames, holding out {:?}; samples {:.2}..{:.1} m",
            a.profile,
            trainer.field()?.param_count(),
            a.backend,
            self.train.len(),
            self.holdout,
            config.pass.sampler.near,
            config.pass.sampler.far
        );
        let bar = indicatif::ProgressBar::new(if iters_target == u64::MAX { 0 } else { iters_target });
        let t0 = Instant::now();
        let mut samples = 0usize;
        let mut last_loss = f64::NAN;
        while trainer.iteration() < iters_target && a.seconds.is_none_or(|s| t0.elapsed().as_secs_f64() < s) {
            let s = trainer.step()?;
            samples += s.samples;
            last_loss = s.total;
            bar.inc(1);
            if trainer.iteration().is_multiple_of(50) {
                bar.set_message(format!("loss {last_loss:.4}"));
            }
        }
        bar.finish_and_clear();
        let seconds = t0.elapsed().as_secs_f64();
        eprintln!(
            "{} iterations in {seconds:.1} s ({:.2e} samples/s), final loss {last_loss:.4}",
            trainer.iteration(),
            samples as f64 / seconds
        );
        std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
        let (mut p, mut s, mut l, mut nl) = (0.0, 0.0, 0.0, 0usize);
        for f in self.test {
            let r = trainer.render_view(&f.camera, &pose_of(f)?).context("rendering a held-out frame")?;
            let rgb = to_u8(&r.rgb);
            let (w, h) = (f.camera.width, f.camera.height);
            let psnr = newton_metrics::psnr(&f.rgb, &rgb);
            let ssim = newton_metrics::ssim(&f.rgb, &rgb, w as usize, h as usize);
            let l1 = newton_metrics::l1_depth(&f.depth, &r.depth);
            eprintln!(
                "frame {}: PSNR {psnr:.2} dB, SSIM {ssim:.4}, L1 depth {}",
                f.index,
                l1.map_or("absent".into(), |v| format!("{v:.4} m"))
            );
            let stem = a.out.join(format!("{:04}", f.index));
            save_rgb(&stem.with_file_name(format!("{:04}_render.png", f.index)), w, h, rgb)?;
            save_rgb(&stem.with_file_name(format!("{:04}_gt.png", f.index)), w, h, f.rgb.clone())?;
            save_depth(&stem.with_file_name(format!("{:04}_depth_render.png", f.index)), w, h, &r.depth)?;
            save_depth(&stem.with_file_name(format!("{:04}_depth_gt.png", f.index)), w, h, &f.depth)?;
            p += psnr;
            s += ssim;
            if let Some(v) = l1 {
                l += v;
                nl += 1;
            }
        }
        let n = self.test.len() as f64;
        let summary = FitSummary {
            psnr: p / n,
            ssim: s / n,
            l1_depth: (nl > 0).then(|| l / nl as f64),
            lpips: None,
            profile: a.profile.clone(),
            backend: format!("{:?}", a.backend).to_lowercase(),
            device,
            iterations: trainer.iteration(),
            seconds,
            samples_per_s: samples as f64 / seconds,
            train_frames: self.train.len(),
            holdout_frames: self.holdout.to_vec(),
        };
        eprintln!(
            "held-out mean: PSNR {:.2} dB, SSIM {:.4}; LPIPS absent (no AlexNet weights)",
            summary.psnr, summary.ssim
        );
        if a.json {
            println!("{}", serde_json::to_string(&summary)?);
        }
        Ok(0)
    }
}
