//! Builders for the Foxglove well-known messages that mirror our frames and
//! poses, so a recording opens in Foxglove Studio or Rerun with the camera,
//! its images and the trajectory.

use crate::foxglove as fg;
use crate::pb;

/// Name of the world frame in every transform we publish.
pub const WORLD_FRAME: &str = "world";
/// Name of the camera frame of the ingested stream.
pub const CAMERA_FRAME: &str = "camera";

pub fn timestamp(stamp_ns: u64) -> prost_types::Timestamp {
    prost_types::Timestamp { seconds: (stamp_ns / 1_000_000_000) as i64, nanos: (stamp_ns % 1_000_000_000) as i32 }
}

/// `rgb8` image of a frame.
pub fn color_image(stamp_ns: u64, camera: &pb::Camera, rgb: &[u8]) -> fg::RawImage {
    fg::RawImage {
        timestamp: Some(timestamp(stamp_ns)),
        frame_id: CAMERA_FRAME.into(),
        width: camera.width,
        height: camera.height,
        encoding: "rgb8".into(),
        step: camera.width * 3,
        data: rgb.to_vec(),
    }
}

/// `32FC1` depth image (metres, little endian) of a frame.
pub fn depth_image(stamp_ns: u64, camera: &pb::Camera, depth: &[u8]) -> fg::RawImage {
    fg::RawImage {
        timestamp: Some(timestamp(stamp_ns)),
        frame_id: CAMERA_FRAME.into(),
        width: camera.width,
        height: camera.height,
        encoding: "32FC1".into(),
        step: camera.width * 4,
        data: depth.to_vec(),
    }
}

/// Pinhole calibration with no distortion.
pub fn calibration(stamp_ns: u64, c: &pb::Camera) -> fg::CameraCalibration {
    fg::CameraCalibration {
        timestamp: Some(timestamp(stamp_ns)),
        frame_id: CAMERA_FRAME.into(),
        width: c.width,
        height: c.height,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

/// Transform world -> `child` (the pose of `child` in the world).
pub fn frame_transform(stamp_ns: u64, child: &str, pose: &pb::Pose) -> fg::FrameTransform {
    fg::FrameTransform {
        timestamp: Some(timestamp(stamp_ns)),
        parent_frame_id: WORLD_FRAME.into(),
        child_frame_id: child.into(),
        translation: Some(fg::Vector3 { x: pose.tx, y: pose.ty, z: pose.tz }),
        rotation: Some(fg::Quaternion { x: pose.qx, y: pose.qy, z: pose.qz, w: pose.qw }),
    }
}

/// A pose in the world frame.
pub fn pose_in_world(stamp_ns: u64, pose: &pb::Pose) -> fg::PoseInFrame {
    fg::PoseInFrame {
        timestamp: Some(timestamp(stamp_ns)),
        frame_id: WORLD_FRAME.into(),
        pose: Some(fg::Pose {
            position: Some(fg::Vector3 { x: pose.tx, y: pose.ty, z: pose.tz }),
            orientation: Some(fg::Quaternion { x: pose.qx, y: pose.qy, z: pose.qz, w: pose.qw }),
        }),
    }
}
