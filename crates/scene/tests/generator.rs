//! Behaviour of the generator through its public API.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use glam::DVec3;
use newton_geom::{Camera, Pose};
use newton_scene::{
    builders, camera_rotation, Generator, Material, NoiseConfig, Plane, Scene, SceneConfig, SceneKind, TextureId,
    Textures, Trajectory,
};

fn small(scene: SceneKind, seed: u64) -> SceneConfig {
    SceneConfig { scene, seed, width: 64, height: 48, ..Default::default() }
}

fn plane_generator(plane: Plane, pose: Pose, noise: NoiseConfig, frames: usize, w: u32, h: u32) -> Generator {
    let scene = Scene::new(vec![], vec![plane], vec![], 1.0, Textures::embedded().unwrap()).unwrap();
    let cfg = SceneConfig { width: w, height: h, frames: Some(frames), noise, ..Default::default() };
    Generator::from_parts(cfg, scene, Trajectory::fixed(pose)).unwrap()
}

#[test]
fn same_seed_same_bytes_any_order_and_thread_count() {
    for kind in [SceneKind::Room, SceneKind::Building] {
        let a = Generator::new(small(kind, 11)).unwrap();
        let b = Generator::new(SceneConfig { threads: 1, ..small(kind, 11) }).unwrap();
        let idx = [0usize, 7, 33];
        let first: Vec<_> = idx.iter().map(|&i| a.render(i).unwrap()).collect();
        // Another generator, one thread, reverse order.
        let second: Vec<_> = idx.iter().rev().map(|&i| b.render(i).unwrap()).collect();
        // Two threads rendering concurrently, interleaved.
        let third: Vec<_> = std::thread::scope(|s| {
            let a = &a;
            let hs: Vec<_> = idx.iter().rev().map(|&i| s.spawn(move || a.render(i).unwrap())).collect();
            hs.into_iter().rev().map(|h| h.join().unwrap()).collect()
        });
        for (k, f) in first.iter().enumerate() {
            let g = &second[idx.len() - 1 - k];
            assert_eq!(f.rgb, g.rgb, "{kind:?} frame {}", f.index);
            assert_eq!(
                f.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
                g.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(f, &third[k]);
            assert_eq!(f.pose, g.pose);
            assert_eq!(f.stamp_ns, f.index as u64 * 50_000_000);
        }
        // A different seed gives a different sequence.
        let c = Generator::new(small(kind, 12)).unwrap();
        assert_ne!(c.render(7).unwrap().rgb, first[1].rgb);
        // Frames look like a real sensor: mostly valid depth, not flat colour.
        for f in &first {
            let valid = f.depth.iter().filter(|d| **d > 0.0).count() as f64 / f.depth.len() as f64;
            assert!(valid > 0.6, "{kind:?} frame {} valid depth {valid}", f.index);
            let mean = f.rgb.iter().map(|&c| c as f64).sum::<f64>() / f.rgb.len() as f64;
            let var = f.rgb.iter().map(|&c| (c as f64 - mean).powi(2)).sum::<f64>() / f.rgb.len() as f64;
            assert!(mean > 40.0 && mean < 220.0 && var.sqrt() > 15.0, "{kind:?} mean {mean} std {}", var.sqrt());
        }
    }
    assert!(Generator::new(small(SceneKind::Room, 1)).unwrap().render(100_000).is_err());
}

#[test]
fn frontal_plane_depth_is_exact() {
    for d in [0.7, 2.0, 5.5] {
        // Camera at the origin looking along world +z (identity pose).
        let plane = Plane::through(
            DVec3::new(0.0, 0.0, d),
            DVec3::Z,
            DVec3::X,
            Material::textured(TextureId::Brick, 1.0, [1.0; 3]),
        );
        let g = plane_generator(plane, Pose::IDENTITY, NoiseConfig::off(), 1, 80, 60);
        let f = g.render(0).unwrap();
        for z in &f.depth {
            assert!((*z as f64 - d).abs() < 1e-4, "depth {z} for plane at {d}");
        }
    }
}

#[test]
fn tilted_plane_depth_matches_ray_plane_intersection() {
    let n = DVec3::new(0.3, -0.2, -1.0).normalize();
    let point = DVec3::new(0.5, 1.0, 3.0);
    let plane = Plane::through(point, n, DVec3::Y, Material::textured(TextureId::Gravel, 0.5, [1.0; 3]));
    let pose = Pose::new(glam::DQuat::from_euler(glam::EulerRot::XYZ, 0.1, -0.15, 0.2), DVec3::new(0.2, 0.8, -0.5));
    let g = plane_generator(plane, pose, NoiseConfig::off(), 1, 80, 60);
    let cam: Camera = g.camera();
    let f = g.render(0).unwrap();
    let mut checked = 0;
    for v in 0..cam.height {
        for u in 0..cam.width {
            let r = pose.rotation * cam.ray(u as f64, v as f64);
            let t = (n.dot(point) - n.dot(pose.translation)) / n.dot(r);
            let z = f.depth[(v * cam.width + u) as usize] as f64;
            assert!(t > 0.0);
            assert!((z - t).abs() < 1e-4 * t.max(1.0), "pixel ({u}, {v}): {z} vs {t}");
            // The hit is on the plane.
            let p = pose.transform_point(cam.backproject(u as f64, v as f64, z));
            assert!((n.dot(p) - n.dot(point)).abs() < 1e-4);
            checked += 1;
        }
    }
    assert_eq!(checked, 80 * 60);
}

struct Reprojection {
    /// Mean absolute colour difference (0..255) over matched pixels.
    colour_mad: f64,
    /// Fraction of frame-k pixels with depth that land inside frame k+1 and
    /// agree in depth within 2 cm.
    matched: f64,
    /// Median |z - depth_k+1| (m) over pixels landing inside.
    median_depth_err: f64,
}

/// Back-projects frame k with its depth and pose, projects into frame k + 1
/// and compares depth and colour there. Frame k+1 is interpolated
/// bilinearly at the projected position: inverse depth (exact on planes,
/// where depth itself is not linear in pixel coordinates) and colour.
fn projection_consistency(kind: SceneKind, k: usize) -> Reprojection {
    let cfg = SceneConfig { scene: kind, seed: 5, noise: NoiseConfig::off(), ..Default::default() };
    let g = Generator::new(cfg).unwrap();
    let cam = g.camera();
    let (a, b) = (g.render(k).unwrap(), g.render(k + 1).unwrap());
    let b_from_a = b.pose.inverse().compose(&a.pose);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let (mut sum, mut n, mut tried) = (0.0, 0usize, 0usize);
    let mut errs = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let z = a.depth[v * w + u] as f64;
            if z <= 0.0 {
                continue;
            }
            tried += 1;
            let p = b_from_a.transform_point(cam.backproject(u as f64, v as f64, z));
            let Some((ub, vb, zb)) = cam.project(p) else { continue };
            if !(ub >= 0.0 && vb >= 0.0 && ub <= (w - 1) as f64 && vb <= (h - 1) as f64) {
                continue;
            }
            let (x0, y0) = ((ub.floor() as usize).min(w - 2), (vb.floor() as usize).min(h - 2));
            let (fx, fy) = (ub - x0 as f64, vb - y0 as f64);
            let corners = [
                (x0, y0, (1.0 - fx) * (1.0 - fy)),
                (x0 + 1, y0, fx * (1.0 - fy)),
                (x0, y0 + 1, (1.0 - fx) * fy),
                (x0 + 1, y0 + 1, fx * fy),
            ];
            if corners.iter().any(|&(x, y, _)| b.depth[y * w + x] <= 0.0) {
                continue;
            }
            let inv_z: f64 = corners.iter().map(|&(x, y, wt)| wt / b.depth[y * w + x] as f64).sum();
            let err = (zb - 1.0 / inv_z).abs();
            errs.push(err);
            if err >= 0.02 {
                continue;
            }
            for c in 0..3 {
                let interp: f64 = corners.iter().map(|&(x, y, wt)| wt * b.rgb[3 * (y * w + x) + c] as f64).sum();
                sum += (interp - a.rgb[3 * (v * w + u) + c] as f64).abs();
            }
            n += 1;
        }
    }
    errs.sort_by(f64::total_cmp);
    Reprojection {
        colour_mad: sum / (3 * n) as f64,
        matched: n as f64 / tried as f64,
        median_depth_err: errs[errs.len() / 2],
    }
}

#[test]
fn consecutive_frames_agree_after_reprojection() {
    for (kind, k) in
        [(SceneKind::Room, 0), (SceneKind::Room, 150), (SceneKind::Building, 300), (SceneKind::Building, 710)]
    {
        let r = projection_consistency(kind, k);
        println!(
            "{kind:?} frames {k}->{}: mean abs colour difference {:.2}, {:.0}% of pixels matched, median depth error {:.2e} m",
            k + 1,
            r.colour_mad,
            r.matched * 100.0,
            r.median_depth_err
        );
        assert!(r.matched > 0.8, "{kind:?} {k}: only {} of the pixels reproject with agreeing depth", r.matched);
        assert!(r.median_depth_err < 1e-4, "{kind:?} {k}: median depth error {}", r.median_depth_err);
        assert!(r.colour_mad < 10.0, "{kind:?} {k}: mean abs colour difference {}", r.colour_mad);
    }
}

#[test]
fn trajectories_close_the_loop_and_stay_in_free_space() {
    for seed in [0u64, 3, 9] {
        for kind in [SceneKind::Room, SceneKind::Building] {
            let g =
                Generator::new(SceneConfig { scene: kind, seed, width: 16, height: 12, ..Default::default() }).unwrap();
            let poses = g.poses();
            let length: f64 = poses.windows(2).map(|w| (w[1].translation - w[0].translation).length()).sum();
            let (dt, dr) = poses[0].distance_to(&poses[poses.len() - 1]);
            assert!(dt < 0.03 && dr.to_degrees() < 2.0, "{kind:?} loop not closed: {dt} m {} deg", dr.to_degrees());
            // Smooth: no jumps between frames.
            for w in poses.windows(2) {
                let (t, r) = w[0].distance_to(&w[1]);
                assert!(t < 0.1 && r.to_degrees() < 6.0, "{kind:?} jump {t} m {} deg", r.to_degrees());
            }
            let step = if kind == SceneKind::Room { 1 } else { 3 };
            for p in poses.iter().step_by(step) {
                let c = p.translation;
                let clear = g.scene().clearance(c);
                assert!(clear > 0.3, "{kind:?} seed {seed}: camera at {c} only {clear} m from an obstacle");
                let inside = match kind {
                    SceneKind::Room => c.x.abs() < builders::ROOM_HALF.0 && c.y.abs() < builders::ROOM_HALF.1,
                    SceneKind::Building => {
                        let (w, d) = builders::BUILDING_SIZE;
                        let cw = builders::CORRIDOR_WIDTH;
                        let in_outer = c.x > 0.0 && c.x < w && c.y > 0.0 && c.y < d;
                        let in_block = c.x > cw && c.x < w - cw && c.y > cw && c.y < d - cw;
                        in_outer && !in_block
                    }
                };
                assert!(inside && c.z > 1.0 && c.z < 2.0, "{kind:?}: camera at {c} outside the free space");
            }
            match kind {
                SceneKind::Room => {
                    assert!((300..=600).contains(&poses.len()), "room frames {}", poses.len());
                    assert!(length > 6.0, "room path {length}");
                }
                SceneKind::Building => {
                    assert!(length > 60.0 && length < 100.0, "building path {length} m");
                    let speed = length / g.trajectory().duration();
                    assert!((0.8..1.3).contains(&speed), "speed {speed}");
                }
            }
            if seed == 0 {
                println!("{kind:?}: {} frames, {:.1} s, path {length:.1} m", poses.len(), g.trajectory().duration());
            }
        }
    }
}

#[test]
fn depth_noise_std_follows_k_z_squared() {
    let k = 0.0012;
    let noise = NoiseConfig { depth_k: k, ..NoiseConfig::off() };
    for d in [2.0, 4.0] {
        let plane = Plane::through(DVec3::new(0.0, 0.0, d), DVec3::Z, DVec3::X, Material::flat([0.5; 3]));
        let g = plane_generator(plane, Pose::IDENTITY, noise, 3, 80, 60);
        let mut e = Vec::new();
        for i in 0..3 {
            e.extend(g.render(i).unwrap().depth.iter().map(|z| *z as f64 - d));
        }
        let mean = e.iter().sum::<f64>() / e.len() as f64;
        let std = (e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / e.len() as f64).sqrt();
        let expect = k * d * d;
        println!("depth noise at {d} m: std {std:.5} m, expected {expect:.5} m, mean {mean:.6}");
        assert!((std / expect - 1.0).abs() < 0.2, "std {std} vs {expect}");
        assert!(mean.abs() < 0.1 * expect);
        // Different frames have different noise.
        assert_ne!(g.render(0).unwrap().depth, g.render(1).unwrap().depth);
    }
}

#[test]
fn dropouts_at_range_grazing_angles_and_edges() {
    let tex = Textures::embedded().unwrap();
    // A floor seen at increasingly grazing angles and a box in front of a wall.
    let floor = Plane::through(DVec3::new(0.0, 0.0, 0.0), DVec3::Z, DVec3::X, Material::flat([0.5; 3]));
    let wall = Plane::through(DVec3::new(10.0, 0.0, 0.0), DVec3::X, DVec3::Y, Material::flat([0.5; 3]));
    let obstacle =
        newton_scene::SceneBox::new(DVec3::new(2.0, -0.3, 0.0), DVec3::new(2.4, 0.3, 1.6), Material::flat([0.8; 3]));
    let scene = Scene::new(vec![obstacle], vec![floor, wall], vec![], 1.0, tex).unwrap();
    let pose = Pose::new(camera_rotation(0.0, -0.1, 0.0), DVec3::new(0.0, 0.0, 1.5));
    let cfg = |noise| SceneConfig { width: 80, height: 60, frames: Some(1), noise, ..Default::default() };
    let exact = Generator::from_parts(cfg(NoiseConfig::off()), scene.clone(), Trajectory::fixed(pose)).unwrap();
    let raw = exact.render_raw(0).unwrap();
    let noisy = Generator::from_parts(
        cfg(NoiseConfig { depth_k: 0.0, color_std: 0.0, ..NoiseConfig::default() }),
        scene,
        Trajectory::fixed(pose),
    )
    .unwrap();
    let f = noisy.render(0).unwrap();
    let cos75 = 75f64.to_radians().cos() as f32;
    let (mut range, mut grazing, mut edge) = (0, 0, 0);
    for i in 0..f.depth.len() {
        let z = raw.depth[i];
        if z > 8.0 {
            assert_eq!(f.depth[i], 0.0);
            range += 1;
        } else if z > 0.0 && raw.cos_incidence[i] < cos75 {
            assert_eq!(f.depth[i], 0.0);
            grazing += 1;
        } else if z > 0.0 && f.depth[i] == 0.0 {
            edge += 1;
        } else {
            assert_eq!(f.depth[i], z);
        }
    }
    assert!(range > 50 && grazing > 20 && edge > 10, "range {range} grazing {grazing} edge {edge}");
}

#[test]
fn bad_configs_are_errors() {
    assert!(Generator::new(SceneConfig { width: 0, ..Default::default() }).is_err());
    assert!(Generator::new(SceneConfig { rate_hz: 0.0, ..Default::default() }).is_err());
    assert!(Generator::new(SceneConfig { frames: Some(0), ..Default::default() }).is_err());
    let noise = NoiseConfig { depth_k: -1.0, ..Default::default() };
    assert!(Generator::new(SceneConfig { noise, ..Default::default() }).is_err());
    let bad =
        Plane { normal: DVec3::new(0.0, 0.0, 2.0), offset: 1.0, u_axis: DVec3::X, material: Material::flat([1.0; 3]) };
    assert!(Scene::new(vec![], vec![bad], vec![], 1.0, Textures::embedded().unwrap()).is_err());
}
