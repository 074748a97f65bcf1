//! The RGB-D sensor model applied to a noise-free [`RawView`].
//!
//! Depth, in this order: no return beyond `max_range_m` (z-depth), at
//! grazing incidence (angle between ray and normal over `grazing_max_deg`),
//! and on the far side of an occlusion edge (a 4-neighbour on a different
//! face is nearer by more than `edge_jump_m`, the shadow a structured-light
//! or ToF sensor leaves behind a foreground edge); surviving depths get
//! Gaussian noise with std `depth_k * z^2` (Kinect-like axial noise).
//! Colour: a global exposure gain `1 + a (0.7 sin(2 pi t / P + p1) + 0.3
//! sin(2 pi t / (0.37 P) + p2))` varying slowly with the frame time, then
//! Gaussian noise of `color_std` (8-bit units) per channel, rounding and
//! clamping to 0..=255.
//!
//! Every random number is keyed by (seed, purpose, frame, pixel), so a frame
//! is the same whatever order or thread renders it.

use serde::{Deserialize, Serialize};

use crate::render::RawView;
use newton_rng::{bits, gaussian, unit, Purpose};

/// Sensor imperfections; each can be switched off (0 or `None`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoiseConfig {
    /// Depth noise std = `depth_k * z^2` (m); 0 = off.
    pub depth_k: f64,
    /// No depth where the incidence angle exceeds this (degrees).
    pub grazing_max_deg: Option<f64>,
    /// No depth behind an occlusion edge deeper than this (m).
    pub edge_jump_m: Option<f64>,
    /// No depth beyond this z-depth (m).
    pub max_range_m: Option<f64>,
    /// Colour noise std in 8-bit units; 0 = off.
    pub color_std: f64,
    /// Relative exposure gain amplitude (0.08 = +-8 %); 0 = off.
    pub exposure_amplitude: f64,
    /// Period of the slow exposure component (s).
    pub exposure_period_s: f64,
}

impl Default for NoiseConfig {
    /// A Kinect-like sensor.
    fn default() -> Self {
        NoiseConfig {
            depth_k: 0.0012,
            grazing_max_deg: Some(75.0),
            edge_jump_m: Some(0.1),
            max_range_m: Some(8.0),
            color_std: 2.0,
            exposure_amplitude: 0.08,
            exposure_period_s: 8.0,
        }
    }
}

impl NoiseConfig {
    /// A perfect sensor: exact depth everywhere a surface is hit.
    pub fn off() -> NoiseConfig {
        NoiseConfig {
            depth_k: 0.0,
            grazing_max_deg: None,
            edge_jump_m: None,
            max_range_m: None,
            color_std: 0.0,
            exposure_amplitude: 0.0,
            exposure_period_s: 8.0,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !nonneg(self.depth_k) {
            return Err(format!("noise.depth_k must be >= 0, got {}", self.depth_k));
        }
        if let Some(g) = self.grazing_max_deg {
            if !(g.is_finite() && g > 0.0 && g <= 90.0) {
                return Err(format!("noise.grazing_max_deg must be in (0, 90], got {g}"));
            }
        }
        if let Some(e) = self.edge_jump_m {
            if !(e.is_finite() && e > 0.0) {
                return Err(format!("noise.edge_jump_m must be > 0, got {e}"));
            }
        }
        if let Some(r) = self.max_range_m {
            if !(r.is_finite() && r > 0.0) {
                return Err(format!("noise.max_range_m must be > 0, got {r}"));
            }
        }
        if !nonneg(self.color_std) || !nonneg(self.exposure_amplitude) || self.exposure_amplitude >= 1.0 {
            return Err("noise.color_std must be >= 0 and noise.exposure_amplitude in [0, 1)".into());
        }
        if !(self.exposure_period_s.is_finite() && self.exposure_period_s > 0.0) {
            return Err("noise.exposure_period_s must be > 0".into());
        }
        Ok(())
    }

    /// Exposure gain at time `t` (s) for `seed`.
    pub fn exposure_gain(&self, seed: u64, t: f64) -> f64 {
        if self.exposure_amplitude == 0.0 {
            return 1.0;
        }
        let p1 = std::f64::consts::TAU * unit(bits(seed, Purpose::Exposure, [0, 0]));
        let p2 = std::f64::consts::TAU * unit(bits(seed, Purpose::Exposure, [0, 1]));
        let w = std::f64::consts::TAU / self.exposure_period_s;
        1.0 + self.exposure_amplitude * (0.7 * (w * t + p1).sin() + 0.3 * (w * t / 0.37 + p2).sin())
    }

    /// Applies the model to frame `frame` (taken at `t` seconds): returns
    /// RGB8 (row-major, 3 bytes a pixel) and z-depth in metres (0 = none).
    pub fn apply(&self, seed: u64, frame: u64, t: f64, raw: &RawView) -> (Vec<u8>, Vec<f32>) {
        let (w, h) = (raw.width as usize, raw.height as usize);
        let n = w * h;
        let cos_min = self.grazing_max_deg.map(|g| g.to_radians().cos() as f32);
        let mut depth = Vec::with_capacity(n);
        for i in 0..n {
            let z = raw.depth[i];
            let mut keep = z > 0.0;
            if let Some(r) = self.max_range_m {
                keep &= (z as f64) <= r;
            }
            if let Some(c) = cos_min {
                keep &= raw.cos_incidence[i] >= c;
            }
            if let (true, Some(jump)) = (keep, self.edge_jump_m) {
                let (x, y) = (i % w, i / w);
                let mut neighbours = [None; 4];
                if x > 0 {
                    neighbours[0] = Some(i - 1);
                }
                if x + 1 < w {
                    neighbours[1] = Some(i + 1);
                }
                if y > 0 {
                    neighbours[2] = Some(i - w);
                }
                if y + 1 < h {
                    neighbours[3] = Some(i + w);
                }
                for j in neighbours.into_iter().flatten() {
                    let zn = raw.depth[j];
                    if zn > 0.0 && raw.surface[j] != raw.surface[i] && (z - zn) as f64 > jump {
                        keep = false;
                    }
                }
            }
            let out = if !keep {
                0.0
            } else if self.depth_k > 0.0 {
                let zf = z as f64;
                let g = gaussian(seed, Purpose::DepthNoise, [frame, i as u64]);
                (zf + self.depth_k * zf * zf * g).max(1e-3) as f32
            } else {
                z
            };
            depth.push(out);
        }
        let gain = self.exposure_gain(seed, t) as f32;
        let mut rgb = Vec::with_capacity(3 * n);
        for (i, c) in raw.rgb.iter().enumerate() {
            for (k, &v) in c.iter().enumerate() {
                let mut x = v * gain * 255.0;
                if self.color_std > 0.0 {
                    x += (self.color_std * gaussian(seed, Purpose::ColorNoise, [frame, (3 * i + k) as u64])) as f32;
                }
                rgb.push(x.round().clamp(0.0, 255.0) as u8);
            }
        }
        (rgb, depth)
    }
}
