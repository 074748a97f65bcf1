//! Feature propagation between fields with different anchors: a field
//! started from a trained predecessor renders close to it, and much closer
//! than a fresh field does.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::{config as test_config, room};

use glam::{DQuat, DVec3};
use newton_field::{propagate, psnr, render_view, Field, Trainer};
use newton_geom::Pose;

const FRAMES: usize = 8;
const ITERS: u64 = 300;

#[test]
fn propagated_field_renders_like_its_source() {
    let gen = room(FRAMES);
    let cam = gen.camera();
    let views = common::views(&gen, FRAMES, None);
    let world_from_source = gen.pose(0).unwrap();
    let mut trainer = Trainer::new(test_config(ITERS), world_from_source, views).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    pool.install(|| {
        for _ in 0..ITERS {
            trainer.step().unwrap();
        }
    });
    let source = trainer.field().unwrap();
    // The new anchor: 0.3 m to the side and a little forward, turned 10°.
    let offset = Pose::new(
        DQuat::from_axis_angle(DVec3::new(0.1, 1.0, 0.2).normalize(), 10f64.to_radians()),
        DVec3::new(0.25, 0.05, 0.15),
    );
    assert!((offset.translation.length() - 0.3).abs() < 0.01);
    let world_from_target = world_from_source.compose(&offset);
    let fresh = Field::<f32>::new(trainer.config.field.clone(), 17).unwrap();
    let mut target = fresh.clone();
    pool.install(|| propagate(source, &world_from_source, &mut target, &world_from_target)).unwrap();
    // The source with its hashed levels reset: what the target can at best
    // reproduce (the same function up to resampling the dense levels).
    let mut coarse = source.clone();
    let f = coarse.grid.config.features;
    for level in coarse.grid.levels.iter().filter(|l| !l.dense) {
        let r = level.offset * f..(level.offset + level.rows) * f;
        coarse.table[r.clone()].copy_from_slice(&fresh.table[r]);
    }

    let pass = &trainer.config.pass;
    let frame = gen.render(FRAMES / 2).unwrap();
    let truth: Vec<f32> = frame.rgb.iter().map(|&v| v as f32 / 255.0).collect();
    let render =
        |field: &Field<f32>, anchor: &Pose| pool.install(|| render_view(field, None, anchor, pass, &cam, &frame.pose));
    let src = render(source, &world_from_source);
    let coarse_src = render(&coarse, &world_from_source);
    let prop = render(&target, &world_from_target);
    let new = render(&fresh, &world_from_target);
    let depth_l1 = |r: &newton_field::RenderedView| {
        let v: Vec<f64> =
            r.depth.iter().zip(&frame.depth).filter(|(_, &d)| d > 0.0).map(|(a, b)| (a - b).abs() as f64).collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let (p_prop, p_new) = (psnr(&prop.rgb, &src.rgb), psnr(&new.rgb, &src.rgb));
    let p_coarse = psnr(&prop.rgb, &coarse_src.rgb);
    let mean_acc = |r: &newton_field::RenderedView| r.acc.iter().map(|&a| a as f64).sum::<f64>() / r.acc.len() as f64;
    eprintln!(
        "vs the source's render: propagated {p_prop:.2} dB, fresh {p_new:.2} dB; propagated vs the coarse-only source {p_coarse:.2} dB; \
         vs truth: source {:.2}, coarse-only source {:.2}, propagated {:.2}, fresh {:.2} dB; depth L1 (m): source {:.3}, coarse-only {:.3}, propagated {:.3}, fresh {:.3}; \
         mean opacity: propagated {:.3}, fresh {:.3}",
        psnr(&src.rgb, &truth),
        psnr(&coarse_src.rgb, &truth),
        psnr(&prop.rgb, &truth),
        psnr(&new.rgb, &truth),
        depth_l1(&src),
        depth_l1(&coarse_src),
        depth_l1(&prop),
        depth_l1(&new),
        mean_acc(&prop),
        mean_acc(&new),
    );
    // Measured (x86-64, AVX2+FMA), vs the source's render: propagated
    // 26.7 dB, fresh 17.4 dB; propagated vs the coarse-only source 30.1 dB.
    // Vs truth: source 24.8, coarse-only 23.1, propagated 22.4, fresh
    // 16.5 dB; depth L1: 0.065, 0.387, 0.419, 1.245 m.
    assert!(p_prop > p_new + 5.0, "{p_prop} vs {p_new}");
    assert!(p_coarse > 26.0, "{p_coarse}");
    assert!(psnr(&prop.rgb, &truth) > psnr(&new.rgb, &truth) + 3.0);
    assert!(depth_l1(&prop) < 0.5 * depth_l1(&new));
    // Coarse levels alone give a blurred but recognisable image.
    assert!(psnr(&coarse_src.rgb, &truth) > 20.0 && depth_l1(&coarse_src) < 0.6);
    assert!(prop.rgb.iter().chain(&prop.depth).all(|v| v.is_finite()));
}
