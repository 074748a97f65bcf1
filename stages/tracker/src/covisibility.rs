//! Covisibility by depth reprojection: the weight between keyframes A and B
//! is the fraction of A's sampled depth pixels that land inside B's image
//! with a depth B agrees with (so occluded or out-of-view points do not count).

use newton_geom::{Camera, Pose};

/// A keyframe's pose and a subsampled copy of its depth.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthKeyframe {
    pub id: u64,
    pose: Pose,
    camera: Camera,
    stride: u32,
    /// Depth at pixels (x * stride, y * stride), row-major.
    samples: Vec<f32>,
    cols: u32,
    rows: u32,
}

impl DepthKeyframe {
    pub fn new(id: u64, pose: Pose, camera: Camera, depth: &[f32], stride: u32) -> Self {
        let stride = stride.max(1);
        let cols = camera.width.div_ceil(stride);
        let rows = camera.height.div_ceil(stride);
        let mut samples = Vec::with_capacity((cols * rows) as usize);
        for r in 0..rows {
            for c in 0..cols {
                let i = (r * stride * camera.width + c * stride) as usize;
                samples.push(depth.get(i).copied().filter(|d| d.is_finite() && *d > 0.0).unwrap_or(0.0));
            }
        }
        DepthKeyframe { id, pose, camera, stride, samples, cols, rows }
    }

    fn depth_near(&self, u: f64, v: f64) -> f32 {
        let c = ((u / self.stride as f64).round() as i64).clamp(0, self.cols as i64 - 1) as u32;
        let r = ((v / self.stride as f64).round() as i64).clamp(0, self.rows as i64 - 1) as u32;
        self.samples[(r * self.cols + c) as usize]
    }

    /// Fraction of this keyframe's valid samples seen consistently by `other`.
    pub fn overlap_with(&self, other: &DepthKeyframe, tolerance: f64) -> f64 {
        let other_from_self = other.pose.inverse().compose(&self.pose);
        let (mut valid, mut seen) = (0u64, 0u64);
        for r in 0..self.rows {
            for c in 0..self.cols {
                let z = self.samples[(r * self.cols + c) as usize];
                if z <= 0.0 {
                    continue;
                }
                valid += 1;
                let p = self.camera.backproject((c * self.stride) as f64, (r * self.stride) as f64, z as f64);
                let Some((u, v, zo)) = other.camera.project(other_from_self.transform_point(p)) else { continue };
                if !other.camera.contains(u, v) {
                    continue;
                }
                let d = other.depth_near(u, v) as f64;
                if d > 0.0 && (zo - d).abs() <= tolerance * d {
                    seen += 1;
                }
            }
        }
        if valid == 0 {
            0.0
        } else {
            seen as f64 / valid as f64
        }
    }
}

/// [`DepthKeyframe`] in a serialisable form (tracker snapshots).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SavedKeyframe {
    id: u64,
    pose: [f64; 7],
    camera: (u32, u32, f64, f64, f64, f64),
    stride: u32,
    samples: Vec<f32>,
}

impl From<&DepthKeyframe> for SavedKeyframe {
    fn from(k: &DepthKeyframe) -> Self {
        let c = k.camera;
        SavedKeyframe { id: k.id, pose: k.pose.to_tum(), camera: (c.width, c.height, c.fx, c.fy, c.cx, c.cy), stride: k.stride, samples: k.samples.clone() }
    }
}

impl SavedKeyframe {
    pub fn restore(self) -> Option<DepthKeyframe> {
        let (width, height, fx, fy, cx, cy) = self.camera;
        let camera = Camera { width, height, fx, fy, cx, cy };
        let stride = self.stride.max(1);
        let (cols, rows) = (width.div_ceil(stride), height.div_ceil(stride));
        if self.samples.len() != (cols * rows) as usize {
            return None;
        }
        Some(DepthKeyframe { id: self.id, pose: Pose::from_tum(self.pose)?, camera, stride, samples: self.samples, cols, rows })
    }
}
