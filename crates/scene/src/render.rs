//! Ray tracing of a [`Scene`] through a pinhole camera.
//!
//! One ray per pixel centre gives the exact z-depth (the ray direction has
//! camera-frame z = 1, so the ray parameter of the hit *is* the z-depth),
//! the incidence cosine and the surface id; colour is either that ray's
//! shading or the mean of four rays at (+-1/4, +-1/4) pixel offsets (2x2
//! supersampling). Shading is `texture * tint * (ambient + lights)`,
//! Lambertian, without shadows; textures are sampled trilinearly from a mip
//! pyramid chosen by the pixel footprint (bilinear within a level, with
//! wrap-around), which keeps distant textures from aliasing.
//!
//! Rows are split across threads; every pixel is a pure function of the
//! scene, camera and pose, so the result does not depend on the thread count.

use glam::DVec3;
use newton_geom::{Camera, Pose};

use crate::scene::{Hit, Light, Scene};

/// Surface id of a pixel whose ray hit nothing.
pub const NO_SURFACE: u32 = u32::MAX;

/// How to trace a view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// 2x2 supersampled colour (depth still from the centre ray).
    pub supersample: bool,
    /// Largest z-depth (m) a ray looks for a surface.
    pub max_depth: f64,
    /// Worker threads; 0 = all available cores.
    pub threads: usize,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { supersample: true, max_depth: 100.0, threads: 0 }
    }
}

/// A noise-free view, row-major, `width * height` entries each.
#[derive(Debug, Clone, PartialEq)]
pub struct RawView {
    pub width: u32,
    pub height: u32,
    /// Linear-intensity colour in [0, 1] (clamped).
    pub rgb: Vec<[f32; 3]>,
    /// Exact z-depth (m); 0 where nothing was hit.
    pub depth: Vec<f32>,
    /// |cos| of the angle between the centre ray and the surface normal; 0
    /// where nothing was hit.
    pub cos_incidence: Vec<f32>,
    /// Which face the centre ray hit ([`NO_SURFACE`] for none).
    pub surface: Vec<u32>,
}

#[derive(Debug, Clone, Copy)]
struct Px {
    rgb: [f32; 3],
    depth: f32,
    cos: f32,
    surface: u32,
}

const EMPTY: Px = Px { rgb: [0.0; 3], depth: 0.0, cos: 0.0, surface: NO_SURFACE };

impl Scene {
    /// Shaded colour of a hit seen along `dir` from a camera with focal
    /// length `fx` (pixels); `spacing` is the sample spacing in pixels.
    fn shade(&self, hit: &Hit, dir: DVec3, fx: f64, spacing: f64) -> [f32; 3] {
        let m = &hit.material;
        let base = match m.texture {
            None => [1.0f32; 3],
            Some(id) => {
                let tex = self.textures().get(id);
                let (tw, _) = tex.size();
                let cos = (hit.normal.dot(dir).abs() / dir.length()).max(0.02);
                // Footprint of one sample on the surface (geometric mean of
                // its two axes) over the size of one texel.
                let footprint = hit.t * spacing / fx / cos.sqrt();
                let texel = m.scale / tw as f64;
                let lod = (footprint / texel).max(1e-12).log2().max(0.0);
                tex.sample(hit.uv_m.0 / m.scale, hit.uv_m.1 / (m.scale * tex.aspect()), lod)
            }
        };
        let mut light = self.ambient();
        for l in self.lights() {
            match *l {
                Light::Directional { towards_light, intensity } => {
                    light += intensity * hit.normal.dot(towards_light).max(0.0) as f32;
                }
                Light::Point { position, intensity, radius } => {
                    let d = position - hit.point;
                    let d2 = d.length_squared();
                    if d2 > 1e-12 {
                        let c = hit.normal.dot(d) / d2.sqrt();
                        if c > 0.0 {
                            light += intensity * (c / (1.0 + d2 / (radius * radius))) as f32;
                        }
                    }
                }
            }
        }
        let mut out = [0.0f32; 3];
        for k in 0..3 {
            out[k] = (base[k] * m.tint[k] * light).clamp(0.0, 1.0);
        }
        out
    }

    fn trace_pixel(&self, camera: &Camera, pose: &Pose, opts: &RenderOptions, u: f64, v: f64) -> Px {
        let origin = pose.translation;
        let ray = |du: f64, dv: f64| pose.rotation * camera.ray(u + du, v + dv);
        let dir = ray(0.0, 0.0);
        let centre = self.intersect(origin, dir, 1e-9, opts.max_depth);
        let mut px = EMPTY;
        if let Some(h) = &centre {
            px.depth = h.t as f32;
            px.cos = (h.normal.dot(dir).abs() / dir.length()) as f32;
            px.surface = h.surface;
        }
        if opts.supersample {
            let mut acc = [0.0f32; 3];
            for (du, dv) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                let d = ray(du, dv);
                if let Some(h) = self.intersect(origin, d, 1e-9, opts.max_depth) {
                    let c = self.shade(&h, d, camera.fx, 0.5);
                    for k in 0..3 {
                        acc[k] += 0.25 * c[k];
                    }
                }
            }
            px.rgb = acc;
        } else if let Some(h) = &centre {
            px.rgb = self.shade(h, dir, camera.fx, 1.0);
        }
        px
    }

    /// Traces the view of `camera` at `pose` (world_from_camera).
    pub fn trace(&self, camera: &Camera, pose: &Pose, opts: &RenderOptions) -> RawView {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut px = vec![EMPTY; w * h];
        let threads =
            if opts.threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { opts.threads }
                .clamp(1, h.max(1));
        let rows_per = h.div_ceil(threads).max(1);
        let render_rows = |row0: usize, out: &mut [Px]| {
            for (i, p) in out.iter_mut().enumerate() {
                let (x, y) = (i % w, row0 + i / w);
                *p = self.trace_pixel(camera, pose, opts, x as f64, y as f64);
            }
        };
        if threads == 1 || w == 0 {
            render_rows(0, &mut px);
        } else {
            std::thread::scope(|s| {
                for (chunk, out) in px.chunks_mut(rows_per * w).enumerate() {
                    let render_rows = &render_rows;
                    s.spawn(move || render_rows(chunk * rows_per, out));
                }
            });
        }
        RawView {
            width: camera.width,
            height: camera.height,
            rgb: px.iter().map(|p| p.rgb).collect(),
            depth: px.iter().map(|p| p.depth).collect(),
            cos_incidence: px.iter().map(|p| p.cos).collect(),
            surface: px.iter().map(|p| p.surface).collect(),
        }
    }
}
