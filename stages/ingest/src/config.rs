//! `[stages.ingest]` of `pipeline.toml`.

use newton_dataflow::InvalidKey;
use serde::Deserialize;
use std::path::PathBuf;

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

    /// Metres per depth unit when the config gives none (None: no default).
    pub fn default_depth_scale(&self) -> Option<f64> {
        match self {
            IngestKind::Folder => Some(0.001),
            IngestKind::Tum => Some(1.0 / 5000.0),
            IngestKind::Replica => Some(1.0 / 6553.5),
            IngestKind::Scannet => Some(0.001),
            IngestKind::IclNuim => Some(0.001),
            // Only used for Foxglove `16UC1` depth (millimetres by convention);
            // NEWTON frames and `32FC1` images are in metres already.
            IngestKind::Mcap | IngestKind::Ros2 => Some(0.001),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IngestConfig {
    pub kind: IngestKind,
    /// The data set folder (the `.mcap` file or rosbag2 folder for kind
    /// `mcap`; not used by kind `ros2`).
    #[serde(default)]
    pub path: PathBuf,
    /// Pinhole intrinsics `[fx, fy, cx, cy]` in pixels (else from the data set).
    /// They describe the images as stored (before `crop` and `resize`).
    #[serde(default)]
    pub intrinsics: Option<[f64; 4]>,
    /// Metres per depth unit (else the format's default).
    #[serde(default)]
    pub depth_scale: Option<f64>,
    /// Virtual clock of data without timestamps: stamp = index * 1e9 / rate_hz.
    #[serde(default = "default_rate_hz")]
    pub rate_hz: f64,
    /// Emit at most this many frames (0 = all).
    #[serde(default)]
    pub max_frames: usize,
    /// Take every `stride`-th frame of the data set.
    #[serde(default = "default_stride")]
    pub stride: usize,
    /// Also publish the Foxglove mirrors (calibration, gt pose; with
    /// `foxglove_images` also image and depth).
    #[serde(default = "default_foxglove")]
    pub foxglove: bool,
    /// Also publish every frame's pixels as `foxglove.RawImage` on
    /// `ingest/image` and `ingest/depth`: the recording then stores every
    /// frame twice. Off: `newton export RUN.mcap --foxglove VIEW.mcap`
    /// writes a copy with them, for Foxglove or Rerun.
    #[serde(default)]
    pub foxglove_images: bool,
    /// How the frames' pixels are laid out for the recorder's compressor.
    #[serde(default)]
    pub pixel_filter: PixelFilter,
    /// Pixels cropped from every edge of colour and depth (before `resize`).
    #[serde(default)]
    pub crop: u32,
    /// `[width, height]` to resize every frame to (after `crop`): colour
    /// bilinear, depth nearest (0 = no depth stays 0). None keeps the size.
    #[serde(default)]
    pub resize: Option<[u32; 2]>,
    /// Kind `mcap`: the colour topic (Foxglove `RawImage` / `CompressedImage`),
    /// or the `ingest/frames` topic of a recording that holds several runs.
    #[serde(default)]
    pub color_topic: Option<String>,
    /// Kind `mcap`: the depth topic (Foxglove `RawImage`, ROS 2 `Image` or
    /// `compressedDepth`; `16UC1` or `32FC1`).
    #[serde(default)]
    pub depth_topic: Option<String>,
    /// Kind `mcap`, ROS 2 bags: the `sensor_msgs/msg/CameraInfo` topic of
    /// the colour camera (when the bag has several).
    #[serde(default)]
    pub camera_info_topic: Option<String>,
    /// Kind `mcap`, ROS 2 bags: the `/tf` frame ground-truth poses are in
    /// (default: the root of the camera frame's tree).
    #[serde(default)]
    pub world_frame: Option<String>,
    /// Kind `mcap`, ROS 2 bags: the camera's `/tf` frame (default: the
    /// colour images' `frame_id`).
    #[serde(default)]
    pub camera_frame: Option<String>,
    /// Kind `mcap` (Foxglove and ROS 2 topics): seconds within which a
    /// colour and a depth image are paired by their stamps.
    #[serde(default = "default_max_dt")]
    pub max_dt: f64,
    /// Kind `ros2`: the zenoh router(s) the robot publishes to.
    #[serde(default = "default_connect")]
    pub connect: Vec<String>,
    /// Kind `ros2`: the ROS domain id (rmw_zenoh keys start with it).
    #[serde(default)]
    pub domain_id: u32,
    /// Kind `ros2`: `rmw-zenoh` or `bridge` (zenoh-bridge-ros2dds) keys.
    #[serde(default)]
    pub ros2_keys: Ros2Keys,
    /// Kind `ros2`: the stream ends when nothing arrives for this long.
    #[serde(default = "default_idle_timeout")]
    pub idle_timeout_s: f64,
    /// Kind `ros2`: megabytes of camera messages held while the pipeline
    /// is behind the camera. A camera cannot be held back (zenoh closes a
    /// link whose sender waited 5 s, and what it queued is lost), so ingest
    /// takes every message at once and keeps up to this much; past it the
    /// oldest are dropped, counted and logged.
    #[serde(default = "default_live_buffer_mb")]
    pub live_buffer_mb: f64,
}

fn default_live_buffer_mb() -> f64 {
    512.0
}

fn default_connect() -> Vec<String> {
    vec!["tcp/127.0.0.1:7447".into()]
}
fn default_idle_timeout() -> f64 {
    10.0
}

fn default_max_dt() -> f64 {
    0.02
}

fn default_rate_hz() -> f64 {
    20.0
}
fn default_stride() -> usize {
    1
}
fn default_foxglove() -> bool {
    true
}

/// Largest `resize` side accepted.
pub const MAX_SIDE: u32 = 16384;

impl IngestConfig {
    /// A config with every default, for `kind` at `path`.
    pub fn new(kind: IngestKind, path: impl Into<PathBuf>) -> Self {
        IngestConfig {
            kind,
            path: path.into(),
            intrinsics: None,
            depth_scale: None,
            rate_hz: default_rate_hz(),
            max_frames: 0,
            stride: default_stride(),
            foxglove: default_foxglove(),
            foxglove_images: false,
            pixel_filter: PixelFilter::Up,
            crop: 0,
            resize: None,
            color_topic: None,
            depth_topic: None,
            camera_info_topic: None,
            world_frame: None,
            camera_frame: None,
            max_dt: default_max_dt(),
            connect: default_connect(),
            domain_id: 0,
            ros2_keys: Ros2Keys::default(),
            idle_timeout_s: default_idle_timeout(),
            live_buffer_mb: default_live_buffer_mb(),
        }
    }

    /// Checks the values; the error names the offending key.
    pub fn validate(&self) -> Result<(), InvalidKey> {
        if self.path.as_os_str().is_empty() && self.kind != IngestKind::Ros2 {
            return Err(InvalidKey::new(
                "stages.ingest.path",
                "must name the data set folder (the .mcap file for kind \"mcap\")",
            ));
        }
        if let Some([fx, fy, cx, cy]) = self.intrinsics {
            if !(fx.is_finite() && fx > 0.0 && fy.is_finite() && fy > 0.0) {
                return Err(InvalidKey::new(
                    "stages.ingest.intrinsics",
                    format!("fx and fy must be positive (got fx = {fx}, fy = {fy}); the order is [fx, fy, cx, cy]"),
                ));
            }
            if !(cx.is_finite() && cy.is_finite()) {
                return Err(InvalidKey::new(
                    "stages.ingest.intrinsics",
                    format!("cx and cy must be finite (got cx = {cx}, cy = {cy})"),
                ));
            }
        }
        if let Some(s) = self.depth_scale {
            if !(s.is_finite() && s > 0.0) {
                return Err(InvalidKey::new(
                    "stages.ingest.depth_scale",
                    format!("must be a positive number of metres per depth unit (got {s})"),
                ));
            }
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(InvalidKey::new("stages.ingest.rate_hz", format!("must be positive (got {})", self.rate_hz)));
        }
        if self.stride < 1 {
            return Err(InvalidKey::new("stages.ingest.stride", "must be at least 1"));
        }
        if self.crop > MAX_SIDE / 2 {
            return Err(InvalidKey::new(
                "stages.ingest.crop",
                format!("{} pixels from every edge is more than any image has", self.crop),
            ));
        }
        if let Some([w, h]) = self.resize {
            if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
                return Err(InvalidKey::new(
                    "stages.ingest.resize",
                    format!("[width, height] must both be in 1..={MAX_SIDE} (got [{w}, {h}])"),
                ));
            }
        }
        for (key, value) in [
            ("color_topic", &self.color_topic),
            ("depth_topic", &self.depth_topic),
            ("camera_info_topic", &self.camera_info_topic),
            ("world_frame", &self.world_frame),
            ("camera_frame", &self.camera_frame),
        ] {
            match value {
                Some(t) if !matches!(self.kind, IngestKind::Mcap | IngestKind::Ros2) => {
                    return Err(InvalidKey::new(
                        format!("stages.ingest.{key}"),
                        format!(
                            "only kinds \"mcap\" and \"ros2\" read topics and frames (kind is \"{}\", {key} = {t:?})",
                            self.kind.as_str()
                        ),
                    ));
                }
                Some(t) if t.trim().is_empty() => {
                    return Err(InvalidKey::new(
                        format!("stages.ingest.{key}"),
                        "must name a topic or frame (got an empty string)",
                    ))
                }
                _ => {}
            }
        }
        if self.kind == IngestKind::Ros2 {
            if self.connect.is_empty() {
                return Err(InvalidKey::new(
                    "stages.ingest.connect",
                    "kind \"ros2\" needs the robot's zenoh router, e.g. [\"tcp/127.0.0.1:7447\"]",
                ));
            }
            if !(self.idle_timeout_s.is_finite() && self.idle_timeout_s > 0.0) {
                return Err(InvalidKey::new(
                    "stages.ingest.idle_timeout_s",
                    format!("must be a positive number of seconds (got {})", self.idle_timeout_s),
                ));
            }
            if !(self.live_buffer_mb.is_finite() && self.live_buffer_mb >= 1.0) {
                return Err(InvalidKey::new(
                    "stages.ingest.live_buffer_mb",
                    format!("must be at least 1 megabyte (got {})", self.live_buffer_mb),
                ));
            }
        }
        if !(self.max_dt.is_finite() && self.max_dt > 0.0 && self.max_dt <= 1.0) {
            return Err(InvalidKey::new(
                "stages.ingest.max_dt",
                format!(
                    "must be in (0, 1] seconds (got {}); colour and depth closer than this are paired",
                    self.max_dt
                ),
            ));
        }
        Ok(())
    }

    /// The depth scale in effect: the configured one, else the format's.
    pub fn effective_depth_scale(&self) -> Result<f64, String> {
        self.depth_scale.or_else(|| self.kind.default_depth_scale()).ok_or_else(|| {
            format!(
                "stages.ingest.depth_scale: no default for kind \"{}\"; set the metres per depth unit (e.g. 0.001 for millimetres)",
                self.kind.as_str()
            )
        })
    }
}
