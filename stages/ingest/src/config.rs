//! `[stages.ingest]` of `pipeline.toml`, parsed: the section as written
//! ([`IngestSection`], every key optional but `kind`) becomes an
//! [`IngestConfig`] whose [`Input`] holds only what its kind reads, every
//! value checked. A key only another kind reads is an error naming it, its
//! line and the kinds that read it, never a silently ignored setting.

use newton_dataflow::InvalidKey;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Which reader opens `path`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IngestKind {
    /// A plain folder: `color/N.png`, `depth/N.pgm`, `pose.txt` (slambook layout).
    Folder,
    /// TUM RGB-D: `rgb.txt`, `depth.txt`, optional `groundtruth.txt`.
    Tum,
    /// Replica as distributed with NICE-SLAM: `results/frame*.jpg`,
    /// `results/depth*.png`, `traj.txt`.
    Replica,
    /// ScanNet exported frames: `color/N.jpg`, `depth/N.png`, `pose/N.txt`,
    /// `intrinsic/intrinsic_depth.txt`.
    Scannet,
    /// ICL-NUIM as Open3D ships it: `rgbd.match`, `color/`, `depth/`,
    /// `trajectory.log`, `camera_primesense.json`.
    IclNuim,
    /// An MCAP file: a NEWTON recording's `ingest/frames`, else Foxglove
    /// `RawImage` / `CompressedImage` topics, else a ROS 2 bag (also as a
    /// rosbag2 folder).
    Mcap,
    /// Live ROS 2 camera topics over zenoh (rmw_zenoh or
    /// zenoh-bridge-ros2dds keys): `newton run` only.
    Ros2,
}

/// How a frame's pixels travel (`RgbdFrame.pixel_filter`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum PixelFilter {
    /// PNG's Up filter: each row as its difference from the row above,
    /// lossless; the recording compresses better and faster.
    #[default]
    Up,
    /// The pixels as they are, for tools that read `ingest/frames`
    /// without NEWTON's decoder.
    None,
}

/// How ROS 2 topics are spelled as zenoh keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Ros2Keys {
    /// ROS 2's zenoh middleware: `<domain_id>/<topic>/<type>/<hash>`.
    #[default]
    RmwZenoh,
    /// zenoh-bridge-ros2dds: the topic name.
    Bridge,
}

impl IngestKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            IngestKind::Folder => "folder",
            IngestKind::Tum => "tum",
            IngestKind::Replica => "replica",
            IngestKind::Scannet => "scannet",
            IngestKind::IclNuim => "icl-nuim",
            IngestKind::Mcap => "mcap",
            IngestKind::Ros2 => "ros2",
        }
    }

    /// Metres per depth unit when the config gives none.
    pub fn default_depth_scale(&self) -> f64 {
        crate::formats::of(*self).default_depth_scale()
    }

    /// Whether this kind reads `key` of `[stages.ingest]`.
    fn reads(self, key: &str) -> bool {
        crate::formats::of(self).keys().iter().any(|g| g.contains(&key))
    }
}

const KINDS: [IngestKind; 7] = [
    IngestKind::Folder,
    IngestKind::Tum,
    IngestKind::Replica,
    IngestKind::Scannet,
    IngestKind::IclNuim,
    IngestKind::Mcap,
    IngestKind::Ros2,
];

/// Keys every kind reads: what is done to each frame.
pub(crate) const FRAME_KEYS: &[&str] =
    &["intrinsics", "depth_scale", "max_frames", "foxglove", "foxglove_images", "pixel_filter", "crop", "resize"];
/// Keys of the recorded sources (a file or folder, read in order; kind
/// `ros2` lets them be, unread).
pub(crate) const FILE_KEYS: &[&str] = &["path", "stride"];
/// The virtual clock of formats whose frames carry no stamps.
pub(crate) const CLOCK_KEYS: &[&str] = &["rate_hz"];
/// Image topics, and how colour and depth are paired (MCAP and live ROS 2).
pub(crate) const TOPIC_KEYS: &[&str] = &["color_topic", "depth_topic", "camera_info_topic", "max_dt"];
/// Ground truth from a bag's `/tf`.
pub(crate) const TF_KEYS: &[&str] = &["world_frame", "camera_frame"];
/// The live ROS 2 stream.
pub(crate) const LIVE_KEYS: &[&str] = &["connect", "domain_id", "ros2_keys", "idle_timeout_s", "live_buffer_mb"];

/// The ingest stage's settings: where frames come from ([`Input`], one
/// variant per source, holding only what it reads) and what is done to
/// every frame. Every value is checked when parsed.
#[derive(Debug, Clone, Deserialize)]
#[serde(try_from = "IngestSection")]
pub struct IngestConfig {
    pub input: Input,
    /// Pinhole intrinsics `[fx, fy, cx, cy]` in pixels (else from the data set).
    /// They describe the images as stored (before `crop` and `resize`).
    pub intrinsics: Option<[f64; 4]>,
    /// Metres per depth unit (the configured one, else the kind's).
    pub depth_scale: f64,
    /// Emit at most this many frames (0 = all).
    pub max_frames: usize,
    /// Also publish the Foxglove mirrors (calibration, gt pose; with
    /// `foxglove_images` also image and depth).
    pub foxglove: bool,
    /// Also publish every frame's pixels as `foxglove.RawImage` on
    /// `ingest/image` and `ingest/depth`: the recording then stores every
    /// frame twice. Off: `newton export RUN.mcap --foxglove VIEW.mcap`
    /// writes a copy with them, for Foxglove or Rerun.
    pub foxglove_images: bool,
    /// How the frames' pixels are laid out for the recorder's compressor.
    pub pixel_filter: PixelFilter,
    /// Pixels cropped from every edge of colour and depth (before `resize`).
    pub crop: u32,
    /// `[width, height]` to resize every frame to (after `crop`): colour
    /// bilinear, depth nearest (0 = no depth stays 0). None keeps the size.
    pub resize: Option<[u32; 2]>,
}

/// Where the frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A data set folder of kind folder, tum, replica, scannet or icl-nuim.
    Files(FilesInput),
    /// An MCAP file or rosbag2 folder.
    Mcap(McapInput),
    /// Live ROS 2 camera topics over zenoh: `newton run` only.
    Ros2(Ros2Input),
}

/// A data set folder.
#[derive(Debug, Clone, PartialEq)]
pub struct FilesInput {
    pub kind: IngestKind,
    pub path: PathBuf,
    /// Take every `stride`-th frame.
    pub stride: usize,
    /// Virtual clock of formats without timestamps (all but tum):
    /// stamp = index * 1e9 / rate_hz.
    pub rate_hz: f64,
}

/// An MCAP file: a NEWTON recording's `ingest/frames`, else Foxglove
/// `RawImage` / `CompressedImage` topics, else a ROS 2 bag (also as a
/// rosbag2 folder).
#[derive(Debug, Clone, PartialEq)]
pub struct McapInput {
    pub path: PathBuf,
    /// Take every `stride`-th frame.
    pub stride: usize,
    /// The colour topic (Foxglove `RawImage` / `CompressedImage`, ROS 2
    /// `Image` / `CompressedImage`), or the `ingest/frames` topic of a
    /// recording that holds several runs.
    pub color_topic: Option<String>,
    /// The depth topic (Foxglove `RawImage`, ROS 2 `Image` or
    /// `compressedDepth`; `16UC1` or `32FC1`).
    pub depth_topic: Option<String>,
    /// ROS 2 bags: the `sensor_msgs/msg/CameraInfo` topic of the colour
    /// camera (when the bag has several).
    pub camera_info_topic: Option<String>,
    /// ROS 2 bags: the `/tf` frame ground-truth poses are in (default: the
    /// root of the camera frame's tree).
    pub world_frame: Option<String>,
    /// ROS 2 bags: the camera's `/tf` frame (default: the colour images'
    /// `frame_id`).
    pub camera_frame: Option<String>,
    /// Seconds within which a colour and a depth image are paired by their
    /// stamps (Foxglove and ROS 2 topics).
    pub max_dt: f64,
}

/// Live ROS 2 camera topics (rmw_zenoh or zenoh-bridge-ros2dds keys).
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Input {
    pub color_topic: String,
    pub depth_topic: String,
    /// Where the intrinsics come from, unless `intrinsics` gives them.
    pub camera_info_topic: Option<String>,
    /// Seconds within which a colour and a depth image are paired.
    pub max_dt: f64,
    /// The zenoh router(s) the robot publishes to.
    pub connect: Vec<String>,
    /// The ROS domain id (rmw_zenoh keys start with it).
    pub domain_id: u32,
    /// `rmw-zenoh` or `bridge` (zenoh-bridge-ros2dds) keys.
    pub keys: Ros2Keys,
    /// The stream ends when nothing arrives for this long.
    pub idle_timeout_s: f64,
    /// Megabytes of camera messages held while the pipeline is behind the
    /// camera. A camera cannot be held back (zenoh closes a link whose
    /// sender waited 5 s, and what it queued is lost), so ingest takes
    /// every message at once and keeps up to this much; past it the oldest
    /// are dropped, counted and logged.
    pub live_buffer_mb: f64,
}

/// `[stages.ingest]` as written: `kind` and whichever keys are set.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct IngestSection {
    kind: Option<IngestKind>,
    path: Option<PathBuf>,
    intrinsics: Option<[f64; 4]>,
    depth_scale: Option<f64>,
    rate_hz: Option<f64>,
    max_frames: Option<usize>,
    stride: Option<usize>,
    foxglove: Option<bool>,
    foxglove_images: Option<bool>,
    pixel_filter: Option<PixelFilter>,
    crop: Option<u32>,
    resize: Option<[u32; 2]>,
    color_topic: Option<String>,
    depth_topic: Option<String>,
    camera_info_topic: Option<String>,
    world_frame: Option<String>,
    camera_frame: Option<String>,
    max_dt: Option<f64>,
    connect: Option<Vec<String>>,
    domain_id: Option<u32>,
    ros2_keys: Option<Ros2Keys>,
    idle_timeout_s: Option<f64>,
    live_buffer_mb: Option<f64>,
}

/// Largest `resize` side accepted.
pub const MAX_SIDE: u32 = 16384;

impl IngestSection {
    /// The keys that are set.
    fn set_keys(&self) -> Vec<&'static str> {
        let s = self;
        [
            ("path", s.path.is_some()),
            ("intrinsics", s.intrinsics.is_some()),
            ("depth_scale", s.depth_scale.is_some()),
            ("rate_hz", s.rate_hz.is_some()),
            ("max_frames", s.max_frames.is_some()),
            ("stride", s.stride.is_some()),
            ("foxglove", s.foxglove.is_some()),
            ("foxglove_images", s.foxglove_images.is_some()),
            ("pixel_filter", s.pixel_filter.is_some()),
            ("crop", s.crop.is_some()),
            ("resize", s.resize.is_some()),
            ("color_topic", s.color_topic.is_some()),
            ("depth_topic", s.depth_topic.is_some()),
            ("camera_info_topic", s.camera_info_topic.is_some()),
            ("world_frame", s.world_frame.is_some()),
            ("camera_frame", s.camera_frame.is_some()),
            ("max_dt", s.max_dt.is_some()),
            ("connect", s.connect.is_some()),
            ("domain_id", s.domain_id.is_some()),
            ("ros2_keys", s.ros2_keys.is_some()),
            ("idle_timeout_s", s.idle_timeout_s.is_some()),
            ("live_buffer_mb", s.live_buffer_mb.is_some()),
        ]
        .into_iter()
        .filter_map(|(k, set)| set.then_some(k))
        .collect()
    }

    /// Refuses a key this section's kind does not read, saying which kinds do.
    fn only_keys_of(&self, kind: IngestKind) -> Result<(), InvalidKey> {
        let Some(key) = self.set_keys().into_iter().find(|k| !kind.reads(k)) else { return Ok(()) };
        let readers: Vec<&str> = KINDS.iter().filter(|k| k.reads(key)).map(|k| k.as_str()).collect();
        Err(InvalidKey::not_read_by(format!("stages.ingest.{key}"), &format!("\"{}\"", kind.as_str()), &readers))
    }

    fn path(&self, kind: IngestKind) -> Result<PathBuf, InvalidKey> {
        match &self.path {
            Some(p) if !p.as_os_str().is_empty() => Ok(p.clone()),
            _ => Err(key_error(
                "path",
                format!(
                    "kind \"{}\" reads {}: set path",
                    kind.as_str(),
                    if kind == IngestKind::Mcap { "an .mcap file or a rosbag2 folder" } else { "a data set folder" }
                ),
            )),
        }
    }

    fn stride(&self) -> Result<usize, InvalidKey> {
        let stride = self.stride.unwrap_or(1);
        check(stride >= 1, "stride", "must be at least 1")?;
        Ok(stride)
    }

    fn max_dt(&self) -> Result<f64, InvalidKey> {
        let max_dt = self.max_dt.unwrap_or(0.02);
        check(
            max_dt.is_finite() && max_dt > 0.0 && max_dt <= 1.0,
            "max_dt",
            &format!("must be in (0, 1] seconds (got {max_dt}); colour and depth closer than this are paired"),
        )?;
        Ok(max_dt)
    }

    /// A topic or frame name, when set: not blank.
    fn name(key: &str, value: &Option<String>) -> Result<Option<String>, InvalidKey> {
        match value {
            Some(t) if t.trim().is_empty() => Err(key_error(key, "must name a topic or frame (got an empty string)")),
            v => Ok(v.clone()),
        }
    }

    fn files(&self, kind: IngestKind) -> Result<FilesInput, InvalidKey> {
        let rate_hz = self.rate_hz.unwrap_or(20.0);
        check(rate_hz.is_finite() && rate_hz > 0.0, "rate_hz", &format!("must be positive (got {rate_hz})"))?;
        Ok(FilesInput { kind, path: self.path(kind)?, stride: self.stride()?, rate_hz })
    }

    fn mcap(&self) -> Result<McapInput, InvalidKey> {
        Ok(McapInput {
            path: self.path(IngestKind::Mcap)?,
            stride: self.stride()?,
            color_topic: Self::name("color_topic", &self.color_topic)?,
            depth_topic: Self::name("depth_topic", &self.depth_topic)?,
            camera_info_topic: Self::name("camera_info_topic", &self.camera_info_topic)?,
            world_frame: Self::name("world_frame", &self.world_frame)?,
            camera_frame: Self::name("camera_frame", &self.camera_frame)?,
            max_dt: self.max_dt()?,
        })
    }

    fn ros2(&self) -> Result<Ros2Input, InvalidKey> {
        let need = |key: &str, v: &Option<String>| {
            Self::name(key, v)?.ok_or_else(|| {
                key_error(key, "kind \"ros2\" subscribes to named topics: set it (e.g. \"/camera/color/image_raw\")")
            })
        };
        let r = Ros2Input {
            color_topic: need("color_topic", &self.color_topic)?,
            depth_topic: need("depth_topic", &self.depth_topic)?,
            camera_info_topic: Self::name("camera_info_topic", &self.camera_info_topic)?,
            max_dt: self.max_dt()?,
            connect: self.connect.clone().unwrap_or_else(|| vec!["tcp/127.0.0.1:7447".into()]),
            domain_id: self.domain_id.unwrap_or(0),
            keys: self.ros2_keys.unwrap_or_default(),
            idle_timeout_s: self.idle_timeout_s.unwrap_or(10.0),
            live_buffer_mb: self.live_buffer_mb.unwrap_or(512.0),
        };
        if self.intrinsics.is_none() && r.camera_info_topic.is_none() {
            return Err(key_error(
                "camera_info_topic",
                "kind \"ros2\" needs intrinsics: set camera_info_topic (e.g. \"/camera/color/camera_info\") or intrinsics = [fx, fy, cx, cy]",
            ));
        }
        check(
            !r.connect.is_empty(),
            "connect",
            "kind \"ros2\" needs the robot's zenoh router, e.g. [\"tcp/127.0.0.1:7447\"]",
        )?;
        check(
            r.idle_timeout_s.is_finite() && r.idle_timeout_s > 0.0,
            "idle_timeout_s",
            &format!("must be a positive number of seconds (got {})", r.idle_timeout_s),
        )?;
        check(
            r.live_buffer_mb.is_finite() && r.live_buffer_mb >= 1.0,
            "live_buffer_mb",
            &format!("must be at least 1 megabyte (got {})", r.live_buffer_mb),
        )?;
        Ok(r)
    }
}

impl TryFrom<IngestSection> for IngestConfig {
    type Error = InvalidKey;

    fn try_from(s: IngestSection) -> Result<Self, InvalidKey> {
        let kind = s.kind.ok_or_else(|| {
            key_error(
                "kind",
                "missing: say where frames come from (mcap, folder, tum, replica, scannet, icl-nuim or ros2)",
            )
        })?;
        s.only_keys_of(kind)?;
        let input = match kind {
            IngestKind::Mcap => Input::Mcap(s.mcap()?),
            IngestKind::Ros2 => {
                for key in FILE_KEYS.iter().filter(|k| s.set_keys().contains(k)) {
                    log::info!("stages.ingest.{key} is not read: kind \"ros2\" is a live stream");
                }
                Input::Ros2(s.ros2()?)
            }
            _ => Input::Files(s.files(kind)?),
        };
        if let Some([fx, fy, cx, cy]) = s.intrinsics {
            check(
                fx.is_finite() && fx > 0.0 && fy.is_finite() && fy > 0.0,
                "intrinsics",
                &format!("fx and fy must be positive (got fx = {fx}, fy = {fy}); the order is [fx, fy, cx, cy]"),
            )?;
            check(
                cx.is_finite() && cy.is_finite(),
                "intrinsics",
                &format!("cx and cy must be finite (got cx = {cx}, cy = {cy})"),
            )?;
        }
        let depth_scale = s.depth_scale.unwrap_or(kind.default_depth_scale());
        check(
            depth_scale.is_finite() && depth_scale > 0.0,
            "depth_scale",
            &format!("must be a positive number of metres per depth unit (got {depth_scale})"),
        )?;
        let crop = s.crop.unwrap_or(0);
        check(crop <= MAX_SIDE / 2, "crop", &format!("{crop} pixels from every edge is more than any image has"))?;
        if let Some([w, h]) = s.resize {
            check(
                w > 0 && h > 0 && w <= MAX_SIDE && h <= MAX_SIDE,
                "resize",
                &format!("[width, height] must both be in 1..={MAX_SIDE} (got [{w}, {h}])"),
            )?;
        }
        Ok(IngestConfig {
            input,
            intrinsics: s.intrinsics,
            depth_scale,
            max_frames: s.max_frames.unwrap_or(0),
            foxglove: s.foxglove.unwrap_or(true),
            foxglove_images: s.foxglove_images.unwrap_or(false),
            pixel_filter: s.pixel_filter.unwrap_or_default(),
            crop,
            resize: s.resize,
        })
    }
}

impl IngestConfig {
    /// Every default, for the data set of `kind` at `path` (for `ros2`, the
    /// path is not read and the topics are left to set).
    pub fn new(kind: IngestKind, path: impl Into<PathBuf>) -> Self {
        let path = path.into();
        let input = match kind {
            IngestKind::Ros2 => Input::Ros2(Ros2Input {
                // Named in pipeline.toml; an empty one is refused when subscribing.
                color_topic: String::new(),
                depth_topic: String::new(),
                camera_info_topic: None,
                max_dt: 0.02,
                connect: vec!["tcp/127.0.0.1:7447".into()],
                domain_id: 0,
                keys: Ros2Keys::default(),
                idle_timeout_s: 10.0,
                live_buffer_mb: 512.0,
            }),
            IngestKind::Mcap => Input::Mcap(McapInput {
                path,
                stride: 1,
                color_topic: None,
                depth_topic: None,
                camera_info_topic: None,
                world_frame: None,
                camera_frame: None,
                max_dt: 0.02,
            }),
            _ => Input::Files(FilesInput { kind, path, stride: 1, rate_hz: 20.0 }),
        };
        IngestConfig {
            input,
            intrinsics: None,
            depth_scale: kind.default_depth_scale(),
            max_frames: 0,
            foxglove: true,
            foxglove_images: false,
            pixel_filter: PixelFilter::Up,
            crop: 0,
            resize: None,
        }
    }

    pub fn kind(&self) -> IngestKind {
        match &self.input {
            Input::Files(f) => f.kind,
            Input::Mcap(_) => IngestKind::Mcap,
            Input::Ros2(_) => IngestKind::Ros2,
        }
    }

    /// The file or folder read (none for a live stream).
    pub fn path(&self) -> Option<&Path> {
        match &self.input {
            Input::Files(f) => Some(&f.path),
            Input::Mcap(m) => Some(&m.path),
            Input::Ros2(_) => None,
        }
    }

    /// Every `stride`-th recorded frame is read (1 for a live stream).
    pub fn stride(&self) -> usize {
        match &self.input {
            Input::Files(f) => f.stride,
            Input::Mcap(m) => m.stride,
            Input::Ros2(_) => 1,
        }
    }

    /// The data set folder's settings, to change them.
    pub fn files_mut(&mut self) -> Option<&mut FilesInput> {
        match &mut self.input {
            Input::Files(f) => Some(f),
            _ => None,
        }
    }

    /// The MCAP input's settings, to change them.
    pub fn mcap_mut(&mut self) -> Option<&mut McapInput> {
        match &mut self.input {
            Input::Mcap(m) => Some(m),
            _ => None,
        }
    }
}

fn key_error(key: &str, why: impl Into<String>) -> InvalidKey {
    InvalidKey::new(format!("stages.ingest.{key}"), why)
}

/// `Ok` when `ok` (false for NaN comparisons too), else the key's error.
fn check(ok: bool, key: &str, why: &str) -> Result<(), InvalidKey> {
    if ok {
        Ok(())
    } else {
        Err(key_error(key, why))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn parse(toml_text: &str) -> Result<IngestConfig, String> {
        toml::from_str::<IngestConfig>(toml_text).map_err(|e| e.to_string())
    }

    #[test]
    fn each_kind_gets_only_what_it_reads() {
        let c = parse("kind = \"mcap\"\npath = \"a.mcap\"\ncolor_topic = \"/cam\"\nstride = 2").unwrap();
        assert_eq!((c.kind(), c.stride(), c.path()), (IngestKind::Mcap, 2, Some(Path::new("a.mcap"))));
        let Input::Mcap(m) = &c.input else { panic!("{c:?}") };
        assert_eq!((m.color_topic.as_deref(), m.max_dt), (Some("/cam"), 0.02));
        assert_eq!(c.depth_scale, 0.001);

        let c = parse("kind = \"tum\"\npath = \"d\"").unwrap();
        assert_eq!((c.kind(), c.depth_scale), (IngestKind::Tum, 1.0 / 5000.0));
        let c = parse("kind = \"replica\"\npath = \"d\"\nrate_hz = 10.0\ndepth_scale = 0.5").unwrap();
        assert_eq!(
            c.input,
            Input::Files(FilesInput { kind: IngestKind::Replica, path: "d".into(), stride: 1, rate_hz: 10.0 })
        );
        assert_eq!(c.depth_scale, 0.5);

        let c = parse("kind = \"ros2\"\ncolor_topic = \"/c\"\ndepth_topic = \"/d\"\nintrinsics = [1.0, 1.0, 0.5, 0.5]")
            .unwrap();
        let Input::Ros2(r) = &c.input else { panic!("{c:?}") };
        assert_eq!((r.connect.len(), r.keys, c.path()), (1, Ros2Keys::RmwZenoh, None));
    }

    #[test]
    fn errors_name_the_key_and_why() {
        for (text, key, why) in [
            (
                "kind = \"tum\"\npath = \"d\"\nrate_hz = 30.0",
                "rate_hz",
                "kind \"tum\" does not read this key (kinds folder, replica, scannet and icl-nuim do)",
            ),
            ("kind = \"mcap\"\npath = \"d\"\nconnect = []", "connect", "(kind ros2 does)"),
            ("kind = \"folder\"\npath = \"d\"\ncolor_topic = \"/c\"", "color_topic", "kinds mcap and ros2 do"),
            ("kind = \"ros2\"\nrate_hz = 1.0", "rate_hz", "does not read this key"),
            ("kind = \"ros2\"\ncolor_topic = \"/c\"\nintrinsics = [1.0, 1.0, 0.5, 0.5]", "depth_topic", "named topics"),
            ("kind = \"ros2\"\ncolor_topic = \"/c\"\ndepth_topic = \"/d\"", "camera_info_topic", "needs intrinsics"),
            ("kind = \"mcap\"", "path", "set path"),
            ("path = \"d\"", "kind", "missing"),
            ("kind = \"mcap\"\npath = \"d\"\ndepth_topic = \" \"", "depth_topic", "empty string"),
            ("kind = \"mcap\"\npath = \"d\"\nmax_dt = 2.0", "max_dt", "(0, 1]"),
            ("kind = \"folder\"\npath = \"d\"\nrate_hz = 0.0", "rate_hz", "positive"),
            ("kind = \"folder\"\npath = \"d\"\nstride = 0", "stride", "at least 1"),
            ("kind = \"folder\"\npath = \"d\"\nintrinsics = [0.0, 1.0, 0.0, 0.0]", "intrinsics", "positive"),
            ("kind = \"folder\"\npath = \"d\"\ndepth_scale = -1.0", "depth_scale", "positive"),
            ("kind = \"folder\"\npath = \"d\"\nresize = [0, 4]", "resize", "1..=16384"),
            ("kind = \"folder\"\npath = \"d\"\ncrop = 9000", "crop", "more than any image"),
        ] {
            let e = parse(text).unwrap_err();
            assert!(e.contains(&format!("stages.ingest.{key}")) && e.contains(why), "{text:?}: {e}");
        }
        assert!(parse("kind = \"folder\"\npath = \"d\"\nnope = 1").unwrap_err().contains("nope"));
    }

    /// The key groups and the section's fields name the same keys, each
    /// read by some kind.
    #[test]
    fn every_key_is_read_by_some_kind() {
        let mut grouped = [FRAME_KEYS, FILE_KEYS, CLOCK_KEYS, TOPIC_KEYS, TF_KEYS, LIVE_KEYS].concat();
        grouped.sort_unstable();
        let all = IngestSection {
            path: Some("p".into()),
            intrinsics: Some([1.0; 4]),
            depth_scale: Some(1.0),
            rate_hz: Some(1.0),
            max_frames: Some(1),
            stride: Some(1),
            foxglove: Some(true),
            foxglove_images: Some(true),
            pixel_filter: Some(PixelFilter::Up),
            crop: Some(0),
            resize: Some([1, 1]),
            color_topic: Some("c".into()),
            depth_topic: Some("d".into()),
            camera_info_topic: Some("i".into()),
            world_frame: Some("w".into()),
            camera_frame: Some("f".into()),
            max_dt: Some(0.1),
            connect: Some(vec![]),
            domain_id: Some(0),
            ros2_keys: Some(Ros2Keys::Bridge),
            idle_timeout_s: Some(1.0),
            live_buffer_mb: Some(1.0),
            kind: None,
        };
        let mut set = all.set_keys();
        set.sort_unstable();
        assert_eq!(set, grouped);
        for key in set {
            assert!(KINDS.iter().any(|k| k.reads(key)), "{key}");
        }
    }
}
