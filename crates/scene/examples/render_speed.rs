//! Render speed of the generator, printed (not a test):
//! `cargo run --release -p newton-scene --example render_speed`

use newton_scene::{Generator, SceneConfig, SceneKind};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for (w, h) in [(160u32, 120u32), (640, 480)] {
        for kind in [SceneKind::Room, SceneKind::Building] {
            let mut line = format!("{kind:?} {w}x{h}:");
            for (supersample, threads) in [(true, 0), (true, 1), (false, 1)] {
                let cfg = SceneConfig { scene: kind, width: w, height: h, supersample, threads, ..Default::default() };
                let g = Generator::new(cfg)?;
                let n = if w == 160 { 40 } else { 4 };
                let t0 = std::time::Instant::now();
                for i in 0..n {
                    std::hint::black_box(g.render(i * 7)?);
                }
                let fps = n as f64 / t0.elapsed().as_secs_f64();
                let threads = if threads == 0 { cores } else { threads };
                line += &format!("  {fps:.1} frames/s ({threads} threads, supersample {supersample})");
            }
            println!("{line}");
        }
    }
    Ok(())
}
