//! Depth images fused into a sparse truncated signed distance field, and
//! its zero level set extracted as a triangle mesh (naive surface nets).
//!
//! Integration walks each pixel's ray through the band `depth ± truncation`
//! and updates the voxels it passes (a running mean of the signed distance
//! along the ray, clamped to the band, and of the colour), so memory grows
//! with the observed surface, not the scene's bounding box. Extraction
//! places one vertex in every cell whose eight observed corners change
//! sign (the mean of its edges' zero crossings) and joins the four cells
//! around every sign-changing edge by two triangles. Voxels are visited in
//! key order, so the same images give the same mesh.

use crate::mesh::Mesh;
use crate::{Camera, Pose};
use glam::DVec3;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Copy, Default)]
struct Voxel {
    sdf: f32,
    weight: f32,
    rgb: [f32; 3],
}

/// A sparse TSDF volume.
#[derive(Debug, Clone)]
pub struct Tsdf {
    voxel: f64,
    truncation: f64,
    voxels: BTreeMap<[i32; 3], Voxel>,
}

impl Tsdf {
    /// Voxels of `voxel` metres; a band of `truncation` metres each side.
    pub fn new(voxel: f64, truncation: f64) -> Tsdf {
        Tsdf { voxel, truncation: truncation.max(voxel), voxels: BTreeMap::new() }
    }

    pub fn len(&self) -> usize {
        self.voxels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.voxels.is_empty()
    }

    /// Fuses one view: `depth` z-depth in metres (0 = none), `rgb` RGB8,
    /// both row-major `camera.width * camera.height`; `world_from_camera`.
    /// Pixels are taken every `stride` in both directions.
    pub fn integrate(&mut self, camera: &Camera, world_from_camera: &Pose, depth: &[f32], rgb: &[u8], stride: usize) {
        let (w, h) = (camera.width as usize, camera.height as usize);
        if depth.len() < w * h || rgb.len() < 3 * w * h {
            return;
        }
        let origin = world_from_camera.translation;
        let step = self.voxel * 0.5;
        for y in (0..h).step_by(stride.max(1)) {
            for x in (0..w).step_by(stride.max(1)) {
                let z = depth[y * w + x] as f64;
                if !(z.is_finite() && z > 0.0) {
                    continue;
                }
                let c = &rgb[3 * (y * w + x)..3 * (y * w + x) + 3];
                let color = [c[0] as f32, c[1] as f32, c[2] as f32];
                // Rays closer than a voxel apart, so every voxel of the band
                // is visited: a pixel wider than a voxel at this depth is
                // walked by several rays across its footprint.
                let footprint = z * stride.max(1) as f64 / camera.fx.min(camera.fy);
                let k = ((footprint / self.voxel) * 1.5).ceil().clamp(1.0, 8.0) as usize;
                for sy in 0..k {
                    for sx in 0..k {
                        let off = |s: usize| ((s as f64 + 0.5) / k as f64 - 0.5) * stride.max(1) as f64;
                        // Pixel (x, y) is centred on (x, y), as the renderer's rays are.
                        let d = camera.ray(x as f64 + off(sx), y as f64 + off(sy));
                        self.walk(origin, world_from_camera.rotation * d, z, color, step);
                    }
                }
            }
        }
    }

    /// Updates the voxels along one ray (direction with camera-frame z of 1)
    /// through the band around z-depth `z`.
    fn walk(&mut self, origin: DVec3, d: DVec3, z: f64, color: [f32; 3], step: f64) {
        let len = d.length();
        let dir = d / len;
        let range = z * len;
        let mut t = (range - self.truncation).max(0.0);
        while t <= range + self.truncation {
            let p = origin + dir * t;
            let key = [p.x, p.y, p.z].map(|v| (v / self.voxel).round() as i32);
            let sdf = ((range - t) / self.truncation).clamp(-1.0, 1.0) as f32;
            let v = self.voxels.entry(key).or_default();
            let nw = v.weight + 1.0;
            v.sdf = (v.sdf * v.weight + sdf) / nw;
            for (mean, c) in v.rgb.iter_mut().zip(color) {
                *mean = (*mean * v.weight + c) / nw;
            }
            v.weight = nw;
            t += step;
        }
    }

    fn at(&self, k: [i32; 3]) -> Option<&Voxel> {
        self.voxels.get(&k).filter(|v| v.weight > 0.0)
    }

    /// The surface (`sdf = 0`) as a mesh with vertex colours, in metres.
    pub fn mesh(&self) -> Mesh {
        const CORNERS: [[i32; 3]; 8] =
            [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]];
        const EDGES: [(usize, usize); 12] =
            [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)];
        let mut mesh = Mesh::default();
        let mut index: BTreeMap<[i32; 3], u32> = BTreeMap::new();
        for &k in self.voxels.keys() {
            let mut corner = [Voxel::default(); 8];
            let mut complete = true;
            for (c, off) in corner.iter_mut().zip(CORNERS) {
                match self.at([k[0] + off[0], k[1] + off[1], k[2] + off[2]]) {
                    Some(v) => *c = *v,
                    None => {
                        complete = false;
                        break;
                    }
                }
            }
            // Truncated corners (|sdf| = 1) on both sides are not a surface.
            if !complete || corner.iter().all(|c| c.sdf > 0.0) || corner.iter().all(|c| c.sdf <= 0.0) {
                continue;
            }
            let (mut sum, mut n, mut rgb) = (DVec3::ZERO, 0.0, [0.0f32; 3]);
            for (a, b) in EDGES {
                let (va, vb) = (corner[a], corner[b]);
                if (va.sdf > 0.0) == (vb.sdf > 0.0) || (va.sdf.abs() >= 1.0 && vb.sdf.abs() >= 1.0) {
                    continue;
                }
                let s = (va.sdf / (va.sdf - vb.sdf)) as f64;
                let pa = DVec3::from(CORNERS[a].map(f64::from));
                let pb = DVec3::from(CORNERS[b].map(f64::from));
                sum += pa + (pb - pa) * s;
                n += 1.0;
                for ((sum, a), b) in rgb.iter_mut().zip(va.rgb).zip(vb.rgb) {
                    *sum += a + (b - a) * s as f32;
                }
            }
            if n == 0.0 {
                continue;
            }
            let p = (DVec3::from(k.map(f64::from)) + sum / n) * self.voxel;
            index.insert(k, mesh.vertices.len() as u32);
            mesh.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
            mesh.colors.push(rgb.map(|c| (c / n as f32).round().clamp(0.0, 255.0) as u8));
        }
        // Every sign-changing edge from voxel k along axis a is shared by
        // the four cells k, k - e_b, k - e_c, k - e_b - e_c.
        for (&k, v) in &self.voxels {
            if v.weight <= 0.0 {
                continue;
            }
            for axis in 0..3 {
                let mut next = k;
                next[axis] += 1;
                let Some(u) = self.at(next) else { continue };
                if (v.sdf > 0.0) == (u.sdf > 0.0) || (v.sdf.abs() >= 1.0 && u.sdf.abs() >= 1.0) {
                    continue;
                }
                let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
                let cell = |db: i32, dc: i32| {
                    let mut q = k;
                    q[b] -= db;
                    q[c] -= dc;
                    index.get(&q).copied()
                };
                let (Some(q0), Some(q1), Some(q2), Some(q3)) = (cell(0, 0), cell(1, 0), cell(1, 1), cell(0, 1)) else {
                    continue;
                };
                // Outward (towards positive, free space) winding.
                if v.sdf > 0.0 {
                    mesh.faces.push([q0, q2, q1]);
                    mesh.faces.push([q0, q3, q2]);
                } else {
                    mesh.faces.push([q0, q1, q2]);
                    mesh.faces.push([q0, q2, q3]);
                }
            }
        }
        mesh
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::evaluate;

    /// A wall at z = 2 m seen from the origin and from one side.
    #[test]
    fn a_fused_wall_is_a_flat_mesh_where_it_was_seen() {
        let camera = Camera { width: 64, height: 48, fx: 40.0, fy: 40.0, cx: 32.0, cy: 24.0 };
        let mut tsdf = Tsdf::new(0.02, 0.06);
        let views = [Pose::IDENTITY, Pose::new(glam::DQuat::IDENTITY, DVec3::new(0.3, 0.0, 0.0))];
        for pose in &views {
            let depth = vec![2.0f32; 64 * 48];
            let rgb = vec![100u8; 64 * 48 * 3];
            tsdf.integrate(&camera, pose, &depth, &rgb, 1);
        }
        let mesh = tsdf.mesh();
        assert!(mesh.faces.len() > 1000, "{} faces", mesh.faces.len());
        assert!(mesh.vertices.iter().all(|v| (v[2] - 2.0).abs() < 0.011), "vertices on the wall");
        assert!(mesh.colors.iter().all(|c| *c == [100, 100, 100]));
        // Against the true wall (what the two views saw of z = 2).
        let mut truth = Mesh::default();
        let (x0, x1, y) = (-1.6, 1.9, 1.2);
        for v in [[x0, -y, 2.0], [x1, -y, 2.0], [x1, y, 2.0], [x0, y, 2.0]] {
            truth.vertices.push(v.map(|c| c as f32));
        }
        truth.faces = vec![[0, 1, 2], [0, 2, 3]];
        let m = evaluate(&truth, &mesh, 20_000, 0.05, 3);
        // Mean distances include the samples' own spacing (about 2 cm here).
        assert!(m.accuracy_cm < 1.5 && m.completion_cm < 1.5 && m.fscore > 99.0, "{m:?}");
    }
}
