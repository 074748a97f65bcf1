//! Conversions between the wire types and `newton-geom`'s, so that no
//! stage spells them out again.

use crate::pb;
use newton_geom::{Camera, Pose};

impl pb::Pose {
    pub fn from_pose(p: &Pose) -> pb::Pose {
        pb::Pose::from_array(p.to_tum())
    }

    /// None when not finite or the quaternion is degenerate; a
    /// non-unit quaternion is normalised.
    pub fn to_pose(&self) -> Option<Pose> {
        Pose::from_tum(self.to_array())
    }
}

impl pb::Camera {
    pub fn from_camera(c: &Camera) -> pb::Camera {
        pb::Camera { width: c.width, height: c.height, fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy }
    }

    pub fn to_camera(&self) -> Camera {
        Camera { width: self.width, height: self.height, fx: self.fx, fy: self.fy, cx: self.cx, cy: self.cy }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips() {
        let p = Pose::new(glam::DQuat::from_rotation_y(0.3), glam::DVec3::new(1.0, -2.0, 0.5));
        let q = pb::Pose::from_pose(&p).to_pose().unwrap();
        assert!(p.distance_to(&q).0 < 1e-12 && p.distance_to(&q).1 < 1e-12);
        assert_eq!(pb::Pose::default().to_pose(), None);
        let c = Camera { width: 4, height: 3, fx: 1.0, fy: 2.0, cx: 1.5, cy: 1.0 };
        assert_eq!(pb::Camera::from_camera(&c).to_camera(), c);
    }
}
