//! Strict encoding and decoding of NEWTON messages.
//!
//! prost alone accepts unknown fields and silently drops them; here a
//! message must re-encode to exactly the bytes it came from, carry a
//! `Header` of the current schema version, and hold image buffers whose
//! sizes match their dimensions. Every error names the topic and, when the
//! header could be read, the sequence number.

use crate::pb;
use std::fmt;

/// A NEWTON message: a prost message that starts with a `Header`.
pub trait Message: prost::Message + Default {
    fn header(&self) -> Option<&pb::Header>;
    /// Checks invariants prost cannot express (buffer sizes and such).
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
    /// Undoes a wire-only layout after validation (a frame's pixel filter),
    /// so every program gets the message in its plain form.
    fn unpack(&mut self) {}
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct DecodeError {
    pub topic: String,
    pub seq: Option<u64>,
    pub reason: String,
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.seq {
            Some(seq) => write!(f, "{} seq {}: {}", self.topic, seq, self.reason),
            None => write!(f, "{}: {}", self.topic, self.reason),
        }
    }
}

/// Encodes a message (prost's canonical encoding).
pub fn encode<M: prost::Message>(msg: &M) -> Vec<u8> {
    msg.encode_to_vec()
}

/// Decodes `bytes` received on `topic` as `M`, strictly.
pub fn decode<M: Message>(topic: &str, bytes: &[u8]) -> Result<M, DecodeError> {
    let err = |seq: Option<u64>, reason: String| DecodeError { topic: topic.to_string(), seq, reason };
    let msg = M::decode(bytes).map_err(|e| err(None, format!("not a valid protobuf message: {e}")))?;
    let header = msg.header().ok_or_else(|| err(None, "message has no header".into()))?;
    let seq = Some(header.seq);
    if header.schema_version != crate::SCHEMA_VERSION {
        return Err(err(
            seq,
            format!("schema version {} (this program reads version {})", header.schema_version, crate::SCHEMA_VERSION),
        ));
    }
    let len = msg.encoded_len();
    if len != bytes.len() {
        return Err(err(
            seq,
            format!(
                "{} bytes, of which only {len} are known fields (unknown fields, duplicates or trailing bytes)",
                bytes.len()
            ),
        ));
    }
    msg.validate().map_err(|reason| err(seq, reason))?;
    let mut msg = msg;
    msg.unpack();
    Ok(msg)
}

/// Decodes only the `Header` of any NEWTON message (field 1 of every one).
pub fn decode_header(topic: &str, bytes: &[u8]) -> Result<pb::Header, DecodeError> {
    #[derive(Clone, PartialEq, prost::Message)]
    struct HeaderOnly {
        #[prost(message, optional, tag = "1")]
        header: Option<pb::Header>,
    }
    let m = <HeaderOnly as prost::Message>::decode(bytes).map_err(|e| DecodeError {
        topic: topic.to_string(),
        seq: None,
        reason: format!("not a valid protobuf message: {e}"),
    })?;
    m.header.ok_or_else(|| DecodeError { topic: topic.to_string(), seq: None, reason: "message has no header".into() })
}

/// The camera is present and not empty, and `rgb` (and `depth`, f32 a
/// pixel, when given) has its size.
fn check_image(what: &str, camera: Option<&pb::Camera>, rgb: &[u8], depth: Option<&[u8]>) -> Result<(), String> {
    let cam = camera.ok_or_else(|| format!("{what} has no camera"))?;
    let pixels = cam.width as usize * cam.height as usize;
    if pixels == 0 {
        return Err(format!("{what} has an empty image ({}x{})", cam.width, cam.height));
    }
    if rgb.len() != pixels * 3 {
        return Err(format!("rgb has {} bytes, expected {} ({}x{}x3)", rgb.len(), pixels * 3, cam.width, cam.height));
    }
    let Some(depth) = depth else { return Ok(()) };
    if depth.len() != pixels * 4 {
        return Err(format!(
            "depth has {} bytes, expected {} ({}x{} f32)",
            depth.len(),
            pixels * 4,
            cam.width,
            cam.height
        ));
    }
    Ok(())
}

macro_rules! with_header {
    ($($t:ident),*) => {
        $( impl Message for pb::$t {
            fn header(&self) -> Option<&pb::Header> { self.header.as_ref() }
        } )*
    };
}

with_header!(
    IngestStatus,
    TrackerStatus,
    Assignment,
    TrainerSnapshot,
    TrainerProgress,
    RenderRequest,
    ViewMetrics,
    MetricsSummary,
    Watermark
);

/// Farthest position a pose may hold, in metres (beyond the Earth's
/// circumference: room for any geo-referenced world frame, none for a
/// forged 1e30).
pub const MAX_POSITION_M: f64 = 1e8;

/// A pose must be finite, within [`MAX_POSITION_M`] of the origin, with a
/// rotation quaternion of about unit norm (0.5 to 2 is accepted; readers
/// normalise it).
fn check_pose(what: &str, p: &pb::Pose) -> Result<(), String> {
    let v = [p.tx, p.ty, p.tz, p.qx, p.qy, p.qz, p.qw];
    if v.iter().any(|x| !x.is_finite()) {
        return Err(format!("{what} is not finite: {v:?}"));
    }
    let distance = (p.tx * p.tx + p.ty * p.ty + p.tz * p.tz).sqrt();
    if distance > MAX_POSITION_M {
        return Err(format!("{what} is {distance:e} m from the origin (at most {MAX_POSITION_M:e})"));
    }
    let norm = (p.qx * p.qx + p.qy * p.qy + p.qz * p.qz + p.qw * p.qw).sqrt();
    if !(0.5..=2.0).contains(&norm) {
        return Err(format!("{what} has a rotation quaternion of norm {norm} (must be about 1)"));
    }
    Ok(())
}

impl Message for pb::Keyframe {
    fn header(&self) -> Option<&pb::Header> {
        self.header.as_ref()
    }
    fn validate(&self) -> Result<(), String> {
        self.pose.as_ref().map_or(Ok(()), |p| check_pose(&format!("keyframe {} pose", self.keyframe_id), p))
    }
}

impl Message for pb::PoseSnapshot {
    fn header(&self) -> Option<&pb::Header> {
        self.header.as_ref()
    }
    fn validate(&self) -> Result<(), String> {
        for kp in &self.poses {
            if let Some(p) = &kp.pose {
                check_pose(&format!("keyframe {} pose", kp.keyframe_id), p)?;
            }
        }
        Ok(())
    }
}

impl Message for pb::ModelCreated {
    fn header(&self) -> Option<&pb::Header> {
        self.header.as_ref()
    }
    fn validate(&self) -> Result<(), String> {
        self.anchor_pose.as_ref().map_or(Ok(()), |p| check_pose(&format!("model {} anchor pose", self.model_id), p))
    }
}

impl Message for pb::RgbdFrame {
    fn header(&self) -> Option<&pb::Header> {
        self.header.as_ref()
    }
    fn validate(&self) -> Result<(), String> {
        if self.depth_u16.is_empty() {
            check_image("frame", self.camera.as_ref(), &self.rgb, Some(&self.depth))?;
        } else {
            if !self.depth.is_empty() {
                return Err("frame carries both f32 depth and depth_u16: one of them must be empty".into());
            }
            if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
                return Err(format!(
                    "depth_scale {} with depth_u16: must be positive metres per unit",
                    self.depth_scale
                ));
            }
            // The u16 plane has the size of an f32 one at half the pixels.
            let pixels = self.camera.as_ref().map_or(0, |c| c.width as usize * c.height as usize);
            if self.depth_u16.len() != 2 * pixels {
                return Err(format!(
                    "depth_u16 has {} bytes, expected {} (2 a pixel)",
                    self.depth_u16.len(),
                    2 * pixels
                ));
            }
            check_image("frame", self.camera.as_ref(), &self.rgb, None)?;
        }
        if pb::PixelFilter::try_from(self.pixel_filter).is_err() {
            return Err(format!("pixel_filter {} is not one this program knows (0: none, 1: up)", self.pixel_filter));
        }
        self.gt_pose.as_ref().map_or(Ok(()), |p| check_pose("ground-truth pose", p))
    }
    fn unpack(&mut self) {
        if self.pixel_filter == pb::PixelFilter::Up as i32 {
            let width = self.camera.as_ref().map_or(0, |c| c.width as usize);
            unfilter_up_u8(&mut self.rgb, 3 * width);
            unfilter_up_u16(&mut self.depth_u16, width);
            self.pixel_filter = pb::PixelFilter::None as i32;
        }
    }
}

/// Applies PNG's Up filter to a plain frame's rgb and 16-bit depth (see
/// `PixelFilter` in messages.proto); [`decode`] undoes it. Smooth images
/// then compress to about two thirds of their plain size, at twice the
/// speed (zstd level 1 on real 640x480 frames).
pub fn filter_frame_up(frame: &mut pb::RgbdFrame) {
    if frame.pixel_filter != pb::PixelFilter::None as i32 {
        return;
    }
    let width = frame.camera.as_ref().map_or(0, |c| c.width as usize);
    filter_up_u8(&mut frame.rgb, 3 * width);
    filter_up_u16(&mut frame.depth_u16, width);
    frame.pixel_filter = pb::PixelFilter::Up as i32;
}

// Bottom to top, so each row is taken from the row above while it is
// still plain; the loops over a row's bytes vectorise.
fn filter_up_u8(data: &mut [u8], stride: usize) {
    if stride == 0 {
        return;
    }
    let rows = data.len() / stride;
    for r in (1..rows).rev() {
        let (above, row) = data.split_at_mut(r * stride);
        for (b, a) in row[..stride].iter_mut().zip(&above[(r - 1) * stride..]) {
            *b = b.wrapping_sub(*a);
        }
    }
}

fn unfilter_up_u8(data: &mut [u8], stride: usize) {
    if stride == 0 {
        return;
    }
    let rows = data.len() / stride;
    for r in 1..rows {
        let (above, row) = data.split_at_mut(r * stride);
        for (b, a) in row[..stride].iter_mut().zip(&above[(r - 1) * stride..]) {
            *b = b.wrapping_add(*a);
        }
    }
}

/// The same over little-endian u16 values, `width` of them a row.
fn filter_up_u16(data: &mut [u8], width: usize) {
    let stride = 2 * width;
    if stride == 0 {
        return;
    }
    let rows = data.len() / stride;
    for r in (1..rows).rev() {
        let (above, row) = data.split_at_mut(r * stride);
        for (b, a) in row[..stride].chunks_exact_mut(2).zip(above[(r - 1) * stride..].chunks_exact(2)) {
            let v = u16::from_le_bytes([b[0], b[1]]).wrapping_sub(u16::from_le_bytes([a[0], a[1]]));
            b.copy_from_slice(&v.to_le_bytes());
        }
    }
}

fn unfilter_up_u16(data: &mut [u8], width: usize) {
    let stride = 2 * width;
    if stride == 0 {
        return;
    }
    let rows = data.len() / stride;
    for r in 1..rows {
        let (above, row) = data.split_at_mut(r * stride);
        for (b, a) in row[..stride].chunks_exact_mut(2).zip(above[(r - 1) * stride..].chunks_exact(2)) {
            let v = u16::from_le_bytes([b[0], b[1]]).wrapping_add(u16::from_le_bytes([a[0], a[1]]));
            b.copy_from_slice(&v.to_le_bytes());
        }
    }
}

impl Message for pb::RenderedView {
    fn header(&self) -> Option<&pb::Header> {
        self.header.as_ref()
    }
    fn validate(&self) -> Result<(), String> {
        check_image("view", self.camera.as_ref(), &self.rgb, Some(&self.depth))
    }
}

/// Reads a little-endian f32 depth buffer.
pub fn depth_from_bytes(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// A frame's z-depth in metres, from whichever plane carries it.
pub fn frame_depth(frame: &pb::RgbdFrame) -> Vec<f32> {
    if frame.depth_u16.is_empty() {
        depth_from_bytes(&frame.depth)
    } else {
        let scale = frame.depth_scale;
        frame.depth_u16.chunks_exact(2).map(|c| depth_of_unit(u16::from_le_bytes([c[0], c[1]]), scale)).collect()
    }
}

/// Metres of a 16-bit depth value (0: unmeasured), as every reader of
/// 16-bit depth computes them.
#[inline]
pub fn depth_of_unit(value: u16, scale: f64) -> f32 {
    if value == 0 {
        0.0
    } else {
        (f64::from(value) * scale) as f32
    }
}

/// The 16-bit plane of `depth` (metres) in units of `scale`, when it holds
/// exactly: every value 0 or [`depth_of_unit`] of some u16, so the frame
/// reads back bit for bit. `None` otherwise (resized or f32 depth).
pub fn pack_depth(depth: &[f32], scale: f64) -> Option<Vec<u8>> {
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let mut out = Vec::with_capacity(2 * depth.len());
    for &d in depth {
        let unit = if d.to_bits() == 0 {
            0
        } else {
            let u = (f64::from(d) / scale).round();
            if !(1.0..=65535.0).contains(&u) || depth_of_unit(u as u16, scale).to_bits() != d.to_bits() {
                return None;
            }
            u as u16
        };
        out.extend_from_slice(&unit.to_le_bytes());
    }
    Some(out)
}

/// Writes a depth image as little-endian f32 bytes.
pub fn depth_to_bytes(depth: &[f32]) -> Vec<u8> {
    depth.iter().flat_map(|d| d.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_up_filter_stores_row_differences_and_decoding_restores_the_pixels() {
        // 2x3 pixels; rgb 6 bytes a row, depth 2 u16 a row.
        let rgb: Vec<u8> = vec![10, 20, 30, 40, 50, 60, 11, 19, 30, 0, 255, 61, 12, 18, 30, 1, 0, 62];
        let units: [u16; 6] = [1000, 2000, 999, 2001, 65535, 0];
        let depth_u16: Vec<u8> = units.iter().flat_map(|u| u.to_le_bytes()).collect();
        let plain = pb::RgbdFrame {
            header: Some(header(0)),
            camera: Some(pb::Camera { width: 2, height: 3, fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0 }),
            rgb: rgb.clone(),
            depth_u16: depth_u16.clone(),
            depth_scale: 0.001,
            ..Default::default()
        };
        let mut filtered = plain.clone();
        filter_frame_up(&mut filtered);
        assert_eq!(filtered.pixel_filter, pb::PixelFilter::Up as i32);
        // Row 0 as it is; row 1 = row 1 - row 0 (mod 256), row 2 = row 2 - row 1.
        assert_eq!(filtered.rgb, vec![10, 20, 30, 40, 50, 60, 1, 255, 0, 216, 205, 1, 1, 255, 0, 1, 1, 1]);
        let diffs: Vec<u16> = filtered.depth_u16.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        assert_eq!(diffs, vec![1000, 2000, 65535, 1, 64536, 63535]);
        // Filtering twice is a no-op: the frame says it is filtered.
        let mut again = filtered.clone();
        filter_frame_up(&mut again);
        assert_eq!(again, filtered);
        let decoded: pb::RgbdFrame = decode("ingest/frames", &encode(&filtered)).unwrap();
        assert_eq!(decoded, plain);
        // An unknown filter is refused, not guessed.
        let unknown = pb::RgbdFrame { pixel_filter: 7, ..filtered };
        let e = decode::<pb::RgbdFrame>("ingest/frames", &encode(&unknown)).unwrap_err();
        assert!(e.reason.contains("pixel_filter 7"), "{e}");
    }

    #[test]
    fn depth_packs_to_16_bits_only_when_it_reads_back_exactly() {
        let mm: Vec<f32> = [0u16, 1, 999, 3670, 65535].iter().map(|&u| depth_of_unit(u, 0.001)).collect();
        let packed = pack_depth(&mm, 0.001).unwrap();
        assert_eq!(packed.len(), 10);
        let frame = pb::RgbdFrame {
            camera: Some(pb::Camera { width: 5, height: 1, fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0 }),
            rgb: vec![0; 15],
            depth_u16: packed,
            depth_scale: 0.001,
            ..Default::default()
        };
        assert_eq!(frame.validate(), Ok(()));
        assert_eq!(
            frame_depth(&frame).iter().map(|d| d.to_bits()).collect::<Vec<_>>(),
            mm.iter().map(|d| d.to_bits()).collect::<Vec<_>>()
        );
        // Off the grid, out of range, negative zero, NaN: stays f32.
        for bad in [1.0005f32, 70.0, -0.0, f32::NAN, -1.0] {
            assert_eq!(pack_depth(&[1.0, bad], 0.001), None, "{bad}");
        }
        assert_eq!(pack_depth(&mm, 0.0), None);
        // Both planes, a bad scale or a short plane are refused.
        let both = pb::RgbdFrame { depth: vec![0; 20], ..frame.clone() };
        assert!(both.validate().unwrap_err().contains("both"));
        let scale = pb::RgbdFrame { depth_scale: 0.0, ..frame.clone() };
        assert!(scale.validate().unwrap_err().contains("depth_scale"));
        let short = pb::RgbdFrame { depth_u16: vec![0; 8], ..frame };
        assert!(short.validate().unwrap_err().contains("depth_u16 has 8 bytes"));
    }

    fn header(seq: u64) -> pb::Header {
        pb::Header {
            schema_version: crate::SCHEMA_VERSION,
            stage: "tracker".into(),
            seq,
            stamp_ns: 5,
            consumed: vec![],
        }
    }

    #[test]
    fn strict_decode_rejects_trailing_and_unknown_fields() {
        let msg = pb::TrackerStatus { header: Some(header(3)), frames_tracked: 9, ..Default::default() };
        let mut bytes = encode(&msg);
        assert_eq!(decode::<pb::TrackerStatus>("tracker/status", &bytes), Ok(msg.clone()));
        // An unknown field 99 (varint 1) appended.
        bytes.extend_from_slice(&[0x98, 0x06, 0x01]);
        let e = decode::<pb::TrackerStatus>("tracker/status", &bytes).unwrap_err();
        assert_eq!(e.seq, Some(3));
        assert!(e.to_string().starts_with("tracker/status seq 3:"), "{e}");
        // Garbage that is not protobuf at all.
        let e = decode::<pb::TrackerStatus>("tracker/status", &[0xff, 0xff, 0xff]).unwrap_err();
        assert_eq!(e.seq, None);
    }

    /// A forged keyframe, anchor or pose update with a non-finite, absurdly
    /// far or zero-rotation pose does not decode; a plain one does.
    #[test]
    fn poses_must_be_finite_near_and_rotations() {
        let good = pb::Pose { tx: 1.0, ty: 2.0, tz: 3.0, qw: 1.0, ..Default::default() };
        let keyframe = |pose: pb::Pose| pb::Keyframe {
            header: Some(header(4)),
            keyframe_id: 9,
            pose: Some(pose),
            ..Default::default()
        };
        assert!(decode::<pb::Keyframe>("tracker/keyframe", &encode(&keyframe(good))).is_ok());
        for (bad, why) in [
            (pb::Pose { tx: 1e30, ..good }, "m from the origin"),
            (pb::Pose { ty: f64::NAN, ..good }, "not finite"),
            (pb::Pose { qw: 0.0, ..good }, "quaternion of norm 0"),
        ] {
            let e = decode::<pb::Keyframe>("tracker/keyframe", &encode(&keyframe(bad))).unwrap_err();
            assert!(
                e.to_string().starts_with("tracker/keyframe seq 4: keyframe 9 pose") && e.reason.contains(why),
                "{e}"
            );
            let m =
                pb::ModelCreated { header: Some(header(1)), model_id: 2, anchor_pose: Some(bad), ..Default::default() };
            assert!(decode::<pb::ModelCreated>("allocator/models", &encode(&m)).is_err());
            let kp = pb::KeyframePose { keyframe_id: 3, pose: Some(bad) };
            let u = pb::PoseSnapshot { header: Some(header(2)), poses: vec![kp], ..Default::default() };
            assert!(decode::<pb::PoseSnapshot>("tracker/poses", &encode(&u)).is_err());
        }
    }

    #[test]
    fn strict_decode_rejects_other_versions_and_bad_sizes() {
        let mut h = header(1);
        h.schema_version = 99;
        let bytes = encode(&pb::Watermark { header: Some(h), ..Default::default() });
        let e = decode::<pb::Watermark>("x/watermark", &bytes).unwrap_err();
        assert!(e.reason.contains("schema version 99"), "{e}");

        let frame = pb::RgbdFrame {
            header: Some(header(7)),
            camera: Some(pb::Camera { width: 2, height: 2, fx: 1.0, fy: 1.0, cx: 1.0, cy: 1.0 }),
            rgb: vec![0; 12],
            depth: vec![0; 15],
            ..Default::default()
        };
        let e = decode::<pb::RgbdFrame>("ingest/frames", &encode(&frame)).unwrap_err();
        assert!(e.to_string().contains("ingest/frames seq 7: depth has 15 bytes"), "{e}");
    }
}
