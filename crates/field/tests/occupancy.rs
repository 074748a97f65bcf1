//! The occupancy grid on a field trained on the generated room: rendering
//! that skips empty cells looks the same as rendering every sample, with
//! fewer samples evaluated.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::{config as test_config, room};

use newton_field::reference::FIELD_THRESHOLD;
use newton_field::{psnr, render_view, OccupancyGrid, Trainer};

const FRAMES: usize = 10;
const HELD_OUT: usize = 4;
const ITERS: u64 = 1000;

#[test]
fn skipping_empty_cells_keeps_the_image() {
    let gen = room(FRAMES);
    let cam = gen.camera();
    let views = common::views(&gen, FRAMES, Some(HELD_OUT));
    let anchor = gen.pose(0).unwrap();
    let mut trainer = Trainer::new(test_config(ITERS), anchor, views).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    pool.install(|| {
        for _ in 0..ITERS {
            trainer.step().unwrap();
        }
    });
    let test = gen.render(HELD_OUT).unwrap();
    let truth: Vec<f32> = test.rgb.iter().map(|&v| v as f32 / 255.0).collect();
    let pass = &trainer.config.pass.clone();
    let field = &trainer.field().unwrap().clone();
    let full = pool.install(|| render_view(field, None, &anchor, pass, &cam, &test.pose));
    assert_eq!(full.samples_evaluated, full.samples_total);
    let p_full = psnr(&full.rgb, &truth);

    // The grid a renderer builds from a snapshot.
    let grid = pool.install(|| OccupancyGrid::from_field(field, FIELD_THRESHOLD));
    let snap = pool.install(|| render_view(field, Some(&grid), &anchor, pass, &cam, &test.pose));
    let p_snap = psnr(&snap.rgb, &full.rgb);
    let f_snap = snap.samples_evaluated as f64 / snap.samples_total as f64;
    // The grid training marked.
    let trained = trainer.occupancy().clone();
    let own = pool.install(|| trainer.render_view(&cam, &test.pose).unwrap());
    let p_own = psnr(&own.rgb, &full.rgb);
    let ddepth = |r: &newton_field::RenderedView| {
        r.depth.iter().zip(&full.depth).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / r.depth.len() as f64
    };
    let (d_snap, d_own) = (ddepth(&snap), ddepth(&own));
    let f_own = own.samples_evaluated as f64 / own.samples_total as f64;
    eprintln!(
        "held-out view, {ITERS} iterations: unskipped {p_full:.2} dB vs truth; from_field({FIELD_THRESHOLD}): {} cells, {:.1}% of samples, {p_snap:.2} dB and {d_snap:.4} m vs unskipped; \
         trainer's grid: {} cells, {:.1}% of samples, {p_own:.2} dB and {d_own:.4} m vs unskipped ({:.2} dB vs truth)",
        grid.occupied(),
        100.0 * f_snap,
        trained.occupied(),
        100.0 * f_own,
        psnr(&own.rgb, &truth)
    );
    // Measured (x86-64, AVX2+FMA): unskipped 28.2 dB vs truth; from_field
    // 4065 cells, 68% of samples, 69.2 dB and 5.7 mm vs unskipped;
    // trainer's grid 245 cells, 52% of samples, 68.8 dB and 7.4 mm.
    assert!(p_snap > 40.0 && p_own > 40.0, "{p_snap} {p_own}");
    assert!(d_snap < 0.01 && d_own < 0.01, "{d_snap} {d_own}");
    assert!(f_snap < 0.8 && f_own < 0.6, "{f_snap} {f_own}");
    // Serialised and back, the grid skips the same samples.
    let back = OccupancyGrid::from_bytes(&trained.to_bytes()).unwrap();
    let again = pool.install(|| render_view(field, Some(&back), &anchor, pass, &cam, &test.pose));
    assert_eq!(again, own);
}
