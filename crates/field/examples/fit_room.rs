//! Fits one field to a few frames of the generated room and reports the
//! loss curve, held-out PSNR and training speed.
//!
//! `cargo run --release -p newton-field --example fit_room -- [--iters N]
//! [--rays B] [--samples S] [--near M] [--far M] [--levels L] [--log2 T]
//! [--top R] [--width W] [--threads K] [--frames N] [--size WxH] [--profile small|cpu|paper]
//! [--proposal on|off] [--proposal-samples M]`

use std::time::Instant;

use newton_field::{psnr, TrainConfig, TrainView, Trainer};
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let get = |k: &str| args.iter().position(|a| a == k).and_then(|i| args.get(i + 1)).cloned();
    let num = |k: &str, d: f64| get(k).and_then(|v| v.parse::<f64>().ok()).unwrap_or(d);
    let mut cfg = match get("--profile").as_deref() {
        Some("cpu") => TrainConfig::cpu(),
        Some("paper") => TrainConfig::paper(),
        _ => TrainConfig::small(),
    };
    let iters = num("--iters", 300.0) as u64;
    cfg.rays_per_batch = num("--rays", cfg.rays_per_batch as f64) as usize;
    cfg.pass.sampler.samples = num("--samples", 48.0) as usize;
    cfg.pass.sampler.near = num("--near", 0.3);
    cfg.pass.sampler.far = num("--far", 12.0);
    cfg.field.grid.levels = num("--levels", cfg.field.grid.levels as f64) as usize;
    cfg.field.grid.log2_table = num("--log2", cfg.field.grid.log2_table as f64) as u32;
    cfg.field.grid.top_resolution = num("--top", cfg.field.grid.top_resolution as f64) as u32;
    let w = num("--width", cfg.field.density_width as f64) as usize;
    cfg.field.density_width = w;
    cfg.field.color_width = w;
    match get("--proposal").as_deref() {
        Some("on") if cfg.field.proposal.is_none() => {
            cfg.field.proposal = Some(newton_field::ProposalConfig::default())
        }
        Some("off") => cfg.field.proposal = None,
        _ => {}
    }
    cfg.pass.sampler.proposal_samples = num("--proposal-samples", cfg.pass.sampler.proposal_samples as f64) as usize;
    cfg.adam.decay_steps = num("--decay", iters as f64) as u64;
    cfg.adam.lr_final = num("--lr-final", 1e-3);
    let threads = num("--threads", 0.0) as usize;
    let frames = num("--frames", 10.0) as usize;
    let (width, height) = get("--size")
        .and_then(|s| s.split_once('x').map(|(a, b)| (a.parse().unwrap_or(64), b.parse().unwrap_or(48))))
        .unwrap_or((64u32, 48u32));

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
    let held_out = frames / 2 - 1;
    let mut views = Vec::new();
    for i in (0..frames).filter(|&i| i != held_out) {
        let f = gen.render(i)?;
        views.push(TrainView::from_rgb8(cam, f.pose, &f.rgb, &f.depth)?);
    }
    let test = gen.render(held_out)?;
    let test_rgb: Vec<f32> = test.rgb.iter().map(|&v| v as f32 / 255.0).collect();
    let anchor = gen.pose(0)?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let mut trainer = Trainer::new(cfg.clone(), anchor, views)?;
    println!(
        "profile: L={} F={} T={} res {}..{} width {} rays {} samples {} proposal {} ({} params, {} threads)",
        cfg.field.grid.levels,
        cfg.field.grid.features,
        cfg.field.grid.log2_table,
        cfg.field.grid.base_resolution,
        cfg.field.grid.top_resolution,
        w,
        cfg.rays_per_batch,
        cfg.pass.sampler.samples,
        if cfg.field.proposal.is_some() {
            format!("{} samples", cfg.pass.sampler.proposal_samples)
        } else {
            "off".into()
        },
        trainer.field()?.param_count(),
        pool.current_num_threads()
    );
    let t0 = Instant::now();
    let mut samples = 0usize;
    pool.install(|| -> Result<(), newton_field::FieldError> {
        for it in 0..iters {
            let s = trainer.step()?;
            samples += s.samples;
            if it % (iters / 10).max(1) == 0 || it + 1 == iters {
                println!(
                    "iter {it:5} loss {:.5} rgb {:.5} depth {:.4} dist {:.4} prop {:.5} {:.1}s",
                    s.total,
                    s.rgb_mse,
                    s.depth_l1,
                    s.distortion,
                    s.proposal,
                    t0.elapsed().as_secs_f64()
                );
            }
        }
        Ok(())
    })?;
    let dt = t0.elapsed().as_secs_f64();
    println!("train: {iters} iters in {dt:.2}s, {:.3e} samples/s", samples as f64 / dt);
    let t1 = Instant::now();
    let r = pool.install(|| trainer.render_view(&cam, &test.pose))?;
    let dr = t1.elapsed().as_secs_f64();
    let depth_err: f64 = r
        .depth
        .iter()
        .zip(&test.depth)
        .filter(|(_, &d)| d > 0.0)
        .map(|(a, &b)| (*a as f64 - b as f64).abs())
        .sum::<f64>()
        / test.depth.iter().filter(|&&d| d > 0.0).count().max(1) as f64;
    println!(
        "held-out frame {held_out}: PSNR {:.2} dB, depth L1 {:.3} m; render {:.3e} rays/s",
        psnr(&r.rgb, &test_rgb),
        depth_err,
        (width * height) as f64 / dr
    );
    Ok(())
}
