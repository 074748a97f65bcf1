//! ROS 2 recordings: rosbag2 bags with MCAP storage (a folder with
//! `metadata.yaml` and one or more `.mcap` splits, or one `.mcap` file),
//! whose channels carry CDR-encoded messages (schema encoding `ros2msg`,
//! message encoding `cdr`). Read in pure Rust, with no ROS installation.
//!
//! - Colour: `sensor_msgs/msg/Image` (`rgb8`, `bgr8`, `rgba8`, `bgra8`,
//!   `mono8`) or `sensor_msgs/msg/CompressedImage` (jpeg, png).
//! - Depth: `sensor_msgs/msg/Image` (`16UC1` times `depth_scale`,
//!   millimetres by default; `32FC1` metres), honouring `step` and
//!   `is_bigendian`; or image_transport's `compressedDepth` (a 12-byte
//!   header, then a 16-bit PNG, or quantised inverse depth for `32FC1`).
//! - Intrinsics: `sensor_msgs/msg/CameraInfo`'s `K`. A non-zero distortion
//!   is refused (NEWTON needs rectified images) unless
//!   `stages.ingest.intrinsics` says to take the images as they are.
//! - Colour and depth are paired by header stamp within `max_dt` (closest
//!   first, as TUM's `associate.py`); a frame's stamp is its colour stamp.
//! - Ground truth, when the bag has `/tf` or `/tf_static`: the chain of
//!   transforms from `world_frame` (default: the root of the camera's tree)
//!   down to the camera frame (default: the colour images' `frame_id`) at
//!   the colour stamp, interpolated between the two nearest samples of each
//!   moving transform as tf2 does.
//! - Topics are chosen automatically when there is one obvious pair (a raw
//!   topic beside its own `…/compressed` transports counts as one);
//!   otherwise `color_topic`, `depth_topic`, `camera_info_topic` choose,
//!   and the error lists the candidates.
//!
//! Every malformed message is an error naming its topic and message index
//! (its position on that topic, from 0, across splits).

use super::mcap::{list, read_message, topic_matches, McapFrame, McapRef};
use crate::config::McapInput;
use crate::raw_image::{depth_from_units, is_color_encoding, is_depth_encoding, RawImageRef};
use crate::reader::{Entry, EntryData, ExpectedSize, IngestError, RawFrame};
use newton_dataflow::mcap_read::{self, Channel, Contents, Message};
use newton_geom::{Camera, Pose};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const IMAGE: &str = "sensor_msgs/msg/Image";
const COMPRESSED: &str = "sensor_msgs/msg/CompressedImage";
const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
const TF: &str = "tf2_msgs/msg/TFMessage";

/// The schema of a channel, by name (`sensor_msgs/Image` as older tools
/// spell it counts too).
fn ros_schema(c: &Contents, ch: &Channel) -> Option<&'static str> {
    if ch.message_encoding != "cdr" {
        return None;
    }
    let name = c.schemas.get(&ch.schema_id).map_or("", |s| s.name.as_str());
    let name = name.replacen("/msg/", "/", 1);
    [IMAGE, COMPRESSED, CAMERA_INFO, TF].into_iter().find(|s| s.replacen("/msg/", "/", 1) == name)
}

// ---------------------------------------------------------------- CDR

/// A reader of one CDR-encoded message (OMG XCDR1 or XCDR2 plain
/// encapsulation, either byte order). Alignment counts from the end of the
/// 4-byte encapsulation header.
struct Cdr<'a> {
    b: &'a [u8],
    pos: usize,
    le: bool,
    /// Largest alignment: 8 in XCDR1, 4 in XCDR2.
    max_align: usize,
}

impl<'a> Cdr<'a> {
    fn new(b: &'a [u8]) -> Result<Cdr<'a>, String> {
        let Some(head) = b.get(..4) else {
            return Err(format!("{} bytes: shorter than the 4-byte CDR header", b.len()));
        };
        let (le, max_align) = match (head[0], head[1]) {
            (0, 0) => (false, 8),
            (0, 1) => (true, 8),
            (0, 6) => (false, 4),
            (0, 7) => (true, 4),
            (a, b) => {
                return Err(format!("CDR encapsulation 0x{a:02x}{b:02x} is not supported (plain CDR or XCDR2 only)"))
            }
        };
        Ok(Cdr { b, pos: 4, le, max_align })
    }

    fn take(&mut self, n: usize, align: usize, what: &str) -> Result<&'a [u8], String> {
        let a = align.min(self.max_align);
        let pad = (a - (self.pos - 4) % a) % a;
        let start = self.pos + pad;
        let end = start.checked_add(n).filter(|&e| e <= self.b.len()).ok_or_else(|| {
            format!("truncated: {what} needs {n} bytes at offset {start}, the message has {}", self.b.len())
        })?;
        self.pos = end;
        Ok(&self.b[start..end])
    }

    fn u8(&mut self, what: &str) -> Result<u8, String> {
        Ok(self.take(1, 1, what)?[0])
    }

    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let w: [u8; 4] = self.take(4, 4, what)?.try_into().map_err(|_| what.to_string())?;
        Ok(if self.le { u32::from_le_bytes(w) } else { u32::from_be_bytes(w) })
    }

    fn i32(&mut self, what: &str) -> Result<i32, String> {
        Ok(self.u32(what)? as i32)
    }

    fn f64(&mut self, what: &str) -> Result<f64, String> {
        let w: [u8; 8] = self.take(8, 8, what)?.try_into().map_err(|_| what.to_string())?;
        Ok(if self.le { f64::from_le_bytes(w) } else { f64::from_be_bytes(w) })
    }

    fn f64s<const N: usize>(&mut self, what: &str) -> Result<[f64; N], String> {
        let mut v = [0.0; N];
        for x in &mut v {
            *x = self.f64(what)?;
        }
        Ok(v)
    }

    /// A sequence's element count, checked against the bytes left so a
    /// corrupt length cannot allocate.
    fn len(&mut self, what: &str, element: usize) -> Result<usize, String> {
        let n = self.u32(what)? as usize;
        let left = self.b.len() - self.pos;
        if n.saturating_mul(element) > left {
            return Err(format!("truncated: {what} claims {n} elements, {left} bytes are left"));
        }
        Ok(n)
    }

    fn string(&mut self, what: &str) -> Result<String, String> {
        let n = self.len(what, 1)?;
        let bytes = self.take(n, 1, what)?;
        // The length counts a terminating NUL.
        let bytes = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        String::from_utf8(bytes.to_vec()).map_err(|_| format!("{what} is not UTF-8"))
    }

    fn bytes(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.len(what, 1)?;
        self.take(n, 1, what)
    }

    fn f64_seq(&mut self, what: &str) -> Result<Vec<f64>, String> {
        let n = self.len(what, 8)?;
        (0..n).map(|_| self.f64(what)).collect()
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Header {
    pub stamp_ns: u64,
    pub frame_id: String,
}

fn header(c: &mut Cdr) -> Result<Header, String> {
    let sec = c.i32("header.stamp.sec")?;
    let nsec = c.u32("header.stamp.nanosec")?;
    let frame_id = c.string("header.frame_id")?;
    if sec < 0 || nsec >= 1_000_000_000 {
        return Err(format!("header stamp {sec} s {nsec} ns is not a valid time"));
    }
    Ok(Header { stamp_ns: sec as u64 * 1_000_000_000 + u64::from(nsec), frame_id })
}

/// `sensor_msgs/msg/Image`.
pub(crate) struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    encoding: String,
    big_endian: bool,
    step: u32,
    data: &'a [u8],
}

impl Image<'_> {
    pub fn decode(b: &[u8]) -> Result<Image<'_>, String> {
        let mut c = Cdr::new(b)?;
        let header = header(&mut c)?;
        let height = c.u32("height")?;
        let width = c.u32("width")?;
        let encoding = c.string("encoding")?;
        let big_endian = c.u8("is_bigendian")? != 0;
        let step = c.u32("step")?;
        let data = c.bytes("data")?;
        Ok(Image { header, height, width, encoding, big_endian, step, data })
    }

    pub fn pixels(&self) -> RawImageRef<'_> {
        RawImageRef {
            width: self.width,
            height: self.height,
            step: self.step,
            encoding: &self.encoding,
            big_endian: self.big_endian,
            data: self.data,
        }
    }
}

/// `sensor_msgs/msg/CompressedImage`.
pub(crate) struct Compressed<'a> {
    pub header: Header,
    pub format: String,
    pub data: &'a [u8],
}

impl Compressed<'_> {
    pub fn decode(b: &[u8]) -> Result<Compressed<'_>, String> {
        let mut c = Cdr::new(b)?;
        let header = header(&mut c)?;
        let format = c.string("format")?;
        let data = c.bytes("data")?;
        Ok(Compressed { header, format, data })
    }
}

/// image_transport's `compressedDepth` format string (`16UC1;
/// compressedDepth png`, `32FC1; compressedDepth`).
fn is_compressed_depth(format: &str) -> bool {
    format.contains("compressedDepth")
}

/// `sensor_msgs/msg/CameraInfo` (what ingest uses of it).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
}

impl CameraInfo {
    pub fn decode(b: &[u8]) -> Result<CameraInfo, String> {
        let mut c = Cdr::new(b)?;
        let header = header(&mut c)?;
        let height = c.u32("height")?;
        let width = c.u32("width")?;
        let distortion_model = c.string("distortion_model")?;
        let d = c.f64_seq("d")?;
        let k = c.f64s::<9>("k")?;
        // r, p, binning and roi follow; ingest does not use them.
        Ok(CameraInfo { header, height, width, distortion_model, d, k })
    }
}

/// One `geometry_msgs/TransformStamped`: `parent_from_child` at `stamp_ns`.
#[derive(Debug, Clone, PartialEq)]
struct Transform {
    stamp_ns: u64,
    parent: String,
    child: String,
    parent_from_child: Pose,
}

fn tf_message(b: &[u8]) -> Result<Vec<Transform>, String> {
    let mut c = Cdr::new(b)?;
    // A TransformStamped is at least 4 + 4 + 4 + 4 + 7 * 8 bytes.
    let n = c.len("transforms", 72)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let h = header(&mut c)?;
        let child = c.string("child_frame_id")?;
        let t = c.f64s::<3>("transform.translation")?;
        let q = c.f64s::<4>("transform.rotation")?;
        let pose = Pose::from_tum([t[0], t[1], t[2], q[0], q[1], q[2], q[3]])
            .ok_or_else(|| format!("transform {} -> {child}: not finite or a zero quaternion", h.frame_id))?;
        out.push(Transform { stamp_ns: h.stamp_ns, parent: h.frame_id, child, parent_from_child: pose });
    }
    Ok(out)
}

// ---------------------------------------------------------------- scan

/// Where one message of a bag is: its split file and its place there.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagRef {
    pub file: usize,
    pub r: McapRef,
    /// Position on its topic, from 0 (for messages).
    pub index: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ImageSchema {
    Raw,
    Compressed,
}

/// What the scan keeps of one image message (no pixels).
#[derive(Debug, Clone)]
struct Scanned {
    at: BagRef,
    stamp: u64,
    /// The raw encoding, or the compressed format.
    encoding: String,
    frame_id: String,
}

#[derive(Debug, Default)]
struct ImageTopic {
    schema: Option<ImageSchema>,
    msgs: Vec<Scanned>,
    /// The first message that does not decode.
    error: Option<String>,
}

/// Everything ROS in a bag, gathered file by file.
#[derive(Debug, Default)]
pub(crate) struct Scan {
    images: BTreeMap<String, ImageTopic>,
    infos: BTreeMap<String, Vec<CameraInfo>>,
    info_errors: BTreeMap<String, String>,
    dynamic: Vec<Transform>,
    statics: Vec<Transform>,
    tf_error: Option<String>,
    counts: BTreeMap<String, u64>,
}

impl Scan {
    /// Takes one message of split `file` (`ordinal`: earlier messages of its
    /// chunk with the same channel, sequence and log time).
    pub(crate) fn take(&mut self, file: usize, c: &Contents, m: &Message, ordinal: u32) {
        let Some(ch) = c.channels.get(&m.channel_id) else { return };
        let Some(schema) = ros_schema(c, ch) else { return };
        let topic = ch.topic.clone();
        let count = self.counts.entry(topic.clone()).or_default();
        let index = *count;
        *count += 1;
        let at = BagRef {
            file,
            r: McapRef {
                offset: m.offset,
                channel_id: m.channel_id,
                sequence: m.sequence,
                log_time: m.log_time,
                ordinal,
            },
            index,
        };
        let here = |why: String| format!("topic {topic} message {index}: {why}");
        match schema {
            IMAGE | COMPRESSED => {
                let entry = self.images.entry(topic.clone()).or_default();
                entry.schema = Some(if schema == IMAGE { ImageSchema::Raw } else { ImageSchema::Compressed });
                if entry.error.is_some() {
                    return;
                }
                let decoded = if schema == IMAGE {
                    Image::decode(&m.data).map(|i| (i.header, i.encoding))
                } else {
                    Compressed::decode(&m.data).map(|i| (i.header, i.format))
                };
                match decoded {
                    Ok((h, encoding)) => {
                        entry.msgs.push(Scanned { at, stamp: h.stamp_ns, encoding, frame_id: h.frame_id })
                    }
                    Err(e) => entry.error = Some(here(format!("not a {schema}: {e}"))),
                }
            }
            CAMERA_INFO => match CameraInfo::decode(&m.data) {
                Ok(info) => self.infos.entry(topic).or_default().push(info),
                Err(e) => {
                    self.info_errors.entry(topic.clone()).or_insert_with(|| here(format!("not a {schema}: {e}")));
                }
            },
            _ => match tf_message(&m.data) {
                Ok(v) if topic.ends_with("tf_static") => self.statics.extend(v),
                Ok(v) => self.dynamic.extend(v),
                Err(e) => {
                    self.tf_error.get_or_insert_with(|| here(format!("not a {schema}: {e}")));
                }
            },
        }
    }

    /// Whether the bag has any ROS image topic.
    pub(crate) fn has_images(&self) -> bool {
        !self.images.is_empty()
    }

    /// Whether any message was CDR on a channel this scan knows.
    pub(crate) fn is_ros(&self) -> bool {
        !self.counts.is_empty()
    }

    /// What a bag without images holds, for the error that says so.
    pub(crate) fn without_images(&self) -> String {
        let mut frames: Vec<&str> =
            self.dynamic.iter().chain(&self.statics).flat_map(|t| [t.parent.as_str(), t.child.as_str()]).collect();
        frames.sort_unstable();
        frames.dedup();
        let tf = match &self.tf_error {
            Some(e) => format!("; {e}"),
            None if frames.is_empty() => String::new(),
            None => format!(
                "; /tf and /tf_static hold {} transforms between frames {}",
                self.dynamic.len() + self.statics.len(),
                frames.join(", ")
            ),
        };
        format!("a ROS 2 recording with no {IMAGE} or {COMPRESSED} topic{tf}")
    }
}

// ---------------------------------------------------------------- opening

/// One split file of a bag, as loading needs it.
#[derive(Debug, Clone)]
pub(crate) struct BagFile {
    pub path: PathBuf,
    pub channels: BTreeMap<u16, Channel>,
    pub file_len: u64,
}

/// The opened bag, as [`super::mcap::McapSource::load`] needs it.
#[derive(Debug, Clone)]
pub(crate) struct Bag {
    files: Vec<BagFile>,
    color_schema: ImageSchema,
    depth_schema: ImageSchema,
}

#[derive(serde::Deserialize)]
struct Metadata {
    rosbag2_bagfile_information: BagInfo,
}

#[derive(serde::Deserialize)]
struct BagInfo {
    #[serde(default)]
    storage_identifier: String,
    #[serde(default)]
    relative_file_paths: Vec<String>,
    #[serde(default)]
    compression_mode: String,
}

/// The split files of the rosbag2 folder `dir`, in order.
pub(crate) fn bag_files(dir: &Path) -> Result<Vec<PathBuf>, IngestError> {
    let meta = dir.join("metadata.yaml");
    let text = std::fs::read_to_string(&meta).map_err(|e| {
        IngestError::file(
            &meta,
            format!(
                "cannot read ({e}): stages.ingest.path must name an .mcap file or a rosbag2 folder with metadata.yaml"
            ),
        )
    })?;
    let m: Metadata = serde_yaml::from_str(&text)
        .map_err(|e| IngestError::file(&meta, format!("not a rosbag2 metadata.yaml: {e}")))?;
    let info = m.rosbag2_bagfile_information;
    if info.storage_identifier != "mcap" {
        return Err(IngestError::file(
            &meta,
            format!(
                "storage {:?}: only MCAP storage is read; convert the bag with `ros2 bag convert` (or `rosbags-convert`) to mcap",
                info.storage_identifier
            ),
        ));
    }
    if !info.compression_mode.is_empty() && info.compression_mode != "none" {
        return Err(IngestError::file(
            &meta,
            format!(
                "compression_mode {:?}: bag-level compression is not read; MCAP's own chunk compression is (record with --storage-preset-profile zstd_fast, or decompress the bag)",
                info.compression_mode
            ),
        ));
    }
    if info.relative_file_paths.is_empty() {
        return Err(IngestError::file(&meta, "relative_file_paths lists no file"));
    }
    Ok(info.relative_file_paths.iter().map(|p| dir.join(p)).collect())
}

/// Reads every split of a bag into one [`Scan`].
pub(crate) fn scan_files(paths: &[PathBuf]) -> Result<(Scan, Vec<BagFile>), IngestError> {
    let mut scan = Scan::default();
    let mut files = Vec::with_capacity(paths.len());
    for (file, path) in paths.iter().enumerate() {
        if !path.is_file() {
            return Err(IngestError::file(path, "split file of the bag not found"));
        }
        let mut last_offset = None;
        let mut chunk_keys: Vec<(u16, u32, u64)> = Vec::new();
        let contents = mcap_read::read(path, |c, m| {
            if last_offset != Some(m.offset) {
                last_offset = Some(m.offset);
                chunk_keys.clear();
            }
            let key = (m.channel_id, m.sequence, m.log_time);
            let ordinal = chunk_keys.iter().filter(|k| **k == key).count() as u32;
            chunk_keys.push(key);
            scan.take(file, c, &m, ordinal);
        })
        .map_err(|e| IngestError::file(path, format!("cannot read: {e}")))?;
        if let Some(d) = contents.damage.first().filter(|d| d.offset == 0 && d.reason.starts_with("not an MCAP")) {
            return Err(IngestError::file(path, &d.reason));
        }
        for d in &contents.damage {
            log::warn!("{}: damaged at byte {}: {}", path.display(), d.offset, d.reason);
        }
        files.push(BagFile { path: path.clone(), channels: contents.channels.clone(), file_len: contents.file_len });
    }
    Ok((scan, files))
}

/// What [`open`] gives [`super::mcap`] to build its reader from.
pub(crate) struct Opened {
    pub entries: Vec<Entry>,
    pub intrinsics: [f64; 4],
    pub expected: Option<ExpectedSize>,
    pub bag: Bag,
}

/// The topic `key` names, else the one obvious candidate.
fn choose<'a>(
    key: &str,
    what: &str,
    configured: Option<&str>,
    all: &[&'a str],
    candidates: &[&'a str],
    raw: impl Fn(&str) -> bool,
) -> Result<&'a str, IngestError> {
    if let Some(name) = configured {
        let hits: Vec<&str> = all.iter().copied().filter(|t| topic_matches(t, name)).collect();
        return match hits[..] {
            [one] => Ok(one),
            [] => Err(IngestError::Config(format!(
                "stages.ingest.{key}: {name:?} is not an image topic of the bag (those are: {})",
                list(all)
            ))),
            _ => Err(IngestError::Config(format!(
                "stages.ingest.{key}: {name:?} matches several topics ({}); name one in full",
                list(&hits)
            ))),
        };
    }
    // A raw topic beside only its own transports (`…/compressed`) is one stream.
    let raws: Vec<&str> = candidates.iter().copied().filter(|t| raw(t)).collect();
    let obvious = match (candidates, &raws[..]) {
        ([one], _) => Some(*one),
        (_, [r]) if candidates.iter().all(|t| t == r || t.starts_with(&format!("{r}/"))) => Some(*r),
        _ => None,
    };
    obvious.ok_or_else(|| {
        IngestError::Config(format!(
            "stages.ingest.{key}: {} {what} topics in the bag ({}); set {key} to one of them",
            if candidates.is_empty() { "no".to_string() } else { candidates.len().to_string() },
            list(candidates)
        ))
    })
}

/// Opens the bag whose messages `scan` holds.
pub(crate) fn open(
    cfg: &McapInput,
    intrinsics: Option<[f64; 4]>,
    origin: &Path,
    mut scan: Scan,
    files: Vec<BagFile>,
) -> Result<Opened, IngestError> {
    let all: Vec<&str> = scan.images.keys().map(String::as_str).collect();
    let first = |t: &str| scan.images.get(t).and_then(|i| i.msgs.first());
    let schema_of = |t: &str| scan.images.get(t).and_then(|i| i.schema);
    let is_depth = |t: &str| match (schema_of(t), first(t)) {
        (Some(ImageSchema::Raw), Some(s)) => is_depth_encoding(&s.encoding),
        (Some(ImageSchema::Compressed), Some(s)) => is_compressed_depth(&s.encoding),
        _ => false,
    };
    let is_color = |t: &str| match (schema_of(t), first(t)) {
        (Some(ImageSchema::Raw), Some(s)) => is_color_encoding(&s.encoding),
        (Some(ImageSchema::Compressed), Some(s)) => !is_compressed_depth(&s.encoding),
        _ => false,
    };
    let is_raw = |t: &str| schema_of(t) == Some(ImageSchema::Raw);
    // Grey (mono8) topics are usually infrared cameras: candidates only
    // when there is no colour one.
    let is_grey = |t: &str| first(t).is_some_and(|s| s.encoding == "mono8");
    let mut colors: Vec<&str> = all.iter().copied().filter(|t| is_color(t) && !is_grey(t)).collect();
    if colors.is_empty() {
        colors = all.iter().copied().filter(|t| is_color(t)).collect();
    }
    let depths: Vec<&str> = all.iter().copied().filter(|t| is_depth(t)).collect();
    let color_topic = choose("color_topic", "colour", cfg.color_topic.as_deref(), &all, &colors, is_raw)?.to_string();
    let depth_topic = choose("depth_topic", "depth", cfg.depth_topic.as_deref(), &all, &depths, is_raw)?.to_string();
    let mut take = |t: &str| -> Result<(ImageSchema, Vec<Scanned>), IngestError> {
        let topic = scan.images.remove(t).unwrap_or_default();
        if let Some(e) = topic.error {
            return Err(IngestError::file(origin, e));
        }
        Ok((topic.schema.unwrap_or(ImageSchema::Raw), topic.msgs))
    };
    let (color_schema, mut colors) = take(&color_topic)?;
    let (depth_schema, mut depths) = take(&depth_topic)?;
    check_encodings(origin, &color_topic, color_schema, &colors, false)?;
    check_encodings(origin, &depth_topic, depth_schema, &depths, true)?;
    if colors.is_empty() || depths.is_empty() {
        return Err(IngestError::file(
            origin,
            format!(
                "topic {color_topic} holds {} intact images and topic {depth_topic} {}",
                colors.len(),
                depths.len()
            ),
        ));
    }
    // Bags are in receive order; header stamps decide the pairing.
    colors.sort_by_key(|s| s.stamp);
    depths.sort_by_key(|s| s.stamp);
    let frame_id = colors[0].frame_id.clone();
    if depths[0].frame_id != frame_id {
        log::warn!(
            "{}: depth on {depth_topic} is in frame {:?}, colour on {color_topic} in {frame_id:?}: depth is taken as registered to colour (record the aligned depth topic if it is not)",
            origin.display(),
            depths[0].frame_id
        );
    }
    let (intrinsics, expected) = match intrinsics {
        Some(k) => (k, None),
        None => camera_info(cfg, origin, &scan, &color_topic, &frame_id)?,
    };
    let max_dt_ns = (cfg.max_dt * 1e9).round() as u64;
    let pairs = super::parse::associate_within(
        &colors.iter().map(|s| s.stamp).collect::<Vec<_>>(),
        &depths.iter().map(|s| s.stamp).collect::<Vec<_>>(),
        max_dt_ns,
    );
    if pairs.len() < colors.len() {
        log::warn!(
            "{}: {} of {} images on {color_topic} have no depth image on {depth_topic} within max_dt = {} s and are left out",
            origin.display(),
            colors.len() - pairs.len(),
            colors.len(),
            cfg.max_dt
        );
    }
    if pairs.is_empty() {
        return Err(IngestError::file(
            origin,
            format!(
                "no image on {color_topic} has a depth image on {depth_topic} within max_dt = {} s (set stages.ingest.max_dt)",
                cfg.max_dt
            ),
        ));
    }
    if let Some(e) = scan.tf_error.take() {
        return Err(IngestError::file(origin, e));
    }
    let tree = TfTree::new(std::mem::take(&mut scan.dynamic), std::mem::take(&mut scan.statics));
    let camera_frame = cfg.camera_frame.clone().unwrap_or_else(|| frame_id.clone());
    let world = match &cfg.world_frame {
        Some(w) => {
            tree.reaches(w, &camera_frame)
                .map_err(|why| IngestError::Config(format!("stages.ingest.world_frame: {why}")))?;
            Some(w.clone())
        }
        None if tree.is_empty() => None,
        None => {
            let root = tree.root_of(&camera_frame);
            if root.is_none() {
                log::warn!(
                    "{}: /tf has no transform to the camera frame {camera_frame:?}: the frames carry no ground truth (set stages.ingest.camera_frame)",
                    origin.display()
                );
            }
            root
        }
    };
    if let Some(w) = &world {
        log::info!("{}: ground truth from /tf: {w} -> {camera_frame}", origin.display());
    }
    let mut missing = 0usize;
    let mut entries = Vec::with_capacity(pairs.len());
    for (index, &(i, j)) in pairs.iter().enumerate() {
        let (c, d) = (&colors[i], &depths[j]);
        let gt_pose = match &world {
            None => None,
            Some(w) => match tree.lookup(w, &camera_frame, c.stamp) {
                Ok(p) => Some(p),
                Err(_) => {
                    missing += 1;
                    None
                }
            },
        };
        entries.push(Entry {
            index: index as u64,
            stamp_ns: c.stamp,
            data: EntryData::Mcap(McapFrame::Ros2 { color: c.at.clone(), depth: d.at.clone() }),
            gt_pose: Ok(gt_pose),
            source: format!("{color_topic} message {}", c.at.index),
        });
    }
    if missing > 0 {
        log::warn!(
            "{}: {missing} of {} frames have no /tf from {} to {camera_frame} at their stamp (outside the recorded transforms) and carry no ground truth",
            origin.display(),
            entries.len(),
            world.as_deref().unwrap_or("?")
        );
    }
    Ok(Opened { entries, intrinsics, expected, bag: Bag { files, color_schema, depth_schema } })
}

/// Every message of an image topic has an encoding ingest reads.
fn check_encodings(
    origin: &Path,
    topic: &str,
    schema: ImageSchema,
    msgs: &[Scanned],
    depth: bool,
) -> Result<(), IngestError> {
    let raw = schema == ImageSchema::Raw;
    let ok = |e: &str| match (depth, raw) {
        (false, true) => is_color_encoding(e),
        (false, false) => is_compressed_color(e),
        (true, true) => is_depth_encoding(e),
        (true, false) => compressed_depth_encoding(e).is_some(),
    };
    let Some(bad) = msgs.iter().find(|s| !ok(&s.encoding)) else { return Ok(()) };
    let supported = match (depth, raw) {
        (false, true) => "rgb8, bgr8, rgba8, bgra8 or mono8",
        (false, false) => "jpeg or png",
        (true, true) => "16UC1 or 32FC1",
        (true, false) => "16UC1 or 32FC1, as image_transport's compressedDepth",
    };
    Err(IngestError::file(
        origin,
        format!(
            "topic {topic} message {}: {} {} {:?} is not supported ({supported})",
            bad.at.index,
            if depth { "depth" } else { "colour" },
            if raw { "encoding" } else { "format" },
            bad.encoding
        ),
    ))
}

fn is_compressed_color(format: &str) -> bool {
    let f = format.to_ascii_lowercase();
    !is_compressed_depth(format) && (f.contains("jpeg") || f.contains("jpg") || f.contains("png"))
}

/// The depth encoding of a `compressedDepth` format (`16UC1` or `32FC1`).
fn compressed_depth_encoding(format: &str) -> Option<&'static str> {
    let enc = format.split(';').next().unwrap_or("").trim();
    match enc {
        "16UC1" => Some("16UC1"),
        "32FC1" => Some("32FC1"),
        _ => None,
    }
}

/// Intrinsics from a `CameraInfo` topic: `camera_info_topic`, else the one
/// in the colour images' frame, else the colour topic's sibling, else the
/// only one.
fn camera_info(
    cfg: &McapInput,
    origin: &Path,
    scan: &Scan,
    color_topic: &str,
    frame_id: &str,
) -> Result<([f64; 4], Option<ExpectedSize>), IngestError> {
    let topics: Vec<&str> = scan.infos.keys().chain(scan.info_errors.keys()).map(String::as_str).collect();
    let chosen = match &cfg.camera_info_topic {
        Some(name) => {
            let hits: Vec<&str> = topics.iter().copied().filter(|t| topic_matches(t, name)).collect();
            match hits[..] {
                [one] => one,
                _ => {
                    return Err(IngestError::Config(format!(
                        "stages.ingest.camera_info_topic: {name:?} matches {} sensor_msgs/msg/CameraInfo topics of the bag (those are: {})",
                        hits.len(),
                        list(&topics)
                    )))
                }
            }
        }
        None => {
            let parent = color_topic.rsplit_once('/').map_or("", |(p, _)| p);
            let same_frame: Vec<&str> = topics
                .iter()
                .copied()
                .filter(|t| scan.infos.get(*t).and_then(|v| v.first()).is_some_and(|i| i.header.frame_id == frame_id))
                .collect();
            let sibling: Vec<&str> =
                topics.iter().copied().filter(|t| t.rsplit_once('/').map_or("", |(p, _)| p) == parent).collect();
            match (&topics[..], &same_frame[..], &sibling[..]) {
                ([], _, _) => {
                    return Err(IngestError::Config(format!(
                        "stages.ingest.intrinsics: {} has no sensor_msgs/msg/CameraInfo topic; set stages.ingest.intrinsics = [fx, fy, cx, cy]",
                        origin.display()
                    )))
                }
                ([one], _, _) | (_, [one], _) | (_, _, [one]) => *one,
                _ => {
                    return Err(IngestError::Config(format!(
                        "stages.ingest.camera_info_topic: {} CameraInfo topics ({}) and none is obviously the colour camera's; set camera_info_topic",
                        topics.len(),
                        list(&topics)
                    )))
                }
            }
        }
    };
    if let Some(e) = scan.info_errors.get(chosen) {
        return Err(IngestError::file(origin, e));
    }
    let infos = scan.infos.get(chosen).map(Vec::as_slice).unwrap_or_default();
    let Some(info) = infos.first() else {
        return Err(IngestError::file(origin, format!("topic {chosen} holds no intact CameraInfo")));
    };
    let fk = pinhole(info, chosen)?;
    if infos.iter().skip(1).any(|i| i.k != info.k || (i.width, i.height) != (info.width, info.height)) {
        log::warn!(
            "{}: topic {chosen}: the calibration changes during the bag; its first message is used",
            origin.display()
        );
    }
    let expected = (info.width > 0 && info.height > 0).then(|| ExpectedSize {
        width: info.width,
        height: info.height,
        origin: format!("the intrinsics of topic {chosen}"),
    });
    Ok((fk, expected))
}

// ---------------------------------------------------------------- tf

/// The transforms of a bag, by child frame (every frame has one parent).
struct TfTree {
    /// child -> (parent, samples sorted by stamp).
    dynamic: BTreeMap<String, (String, Vec<(u64, Pose)>)>,
    statics: BTreeMap<String, (String, Pose)>,
}

impl TfTree {
    fn new(dynamic: Vec<Transform>, statics: Vec<Transform>) -> TfTree {
        let mut d: BTreeMap<String, (String, Vec<(u64, Pose)>)> = BTreeMap::new();
        for t in dynamic {
            let e = d.entry(t.child).or_insert_with(|| (t.parent.clone(), Vec::new()));
            e.0 = t.parent;
            e.1.push((t.stamp_ns, t.parent_from_child));
        }
        for (_, samples) in d.values_mut() {
            samples.sort_by_key(|s| s.0);
        }
        // A later static transform of a frame replaces an earlier one, as in tf2.
        let statics = statics.into_iter().map(|t| (t.child, (t.parent, t.parent_from_child))).collect();
        TfTree { dynamic: d, statics }
    }

    fn is_empty(&self) -> bool {
        self.dynamic.is_empty() && self.statics.is_empty()
    }

    fn parent(&self, frame: &str) -> Option<&str> {
        self.statics.get(frame).map(|s| s.0.as_str()).or_else(|| self.dynamic.get(frame).map(|d| d.0.as_str()))
    }

    /// Whether `frame` is below `world` (whatever the time).
    fn reaches(&self, world: &str, frame: &str) -> Result<(), String> {
        let mut f = frame;
        for _ in 0..=self.dynamic.len() + self.statics.len() {
            if f == world {
                return Ok(());
            }
            match self.parent(f) {
                Some(p) => f = p,
                None => {
                    return Err(format!("frame {frame} is not below frame {world} in /tf (its tree's root is {f})"))
                }
            }
        }
        Err(format!("/tf has a cycle above frame {frame}"))
    }

    /// The topmost frame above `frame`.
    fn root_of(&self, frame: &str) -> Option<String> {
        let mut f = frame;
        for _ in 0..=self.dynamic.len() + self.statics.len() {
            match self.parent(f) {
                Some(p) => f = p,
                None => return (f != frame).then(|| f.to_string()),
            }
        }
        None // a cycle
    }

    /// `parent_from_child` of `child` at `t`: a static transform, or the
    /// moving one interpolated (linear translation, slerp rotation).
    fn step(&self, child: &str, t: u64) -> Result<Pose, String> {
        if let Some((_, p)) = self.statics.get(child) {
            return Ok(*p);
        }
        let Some((parent, s)) = self.dynamic.get(child) else { return Err(format!("no transform to frame {child}")) };
        let k = s.partition_point(|x| x.0 < t);
        match (k.checked_sub(1).and_then(|i| s.get(i)), s.get(k)) {
            (_, Some(&(t1, p1))) if t1 == t => Ok(p1),
            (Some(&(t0, p0)), Some(&(t1, p1))) => {
                let a = (t - t0) as f64 / (t1 - t0) as f64;
                Ok(Pose {
                    rotation: p0.rotation.slerp(p1.rotation, a).normalize(),
                    translation: p0.translation.lerp(p1.translation, a),
                })
            }
            _ => Err(format!("{parent} -> {child} is not recorded around {} ns (extrapolation)", t)),
        }
    }

    /// `world_from_frame` at `t`.
    fn lookup(&self, world: &str, frame: &str, t: u64) -> Result<Pose, String> {
        let mut pose = Pose::IDENTITY;
        let mut f = frame.to_string();
        for _ in 0..=self.dynamic.len() + self.statics.len() {
            if f == world {
                return Ok(pose);
            }
            let Some(parent) = self.parent(&f).map(str::to_string) else {
                return Err(format!("frame {frame} is not below frame {world} in /tf (its tree's root is {f})"));
            };
            pose = self.step(&f, t)?.compose(&pose);
            f = parent;
        }
        Err(format!("/tf has a cycle above frame {frame}"))
    }
}

// ---------------------------------------------------------------- loading

/// One colour message's RGB8 pixels: `(width, height, rgb)`.
pub(crate) fn decode_color(compressed: bool, bytes: &[u8]) -> Result<(u32, u32, Vec<u8>), String> {
    if !compressed {
        let img = Image::decode(bytes).map_err(|e| format!("not a {IMAGE}: {e}"))?;
        return Ok((img.width, img.height, img.pixels().to_rgb()?));
    }
    let img = Compressed::decode(bytes).map_err(|e| format!("not a {COMPRESSED}: {e}"))?;
    let rgb = crate::reader::decode_image(img.data, None)
        .map_err(|e| format!("cannot decode the {} image: {e}", img.format))?
        .into_rgb8();
    let (w, h) = rgb.dimensions();
    if w == 0 || h == 0 {
        return Err(format!("empty colour image ({w}x{h})"));
    }
    Ok((w, h, rgb.into_raw()))
}

/// One depth message in metres: `(width, height, depth)`.
pub(crate) fn decode_depth(compressed: bool, bytes: &[u8], scale: f64) -> Result<(u32, u32, Vec<f32>), String> {
    if !compressed {
        let img = Image::decode(bytes).map_err(|e| format!("not a {IMAGE}: {e}"))?;
        return Ok((img.width, img.height, img.pixels().to_depth(scale)?));
    }
    let img = Compressed::decode(bytes).map_err(|e| format!("not a {COMPRESSED}: {e}"))?;
    decode_compressed_depth(&img, scale)
}

/// The header of an image message (raw or compressed).
pub(crate) fn image_header(compressed: bool, bytes: &[u8]) -> Result<Header, String> {
    if compressed {
        Compressed::decode(bytes).map(|i| i.header).map_err(|e| format!("not a {COMPRESSED}: {e}"))
    } else {
        Image::decode(bytes).map(|i| i.header).map_err(|e| format!("not a {IMAGE}: {e}"))
    }
}

/// Every decoding ingest applies to a CDR message from a bag or a live
/// topic, all on `bytes`: colour and depth, raw and compressed, camera
/// info with its pinhole check, and `/tf`. Returns how many succeeded; for
/// the fuzzer, which checks that none panics on any input.
pub fn decode_every_way(bytes: &[u8]) -> usize {
    let results = [
        decode_color(false, bytes).is_ok(),
        decode_color(true, bytes).is_ok(),
        decode_depth(false, bytes, 0.001).is_ok(),
        decode_depth(true, bytes, 0.001).is_ok(),
        image_header(false, bytes).is_ok(),
        CameraInfo::decode(bytes).is_ok_and(|info| pinhole(&info, "fuzz").is_ok()),
        tf_message(bytes).is_ok(),
    ];
    results.iter().filter(|&&ok| ok).count()
}

/// `[fx, fy, cx, cy]` of a camera info, refused when not a pinhole camera
/// or not rectified.
pub(crate) fn pinhole(info: &CameraInfo, topic: &str) -> Result<[f64; 4], IngestError> {
    let k = info.k;
    let fk = [k[0], k[4], k[2], k[5]];
    let [fx, fy, cx, cy] = fk;
    if !(fx.is_finite() && fx > 0.0 && fy.is_finite() && fy > 0.0 && cx.is_finite() && cy.is_finite()) {
        return Err(IngestError::Config(format!(
            "stages.ingest.intrinsics: topic {topic}: K gives fx = {fx}, fy = {fy}, cx = {cx}, cy = {cy}; set stages.ingest.intrinsics"
        )));
    }
    if info.d.iter().any(|&d| d != 0.0) {
        return Err(IngestError::Config(format!(
            "stages.ingest.intrinsics: topic {topic}: distortion {} {:?} is not zero, and NEWTON needs rectified images: record the rectified topic (image_proc's image_rect), or set stages.ingest.intrinsics = [fx, fy, cx, cy] to take these images as undistorted",
            info.distortion_model, info.d
        )));
    }
    Ok(fk)
}

impl Bag {
    fn payload(&self, at: &BagRef) -> Result<(Vec<u8>, String, PathBuf), IngestError> {
        let file = self.files.get(at.file).ok_or_else(|| IngestError::Config("a bag entry of no split file".into()))?;
        let topic = file.channels.get(&at.r.channel_id).map_or("?".to_string(), |c| c.topic.clone());
        let bytes = read_message(&file.path, file.file_len, &file.channels, &at.r)
            .map_err(|why| IngestError::file(&file.path, format!("topic {topic} message {}: {why}", at.index)))?;
        Ok((bytes, topic, file.path.clone()))
    }

    /// Colour and depth of one frame.
    pub(crate) fn load(
        &self,
        color: &BagRef,
        depth: &BagRef,
        intrinsics: [f64; 4],
        depth_scale: f64,
    ) -> Result<RawFrame, IngestError> {
        let (bytes, topic, path) = self.payload(color)?;
        let err = |why: String| IngestError::file(&path, format!("topic {topic} message {}: {why}", color.index));
        let (w, h, rgb) = decode_color(self.color_schema == ImageSchema::Compressed, &bytes).map_err(err)?;
        let (dbytes, dtopic, dpath) = self.payload(depth)?;
        let derr = |why: String| IngestError::file(&dpath, format!("topic {dtopic} message {}: {why}", depth.index));
        let (dw, dh, depth_m) =
            decode_depth(self.depth_schema == ImageSchema::Compressed, &dbytes, depth_scale).map_err(derr)?;
        if (w, h) != (dw, dh) {
            return Err(derr(format!(
                "depth is {dw}x{dh} but its colour image (topic {topic} message {}) is {w}x{h}",
                color.index
            )));
        }
        let [fx, fy, cx, cy] = intrinsics;
        Ok(RawFrame { camera: Camera { width: w, height: h, fx, fy, cx, cy }, rgb, depth: depth_m, path })
    }
}

/// image_transport's `compressedDepth`: a 12-byte header (`int32` format,
/// two `f32` quantisation parameters), then a PNG: 16-bit depth units for
/// `16UC1`, quantised inverse depth (`a / (v - b)` metres) for `32FC1`.
pub(crate) fn decode_compressed_depth(img: &Compressed, scale: f64) -> Result<(u32, u32, Vec<f32>), String> {
    let enc = compressed_depth_encoding(&img.format)
        .ok_or_else(|| format!("compressedDepth format {:?}: expected 16UC1 or 32FC1", img.format))?;
    let (head, png) = img.data.split_at_checked(12).ok_or_else(|| {
        format!("compressedDepth data of {} bytes is shorter than its 12-byte header", img.data.len())
    })?;
    let qa = f32::from_le_bytes([head[4], head[5], head[6], head[7]]);
    let qb = f32::from_le_bytes([head[8], head[9], head[10], head[11]]);
    let decoded = crate::reader::decode_image(png, Some(image::ImageFormat::Png))
        .map_err(|e| format!("cannot decode the compressedDepth PNG: {e}"))?;
    let (w, h) = (decoded.width(), decoded.height());
    let units = decoded.into_luma16().into_raw();
    let depth = match enc {
        "16UC1" => units.iter().map(|&v| depth_from_units(v, scale)).collect(),
        _ => units
            .iter()
            .map(|&v| {
                let z = if v == 0 { 0.0 } else { qa / (f32::from(v) - qb) };
                if z.is_finite() && z > 0.0 {
                    z
                } else {
                    0.0
                }
            })
            .collect(),
    };
    Ok((w, h, depth))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A little-endian CDR writer for the tests.
    #[derive(Default)]
    struct W(Vec<u8>);
    impl W {
        fn new() -> W {
            W(vec![0, 1, 0, 0])
        }
        fn pad(&mut self, a: usize) {
            while !(self.0.len() - 4).is_multiple_of(a) {
                self.0.push(0);
            }
        }
        fn u32(&mut self, v: u32) -> &mut W {
            self.pad(4);
            self.0.extend(v.to_le_bytes());
            self
        }
        fn f64(&mut self, v: f64) -> &mut W {
            self.pad(8);
            self.0.extend(v.to_le_bytes());
            self
        }
        fn string(&mut self, s: &str) -> &mut W {
            self.u32(s.len() as u32 + 1);
            self.0.extend(s.as_bytes());
            self.0.push(0);
            self
        }
        fn header(&mut self, sec: u32, nsec: u32, frame: &str) -> &mut W {
            self.u32(sec).u32(nsec).string(frame)
        }
    }

    fn image(encoding: &str, w: u32, h: u32, step: u32, data: &[u8]) -> Vec<u8> {
        let mut m = W::new();
        m.header(12, 5, "cam").u32(h).u32(w).string(encoding);
        m.0.push(0);
        m.u32(step).u32(data.len() as u32);
        m.0.extend(data);
        m.0
    }

    #[test]
    fn image_decodes_and_every_truncation_is_an_error() {
        let b = image("rgb8", 2, 1, 6, &[1, 2, 3, 4, 5, 6]);
        let img = Image::decode(&b).unwrap();
        assert_eq!(img.header, Header { stamp_ns: 12_000_000_005, frame_id: "cam".into() });
        assert_eq!((img.width, img.height, img.step, img.encoding.as_str()), (2, 1, 6, "rgb8"));
        assert_eq!(img.pixels().to_rgb().unwrap(), [1, 2, 3, 4, 5, 6]);
        for n in 0..b.len() {
            let e = Image::decode(&b[..n]).err().unwrap_or_else(|| panic!("{n} bytes decoded"));
            assert!(e.contains("truncated") || e.contains("shorter"), "{n}: {e}");
        }
        let mut huge = b.clone();
        let len_at = b.len() - 6 - 4;
        huge[len_at..len_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(Image::decode(&huge).err().unwrap().contains("claims"));
        let mut other = b.clone();
        other[1] = 2;
        assert!(Image::decode(&other).err().unwrap().contains("0x0002"));
    }

    #[test]
    fn camera_info_and_tf_decode() {
        let mut m = W::new();
        m.header(1, 0, "cam").u32(480).u32(640).string("plumb_bob").u32(5);
        for _ in 0..5 {
            m.f64(0.0);
        }
        for v in [500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0] {
            m.f64(v);
        }
        let info = CameraInfo::decode(&m.0).unwrap();
        assert_eq!((info.width, info.height, info.k[0], info.k[5]), (640, 480, 500.0, 240.0));
        assert_eq!(info.d, vec![0.0; 5]);

        let mut t = W::new();
        t.u32(1).header(3, 0, "odom").string("base");
        for v in [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
            t.f64(v);
        }
        let v = tf_message(&t.0).unwrap();
        assert_eq!(v.len(), 1);
        assert_eq!((v[0].parent.as_str(), v[0].child.as_str(), v[0].stamp_ns), ("odom", "base", 3_000_000_000));
        assert_eq!(v[0].parent_from_child.translation, glam::DVec3::new(1.0, 2.0, 3.0));
    }

    fn tf(stamp: u64, parent: &str, child: &str, x: f64, yaw: f64) -> Transform {
        Transform {
            stamp_ns: stamp,
            parent: parent.into(),
            child: child.into(),
            parent_from_child: Pose::new(glam::DQuat::from_rotation_z(yaw), glam::DVec3::new(x, 0.0, 0.0)),
        }
    }

    #[test]
    fn tf_chains_statics_and_interpolates_moving_frames() {
        let tree = TfTree::new(
            vec![tf(10, "odom", "base", 0.0, 0.0), tf(20, "odom", "base", 2.0, 1.0)],
            vec![tf(0, "map", "odom", 5.0, 0.0), tf(0, "base", "cam", 0.0, 0.5)],
        );
        assert_eq!(tree.root_of("cam").as_deref(), Some("map"));
        let p = tree.lookup("map", "cam", 20).unwrap();
        let want = tf(0, "", "", 5.0, 0.0)
            .parent_from_child
            .compose(&tf(0, "", "", 2.0, 1.0).parent_from_child)
            .compose(&tf(0, "", "", 0.0, 0.5).parent_from_child);
        assert!(p.distance_to(&want).0 < 1e-12 && p.distance_to(&want).1 < 1e-12);
        let mid = tree.lookup("odom", "base", 15).unwrap();
        assert!((mid.translation.x - 1.0).abs() < 1e-12 && (mid.angle() - 0.5).abs() < 1e-12);
        assert!(tree.lookup("map", "cam", 25).unwrap_err().contains("extrapolation"));
        assert!(tree.lookup("world", "cam", 20).unwrap_err().contains("not below frame world"));
    }

    #[test]
    fn topic_choice_prefers_a_raw_stream_over_its_own_transports() {
        let all = ["/cam/image_raw", "/cam/image_raw/compressed", "/depth/image_raw"];
        let raw = |t: &str| !t.ends_with("compressed");
        let c = choose("color_topic", "colour", None, &all, &all[..2], raw).unwrap();
        assert_eq!(c, "/cam/image_raw");
        let e = choose("color_topic", "colour", None, &all, &["/a/image", "/b/image"], |_| true).unwrap_err();
        assert!(e.to_string().contains("/a/image, /b/image"), "{e}");
        assert_eq!(choose("color_topic", "colour", Some("compressed"), &all, &[], raw).unwrap(), all[1]);
    }
}
