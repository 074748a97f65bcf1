//! Dense RGB-D odometry: the rigid motion between a reference RGB-D frame
//! and a current one, by Gauss-Newton on photometric and depth residuals
//! (Kerl et al.'s formulation, as in Open3D's "hybrid" odometry), coarse to
//! fine over an image pyramid, with Huber weights.
//!
//! For each reference pixel x with depth z, p = K^-1 [x, 1] z is moved by
//! T = current_from_reference and projected to x' = pi(K T p). Residuals:
//! r_I = (I_cur(x') - I_ref(x)) / sigma_I and r_Z = (Z_cur(x') - [T p]_z) /
//! sigma_Z(z). Updates are left perturbations T <- exp(xi) T, xi = (v, w).
//! Single-threaded sums in a fixed order: the result is deterministic.

// 6x6 normal equations read best with explicit indices.
#![allow(clippy::needless_range_loop)]

use glam::{DMat3, DQuat, DVec3};
use newton_geom::{Camera, Pose};

/// One pyramid level: grey image, depth and their gradients.
struct Level {
    w: usize,
    h: usize,
    cam: Camera,
    gray: Vec<f32>,
    depth: Vec<f32>,
}

impl Level {
    fn at(&self, img: &[f32], x: f64, y: f64) -> Option<f32> {
        if x < 0.0 || y < 0.0 || x > (self.w - 1) as f64 || y > (self.h - 1) as f64 {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.w - 1), (y0 + 1).min(self.h - 1));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let v = |xx: usize, yy: usize| img[yy * self.w + xx];
        Some((v(x0, y0) * (1.0 - fx) + v(x1, y0) * fx) * (1.0 - fy) + (v(x0, y1) * (1.0 - fx) + v(x1, y1) * fx) * fy)
    }

    /// Depth at (x, y) interpolated only among valid neighbours that agree.
    fn depth_at(&self, x: f64, y: f64) -> Option<f32> {
        if x < 0.0 || y < 0.0 || x > (self.w - 1) as f64 || y > (self.h - 1) as f64 {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.w - 1), (y0 + 1).min(self.h - 1));
        let c = [
            self.depth[y0 * self.w + x0],
            self.depth[y0 * self.w + x1],
            self.depth[y1 * self.w + x0],
            self.depth[y1 * self.w + x1],
        ];
        if c.iter().any(|&d| d <= 0.0) {
            return None;
        }
        let (lo, hi) = c.iter().fold((f32::MAX, 0f32), |(l, h), &d| (l.min(d), h.max(d)));
        if hi - lo > 0.05 * lo {
            return None; // across a depth edge
        }
        self.at(&self.depth, x, y)
    }

    /// Central-difference gradient of the grey image at (x, y), per pixel.
    fn grad(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let g = &self.gray;
        let gx = (self.at(g, x + 1.0, y)? - self.at(g, x - 1.0, y)?) as f64 * 0.5;
        let gy = (self.at(g, x, y + 1.0)? - self.at(g, x, y - 1.0)?) as f64 * 0.5;
        Some((gx, gy))
    }

    /// Depth gradient at (x, y), only where the neighbourhood is one surface.
    fn depth_grad(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let gx = (self.depth_at(x + 1.0, y)? - self.depth_at(x - 1.0, y)?) as f64 * 0.5;
        let gy = (self.depth_at(x, y + 1.0)? - self.depth_at(x, y - 1.0)?) as f64 * 0.5;
        Some((gx, gy))
    }

    fn half(&self) -> Level {
        let (w, h) = (self.w / 2, self.h / 2);
        let mut gray = vec![0.0; w * h];
        let mut depth = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                let idx = [
                    (2 * y) * self.w + 2 * x,
                    (2 * y) * self.w + 2 * x + 1,
                    (2 * y + 1) * self.w + 2 * x,
                    (2 * y + 1) * self.w + 2 * x + 1,
                ];
                gray[y * w + x] = idx.iter().map(|&i| self.gray[i]).sum::<f32>() / 4.0;
                let valid: Vec<f32> = idx.iter().map(|&i| self.depth[i]).filter(|&d| d > 0.0).collect();
                let ok = valid.len() == 4 && {
                    let (lo, hi) = valid.iter().fold((f32::MAX, 0f32), |(l, h), &d| (l.min(d), h.max(d)));
                    hi - lo <= 0.05 * lo
                };
                depth[y * w + x] = if ok { valid.iter().sum::<f32>() / 4.0 } else { 0.0 };
            }
        }
        let c = self.cam;
        let cam = Camera {
            width: w as u32,
            height: h as u32,
            fx: c.fx / 2.0,
            fy: c.fy / 2.0,
            cx: (c.cx + 0.5) / 2.0 - 0.5,
            cy: (c.cy + 0.5) / 2.0 - 0.5,
        };
        Level { w, h, cam, gray, depth }
    }
}

/// A [`Pyramid`] as data (tracker snapshots): each level's size, camera
/// (as bits) and pixels (as `f32` bits), so restoring is exact.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SavedPyramid {
    levels: Vec<SavedLevel>,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct SavedLevel {
    /// width, height and the bits of fx, fy, cx, cy.
    camera: (u32, u32, u64, u64, u64, u64),
    gray: Vec<u32>,
    depth: Vec<u32>,
}

impl SavedPyramid {
    /// The pyramid saved; None if a level's pixels do not fill its size.
    pub fn restore(self) -> Option<Pyramid> {
        let mut levels = Vec::with_capacity(self.levels.len());
        for l in self.levels {
            let (width, height, fx, fy, cx, cy) = l.camera;
            let (w, h) = (width as usize, height as usize);
            if l.gray.len() != w * h || l.depth.len() != w * h {
                return None;
            }
            let [fx, fy, cx, cy] = [fx, fy, cx, cy].map(f64::from_bits);
            levels.push(Level {
                w,
                h,
                cam: Camera { width, height, fx, fy, cx, cy },
                gray: l.gray.into_iter().map(f32::from_bits).collect(),
                depth: l.depth.into_iter().map(f32::from_bits).collect(),
            });
        }
        (!levels.is_empty()).then_some(Pyramid { levels })
    }
}

/// An RGB-D frame prepared for alignment.
pub struct Pyramid {
    levels: Vec<Level>,
}

impl Pyramid {
    /// Everything it holds, exactly ([`SavedPyramid::restore`]).
    pub fn save(&self) -> SavedPyramid {
        let levels = self
            .levels
            .iter()
            .map(|l| {
                let c = l.cam;
                SavedLevel {
                    camera: (c.width, c.height, c.fx.to_bits(), c.fy.to_bits(), c.cx.to_bits(), c.cy.to_bits()),
                    gray: l.gray.iter().map(|v| v.to_bits()).collect(),
                    depth: l.depth.iter().map(|v| v.to_bits()).collect(),
                }
            })
            .collect();
        SavedPyramid { levels }
    }

    /// `rgb`: RGB8; `depth`: z-depth in metres (0 = none). At least
    /// `levels` levels, more until the coarsest is at most 64 pixels wide.
    pub fn new(camera: &Camera, rgb: &[u8], depth: &[f32], levels: usize) -> Pyramid {
        let gray = rgb
            .chunks_exact(3)
            .map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) / 255.0)
            .collect();
        let depth = depth.iter().map(|&d| if d.is_finite() && d > 0.0 { d } else { 0.0 }).collect();
        let mut v = vec![Level { w: camera.width as usize, h: camera.height as usize, cam: *camera, gray, depth }];
        while let Some(last) = v.last() {
            if v.len() >= levels.max(1) && last.w <= 64 {
                break;
            }
            if last.w < 16 || last.h < 12 {
                break;
            }
            let next = last.half();
            v.push(next);
        }
        Pyramid { levels: v }
    }
}

#[derive(Debug, Clone)]
pub struct OdometryConfig {
    /// Gauss-Newton iterations per level, coarsest first.
    pub iterations: Vec<usize>,
    /// Photometric noise (grey levels in [0, 1]).
    pub sigma_intensity: f64,
    /// Depth noise at 1 m (m); it grows with z^2.
    pub sigma_depth: f64,
    /// Huber threshold on normalised residuals.
    pub huber: f64,
    /// Reference pixels farther than this are not used (m).
    pub max_depth: f64,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        OdometryConfig {
            iterations: vec![12, 10, 8],
            sigma_intensity: 0.03,
            sigma_depth: 0.01,
            huber: 1.345,
            max_depth: 8.0,
        }
    }
}

/// Result of an alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// current_from_reference.
    pub current_from_reference: Pose,
    /// Fraction of the reference's valid pixels that landed on valid,
    /// depth-consistent pixels of the current frame at the finest level.
    pub inlier_ratio: f64,
    /// RMS of the photometric residual over those pixels (grey levels in [0, 1]).
    pub photometric_rms: f64,
}

fn exp_se3(xi: &[f64; 6]) -> Pose {
    let v = DVec3::new(xi[0], xi[1], xi[2]);
    let w = DVec3::new(xi[3], xi[4], xi[5]);
    Pose::new(DQuat::from_scaled_axis(w), v)
}

fn skew(v: DVec3) -> DMat3 {
    DMat3::from_cols(DVec3::new(0.0, v.z, -v.y), DVec3::new(-v.z, 0.0, v.x), DVec3::new(v.y, -v.x, 0.0))
}

/// Solves the 6x6 symmetric positive system `a x = b` (Cholesky); None if singular.
fn solve6(a: &[[f64; 6]; 6], b: &[f64; 6]) -> Option<[f64; 6]> {
    let mut l = [[0.0f64; 6]; 6];
    for i in 0..6 {
        for j in 0..=i {
            let s: f64 = a[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if s <= 1e-12 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; 6];
    for i in 0..6 {
        y[i] = (b[i] - (0..i).map(|k| l[i][k] * y[k]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0; 6];
    for i in (0..6).rev() {
        x[i] = (y[i] - (i + 1..6).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    Some(x)
}

fn huber_weight(r: f64, k: f64) -> f64 {
    let a = r.abs();
    if a <= k {
        1.0
    } else {
        k / a
    }
}

/// Normal equations at `t`: (H, g, robust cost, residual count).
fn linearize(
    rl: &Level,
    cl: &Level,
    t: &Pose,
    step: usize,
    cfg: &OdometryConfig,
) -> ([[f64; 6]; 6], [f64; 6], f64, usize) {
    let mut h = [[0.0f64; 6]; 6];
    let mut g = [0.0f64; 6];
    let mut cost = 0.0;
    let mut count = 0usize;
    let r = DMat3::from_quat(t.rotation);
    for y in (1..rl.h - 1).step_by(step) {
        for x in (1..rl.w - 1).step_by(step) {
            let z = rl.depth[y * rl.w + x] as f64;
            if z <= 0.0 || z > cfg.max_depth {
                continue;
            }
            let q = r * rl.cam.backproject(x as f64, y as f64, z) + t.translation;
            if q.z <= 1e-3 {
                continue;
            }
            let (u, v) = (cl.cam.fx * q.x / q.z + cl.cam.cx, cl.cam.fy * q.y / q.z + cl.cam.cy);
            let (Some(ic), Some(zc), Some((gx, gy)), Some((zx, zy))) =
                (cl.at(&cl.gray, u, v), cl.depth_at(u, v), cl.grad(u, v), cl.depth_grad(u, v))
            else {
                continue;
            };
            // du/dq (2x3) times dq/dxi = [I | -[q]x], as rows of 6.
            let iz = 1.0 / q.z;
            let du = [cl.cam.fx * iz, 0.0, -cl.cam.fx * q.x * iz * iz];
            let dv = [0.0, cl.cam.fy * iz, -cl.cam.fy * q.y * iz * iz];
            let sq = skew(q);
            let dq = |row: [f64; 3]| -> [f64; 6] {
                let rv = DVec3::from_array(row);
                let wpart = -(sq.transpose() * rv);
                [rv.x, rv.y, rv.z, wpart.x, wpart.y, wpart.z]
            };
            let image_row = |a: f64, b: f64| [a * du[0] + b * dv[0], a * du[1] + b * dv[1], a * du[2] + b * dv[2]];
            let (si, sz) = (cfg.sigma_intensity, cfg.sigma_depth * z * z);
            let ri = (ic as f64 - rl.gray[y * rl.w + x] as f64) / si;
            let ji = dq(image_row(gx, gy)).map(|j| j / si);
            let rz = (zc as f64 - q.z) / sz;
            let (jzi, dz) = (dq(image_row(zx, zy)), dq([0.0, 0.0, 1.0]));
            let jz: [f64; 6] = std::array::from_fn(|k| (jzi[k] - dz[k]) / sz);
            for (res, jac) in [(ri, ji), (rz, jz)] {
                let w = huber_weight(res, cfg.huber);
                cost += huber_cost(res, cfg.huber);
                for a in 0..6 {
                    g[a] += w * jac[a] * res;
                    for b in 0..=a {
                        h[a][b] += w * jac[a] * jac[b];
                    }
                }
            }
            count += 1;
        }
    }
    for a in 0..6 {
        for b in a + 1..6 {
            h[a][b] = h[b][a];
        }
    }
    (h, g, cost, count)
}

fn huber_cost(r: f64, k: f64) -> f64 {
    let a = r.abs();
    if a <= k {
        0.5 * a * a
    } else {
        k * (a - 0.5 * k)
    }
}

/// Aligns `current` to `reference`, starting from `init` (current_from_reference),
/// by Levenberg-Marquardt on each level (a step is kept only if the robust
/// cost per residual falls).
pub fn align(reference: &Pyramid, current: &Pyramid, init: Pose, cfg: &OdometryConfig) -> Alignment {
    let mut t = init;
    let n = reference.levels.len().min(current.levels.len());
    for lvl in (0..n).rev() {
        let (rl, cl) = (&reference.levels[lvl], &current.levels[lvl]);
        let iters = cfg.iterations.get(n - 1 - lvl).copied().unwrap_or(8);
        // About 5000 residual pixels per level at most: fine levels of
        // large images are subsampled.
        let step = ((rl.w * rl.h) as f64 / 5000.0).sqrt().round().max(1.0) as usize;
        let (mut h, mut g, mut cost, mut count) = linearize(rl, cl, &t, step, cfg);
        let mut lambda = 1e-4;
        for _ in 0..iters {
            if count < 30 {
                break;
            }
            let mut damped = h;
            for a in 0..6 {
                damped[a][a] *= 1.0 + lambda;
            }
            let Some(xi) = solve6(&damped, &g.map(|x| -x)) else { break };
            let candidate = exp_se3(&xi).compose(&t);
            let (h2, g2, cost2, count2) = linearize(rl, cl, &candidate, step, cfg);
            if count2 >= 30 && cost2 / count2 as f64 <= cost / count as f64 {
                (t, h, g, cost, count) = (candidate, h2, g2, cost2, count2);
                lambda = (lambda * 0.3).max(1e-7);
                if xi.iter().map(|x| x * x).sum::<f64>().sqrt() < 1e-6 {
                    break;
                }
            } else {
                lambda *= 10.0;
                if lambda > 1e4 {
                    break;
                }
            }
        }
    }
    let (inlier_ratio, photometric_rms) = quality(&reference.levels[0], &current.levels[0], &t);
    Alignment { current_from_reference: t, inlier_ratio, photometric_rms }
}

fn quality(rl: &Level, cl: &Level, t: &Pose) -> (f64, f64) {
    let (mut valid, mut ok, mut sq) = (0usize, 0usize, 0.0f64);
    let step = ((rl.w * rl.h) as f64 / 5000.0).sqrt().round().max(1.0) as usize;
    for y in (0..rl.h).step_by(step) {
        for x in (0..rl.w).step_by(step) {
            let z = rl.depth[y * rl.w + x] as f64;
            if z <= 0.0 {
                continue;
            }
            valid += 1;
            let q = t.transform_point(rl.cam.backproject(x as f64, y as f64, z));
            let Some((u, v, qz)) = cl.cam.project(q) else { continue };
            let (Some(zc), Some(ic)) = (cl.depth_at(u, v), cl.at(&cl.gray, u, v)) else { continue };
            if ((zc as f64) - qz).abs() <= 0.05 * qz {
                ok += 1;
                let d = ic as f64 - rl.gray[y * rl.w + x] as f64;
                sq += d * d;
            }
        }
    }
    (ok as f64 / valid.max(1) as f64, if ok > 0 { (sq / ok as f64).sqrt() } else { f64::INFINITY })
}

#[cfg(test)]
mod tests {
    use super::*;
    use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};

    #[test]
    fn aligns_generated_frames_with_noise_to_millimetres() {
        let cfg = SceneConfig {
            scene: SceneKind::Room,
            width: 128,
            height: 96,
            rate_hz: 10.0,
            noise: NoiseConfig::default(),
            ..Default::default()
        };
        let g = Generator::new(cfg).unwrap();
        let cam = g.camera();
        let (mut sum, mut worst, mut n) = (0.0, 0.0f64, 0);
        for k in (0..190).step_by(11) {
            let (a, b) = (g.render(k).unwrap(), g.render(k + 2).unwrap());
            let truth = b.pose.inverse().compose(&a.pose);
            let al = align(
                &Pyramid::new(&cam, &a.rgb, &a.depth, 3),
                &Pyramid::new(&cam, &b.rgb, &b.depth, 3),
                Pose::IDENTITY,
                &OdometryConfig::default(),
            );
            let (dt, dr) = truth.distance_to(&al.current_from_reference);
            assert!(dt < 0.02 && dr.to_degrees() < 0.5, "frames {k}->{}: {dt} m, {} deg", k + 2, dr.to_degrees());
            assert!(al.inlier_ratio > 0.5);
            sum += dt;
            worst = worst.max(dt);
            n += 1;
        }
        assert!(sum / (n as f64) < 0.006, "mean error {} m", sum / n as f64);
        let _ = worst;
    }

    #[test]
    fn solve6_inverts_a_known_system() {
        let mut a = [[0.0; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = if i == j { 4.0 + i as f64 } else { 0.5 / (1.0 + (i + j) as f64) };
            }
        }
        let x0 = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let b: Vec<f64> = (0..6).map(|i| (0..6).map(|j| a[i][j] * x0[j]).sum()).collect();
        let x = solve6(&a, &b.try_into().unwrap()).unwrap();
        for i in 0..6 {
            assert!((x[i] - x0[i]).abs() < 1e-12);
        }
    }
}
