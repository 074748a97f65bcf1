//! Tracking speed of the built-in RGB-D tracker (frames/s, one thread),
//! at the default resolution (128x96) and at 640x480, on generated room
//! frames (rendered beforehand, so only tracking is timed).
//!
//! `cargo run --release -p newton-tools --bin bench-tracker -- --frames 60`

use anyhow::Result;
use clap::Parser;
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};
use newton_tracker::{RgbdConfig, RgbdTracker};
use std::time::Instant;

#[derive(Parser)]
#[command(about = "Frames/s of the rgbd tracker at 128x96 and 640x480")]
struct Args {
    /// Frames tracked per resolution.
    #[arg(long, default_value_t = 60)]
    frames: usize,
}

fn main() -> Result<()> {
    let args = Args::parse();
    println!("rgbd tracker, {} consecutive frames of the generated room at 10 Hz, one thread:", args.frames);
    for (w, h) in [(128u32, 96u32), (640, 480)] {
        let cfg = SceneConfig {
            scene: SceneKind::Room,
            width: w,
            height: h,
            rate_hz: 10.0,
            supersample: false,
            noise: NoiseConfig::default(),
            ..Default::default()
        };
        let g = Generator::new(cfg)?;
        let cam = g.camera();
        let frames = (0..args.frames.min(g.frame_count())).map(|i| g.render(i)).collect::<Result<Vec<_>, _>>()?;
        let mut tracker = RgbdTracker::new(RgbdConfig::default()); // loop closure on
        let t0 = Instant::now();
        for f in &frames {
            std::hint::black_box(tracker.track_rgbd(&cam, &f.rgb, &f.depth));
        }
        let fps = frames.len() as f64 / t0.elapsed().as_secs_f64();
        println!("  {w}x{h}: {fps:.1} frames/s ({} keyframes); stream rate to beat: 20 frames/s", tracker.keyframes());
    }
    Ok(())
}
