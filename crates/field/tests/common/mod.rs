//! What the field's integration tests share: the generated room, its
//! posed views, and the small test profile.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use newton_field::{TrainConfig, TrainView};
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};

/// The generated room, noise-free, `frames` frames at 64x48 and 10 Hz.
pub fn room(frames: usize) -> Generator {
    Generator::new(SceneConfig {
        scene: SceneKind::Room,
        width: 64,
        height: 48,
        frames: Some(frames),
        rate_hz: 10.0,
        noise: NoiseConfig::off(),
        ..Default::default()
    })
    .unwrap()
}

/// Frames `0..frames` but `held_out`, as posed training views.
pub fn views(gen: &Generator, frames: usize, held_out: Option<usize>) -> Vec<TrainView> {
    let cam = gen.camera();
    (0..frames)
        .filter(|&i| Some(i) != held_out)
        .map(|i| {
            let f = gen.render(i).unwrap();
            TrainView::from_rgb8(cam, f.pose, &f.rgb, &f.depth).unwrap()
        })
        .collect()
}

/// The small test profile: 8 levels x 2 features, 2^14 table, resolution
/// 8..256, widths 32, 512 rays x 48 samples, disparity-spaced from 0.3 m
/// to 12 m, the learning rate decaying over `iters`.
pub fn config(iters: u64) -> TrainConfig {
    let mut c = TrainConfig::small();
    c.pass.sampler.near = 0.3;
    c.pass.sampler.far = 12.0;
    c.pass.sampler.samples = 48;
    c.adam.decay_steps = iters;
    c.adam.lr_final = 1e-3;
    c
}
