//! What every reader shares: the [`Frame`] it returns, the list of
//! [`Entry`]s it finds when it opens a data set, and the image decoding.
//!
//! A reader lists the whole sequence when it opens (file names, stamps,
//! poses), so a missing file or a malformed index line is an error before
//! the first frame, and the number of frames is known. Images are decoded
//! one frame at a time by [`Reader::load`].

use crate::config::IngestConfig;
use crate::formats::mcap::{McapFrame, McapSource};
use newton_geom::{Camera, Pose};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One RGB-D frame as read from disk.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Position in the data set's sequence, from 0.
    pub index: u64,
    /// Source time (the data set's timestamp, or the virtual clock).
    pub stamp_ns: u64,
    pub camera: Camera,
    /// RGB8, row-major, `width * height * 3` bytes.
    pub rgb: Vec<u8>,
    /// z-depth in metres, `width * height`, 0 = no measurement.
    pub depth: Vec<f32>,
    /// Ground truth world_from_camera, when the data set has one.
    pub gt_pose: Option<Pose>,
    /// The colour file, relative to the data set folder.
    pub source: String,
}

/// A reading error: what is wrong, and with which key or file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IngestError {
    /// A configuration value is missing or wrong (the message names the key).
    #[error("{0}")]
    Config(String),
    /// A file of the data set is missing, unreadable or malformed.
    #[error("{}: {reason}", path.display())]
    File { path: PathBuf, reason: String },
}

impl IngestError {
    pub fn file(path: &Path, reason: impl std::fmt::Display) -> Self {
        IngestError::File { path: path.to_path_buf(), reason: reason.to_string() }
    }

    /// `file:line: reason`.
    pub fn line(path: &Path, line: usize, reason: impl std::fmt::Display) -> Self {
        IngestError::File { path: PathBuf::from(format!("{}:{line}", path.display())), reason: reason.to_string() }
    }
}

/// Where the images of an [`Entry`] are.
#[derive(Debug, Clone, PartialEq)]
pub enum EntryData {
    /// A colour and a depth image file.
    Files { color: PathBuf, depth: PathBuf },
    /// Messages of the MCAP file the reader opened.
    Mcap(McapFrame),
}

/// One frame of a sequence, before its images are read.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub index: u64,
    pub stamp_ns: u64,
    pub data: EntryData,
    /// `Err(why)`: the frame must be skipped (non-finite ground truth...).
    pub gt_pose: Result<Option<Pose>, String>,
    /// The colour file relative to the data set folder (or the message).
    pub source: String,
}

impl Entry {
    /// An entry of two image files.
    pub fn files(
        index: u64,
        stamp_ns: u64,
        color: PathBuf,
        depth: PathBuf,
        gt_pose: Result<Option<Pose>, String>,
        source: String,
    ) -> Entry {
        Entry { index, stamp_ns, data: EntryData::Files { color, depth }, gt_pose, source }
    }

    /// The colour image file, for entries read from files.
    pub fn color_path(&self) -> Option<&Path> {
        match &self.data {
            EntryData::Files { color, .. } => Some(color),
            EntryData::Mcap(_) => None,
        }
    }
}

/// Intrinsics known to hold for one image size only (format defaults, or a
/// calibration file that states its size).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ExpectedSize {
    pub width: u32,
    pub height: u32,
    /// Where the intrinsics come from, for the error message.
    pub origin: String,
}

/// An opened data set: its frames, intrinsics and depth scale.
#[derive(Debug, Clone)]
pub struct Reader {
    entries: Vec<Entry>,
    intrinsics: [f64; 4],
    depth_scale: f64,
    next: usize,
    skipped: u64,
    /// ScanNet: resize colour to the depth image's size when they differ.
    color_to_depth: bool,
    expected_size: Option<ExpectedSize>,
    crop: u32,
    resize: Option<[u32; 2]>,
    mcap: Option<Arc<McapSource>>,
}

impl Reader {
    /// Opens the file or folder of `cfg` with the reader of its kind.
    pub fn open(cfg: &IngestConfig) -> Result<Reader, IngestError> {
        let mut reader = crate::formats::of(cfg.kind()).open(cfg)?;
        reader.crop = cfg.crop;
        reader.resize = cfg.resize;
        Ok(reader)
    }

    pub(crate) fn new(entries: Vec<Entry>, intrinsics: [f64; 4], depth_scale: f64) -> Reader {
        Reader {
            entries,
            intrinsics,
            depth_scale,
            next: 0,
            skipped: 0,
            color_to_depth: false,
            expected_size: None,
            crop: 0,
            resize: None,
            mcap: None,
        }
    }

    pub(crate) fn with_color_to_depth(mut self) -> Reader {
        self.color_to_depth = true;
        self
    }

    pub(crate) fn with_expected_size(mut self, size: Option<ExpectedSize>) -> Reader {
        self.expected_size = size;
        self
    }

    pub(crate) fn with_mcap(mut self, source: McapSource) -> Reader {
        self.mcap = Some(Arc::new(source));
        self
    }

    /// Every frame of the sequence, skipped ones included.
    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    /// `[fx, fy, cx, cy]` of the images as stored (before crop and resize;
    /// for a NEWTON recording, those of its first frame).
    pub fn intrinsics(&self) -> [f64; 4] {
        self.intrinsics
    }

    /// Metres per depth unit in use.
    pub fn depth_scale(&self) -> f64 {
        self.depth_scale
    }

    /// Frames the iterator has skipped so far.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The file to name in an error about `entry`.
    pub fn entry_path(&self, entry: &Entry) -> PathBuf {
        match (&entry.data, &self.mcap) {
            (EntryData::Files { color, .. }, _) => color.clone(),
            (EntryData::Mcap(_), Some(m)) => m.path.clone(),
            (EntryData::Mcap(_), None) => PathBuf::from(&entry.source),
        }
    }

    /// Reads the images of `entry`, then applies `crop` and `resize`.
    /// Errors for a frame to skip too.
    pub fn load(&self, entry: &Entry) -> Result<Frame, IngestError> {
        let gt_pose = entry.gt_pose.clone().map_err(|why| IngestError::file(&self.entry_path(entry), why))?;
        let raw = match &entry.data {
            EntryData::Files { color, depth } => self.load_files(color, depth)?,
            EntryData::Mcap(m) => match &self.mcap {
                Some(source) => source.load(m, self.depth_scale)?,
                None => {
                    return Err(IngestError::file(
                        &self.entry_path(entry),
                        "an MCAP entry in a reader without an MCAP file",
                    ))
                }
            },
        };
        if let Some(e) = &self.expected_size {
            if (raw.camera.width, raw.camera.height) != (e.width, e.height) {
                return Err(IngestError::file(
                    &raw.path,
                    format!(
                        "the image is {}x{} but {} are for {}x{}; set stages.ingest.intrinsics = [fx, fy, cx, cy] for this size",
                        raw.camera.width, raw.camera.height, e.origin, e.width, e.height
                    ),
                ));
            }
        }
        let raw = apply_crop(raw, self.crop)?;
        let raw = match self.resize {
            Some([w, h]) => apply_resize(raw, w, h),
            None => raw,
        };
        Ok(Frame {
            index: entry.index,
            stamp_ns: entry.stamp_ns,
            camera: raw.camera,
            rgb: raw.rgb,
            depth: raw.depth,
            gt_pose,
            source: entry.source.clone(),
        })
    }

    fn load_files(&self, color: &Path, depth: &Path) -> Result<RawFrame, IngestError> {
        let (mut w, mut h, mut rgb) = load_color(color)?;
        let (dw, dh, depth_m) = load_depth(depth, self.depth_scale)?;
        if (w, h) != (dw, dh) {
            if !self.color_to_depth {
                return Err(IngestError::file(
                    depth,
                    format!("depth is {dw}x{dh} but its colour image {} is {w}x{h}", color.display()),
                ));
            }
            // ScanNet: colour (1296x968) is brought to the depth size (640x480),
            // whose intrinsics are the ones in use.
            rgb = resize_rgb(&rgb, w, h, dw, dh);
            (w, h) = (dw, dh);
        }
        let [fx, fy, cx, cy] = self.intrinsics;
        Ok(RawFrame {
            camera: Camera { width: w, height: h, fx, fy, cx, cy },
            rgb,
            depth: depth_m,
            path: color.to_path_buf(),
        })
    }
}

/// Decoded images before crop and resize.
#[derive(Debug, Clone)]
pub(crate) struct RawFrame {
    pub camera: Camera,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    /// The file to name in errors.
    pub path: PathBuf,
}

pub(crate) fn apply_crop(raw: RawFrame, crop: u32) -> Result<RawFrame, IngestError> {
    if crop == 0 {
        return Ok(raw);
    }
    let c = raw.camera;
    if 2 * crop >= c.width || 2 * crop >= c.height {
        return Err(IngestError::Config(format!(
            "stages.ingest.crop: {crop} pixels from every edge leaves nothing of the {}x{} image {}",
            c.width,
            c.height,
            raw.path.display()
        )));
    }
    let (w, h, k) = (c.width as usize, c.height as usize, crop as usize);
    let (nw, nh) = (w - 2 * k, h - 2 * k);
    let mut rgb = Vec::with_capacity(nw * nh * 3);
    let mut depth = Vec::with_capacity(nw * nh);
    for y in k..h - k {
        rgb.extend_from_slice(&raw.rgb[(y * w + k) * 3..(y * w + k + nw) * 3]);
        depth.extend_from_slice(&raw.depth[y * w + k..y * w + k + nw]);
    }
    Ok(RawFrame { camera: c.cropped(crop), rgb, depth, path: raw.path })
}

pub(crate) fn apply_resize(raw: RawFrame, w: u32, h: u32) -> RawFrame {
    let c = raw.camera;
    if (c.width, c.height) == (w, h) {
        return raw;
    }
    RawFrame {
        camera: c.scaled(w, h),
        rgb: resize_rgb(&raw.rgb, c.width, c.height, w, h),
        depth: resize_depth_nearest(&raw.depth, c.width, c.height, w, h),
        path: raw.path,
    }
}

/// Bilinear resize of an RGB8 image (the `image` crate's triangle filter:
/// pixel centres at half-integers, as [`Camera::scaled`] assumes; when
/// shrinking, the kernel widens with the scale factor, so every source pixel
/// contributes, as PIL's BILINEAR does).
pub fn resize_rgb(rgb: &[u8], w: u32, h: u32, nw: u32, nh: u32) -> Vec<u8> {
    match image::RgbImage::from_raw(w, h, rgb.to_vec()) {
        Some(img) => image::imageops::resize(&img, nw, nh, image::imageops::FilterType::Triangle).into_raw(),
        // Unreachable for buffers this crate decoded; keep the size contract.
        None => vec![0; nw as usize * nh as usize * 3],
    }
}

/// Nearest-neighbour resize of a depth image: every output pixel is one
/// source pixel (the one under its centre), so no depth is blended across
/// edges and 0 (no measurement) stays 0.
pub fn resize_depth_nearest(depth: &[f32], w: u32, h: u32, nw: u32, nh: u32) -> Vec<f32> {
    let src = |out: u32, n: u32, total: u32| -> usize {
        let s = ((f64::from(out) + 0.5) * f64::from(total) / f64::from(n)).floor() as u32;
        s.min(total - 1) as usize
    };
    let xs: Vec<usize> = (0..nw).map(|x| src(x, nw, w)).collect();
    let mut out = Vec::with_capacity(nw as usize * nh as usize);
    for y in 0..nh {
        let row = src(y, nh, h) * w as usize;
        out.extend(xs.iter().map(|&x| depth.get(row + x).copied().unwrap_or(0.0)));
    }
    out
}

/// Frames one by one; frames to skip are logged, counted and left out.
impl Iterator for Reader {
    type Item = Result<Frame, IngestError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let entry = self.entries.get(self.next)?;
            self.next += 1;
            if let Err(why) = &entry.gt_pose {
                log::warn!("{}: {why}; frame {} skipped", entry.source, entry.index);
                self.skipped += 1;
                continue;
            }
            return Some(self.load(entry));
        }
    }
}

/// Most memory one image may decode to: a 4K RGB frame needs 25 MB, its
/// 16-bit depth 17 MB. An image header is outside input, and claims sizes
/// before any pixel arrives; above this the image is refused instead.
pub const MAX_IMAGE_BYTES: u64 = 64 << 20;

/// Decodes an image of any format the `image` crate reads (`format`: the
/// one it must be, else guessed from the bytes), within [`MAX_IMAGE_BYTES`].
pub(crate) fn decode_image(bytes: &[u8], format: Option<image::ImageFormat>) -> Result<image::DynamicImage, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes));
    match format {
        Some(f) => reader.set_format(f),
        None => reader = reader.with_guessed_format().map_err(|e| e.to_string())?,
    }
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(MAX_IMAGE_BYTES);
    reader.limits(limits);
    reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => format!("larger than {} MiB decoded ({e})", MAX_IMAGE_BYTES >> 20),
        e => e.to_string(),
    })
}

/// Decodes a colour image as RGB8 (any format the `image` crate reads).
pub fn load_color(path: &Path) -> Result<(u32, u32, Vec<u8>), IngestError> {
    let bytes = std::fs::read(path).map_err(|e| IngestError::file(path, format!("cannot open colour image: {e}")))?;
    let img =
        decode_image(&bytes, None).map_err(|e| IngestError::file(path, format!("cannot decode colour image: {e}")))?;
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    if w == 0 || h == 0 {
        return Err(IngestError::file(path, "empty colour image"));
    }
    Ok((w, h, rgb.into_raw()))
}

/// Decodes a 16-bit single-channel depth image (PNG, or binary PGM whose raw
/// values are kept whatever its maxval) into metres.
pub fn load_depth(path: &Path, scale: f64) -> Result<(u32, u32, Vec<f32>), IngestError> {
    let (w, h, raw) = load_depth_raw(path)?;
    if w == 0 || h == 0 {
        return Err(IngestError::file(path, "empty depth image"));
    }
    let depth = raw.iter().map(|&v| if v == 0 { 0.0 } else { (f64::from(v) * scale) as f32 }).collect();
    Ok((w, h, depth))
}

/// Raw depth units of a depth image.
pub fn load_depth_raw(path: &Path) -> Result<(u32, u32, Vec<u16>), IngestError> {
    let bytes = std::fs::read(path).map_err(|e| IngestError::file(path, format!("cannot read depth image: {e}")))?;
    if bytes.starts_with(b"P5") {
        return parse_pgm(&bytes).map_err(|why| IngestError::file(path, why));
    }
    let img =
        decode_image(&bytes, None).map_err(|e| IngestError::file(path, format!("cannot decode depth image: {e}")))?;
    match img {
        image::DynamicImage::ImageLuma16(buf) => {
            let (w, h) = buf.dimensions();
            Ok((w, h, buf.into_raw()))
        }
        other => Err(IngestError::file(
            path,
            format!("depth must be a 16-bit single-channel image, this one is {:?}", other.color()),
        )),
    }
}

/// Binary PGM (`P5`): 8-bit samples when maxval < 256, else 16-bit big endian.
/// Values are returned as stored: `image` would rescale them to the maxval.
fn parse_pgm(bytes: &[u8]) -> Result<(u32, u32, Vec<u16>), String> {
    let mut pos = 2;
    let mut fields = [0u32; 3];
    for (i, name) in ["width", "height", "maxval"].iter().enumerate() {
        loop {
            match bytes.get(pos) {
                Some(b'#') => {
                    while bytes.get(pos).is_some_and(|&b| b != b'\n') {
                        pos += 1;
                    }
                }
                Some(b) if b.is_ascii_whitespace() => pos += 1,
                _ => break,
            }
        }
        let start = pos;
        while bytes.get(pos).is_some_and(|b| b.is_ascii_digit()) {
            pos += 1;
        }
        let text = std::str::from_utf8(&bytes[start..pos]).unwrap_or("");
        fields[i] = text.parse().map_err(|_| format!("PGM header: bad {name}"))?;
    }
    // Exactly one whitespace byte separates the header from the samples.
    if !bytes.get(pos).is_some_and(|b| b.is_ascii_whitespace()) {
        return Err("PGM header: no whitespace after maxval".into());
    }
    pos += 1;
    let [w, h, maxval] = fields;
    if maxval == 0 || maxval > 65535 {
        return Err(format!("PGM header: maxval {maxval} is not in 1..=65535"));
    }
    let n = w as usize * h as usize;
    let data = &bytes[pos..];
    let values: Vec<u16> = if maxval < 256 {
        data.get(..n).map(|d| d.iter().map(|&b| u16::from(b)).collect()).unwrap_or_default()
    } else {
        data.get(..2 * n)
            .map(|d| d.chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect())
            .unwrap_or_default()
    };
    if values.len() != n {
        let per = if maxval < 256 { 1 } else { 2 };
        return Err(format!("PGM is truncated: {} sample bytes for {w}x{h} ({} expected)", data.len(), n * per));
    }
    Ok((w, h, values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pgm_keeps_raw_values_whatever_the_maxval() {
        let mut b = b"P5\n# comment\n2 1\n4095\n".to_vec();
        b.extend_from_slice(&[0x01, 0x02, 0x0f, 0xff]);
        assert_eq!(parse_pgm(&b), Ok((2, 1, vec![0x0102, 0x0fff])));
        let b = b"P5 2 1 255\n\x07\x09".to_vec();
        assert_eq!(parse_pgm(&b), Ok((2, 1, vec![7, 9])));
        let e = parse_pgm(b"P5 2 2 65535\n\x00\x01").unwrap_err();
        assert!(e.contains("truncated"), "{e}");
    }
}
