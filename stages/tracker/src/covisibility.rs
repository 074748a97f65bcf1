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

    /// The pose covisibility is computed with (the tracker's estimate).
    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// Moves the keyframe (after a pose-graph correction).
    pub fn set_pose(&mut self, pose: Pose) {
        self.pose = pose;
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
    /// The pose's bits (JSON numbers would not round-trip every f64).
    pose: [u64; 7],
    /// width, height and the bits of fx, fy, cx, cy.
    camera: (u32, u32, u64, u64, u64, u64),
    stride: u32,
    samples: Vec<f32>,
}

impl From<&DepthKeyframe> for SavedKeyframe {
    fn from(k: &DepthKeyframe) -> Self {
        let c = k.camera;
        SavedKeyframe {
            id: k.id,
            pose: pose_to_bits(&k.pose),
            camera: (c.width, c.height, c.fx.to_bits(), c.fy.to_bits(), c.cx.to_bits(), c.cy.to_bits()),
            stride: k.stride,
            samples: k.samples.clone(),
        }
    }
}

impl SavedKeyframe {
    pub fn restore(self) -> Option<DepthKeyframe> {
        let (width, height, fx, fy, cx, cy) = self.camera;
        let camera = Camera {
            width,
            height,
            fx: f64::from_bits(fx),
            fy: f64::from_bits(fy),
            cx: f64::from_bits(cx),
            cy: f64::from_bits(cy),
        };
        let stride = self.stride.max(1);
        let (cols, rows) = (width.div_ceil(stride), height.div_ceil(stride));
        if self.samples.len() != (cols * rows) as usize {
            return None;
        }
        Some(DepthKeyframe {
            id: self.id,
            pose: pose_from_bits(self.pose)?,
            camera,
            stride,
            samples: self.samples,
            cols,
            rows,
        })
    }
}

/// A pose as the bit patterns of `tx ty tz qx qy qz qw`, for snapshots that
/// must restore it exactly.
pub fn pose_to_bits(p: &Pose) -> [u64; 7] {
    p.to_tum().map(f64::to_bits)
}

/// The exact pose of [`pose_to_bits`] (not renormalised); None if not finite
/// or the quaternion is degenerate.
pub fn pose_from_bits(bits: [u64; 7]) -> Option<Pose> {
    let v = bits.map(f64::from_bits);
    Pose::from_tum(v)?;
    Some(Pose {
        rotation: glam::DQuat::from_xyzw(v[3], v[4], v[5], v[6]),
        translation: glam::DVec3::new(v[0], v[1], v[2]),
    })
}
