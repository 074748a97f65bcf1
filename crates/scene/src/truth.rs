//! The true surface a generated sequence observed, as a triangle mesh: the
//! faces of the scene's boxes, cut into square cells, keeping the cells
//! some frame saw. This is the culling NICE-SLAM applies to its ground
//! truth (surface no camera saw is not asked of the map).
//!
//! A cell is seen when, in at least one frame, it faces the camera, its
//! centre projects into the image in front of the camera, and the frame's
//! exact (noise-free) depth at that pixel is the cell's own depth within a
//! pixel's footprint at that depth (at least 1 cm), so a cell behind
//! another surface or inside a solid box is left out.

use crate::{Generator, SceneError};
use glam::DVec3;
use newton_geom::mesh::Mesh;

/// The observed surface of `generator`'s sequence, in cells of at most
/// `cell` metres a side.
pub fn observed_surface(generator: &Generator, cell: f64) -> Result<Mesh, SceneError> {
    let camera = generator.camera();
    let frames: Vec<_> = (0..generator.frame_count())
        .map(|i| Ok((generator.pose(i)?.inverse(), generator.render_raw(i)?.depth)))
        .collect::<Result<_, SceneError>>()?;
    let seen = |p: DVec3, normal: DVec3| {
        frames.iter().any(|(camera_from_world, depth)| {
            let q = camera_from_world.transform_point(p);
            // Facing the camera: the normal points towards its centre.
            if q.z < 0.05 || (camera_from_world.rotation * normal).dot(-q) <= 0.0 {
                return false;
            }
            let (u, v) = (camera.fx * q.x / q.z + camera.cx, camera.fy * q.y / q.z + camera.cy);
            let (x, y) = (u.round(), v.round());
            if x < 0.0 || y < 0.0 || x >= camera.width as f64 || y >= camera.height as f64 {
                return false;
            }
            let d = depth[y as usize * camera.width as usize + x as usize] as f64;
            let tolerance = (q.z / camera.fx.min(camera.fy)).max(0.01);
            d > 0.0 && (d - q.z).abs() < tolerance
        })
    };
    let mut mesh = Mesh::default();
    for b in generator.scene().boxes() {
        for face in 0..6 {
            let axis = face / 2;
            let (u_axis, v_axis) = ((axis + 1) % 3, (axis + 2) % 3);
            let mut normal = DVec3::ZERO;
            normal[axis] = if face % 2 == 0 { -1.0 } else { 1.0 };
            let plane = if face % 2 == 0 { b.min[axis] } else { b.max[axis] };
            let (u0, u1, v0, v1) = (b.min[u_axis], b.max[u_axis], b.min[v_axis], b.max[v_axis]);
            let nu = ((u1 - u0) / cell).ceil().max(1.0) as usize;
            let nv = ((v1 - v0) / cell).ceil().max(1.0) as usize;
            let (du, dv) = ((u1 - u0) / nu as f64, (v1 - v0) / nv as f64);
            let point = |u: f64, v: f64| {
                let mut p = DVec3::ZERO;
                p[axis] = plane;
                p[u_axis] = u;
                p[v_axis] = v;
                p
            };
            for j in 0..nv {
                for i in 0..nu {
                    let (ua, va) = (u0 + i as f64 * du, v0 + j as f64 * dv);
                    if !seen(point(ua + du / 2.0, va + dv / 2.0), normal) {
                        continue;
                    }
                    let base = mesh.vertices.len() as u32;
                    for (u, v) in [(ua, va), (ua + du, va), (ua + du, va + dv), (ua, va + dv)] {
                        let p = point(u, v);
                        mesh.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
                        mesh.colors.push([180, 180, 180]);
                    }
                    // Counter-clockwise seen from outside (u, v, normal right-handed).
                    if face % 2 == 1 {
                        mesh.faces.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]]);
                    } else {
                        mesh.faces.extend([[base, base + 2, base + 1], [base, base + 3, base + 2]]);
                    }
                }
            }
        }
    }
    Ok(mesh)
}
