//! The local-frame bookkeeping: a field lives in its anchor's frame and
//! only relative poses matter, so moving the whole world rigidly (anchor
//! and views alike) changes nothing but floating-point rounding.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use glam::{DQuat, DVec3};
use newton_field::{TrainConfig, TrainView, Trainer};
use newton_geom::Pose;
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};

const FRAMES: usize = 8;
const HELD_OUT: usize = 3;
const ITERS: u64 = 150;

fn generator() -> Generator {
    Generator::new(SceneConfig {
        scene: SceneKind::Room,
        width: 48,
        height: 36,
        frames: Some(FRAMES),
        rate_hz: 10.0,
        noise: NoiseConfig::off(),
        ..Default::default()
    })
    .unwrap()
}

fn config() -> TrainConfig {
    let mut c = TrainConfig::small();
    c.pass.sampler.near = 0.3;
    c.pass.sampler.far = 12.0;
    c.pass.sampler.samples = 32;
    c.rays_per_batch = 256;
    c.adam.decay_steps = ITERS;
    c.adam.lr_final = 1e-3;
    c
}

/// Trains with every pose premultiplied by `g`, returns the held-out render.
fn train_and_render(gen: &Generator, g: &Pose) -> (Vec<f32>, Vec<f32>) {
    let cam = gen.camera();
    let views: Vec<TrainView> = (0..FRAMES)
        .filter(|&i| i != HELD_OUT)
        .map(|i| {
            let f = gen.render(i).unwrap();
            TrainView::from_rgb8(cam, g.compose(&f.pose), &f.rgb, &f.depth).unwrap()
        })
        .collect();
    let anchor = g.compose(&gen.pose(0).unwrap());
    let mut trainer = Trainer::new(config(), anchor, views).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    pool.install(|| {
        for _ in 0..ITERS {
            trainer.step().unwrap();
        }
    });
    let held = g.compose(&gen.pose(HELD_OUT).unwrap());
    let r = pool.install(|| trainer.render_view(&cam, &held).unwrap());
    (r.rgb, r.depth)
}

#[test]
fn moving_anchor_and_views_together_changes_only_rounding() {
    let gen = generator();
    let identity = Pose::IDENTITY;
    // 30 degrees about a tilted axis, then 2 m.
    let g = Pose::new(
        DQuat::from_axis_angle(DVec3::new(0.3, 1.0, -0.2).normalize(), 30f64.to_radians()),
        DVec3::new(2.0, -0.5, 1.2).normalize() * 2.0,
    );
    let (rgb_a, depth_a) = train_and_render(&gen, &identity);
    let (rgb_b, depth_b) = train_and_render(&gen, &g);
    let max_rgb = rgb_a.iter().zip(&rgb_b).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    let mean_rgb = rgb_a.iter().zip(&rgb_b).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / rgb_a.len() as f64;
    let max_depth = depth_a.iter().zip(&depth_b).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    let same = rgb_a.iter().zip(&rgb_b).filter(|(a, b)| a.to_bits() == b.to_bits()).count();
    // A control: the same data with the views moved but the anchor not
    // (inconsistent bookkeeping) gives a clearly different image.
    let cam = gen.camera();
    let views: Vec<TrainView> = (0..FRAMES)
        .filter(|&i| i != HELD_OUT)
        .map(|i| {
            let f = gen.render(i).unwrap();
            TrainView::from_rgb8(cam, g.compose(&f.pose), &f.rgb, &f.depth).unwrap()
        })
        .collect();
    let mut wrong = Trainer::new(config(), gen.pose(0).unwrap(), views).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    pool.install(|| {
        for _ in 0..ITERS {
            wrong.step().unwrap();
        }
    });
    let rgb_c = pool.install(|| wrong.render_view(&cam, &gen.pose(HELD_OUT).unwrap()).unwrap()).rgb;
    let mean_wrong = rgb_a.iter().zip(&rgb_c).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / rgb_a.len() as f64;
    eprintln!(
        "anchor A vs G·A after {ITERS} iterations: max |Δrgb| {max_rgb:e}, mean |Δrgb| {mean_rgb:e}, max |Δdepth| {max_depth:e} m, {same}/{} values bit-identical; inconsistent control: mean |Δrgb| {mean_wrong:e}",
        rgb_a.len()
    );
    assert!(max_rgb < 1e-3, "max |Δrgb| {max_rgb}");
    assert!(mean_rgb < 1e-5, "mean |Δrgb| {mean_rgb}");
    assert!(max_depth < 1e-2, "max |Δdepth| {max_depth}");
    assert!(mean_wrong > 100.0 * mean_rgb.max(1e-6), "control {mean_wrong} vs {mean_rgb}");
}
