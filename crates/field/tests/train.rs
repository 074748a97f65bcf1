//! Training one field on frames of the generated room: it learns, and the
//! result does not depend on the number of threads.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::{config, room};

use newton_field::{psnr, ProposalConfig, TrainConfig, Trainer};
use newton_scene::Generator;

const FRAMES: usize = 10;
const HELD_OUT: usize = 4;

#[test]
fn learns_the_room_and_renders_a_held_out_view() {
    let gen = room(FRAMES);
    let iters = 600;
    let mut trainer =
        Trainer::new(config(iters), gen.pose(0).unwrap(), common::views(&gen, FRAMES, Some(HELD_OUT))).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let t0 = std::time::Instant::now();
    let mut losses = Vec::new();
    let mut samples = 0;
    pool.install(|| {
        for _ in 0..iters {
            let s = trainer.step().unwrap();
            samples += s.samples;
            losses.push(s.total);
        }
    });
    let secs = t0.elapsed().as_secs_f64();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let first = mean(&losses[..5]);
    let last = mean(&losses[losses.len() - 10..]);
    let test = gen.render(HELD_OUT).unwrap();
    let truth: Vec<f32> = test.rgb.iter().map(|&v| v as f32 / 255.0).collect();
    let r = pool.install(|| trainer.render_view(&gen.camera(), &test.pose).unwrap());
    let p = psnr(&r.rgb, &truth);
    let valid: Vec<(f32, f32)> =
        r.depth.iter().zip(&test.depth).filter(|(_, &d)| d > 0.0).map(|(&a, &b)| (a, b)).collect();
    let depth_l1 = valid.iter().map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / valid.len() as f64;
    let curve: Vec<String> = (0..losses.len()).step_by(50).map(|i| format!("{i}:{:.4}", losses[i])).collect();
    eprintln!(
        "loss curve {} ; first5 {first:.4} last10 {last:.4}; held-out PSNR {p:.2} dB, depth L1 {depth_l1:.3} m; {:.3e} samples/s on 2 threads ({secs:.1}s)",
        curve.join(" "),
        samples as f64 / secs
    );
    // Measured (x86-64, AVX2+FMA): 0.70 -> 0.034, 26.5 dB, 0.033 m.
    assert!(last < 0.1 * first, "loss {first} -> {last}");
    assert!(p > 25.0, "held-out PSNR {p}");
    assert!(depth_l1 < 0.06, "held-out depth L1 {depth_l1}");
}

/// Held-out PSNR and depth L1 after `iters` iterations of `cfg`.
fn fit(gen: &Generator, cfg: TrainConfig, iters: u64) -> (f64, f64, f64) {
    let mut trainer = Trainer::new(cfg, gen.pose(0).unwrap(), common::views(gen, FRAMES, Some(HELD_OUT))).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let t0 = std::time::Instant::now();
    pool.install(|| {
        for _ in 0..iters {
            trainer.step().unwrap();
        }
    });
    let secs = t0.elapsed().as_secs_f64();
    let test = gen.render(HELD_OUT).unwrap();
    let truth: Vec<f32> = test.rgb.iter().map(|&v| v as f32 / 255.0).collect();
    let r = pool.install(|| trainer.render_view(&gen.camera(), &test.pose).unwrap());
    let valid: Vec<f64> =
        r.depth.iter().zip(&test.depth).filter(|(_, &d)| d > 0.0).map(|(&a, &b)| (a - b).abs() as f64).collect();
    (psnr(&r.rgb, &truth), valid.iter().sum::<f64>() / valid.len() as f64, secs)
}

/// Proposal sampling (64 proposal samples drawing the field's 48) against
/// the field's 48 evenly spaced samples, the same iterations, over three
/// seeds. The depth gain is large for every seed (L1 falls by 45 to 65%);
/// the colour gain at this budget is not, per seed (-0.1 to +1.5 dB), so
/// only its mean over the seeds is asserted (measured 0.5 dB; the single
/// seed this test used before gave 2.2 dB with the earlier draws).
#[test]
fn proposal_network_improves_the_fit() {
    let gen = room(FRAMES);
    let iters = 300;
    let mut gains = Vec::new();
    for seed in 0..3 {
        let off = TrainConfig { seed, ..config(iters) };
        let mut on = off.clone();
        on.field.proposal = Some(ProposalConfig::default());
        let (p_off, d_off, t_off) = fit(&gen, off, iters);
        let (p_on, d_on, t_on) = fit(&gen, on, iters);
        eprintln!("seed {seed}, {iters} iterations, held-out view: evenly spaced {p_off:.2} dB, depth L1 {d_off:.3} m ({t_off:.1}s); proposal {p_on:.2} dB, {d_on:.3} m ({t_on:.1}s)");
        assert!(d_on < 0.6 * d_off, "seed {seed}: {d_on} vs {d_off}");
        gains.push(p_on - p_off);
    }
    // Measured (x86-64, AVX2+FMA): gains of 0.1, -0.1 and 1.5 dB; depth
    // L1 0.043-0.057 -> 0.021-0.023 m.
    let mean = gains.iter().sum::<f64>() / gains.len() as f64;
    assert!(mean > 0.3, "mean PSNR gain {mean} dB ({gains:?})");
}

#[test]
fn parameters_do_not_depend_on_the_thread_count() {
    let gen = room(FRAMES);
    let views = common::views(&gen, FRAMES, Some(HELD_OUT));
    let mut cfg = config(100);
    cfg.rays_per_batch = 256;
    cfg.pass.sampler.samples = 32;
    let mut with_proposal = cfg.clone();
    with_proposal.field.proposal = Some(ProposalConfig::default());
    with_proposal.pass.sampler.proposal_samples = 24;
    for (cfg, iters) in [(cfg, 100), (with_proposal, 30)] {
        let run = |threads: usize| {
            let mut trainer = Trainer::new(cfg.clone(), gen.pose(0).unwrap(), views.clone()).unwrap();
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                for _ in 0..iters {
                    trainer.step().unwrap();
                }
            });
            let f = trainer.field().unwrap();
            let mut bits: Vec<u32> =
                f.table.iter().chain(&f.density.params).chain(&f.color.params).map(|v| v.to_bits()).collect();
            if let Some(p) = &f.proposal {
                bits.extend(p.table.iter().chain(&p.mlp.params).map(|v| v.to_bits()));
            }
            bits.extend(trainer.occupancy().to_bytes().into_iter().map(u32::from));
            bits
        };
        let one = run(1);
        let two = run(2);
        assert_eq!(one.len(), two.len());
        let differing = one.iter().zip(&two).filter(|(a, b)| a != b).count();
        assert_eq!(differing, 0, "{differing} of {} parameters differ between 1 and 2 threads", one.len());
        assert_eq!(one, run(3));
    }
}
