//! MCAP files, read with the project's forgiving reader
//! ([`newton_dataflow::mcap_read`]): damaged chunks are logged as warnings
//! and every intact message is used.
//!
//! Two sources, in this order:
//! - A NEWTON recording: the channel whose topic ends with `/ingest/frames`
//!   and whose schema is `newton.RgbdFrame` (any run name). Messages are
//!   decoded strictly ([`newton_msgs::decode`]); each frame keeps its
//!   camera, ground-truth pose, `frame_index` and `source`, and its stamp is
//!   the header's `stamp_ns`. Config `intrinsics` replace the frames'.
//!   When a file holds several such channels, `color_topic` picks one.
//! - Foxglove images, when there is no such channel (or `color_topic` /
//!   `depth_topic` name Foxglove topics): colour from a `foxglove.RawImage`
//!   (`rgb8`, `bgr8`, `rgba8`, `bgra8`) or `foxglove.CompressedImage` (jpeg
//!   or png) topic, depth from a `foxglove.RawImage` topic (`16UC1`, times
//!   `depth_scale`, millimetres by default; or `32FC1` in metres, non-finite
//!   or non-positive values meaning no depth). Colour and depth are paired
//!   by their message timestamps as TUM's tools do (closest first, |dt| <
//!   0.02 s); stamps are the colour timestamps. Intrinsics come from the
//!   config, else the first message of a `foxglove.CameraCalibration` topic
//!   (its `K`, row-major; a non-zero distortion is ignored with a warning).
//!   When several topics qualify, `color_topic` / `depth_topic` choose;
//!   a topic is named in full, or by its end after a `/` (`ingest/image`).
//!
//! Opening scans the file once and keeps, for each frame, where its
//! messages are (the chunk or record offset); [`McapSource::load`] reads
//! that one record back (re-framed as a tiny MCAP for the same reader), so
//! memory stays at one chunk whatever the recording's length.

use super::parse::{associate_within, fmt_stamp};
use super::ros2::{self, BagRef};
use super::{mcap_input, Format, KeyGroups};
use crate::config::{IngestConfig, McapInput, FILE_KEYS, FRAME_KEYS, TF_KEYS, TOPIC_KEYS};
use crate::raw_image::{is_color_encoding, is_depth_encoding, RawImageRef};
use crate::reader::{Entry, EntryData, ExpectedSize, IngestError, RawFrame, Reader};
use newton_dataflow::mcap_read::{self, Channel, Contents, Message};
use newton_geom::{Camera, Pose};
use newton_msgs::foxglove::{CameraCalibration, RawImage};
use newton_msgs::pb;
use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

const RGBD_SCHEMA: &str = "newton.RgbdFrame";
const FRAMES_SUFFIX: &str = "/ingest/frames";
const RAW_SCHEMA: &str = "foxglove.RawImage";
const COMPRESSED_SCHEMA: &str = "foxglove.CompressedImage";
const CALIBRATION_SCHEMA: &str = "foxglove.CameraCalibration";

/// Foxglove's `CompressedImage` (not among `newton_msgs`' schemas).
#[derive(Clone, PartialEq, prost::Message)]
pub struct CompressedImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<prost_types::Timestamp>,
    #[prost(string, tag = "4")]
    pub frame_id: String,
    #[prost(bytes = "vec", tag = "2")]
    pub data: Vec<u8>,
    /// `jpeg`, `png`, ...
    #[prost(string, tag = "3")]
    pub format: String,
}

/// Where one message is in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct McapRef {
    /// Byte offset of the chunk holding the message (or of its record).
    pub offset: u64,
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time: u64,
    /// Earlier messages of the same chunk with the same three keys.
    pub ordinal: u32,
}

/// The messages of one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum McapFrame {
    /// A NEWTON `RgbdFrame`.
    Newton(McapRef),
    /// A Foxglove colour image and depth image.
    Foxglove { color: McapRef, depth: McapRef },
    /// A ROS 2 colour image and depth image (of any split of the bag).
    Ros2 { color: BagRef, depth: BagRef },
}

/// The opened file, as [`Reader::load`] needs it.
#[derive(Debug, Clone)]
pub struct McapSource {
    pub(crate) path: PathBuf,
    channels: BTreeMap<u16, Channel>,
    /// Channel id -> schema name.
    schemas: BTreeMap<u16, String>,
    file_len: u64,
    /// NEWTON frames: config intrinsics replacing the frames' own.
    /// Foxglove and ROS 2: the intrinsics in use.
    intrinsics: Option<[f64; 4]>,
    /// A ROS 2 bag's split files.
    bag: Option<ros2::Bag>,
}

fn stamp_of(t: Option<&prost_types::Timestamp>) -> Option<u64> {
    let t = t?;
    let s = u64::try_from(t.seconds).ok()?;
    let n = u64::try_from(t.nanos).ok().filter(|&n| n < 1_000_000_000)?;
    s.checked_mul(1_000_000_000)?.checked_add(n)
}

/// What the scan keeps of one message (no image buffers).
#[derive(Debug, Clone)]
struct Scanned {
    r: McapRef,
    stamp: u64,
    /// Colour/depth encoding (`rgb8`, `16UC1`, `jpeg`...).
    encoding: String,
    frame_id: String,
    newton: Option<NewtonInfo>,
}

#[derive(Debug, Clone)]
struct NewtonInfo {
    seq: u64,
    frame_index: u64,
    camera: Camera,
    gt_pose: Result<Option<Pose>, String>,
    source: String,
}

#[derive(Default)]
struct Scan {
    by_channel: BTreeMap<u16, Vec<Scanned>>,
    calibrations: BTreeMap<u16, Vec<CameraCalibration>>,
    /// Per channel, the first message that does not decode (an error if
    /// that channel is used, ignored otherwise).
    errors: BTreeMap<u16, String>,
    last_offset: Option<u64>,
    chunk_keys: Vec<(u16, u32, u64)>,
    /// The CDR channels' messages (a ROS 2 bag).
    ros: ros2::Scan,
}

fn schema_of<'a>(c: &'a Contents, ch: &Channel) -> &'a str {
    c.schemas.get(&ch.schema_id).map_or("", |s| s.name.as_str())
}

fn is_protobuf(ch: &Channel) -> bool {
    ch.message_encoding == "protobuf"
}

impl Scan {
    fn take(&mut self, c: &Contents, m: Message) {
        if self.last_offset != Some(m.offset) {
            self.last_offset = Some(m.offset);
            self.chunk_keys.clear();
        }
        let key = (m.channel_id, m.sequence, m.log_time);
        let ordinal = self.chunk_keys.iter().filter(|k| **k == key).count() as u32;
        self.chunk_keys.push(key);
        let Some(ch) = c.channels.get(&m.channel_id) else { return };
        if ch.message_encoding == "cdr" {
            self.ros.take(0, c, &m, ordinal);
            return;
        }
        if !is_protobuf(ch) || self.errors.contains_key(&m.channel_id) {
            return;
        }
        let r =
            McapRef { offset: m.offset, channel_id: m.channel_id, sequence: m.sequence, log_time: m.log_time, ordinal };
        let topic = ch.topic.as_str();
        let at =
            |what: &str| format!("topic {topic} message {} (log time {}): {what}", m.sequence, fmt_stamp(m.log_time));
        let scanned = match schema_of(c, ch) {
            RGBD_SCHEMA if topic.ends_with(FRAMES_SUFFIX) => match newton_msgs::decode::<pb::RgbdFrame>(topic, &m.data)
            {
                Err(e) => {
                    self.errors.insert(m.channel_id, e.to_string());
                    return;
                }
                Ok(f) => {
                    let h = f.header.unwrap_or_default();
                    let cam = f.camera.unwrap_or_default();
                    let camera =
                        Camera { width: cam.width, height: cam.height, fx: cam.fx, fy: cam.fy, cx: cam.cx, cy: cam.cy };
                    let gt_pose = match f.gt_pose {
                        None => Ok(None),
                        Some(p) => recorded_pose(&p)
                            .map(Some)
                            .ok_or_else(|| format!("{topic} seq {}: non-finite or degenerate gt_pose", h.seq)),
                    };
                    let source = if f.source.is_empty() { format!("{topic} seq {}", h.seq) } else { f.source };
                    Scanned {
                        r,
                        stamp: h.stamp_ns,
                        encoding: String::new(),
                        frame_id: String::new(),
                        newton: Some(NewtonInfo { seq: h.seq, frame_index: f.frame_index, camera, gt_pose, source }),
                    }
                }
            },
            RAW_SCHEMA => match <RawImage as prost::Message>::decode(&m.data[..]) {
                Err(e) => {
                    self.errors.insert(m.channel_id, at(&format!("not a foxglove.RawImage: {e}")));
                    return;
                }
                Ok(img) => {
                    let Some(stamp) = stamp_of(img.timestamp.as_ref()) else {
                        self.errors.insert(m.channel_id, at("no valid timestamp"));
                        return;
                    };
                    Scanned { r, stamp, encoding: img.encoding, frame_id: img.frame_id, newton: None }
                }
            },
            COMPRESSED_SCHEMA => match <CompressedImage as prost::Message>::decode(&m.data[..]) {
                Err(e) => {
                    self.errors.insert(m.channel_id, at(&format!("not a foxglove.CompressedImage: {e}")));
                    return;
                }
                Ok(img) => {
                    let Some(stamp) = stamp_of(img.timestamp.as_ref()) else {
                        self.errors.insert(m.channel_id, at("no valid timestamp"));
                        return;
                    };
                    Scanned {
                        r,
                        stamp,
                        encoding: img.format.to_ascii_lowercase(),
                        frame_id: img.frame_id,
                        newton: None,
                    }
                }
            },
            CALIBRATION_SCHEMA => {
                match <CameraCalibration as prost::Message>::decode(&m.data[..]) {
                    Ok(cal) => self.calibrations.entry(m.channel_id).or_default().push(cal),
                    Err(e) => log::warn!(
                        "{}; calibration message ignored",
                        at(&format!("not a foxglove.CameraCalibration: {e}"))
                    ),
                }
                return;
            }
            _ => return,
        };
        self.by_channel.entry(m.channel_id).or_default().push(scanned);
    }
}

/// A recorded pose, bit for bit when its quaternion is already a unit one
/// (so re-ingesting a recording republishes the same bytes).
fn recorded_pose(p: &pb::Pose) -> Option<Pose> {
    let normalised = Pose::from_tum(p.to_array())?;
    let q = glam::DQuat::from_xyzw(p.qx, p.qy, p.qz, p.qw);
    if (q.length() - 1.0).abs() > 1e-9 {
        return Some(normalised);
    }
    Some(Pose { rotation: q, translation: glam::DVec3::new(p.tx, p.ty, p.tz) })
}

fn is_compressed_format(e: &str) -> bool {
    matches!(e, "jpeg" | "jpg" | "png" | "image/jpeg" | "image/png")
}

/// Does `topic` answer to the configured `name` (in full, or its end after a `/`)?
pub(crate) fn topic_matches(topic: &str, name: &str) -> bool {
    let name = name.trim_start_matches('/');
    topic == name || topic.trim_start_matches('/') == name || topic.ends_with(&format!("/{name}"))
}

/// An MCAP file or a rosbag2 folder. Its depth scale is only used for
/// Foxglove and ROS `16UC1` depth (millimetres by convention); NEWTON frames
/// and `32FC1` images are in metres already.
pub(crate) struct Mcap;

impl Format for Mcap {
    fn default_depth_scale(&self) -> f64 {
        0.001
    }

    fn keys(&self) -> KeyGroups {
        &[FRAME_KEYS, FILE_KEYS, TOPIC_KEYS, TF_KEYS]
    }

    fn open(&self, cfg: &IngestConfig) -> Result<Reader, IngestError> {
        open(mcap_input(cfg)?, cfg.intrinsics, cfg.depth_scale)
    }
}

/// Opens an MCAP file as a frame source.
pub fn open(cfg: &McapInput, intrinsics: Option<[f64; 4]>, depth_scale: f64) -> Result<Reader, IngestError> {
    let path = cfg.path.as_path();
    if path.is_dir() {
        let files = ros2::bag_files(path)?;
        let (scan, files) = ros2::scan_files(&files)?;
        return open_ros2(cfg, intrinsics, depth_scale, path, scan, files);
    }
    if !path.is_file() {
        return Err(IngestError::file(
            path,
            "recording not found (stages.ingest.path must name an .mcap file or a rosbag2 folder)",
        ));
    }
    let mut scan = Scan::default();
    let contents = mcap_read::read(path, |c, m| scan.take(c, m))
        .map_err(|e| IngestError::file(path, format!("cannot read: {e}")))?;
    if let Some(d) = contents.damage.first().filter(|d| d.offset == 0 && d.reason.starts_with("not an MCAP")) {
        return Err(IngestError::file(path, &d.reason));
    }
    for d in &contents.damage {
        let lost =
            if d.topics.is_empty() { String::new() } else { format!(" (messages lost on {})", d.topics.join(", ")) };
        log::warn!("{}: damaged at byte {}: {}{lost}", path.display(), d.offset, d.reason);
    }
    let channels: Vec<&Channel> = contents.channels.values().collect();
    let has_schema = |ch: &Channel, s: &str| schema_of(&contents, ch) == s && is_protobuf(ch);
    let newton: Vec<&Channel> = channels
        .iter()
        .copied()
        .filter(|ch| has_schema(ch, RGBD_SCHEMA) && ch.topic.ends_with(FRAMES_SUFFIX))
        .collect();
    let images: Vec<&Channel> =
        channels.iter().copied().filter(|ch| has_schema(ch, RAW_SCHEMA) || has_schema(ch, COMPRESSED_SCHEMA)).collect();

    // Which source: an explicit colour topic decides, else ingest/frames first.
    let chosen_color = match &cfg.color_topic {
        Some(name) => {
            let hits: Vec<&Channel> =
                newton.iter().chain(images.iter()).copied().filter(|ch| topic_matches(&ch.topic, name)).collect();
            match hits[..] {
                [one] => Some(one),
                [] => {
                    let all: Vec<&str> = newton.iter().chain(images.iter()).map(|ch| ch.topic.as_str()).collect();
                    return Err(IngestError::Config(format!(
                        "stages.ingest.color_topic: {name:?} is not an ingest/frames, foxglove.RawImage or foxglove.CompressedImage topic of {} (those are: {})",
                        path.display(),
                        list(&all)
                    )));
                }
                _ => {
                    return Err(IngestError::Config(format!(
                        "stages.ingest.color_topic: {name:?} matches several topics of {} ({}); name one in full",
                        path.display(),
                        list(&hits.iter().map(|c| c.topic.as_str()).collect::<Vec<_>>())
                    )))
                }
            }
        }
        None => None,
    };
    let use_newton = match chosen_color {
        Some(ch) => has_schema(ch, RGBD_SCHEMA),
        None => !newton.is_empty() && cfg.depth_topic.is_none(),
    };
    let source = McapSource {
        path: path.to_path_buf(),
        channels: contents.channels.clone(),
        schemas: contents.channels.values().map(|ch| (ch.id, schema_of(&contents, ch).to_string())).collect(),
        file_len: contents.file_len,
        intrinsics: None,
        bag: None,
    };
    if newton.is_empty() && images.is_empty() && scan.ros.has_images() {
        let file = ros2::BagFile {
            path: path.to_path_buf(),
            channels: contents.channels.clone(),
            file_len: contents.file_len,
        };
        return open_ros2(cfg, intrinsics, depth_scale, path, scan.ros, vec![file]);
    }
    if use_newton {
        if let Some(d) = &cfg.depth_topic {
            return Err(IngestError::Config(format!(
                "stages.ingest.depth_topic: {d:?} is set, but the frames of a NEWTON recording carry their depth; remove depth_topic or name a Foxglove colour topic in color_topic"
            )));
        }
        let ch = match (chosen_color, &newton[..]) {
            (Some(ch), _) => ch,
            (None, [ch]) => *ch,
            (None, _) => {
                return Err(IngestError::Config(format!(
                    "stages.ingest.color_topic: {} holds several ingest/frames channels ({}); set color_topic to one of them",
                    path.display(),
                    list(&newton.iter().map(|c| c.topic.as_str()).collect::<Vec<_>>())
                )))
            }
        };
        if let Some(e) = scan.errors.remove(&ch.id) {
            return Err(IngestError::file(path, e));
        }
        return open_newton(intrinsics, depth_scale, source, ch, scan.by_channel.remove(&ch.id).unwrap_or_default());
    }

    if images.is_empty() && scan.ros.is_ros() {
        let all: Vec<String> =
            channels.iter().map(|ch| format!("{} ({})", ch.topic, schema_of(&contents, ch))).collect();
        return Err(IngestError::file(path, format!("{}; channels: {}", scan.ros.without_images(), all.join(", "))));
    }
    if images.is_empty() {
        let all: Vec<String> = channels
            .iter()
            .map(|ch| format!("{} ({} {})", ch.topic, schema_of(&contents, ch), ch.message_encoding))
            .collect();
        return Err(IngestError::file(
            path,
            format!(
                "no {RGBD_SCHEMA} channel on */ingest/frames and no protobuf foxglove.RawImage or foxglove.CompressedImage topic; channels: {}{}",
                if all.is_empty() { "none".to_string() } else { all.join(", ") },
                if contents.damage.is_empty() { String::new() } else { format!(" ({} damaged regions, see the warnings)", contents.damage.len()) }
            ),
        ));
    }
    let first_encoding = |ch: &Channel| scan.by_channel.get(&ch.id).and_then(|v| v.first()).map(|s| s.encoding.clone());
    let color_ch = match chosen_color {
        Some(ch) => ch,
        None => {
            let candidates: Vec<&Channel> = images
                .iter()
                .copied()
                .filter(|ch| {
                    has_schema(ch, COMPRESSED_SCHEMA) || first_encoding(ch).is_some_and(|e| is_color_encoding(&e))
                })
                .collect();
            pick("color_topic", "colour", path, candidates)?
        }
    };
    let depth_ch = match &cfg.depth_topic {
        Some(name) => {
            let hits: Vec<&Channel> = images
                .iter()
                .copied()
                .filter(|ch| has_schema(ch, RAW_SCHEMA) && topic_matches(&ch.topic, name))
                .collect();
            match hits[..] {
                [one] => one,
                _ => {
                    let raw: Vec<&str> =
                        images.iter().filter(|ch| has_schema(ch, RAW_SCHEMA)).map(|ch| ch.topic.as_str()).collect();
                    return Err(IngestError::Config(format!(
                        "stages.ingest.depth_topic: {name:?} matches {} foxglove.RawImage topics of {} (those are: {})",
                        if hits.is_empty() { "no".to_string() } else { format!("{} (name one in full)", hits.len()) },
                        path.display(),
                        list(&raw)
                    )));
                }
            }
        }
        None => {
            let candidates: Vec<&Channel> = images
                .iter()
                .copied()
                .filter(|ch| has_schema(ch, RAW_SCHEMA) && first_encoding(ch).is_some_and(|e| is_depth_encoding(&e)))
                .collect();
            pick("depth_topic", "depth", path, candidates)?
        }
    };
    for ch in [color_ch, depth_ch] {
        if let Some(e) = scan.errors.remove(&ch.id) {
            return Err(IngestError::file(path, e));
        }
    }
    let colors = scan.by_channel.remove(&color_ch.id).unwrap_or_default();
    let depths = scan.by_channel.remove(&depth_ch.id).unwrap_or_default();
    open_foxglove(
        cfg,
        (intrinsics, depth_scale),
        source,
        (color_ch, colors),
        (depth_ch, depths),
        &contents,
        &scan.calibrations,
    )
}

/// A ROS 2 bag (a folder of splits, or one file) as a frame source.
fn open_ros2(
    cfg: &McapInput,
    intrinsics: Option<[f64; 4]>,
    depth_scale: f64,
    path: &Path,
    scan: ros2::Scan,
    files: Vec<ros2::BagFile>,
) -> Result<Reader, IngestError> {
    let opened = ros2::open(cfg, intrinsics, path, scan, files)?;
    let source = McapSource {
        path: path.to_path_buf(),
        channels: BTreeMap::new(),
        schemas: BTreeMap::new(),
        file_len: 0,
        intrinsics: Some(opened.intrinsics),
        bag: Some(opened.bag),
    };
    Ok(Reader::new(opened.entries, opened.intrinsics, depth_scale)
        .with_mcap(source)
        .with_expected_size(opened.expected))
}

pub(crate) fn list(items: &[&str]) -> String {
    if items.is_empty() {
        "none".into()
    } else {
        items.join(", ")
    }
}

fn pick<'a>(key: &str, what: &str, path: &Path, candidates: Vec<&'a Channel>) -> Result<&'a Channel, IngestError> {
    match candidates[..] {
        [one] => Ok(one),
        [] => Err(IngestError::file(
            path,
            format!(
                "no {what} image topic (foxglove.RawImage with a {what} encoding{}); name one in stages.ingest.{key}",
                if what == "colour" { " or foxglove.CompressedImage" } else { "" }
            ),
        )),
        _ => Err(IngestError::Config(format!(
            "stages.ingest.{key}: {} has several {what} topics ({}); set {key} to one of them",
            path.display(),
            list(&candidates.iter().map(|c| c.topic.as_str()).collect::<Vec<_>>())
        ))),
    }
}

/// Stamps of one topic must increase.
fn check_order(path: &Path, topic: &str, msgs: &[Scanned]) -> Result<(), IngestError> {
    for w in msgs.windows(2) {
        if w[1].stamp <= w[0].stamp {
            return Err(IngestError::file(
                path,
                format!(
                    "topic {topic}: timestamp out of order: message {} is stamped {} after {} (message {})",
                    w[1].r.sequence,
                    fmt_stamp(w[1].stamp),
                    fmt_stamp(w[0].stamp),
                    w[0].r.sequence
                ),
            ));
        }
    }
    Ok(())
}

fn open_newton(
    intrinsics: Option<[f64; 4]>,
    depth_scale: f64,
    mut source: McapSource,
    ch: &Channel,
    msgs: Vec<Scanned>,
) -> Result<Reader, IngestError> {
    let path = source.path.clone();
    if msgs.is_empty() {
        return Err(IngestError::file(&path, format!("topic {} holds no intact frame", ch.topic)));
    }
    check_order(&path, &ch.topic, &msgs)?;
    let mut entries = Vec::with_capacity(msgs.len());
    let mut prev_seq: Option<u64> = None;
    for s in msgs {
        let Some(info) = s.newton else { continue };
        if let Some(p) = prev_seq {
            if info.seq != p + 1 {
                log::warn!(
                    "{}: topic {}: frames seq {}..{} are missing",
                    path.display(),
                    ch.topic,
                    p + 1,
                    info.seq.saturating_sub(1)
                );
            }
        }
        prev_seq = Some(info.seq);
        if intrinsics.is_none() {
            let c = info.camera;
            if !(c.fx.is_finite()
                && c.fx > 0.0
                && c.fy.is_finite()
                && c.fy > 0.0
                && c.cx.is_finite()
                && c.cy.is_finite())
            {
                return Err(IngestError::file(
                    &path,
                    format!("topic {} seq {}: camera fx = {}, fy = {}, cx = {}, cy = {} is not a pinhole camera; set stages.ingest.intrinsics", ch.topic, info.seq, c.fx, c.fy, c.cx, c.cy),
                ));
            }
        }
        entries.push(Entry {
            index: info.frame_index,
            stamp_ns: s.stamp,
            data: EntryData::Mcap(McapFrame::Newton(s.r)),
            gt_pose: info.gt_pose,
            source: info.source,
        });
        if entries.len() == 1 {
            let c = info.camera;
            source.intrinsics = Some(intrinsics.unwrap_or([c.fx, c.fy, c.cx, c.cy]));
        }
    }
    let k = source.intrinsics.unwrap_or([0.0; 4]);
    source.intrinsics = intrinsics;
    Ok(Reader::new(entries, k, depth_scale).with_mcap(source))
}

fn open_foxglove(
    cfg: &McapInput,
    (intrinsics, depth_scale): (Option<[f64; 4]>, f64),
    mut source: McapSource,
    (color_ch, colors): (&Channel, Vec<Scanned>),
    (depth_ch, depths): (&Channel, Vec<Scanned>),
    contents: &Contents,
    calibrations: &BTreeMap<u16, Vec<CameraCalibration>>,
) -> Result<Reader, IngestError> {
    let path = source.path.clone();
    let compressed = schema_of(contents, color_ch) == COMPRESSED_SCHEMA;
    for s in &colors {
        let ok = if compressed { is_compressed_format(&s.encoding) } else { is_color_encoding(&s.encoding) };
        if !ok {
            return Err(IngestError::file(
                &path,
                format!(
                    "topic {} message {}: colour {} {:?} is not supported ({})",
                    color_ch.topic,
                    s.r.sequence,
                    if compressed { "format" } else { "encoding" },
                    s.encoding,
                    if compressed { "jpeg or png" } else { "rgb8, bgr8, rgba8 or bgra8" }
                ),
            ));
        }
    }
    for s in &depths {
        if !is_depth_encoding(&s.encoding) {
            return Err(IngestError::file(
                &path,
                format!(
                    "topic {} message {}: depth encoding {:?} has no known depth scale; expected 16UC1 (stages.ingest.depth_scale metres per unit, default 0.001) or 32FC1 (metres)",
                    depth_ch.topic, s.r.sequence, s.encoding
                ),
            ));
        }
    }
    if colors.is_empty() || depths.is_empty() {
        return Err(IngestError::file(
            &path,
            format!(
                "topic {} holds {} intact images and topic {} {}",
                color_ch.topic,
                colors.len(),
                depth_ch.topic,
                depths.len()
            ),
        ));
    }
    check_order(&path, &color_ch.topic, &colors)?;
    check_order(&path, &depth_ch.topic, &depths)?;

    let (k, expected) = match intrinsics {
        Some(k) => (k, None),
        None => calibration_intrinsics(&path, contents, calibrations, &colors[0].frame_id)?,
    };
    source.intrinsics = Some(k);
    let pairs = associate_within(
        &colors.iter().map(|s| s.stamp).collect::<Vec<_>>(),
        &depths.iter().map(|s| s.stamp).collect::<Vec<_>>(),
        (cfg.max_dt * 1e9).round() as u64,
    );
    if pairs.len() < colors.len() {
        log::warn!(
            "{}: {} of {} images on {} have no depth image on {} within max_dt = {} s and are left out",
            path.display(),
            colors.len() - pairs.len(),
            colors.len(),
            color_ch.topic,
            depth_ch.topic,
            cfg.max_dt
        );
    }
    if pairs.is_empty() {
        return Err(IngestError::file(
            &path,
            format!(
                "no image on {} has a depth image on {} within max_dt = {} s (set stages.ingest.max_dt)",
                color_ch.topic, depth_ch.topic, cfg.max_dt
            ),
        ));
    }
    let entries = pairs
        .iter()
        .enumerate()
        .map(|(index, &(i, j))| {
            let (c, d) = (&colors[i], &depths[j]);
            Entry {
                index: index as u64,
                stamp_ns: c.stamp,
                data: EntryData::Mcap(McapFrame::Foxglove { color: c.r.clone(), depth: d.r.clone() }),
                gt_pose: Ok(None),
                source: format!("{} message {}", color_ch.topic, c.r.sequence),
            }
        })
        .collect();
    Ok(Reader::new(entries, k, depth_scale).with_mcap(source).with_expected_size(expected))
}

/// The first message of the calibration topic: the only one, else the one
/// whose frame_id is the colour images', else the first by topic name.
fn calibration_intrinsics(
    path: &Path,
    contents: &Contents,
    calibrations: &BTreeMap<u16, Vec<CameraCalibration>>,
    frame_id: &str,
) -> Result<([f64; 4], Option<ExpectedSize>), IngestError> {
    let mut cals: Vec<(&str, &Vec<CameraCalibration>)> = calibrations
        .iter()
        .filter(|(_, v)| !v.is_empty())
        .filter_map(|(id, v)| contents.channels.get(id).map(|ch| (ch.topic.as_str(), v)))
        .collect();
    cals.sort_by_key(|(t, _)| *t);
    if cals.is_empty() {
        return Err(IngestError::Config(format!(
            "stages.ingest.intrinsics: {} has no foxglove.CameraCalibration topic; set stages.ingest.intrinsics = [fx, fy, cx, cy]",
            path.display()
        )));
    }
    let (topic, msgs) = cals.iter().find(|(_, v)| v[0].frame_id == frame_id).copied().unwrap_or(cals[0]);
    if cals.len() > 1 {
        log::warn!("{}: {} calibration topics; using {topic}", path.display(), cals.len());
    }
    let cal = &msgs[0];
    let k: [f64; 9] = cal.k.clone().try_into().map_err(|k: Vec<f64>| {
        IngestError::file(
            path,
            format!(
                "topic {topic}: K has {} numbers, expected 9 (3x3 row-major); set stages.ingest.intrinsics",
                k.len()
            ),
        )
    })?;
    let fk = [k[0], k[4], k[2], k[5]];
    let [fx, fy, cx, cy] = fk;
    if !(fx.is_finite() && fx > 0.0 && fy.is_finite() && fy > 0.0 && cx.is_finite() && cy.is_finite()) {
        return Err(IngestError::file(
            path,
            format!("topic {topic}: K gives fx = {fx}, fy = {fy}, cx = {cx}, cy = {cy}; set stages.ingest.intrinsics"),
        ));
    }
    if cal.d.iter().any(|&d| d != 0.0) {
        log::warn!(
            "{}: topic {topic}: distortion {:?} ({}) is ignored: the images are taken as undistorted",
            path.display(),
            cal.d,
            cal.distortion_model
        );
    }
    if msgs.iter().skip(1).any(|c| c.k != cal.k || (c.width, c.height) != (cal.width, cal.height)) {
        log::warn!(
            "{}: topic {topic}: the calibration changes during the recording; its first message is used",
            path.display()
        );
    }
    let expected = (cal.width > 0 && cal.height > 0).then(|| ExpectedSize {
        width: cal.width,
        height: cal.height,
        origin: format!("the intrinsics of topic {topic}"),
    });
    Ok((fk, expected))
}

/// An MCAP channel record (what the reader needs before a message).
fn channel_record(ch: &Channel) -> Vec<u8> {
    fn string(b: &mut Vec<u8>, s: &str) {
        b.extend_from_slice(&(s.len() as u32).to_le_bytes());
        b.extend_from_slice(s.as_bytes());
    }
    let mut body = Vec::new();
    body.extend_from_slice(&ch.id.to_le_bytes());
    body.extend_from_slice(&ch.schema_id.to_le_bytes());
    string(&mut body, &ch.topic);
    string(&mut body, &ch.message_encoding);
    let mut map = Vec::new();
    for (k, v) in &ch.metadata {
        string(&mut map, k);
        string(&mut map, v);
    }
    body.extend_from_slice(&(map.len() as u32).to_le_bytes());
    body.extend_from_slice(&map);
    let mut rec = vec![0x04];
    rec.extend_from_slice(&(body.len() as u64).to_le_bytes());
    rec.extend_from_slice(&body);
    rec
}

/// The payload of one message: its record (a chunk, usually) is read from
/// the file and handed, behind the channel records, to the forgiving reader.
pub(crate) fn read_message(
    path: &Path,
    file_len: u64,
    channels: &BTreeMap<u16, Channel>,
    r: &McapRef,
) -> Result<Vec<u8>, String> {
    let mut f = std::fs::File::open(path).map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    let mut head = [0u8; 9];
    f.seek(SeekFrom::Start(r.offset))
        .and_then(|_| f.read_exact(&mut head))
        .map_err(|e| format!("cannot read the record at byte {}: {e}", r.offset))?;
    let len = u64::from_le_bytes([head[1], head[2], head[3], head[4], head[5], head[6], head[7], head[8]]);
    // Never less than the header (the file may have changed since the scan).
    let end = r.offset.saturating_add(9).saturating_add(len).min(file_len).max(r.offset + 9);
    let mut mcap = b"\x89MCAP0\r\n".to_vec();
    for ch in channels.values() {
        mcap.extend(channel_record(ch));
    }
    let start = mcap.len();
    mcap.resize(start + (end - r.offset) as usize, 0);
    mcap[start..start + 9].copy_from_slice(&head);
    f.read_exact(&mut mcap[start + 9..]).map_err(|e| format!("cannot read the record at byte {}: {e}", r.offset))?;
    let mut seen = 0;
    let mut found = None;
    mcap_read::read_bytes(&mcap, |_, m| {
        if (m.channel_id, m.sequence, m.log_time) == (r.channel_id, r.sequence, r.log_time) {
            if seen == r.ordinal && found.is_none() {
                found = Some(m.data);
            }
            seen += 1;
        }
    });
    found.ok_or_else(|| format!("no longer readable at byte {} (the file changed since it was opened?)", r.offset))
}

impl McapSource {
    fn topic(&self, r: &McapRef) -> &str {
        self.channels.get(&r.channel_id).map_or("?", |c| c.topic.as_str())
    }

    fn err(&self, r: &McapRef, why: impl std::fmt::Display) -> IngestError {
        IngestError::file(&self.path, format!("topic {} message {}: {why}", self.topic(r), r.sequence))
    }

    fn payload(&self, r: &McapRef) -> Result<Vec<u8>, IngestError> {
        read_message(&self.path, self.file_len, &self.channels, r).map_err(|why| self.err(r, why))
    }

    pub(crate) fn load(&self, frame: &McapFrame, depth_scale: f64) -> Result<RawFrame, IngestError> {
        match frame {
            McapFrame::Newton(r) => {
                let bytes = self.payload(r)?;
                let f = newton_msgs::decode::<pb::RgbdFrame>(self.topic(r), &bytes)
                    .map_err(|e| IngestError::file(&self.path, e))?;
                let c = f.camera.unwrap_or_default();
                let [fx, fy, cx, cy] = self.intrinsics.unwrap_or([c.fx, c.fy, c.cx, c.cy]);
                let depth = newton_msgs::codec::frame_depth(&f);
                Ok(RawFrame {
                    camera: Camera { width: c.width, height: c.height, fx, fy, cx, cy },
                    rgb: f.rgb,
                    depth,
                    path: self.path.clone(),
                })
            }
            McapFrame::Foxglove { color, depth } => {
                let (w, h, rgb) = self.color(color)?;
                let (dw, dh, depth_m) = self.depth(depth, depth_scale)?;
                if (w, h) != (dw, dh) {
                    return Err(self.err(
                        depth,
                        format!(
                            "depth is {dw}x{dh} but its colour image (topic {} message {}) is {w}x{h}",
                            self.topic(color),
                            color.sequence
                        ),
                    ));
                }
                let [fx, fy, cx, cy] = self.intrinsics.unwrap_or([0.0; 4]);
                Ok(RawFrame {
                    camera: Camera { width: w, height: h, fx, fy, cx, cy },
                    rgb,
                    depth: depth_m,
                    path: self.path.clone(),
                })
            }
            McapFrame::Ros2 { color, depth } => match &self.bag {
                Some(bag) => bag.load(color, depth, self.intrinsics.unwrap_or([0.0; 4]), depth_scale),
                None => Err(IngestError::file(&self.path, "a ROS 2 frame in a file opened as no bag")),
            },
        }
    }

    fn color(&self, r: &McapRef) -> Result<(u32, u32, Vec<u8>), IngestError> {
        let bytes = self.payload(r)?;
        if self.schemas.get(&r.channel_id).map(String::as_str) == Some(RAW_SCHEMA) {
            let img = <RawImage as prost::Message>::decode(&bytes[..])
                .map_err(|e| self.err(r, format!("not a foxglove.RawImage: {e}")))?;
            let rgb = raw_ref(&img).to_rgb().map_err(|why| self.err(r, why))?;
            return Ok((img.width, img.height, rgb));
        }
        let img = <CompressedImage as prost::Message>::decode(&bytes[..])
            .map_err(|e| self.err(r, format!("not a colour image: {e}")))?;
        let rgb = crate::reader::decode_image(&img.data, None)
            .map_err(|e| self.err(r, format!("cannot decode the {} image: {e}", img.format)))?
            .into_rgb8();
        let (w, h) = rgb.dimensions();
        if w == 0 || h == 0 {
            return Err(self.err(r, "empty colour image"));
        }
        Ok((w, h, rgb.into_raw()))
    }

    fn depth(&self, r: &McapRef, scale: f64) -> Result<(u32, u32, Vec<f32>), IngestError> {
        let bytes = self.payload(r)?;
        let img = <RawImage as prost::Message>::decode(&bytes[..])
            .map_err(|e| self.err(r, format!("not a foxglove.RawImage: {e}")))?;
        let depth = raw_ref(&img).to_depth(scale).map_err(|why| self.err(r, why))?;
        Ok((img.width, img.height, depth))
    }
}

/// A Foxglove `RawImage`'s pixels (always little-endian).
fn raw_ref(img: &RawImage) -> RawImageRef<'_> {
    RawImageRef {
        width: img.width,
        height: img.height,
        step: img.step,
        encoding: &img.encoding,
        big_endian: false,
        data: &img.data,
    }
}
