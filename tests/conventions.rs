//! Pose and camera conventions, on real and on generated data: warping
//! frame k into frame k+1 with depth and poses must line up the colours,
//! and real frames back-projected with their poses must agree in 3-D.
//! Each check is compared against the same warp with a wrong convention
//! (inverted poses), so it cannot pass by accident.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use glam::DVec3;
use newton_geom::{Camera, Pose};
use newton_ingest::{Frame, IngestConfig, IngestKind, Reader};
use std::collections::HashMap;
use std::path::Path;

fn read(kind: IngestKind, path: &Path, intrinsics: Option<[f64; 4]>) -> Vec<Frame> {
    let mut cfg = IngestConfig::new(kind, path);
    cfg.intrinsics = intrinsics;
    Reader::open(&cfg).unwrap().map(|f| f.unwrap()).collect()
}

fn grey(rgb: &[u8], i: usize) -> f64 {
    (rgb[3 * i] as f64 + rgb[3 * i + 1] as f64 + rgb[3 * i + 2] as f64) / 3.0
}

/// Mean absolute grey difference (0..255) over the pixels of `a` that
/// reproject into `b` with agreeing depth, and the fraction that did.
fn warp_error(a: &Frame, pa: &Pose, b: &Frame, pb: &Pose) -> (f64, f64) {
    let cam: &Camera = &a.camera;
    let b_from_a = pb.inverse().compose(pa);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (mut sum, mut n, mut valid) = (0.0, 0usize, 0usize);
    for v in (0..h).step_by(2) {
        for u in (0..w).step_by(2) {
            let z = a.depth[v * w + u] as f64;
            if z <= 0.0 {
                continue;
            }
            valid += 1;
            let p = b_from_a.transform_point(cam.backproject(u as f64, v as f64, z));
            let Some((ub, vb, zb)) = b.camera.project(p) else { continue };
            let (ui, vi) = (ub.round() as i64, vb.round() as i64);
            if ui < 0 || vi < 0 || ui >= w as i64 || vi >= h as i64 {
                continue;
            }
            let j = vi as usize * w + ui as usize;
            let d = b.depth[j] as f64;
            if d <= 0.0 || (d - zb).abs() > 0.1 * zb {
                continue;
            }
            sum += (grey(&a.rgb, v * w + u) - grey(&b.rgb, j)).abs();
            n += 1;
        }
    }
    (if n > 0 { sum / n as f64 } else { f64::INFINITY }, n as f64 / valid.max(1) as f64)
}

#[test]
fn real_slambook_frames_warp_into_each_other() {
    let frames = read(IngestKind::Folder, &shared_data().join("slambook-joinmap"), Some([518.0, 519.0, 325.5, 253.5]));
    assert_eq!(frames.len(), 5);
    for k in 0..4 {
        let (a, b) = (&frames[k], &frames[k + 1]);
        let (pa, pb) = (a.gt_pose.unwrap(), b.gt_pose.unwrap());
        let (err, frac) = warp_error(a, &pa, b, &pb);
        let (bad_err, bad_frac) = warp_error(a, &pa.inverse(), b, &pb.inverse());
        eprintln!(
            "slambook {k}->{}: {err:.1} grey levels on {:.0}% of pixels (inverted poses: {bad_err:.1} on {:.0}%)",
            k + 1,
            frac * 100.0,
            bad_frac * 100.0
        );
        // Real frames: auto-exposure and sensor noise leave some error.
        assert!(frac > 0.25, "only {frac} of pixels reproject consistently");
        assert!(err < 15.0, "photometric error {err} after warping");
        assert!(bad_frac < frac / 2.0 || bad_err > 2.0 * err, "the wrong convention fits as well");
    }
}

/// Distances from sampled world points of `a` (where `b` sees the same
/// surface) to the nearest world point of `b` (all of b's pixels), capped
/// at 10 cm. `pose` maps each frame to its world pose.
fn nearest_distances(a: &Frame, b: &Frame, pose: &dyn Fn(&Frame) -> Pose) -> Vec<f64> {
    let cell = 0.05;
    let key = |p: DVec3| ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64, (p.z / cell).floor() as i64);
    let points = |f: &Frame, step: usize| {
        let c = &f.camera;
        let pose = pose(f);
        let mut v = Vec::new();
        for y in (0..c.height as usize).step_by(step) {
            for x in (0..c.width as usize).step_by(step) {
                let z = f.depth[y * c.width as usize + x] as f64;
                if z > 0.0 {
                    v.push(pose.transform_point(c.backproject(x as f64, y as f64, z)));
                }
            }
        }
        v
    };
    let mut grid: HashMap<(i64, i64, i64), Vec<DVec3>> = HashMap::new();
    for p in points(b, 1) {
        grid.entry(key(p)).or_default().push(p);
    }
    let b_inv = pose(b).inverse();
    let w = b.camera.width as usize;
    let mut d = Vec::new();
    for p in points(a, 4) {
        // Where they overlap: inside b's view and not hidden from b.
        let Some((u, v, z)) = b.camera.project(b_inv.transform_point(p)) else { continue };
        if !b.camera.contains(u, v) {
            continue;
        }
        let seen = b.depth[v as usize * w + u as usize] as f64;
        if seen <= 0.0 || (seen - z).abs() > 0.1 * z {
            continue;
        }
        let (i, j, k) = key(p);
        let mut best = f64::INFINITY;
        for di in -1..=1 {
            for dj in -1..=1 {
                for dk in -1..=1 {
                    for q in grid.get(&(i + di, j + dj, k + dk)).into_iter().flatten() {
                        best = best.min(p.distance(*q));
                    }
                }
            }
        }
        d.push(best.min(cell * 2.0));
    }
    d
}

fn median(mut d: Vec<f64>) -> f64 {
    d.sort_by(f64::total_cmp);
    d[d.len() / 2]
}

#[test]
fn real_slambook_frames_agree_in_3d_where_they_overlap() {
    let frames = read(IngestKind::Folder, &shared_data().join("slambook-joinmap"), Some([518.0, 519.0, 325.5, 253.5]));
    let truth = |f: &Frame| f.gt_pose.unwrap();
    let inverted = |f: &Frame| f.gt_pose.unwrap().inverse();
    let (mut all, mut wrong) = (Vec::new(), Vec::new());
    for k in 0..4 {
        let d = nearest_distances(&frames[k], &frames[k + 1], &truth);
        eprintln!(
            "slambook {k}->{}: median point-to-nearest {:.1} mm over {} points",
            k + 1,
            median(d.clone()) * 1000.0,
            d.len()
        );
        all.extend(d);
        wrong.extend(nearest_distances(&frames[k], &frames[k + 1], &inverted));
    }
    let (m, bad) = (median(all), median(wrong));
    eprintln!("all consecutive pairs: median {:.1} mm (inverted poses: {:.1} mm)", m * 1000.0, bad * 1000.0);
    assert!(m < 0.03, "the frames disagree by {m} m where they overlap");
    assert!(bad > 2.0 * m, "the wrong convention agrees as well ({bad} m)");
}

#[test]
fn generated_frames_warp_into_each_other() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("g.mcap");
    run_ok(&[
        "generate",
        "--scene",
        "building",
        "--seed",
        "4",
        "--frames",
        "40",
        "--width",
        "128",
        "--height",
        "96",
        "--no-noise",
        "--out",
        rec.to_str().unwrap(),
    ]);
    let frames = read(IngestKind::Mcap, &rec, None);
    assert_eq!(frames.len(), 40);
    // Five frames (0.25 s) apart, so a wrong convention shows.
    for k in [0, 13, 27, 34] {
        let (a, b) = (&frames[k], &frames[k + 5]);
        let (pa, pb) = (a.gt_pose.unwrap(), b.gt_pose.unwrap());
        let (err, frac) = warp_error(a, &pa, b, &pb);
        let (bad_err, bad_frac) = warp_error(a, &pa.inverse(), b, &pb.inverse());
        eprintln!(
            "generated {k}->{}: {err:.1} grey levels on {:.0}% (inverted poses: {bad_err:.1} on {:.0}%)",
            k + 5,
            frac * 100.0,
            bad_frac * 100.0
        );
        assert!(frac > 0.6, "only {frac} of pixels reproject consistently");
        assert!(err < 10.0, "photometric error {err} after warping");
        assert!(bad_frac < frac / 2.0 || bad_err > 2.0 * err, "the wrong convention fits as well");
    }
}
