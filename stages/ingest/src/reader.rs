//! What every reader shares: the [`Frame`] it returns, the list of
//! [`Entry`]s it finds when it opens a data set, and the image decoding.
//!
//! A reader lists the whole sequence when it opens (file names, stamps,
//! poses), so a missing file or a malformed index line is an error before
//! the first frame, and the number of frames is known. Images are decoded
//! one frame at a time by [`Reader::load`].

use crate::config::{IngestConfig, IngestKind};
use newton_geom::{Camera, Pose};
use std::path::{Path, PathBuf};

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

/// One frame of a sequence, before its images are read.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub index: u64,
    pub stamp_ns: u64,
    pub color: PathBuf,
    pub depth: PathBuf,
    /// `Err(why)`: the frame must be skipped (non-finite ground truth...).
    pub gt_pose: Result<Option<Pose>, String>,
    /// The colour file relative to the data set folder.
    pub source: String,
}

/// An opened data set: its frames, intrinsics and depth scale.
#[derive(Debug, Clone)]
pub struct Reader {
    entries: Vec<Entry>,
    intrinsics: [f64; 4],
    depth_scale: f64,
    next: usize,
    skipped: u64,
}

impl Reader {
    /// Opens `cfg.path` with the reader of `cfg.kind` (after validating `cfg`).
    pub fn open(cfg: &IngestConfig) -> Result<Reader, IngestError> {
        cfg.validate().map_err(IngestError::Config)?;
        let scale = cfg.effective_depth_scale().map_err(IngestError::Config)?;
        match cfg.kind {
            IngestKind::Folder => crate::folder::open(&cfg.path, cfg.intrinsics, scale, cfg.rate_hz),
            IngestKind::Tum => crate::tum::open(&cfg.path, cfg.intrinsics, scale),
        }
    }

    pub(crate) fn new(entries: Vec<Entry>, intrinsics: [f64; 4], depth_scale: f64) -> Reader {
        Reader { entries, intrinsics, depth_scale, next: 0, skipped: 0 }
    }

    /// Every frame of the sequence, skipped ones included.
    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    /// `[fx, fy, cx, cy]` in use.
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

    /// Reads the images of `entry`. Errors for a frame to skip too.
    pub fn load(&self, entry: &Entry) -> Result<Frame, IngestError> {
        let gt_pose = entry.gt_pose.clone().map_err(|why| IngestError::file(&entry.color, why))?;
        let (w, h, rgb) = load_color(&entry.color)?;
        let (dw, dh, depth) = load_depth(&entry.depth, self.depth_scale)?;
        if (w, h) != (dw, dh) {
            return Err(IngestError::file(
                &entry.depth,
                format!("depth is {dw}x{dh} but its colour image {} is {w}x{h}", entry.color.display()),
            ));
        }
        let [fx, fy, cx, cy] = self.intrinsics;
        Ok(Frame {
            index: entry.index,
            stamp_ns: entry.stamp_ns,
            camera: Camera { width: w, height: h, fx, fy, cx, cy },
            rgb,
            depth,
            gt_pose,
            source: entry.source.clone(),
        })
    }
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

/// `dir/name` relative to `dir` as a `/`-separated string.
pub(crate) fn relative(dir: &Path, path: &Path) -> String {
    let rel = path.strip_prefix(dir).unwrap_or(path);
    rel.components().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/")
}

/// Decodes a colour image as RGB8 (any format the `image` crate reads).
pub fn load_color(path: &Path) -> Result<(u32, u32, Vec<u8>), IngestError> {
    let img = image::ImageReader::open(path)
        .map_err(|e| IngestError::file(path, format!("cannot open colour image: {e}")))?
        .with_guessed_format()
        .map_err(|e| IngestError::file(path, format!("cannot read colour image: {e}")))?
        .decode()
        .map_err(|e| IngestError::file(path, format!("cannot decode colour image: {e}")))?;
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
    let img = image::load_from_memory(&bytes)
        .map_err(|e| IngestError::file(path, format!("cannot decode depth image: {e}")))?;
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
        data.get(..2 * n).map(|d| d.chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect()).unwrap_or_default()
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
