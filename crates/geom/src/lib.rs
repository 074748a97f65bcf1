//! Geometry shared by every stage: rigid transforms (SE(3)), pinhole
//! cameras, and depth conversions. Poses are `world_from_camera`
//! (p_world = R p_camera + t) and cameras use the OpenCV convention
//! (x right, y down, z forward), and trajectory evaluation ([`trajectory`]:
//! TUM files, association, ATE and RPE), and triangle meshes ([`mesh`]:
//! PLY files, accuracy and completion). No message or bus lives here.

pub mod mesh;
pub mod trajectory;
pub mod tsdf;

use glam::{DMat3, DQuat, DVec3};

/// A rigid transform `a_from_b`: rotation then translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: DQuat,
    pub translation: DVec3,
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

impl Pose {
    pub const IDENTITY: Pose = Pose { rotation: DQuat::IDENTITY, translation: DVec3::ZERO };

    pub fn new(rotation: DQuat, translation: DVec3) -> Pose {
        Pose { rotation: rotation.normalize(), translation }
    }

    /// From TUM order `tx ty tz qx qy qz qw`. None if not finite or the
    /// quaternion is degenerate.
    pub fn from_tum(v: [f64; 7]) -> Option<Pose> {
        if v.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let q = DQuat::from_xyzw(v[3], v[4], v[5], v[6]);
        if q.length() < 1e-6 {
            return None;
        }
        Some(Pose::new(q, DVec3::new(v[0], v[1], v[2])))
    }

    /// Exactly the pose whose [`Pose::to_tum`] is `v`, not renormalised
    /// (restoring a saved state bit for bit); `v` must come from `to_tum`.
    pub fn from_tum_exact(v: [f64; 7]) -> Pose {
        Pose { rotation: DQuat::from_xyzw(v[3], v[4], v[5], v[6]), translation: DVec3::new(v[0], v[1], v[2]) }
    }

    /// To TUM order `tx ty tz qx qy qz qw`.
    pub fn to_tum(&self) -> [f64; 7] {
        let (t, q) = (self.translation, self.rotation);
        [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
    }

    /// From a row-major 3x4 or 4x4 matrix. None if not finite or not a rotation.
    pub fn from_rows(m: &[[f64; 4]; 3]) -> Option<Pose> {
        if m.iter().flatten().any(|x| !x.is_finite()) {
            return None;
        }
        let r = DMat3::from_cols(
            DVec3::new(m[0][0], m[1][0], m[2][0]),
            DVec3::new(m[0][1], m[1][1], m[2][1]),
            DVec3::new(m[0][2], m[1][2], m[2][2]),
        );
        let orth = (r.transpose() * r - DMat3::IDENTITY).to_cols_array().iter().map(|x| x.abs()).fold(0.0, f64::max);
        if orth > 1e-3 || r.determinant() < 0.0 {
            return None;
        }
        Some(Pose::new(DQuat::from_mat3(&r), DVec3::new(m[0][3], m[1][3], m[2][3])))
    }

    pub fn inverse(&self) -> Pose {
        let inv = self.rotation.inverse();
        Pose { rotation: inv, translation: -(inv * self.translation) }
    }

    /// `self * other`: (a_from_b) * (b_from_c) = a_from_c.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            rotation: (self.rotation * other.rotation).normalize(),
            translation: self.rotation * other.translation + self.translation,
        }
    }

    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// Rotation angle in radians.
    pub fn angle(&self) -> f64 {
        let w = self.rotation.w.abs().min(1.0);
        2.0 * w.acos()
    }

    /// Translation distance (m) and rotation angle (rad) of `self^-1 * other`.
    pub fn distance_to(&self, other: &Pose) -> (f64, f64) {
        let rel = self.inverse().compose(other);
        (rel.translation.length(), rel.angle())
    }
}

/// Pinhole intrinsics of an undistorted image.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Camera {
    /// Camera-frame point of pixel (u, v) at z-depth `z`.
    pub fn backproject(&self, u: f64, v: f64, z: f64) -> DVec3 {
        DVec3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z)
    }

    /// Pixel coordinates and z of a camera-frame point (None behind the camera).
    pub fn project(&self, p: DVec3) -> Option<(f64, f64, f64)> {
        (p.z > 1e-9).then(|| (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy, p.z))
    }

    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64
    }

    /// Unit-z ray direction through pixel centre (u, v): its length is the
    /// factor from z-depth to distance along the ray.
    pub fn ray(&self, u: f64, v: f64) -> DVec3 {
        DVec3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Intrinsics after scaling the image by `sx`, `sy` to `width` x `height`.
    pub fn scaled(&self, width: u32, height: u32) -> Camera {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Camera {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
        }
    }

    /// Intrinsics after cropping `px` pixels from every edge.
    pub fn cropped(&self, px: u32) -> Camera {
        Camera {
            width: self.width - 2 * px,
            height: self.height - 2 * px,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx - px as f64,
            cy: self.cy - px as f64,
        }
    }
}

/// Converts z-depth to distance along the pixel's ray.
pub fn z_to_ray_distance(camera: &Camera, u: f64, v: f64, z: f64) -> f64 {
    camera.ray(u, v).length() * z
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compose_inverse_and_tum_round_trip() {
        let a = Pose::from_tum([1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.9]).unwrap();
        let id = a.compose(&a.inverse());
        assert!(id.translation.length() < 1e-12 && id.angle() < 1e-7);
        let b = Pose::from_tum(a.to_tum()).unwrap();
        assert!(a.distance_to(&b).0 < 1e-12);
        assert!(Pose::from_tum([f64::NEG_INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).is_none());
    }

    #[test]
    fn project_backproject_and_ray_distance() {
        let c = Camera { width: 640, height: 480, fx: 500.0, fy: 510.0, cx: 320.0, cy: 240.0 };
        let p = c.backproject(100.0, 50.0, 2.0);
        let (u, v, z) = c.project(p).unwrap();
        assert!((u - 100.0).abs() < 1e-9 && (v - 50.0).abs() < 1e-9 && (z - 2.0).abs() < 1e-12);
        assert!((z_to_ray_distance(&c, 100.0, 50.0, 2.0) - p.length()).abs() < 1e-12);
        let m = [[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0]];
        let r = Pose::from_rows(&m).unwrap();
        let q = r.transform_point(DVec3::X);
        assert!((q - DVec3::new(1.0, 3.0, 3.0)).length() < 1e-9);
    }
}
