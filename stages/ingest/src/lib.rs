//! The ingest stage: the dataflow's only source. It reads an RGB-D data set
//! from disk (a plain color/depth/pose folder, TUM RGB-D, Replica in
//! NICE-SLAM's layout, ScanNet exported frames, ICL-NUIM in Open3D's
//! layout, NEWTON recordings and Foxglove image topics in MCAP, rosbag2
//! bags with MCAP storage), or subscribes to a robot's live ROS 2 camera
//! topics over zenoh (kind `ros2`), turns every frame into RGB8 colour,
//! z-depth in metres, pinhole intrinsics and the optional ground-truth
//! pose, optionally crops and resizes it, and publishes it on
//! `ingest/frames` with a running `ingest/status`, plus Foxglove mirrors of
//! the images, calibration and ground truth for viewers.
//! It owns the file formats (`formats/`, one module per kind behind one
//! trait, their shared text parsing in `formats/parse.rs`), their
//! validation (every error names the file or config key), the depth
//! scales, the association of colour, depth and ground truth by timestamp,
//! and the stamps: data set time, or a virtual clock at `rate_hz` for data
//! without timestamps. No wall clock, no randomness.
//!
//! The readers ([`reader::Reader`]) are plain code with no bus; the
//! [`IngestStage`] only adapts them to the [`Stage`] trait. It must not know
//! anything about what consumes frames: no tracker, no field, no metric.

mod config;
mod formats;
mod raw_image;
mod reader;

pub use config::{FilesInput, IngestConfig, IngestKind, Input, McapInput, PixelFilter, Ros2Input, Ros2Keys};
use formats::ros2_live;
pub use reader::{Entry, EntryData, Frame, IngestError, Reader, MAX_IMAGE_BYTES};

/// What the fuzz targets (`tools/src/fuzz_targets.rs`) drive: decoders of
/// untrusted files and messages, each of which must return an error, never
/// panic.
pub mod fuzzed {
    pub use crate::formats::ros2::decode_every_way;
    pub use crate::reader::{load_color, load_depth};
}

use newton_dataflow::{DataflowError, Outbox, Ports, Produced, Result, Stage, StageRole, Stateful};
use newton_msgs::codec::{self, depth_to_bytes, pack_depth};
use newton_msgs::{foxglove_msgs, pb, topics, Topic};

const NAME: &str = "ingest";

/// One frame the stage will emit: its entry, and the frames skipped since
/// the previous one.
#[derive(Debug, Clone)]
struct Planned {
    entry: usize,
    skipped: Vec<String>,
}

/// Where the stage's frames come from.
enum Source {
    /// A data set on disk, its frames planned when it opens.
    Recorded {
        reader: Box<Reader>,
        plan: Vec<Planned>,
        /// Skips after the last planned frame (logged when the stream ends).
        trailing: Vec<String>,
        next: usize,
    },
    /// A live ROS 2 stream; `max_frames` ends it early (0 = no limit).
    Live { live: Box<ros2_live::Live>, max_frames: usize },
}

/// The source stage over a [`Reader`] (stride and max_frames applied) or a
/// live ROS 2 stream.
pub struct IngestStage {
    source: Source,
    emitted: u64,
    skipped: u64,
    foxglove: bool,
    /// The pixel mirrors too (`foxglove_images`).
    foxglove_images: bool,
    pixel_filter: PixelFilter,
    ports: Ports,
    /// Metres per unit of the source's 16-bit depth: frames whose depth is
    /// exactly such units travel as 16 bits.
    depth_scale: f64,
    describe: String,
}

impl IngestStage {
    /// Opens the data set of `cfg`; any problem is a [`DataflowError::Config`].
    pub fn new(cfg: &IngestConfig) -> Result<Self> {
        if let Input::Ros2(input) = &cfg.input {
            let scale = cfg.depth_scale;
            let live = ros2_live::Live::open(cfg, input).map_err(|e| DataflowError::Config(e.to_string()))?;
            return Ok(IngestStage {
                describe: live.describe(),
                source: Source::Live { live: Box::new(live), max_frames: cfg.max_frames },
                emitted: 0,
                skipped: 0,
                foxglove: cfg.foxglove,
                foxglove_images: cfg.foxglove && cfg.foxglove_images,
                pixel_filter: cfg.pixel_filter,
                depth_scale: scale,
                ports: ports(cfg),
            });
        }
        let reader = Reader::open(cfg).map_err(|e| DataflowError::Config(e.to_string()))?;
        let depth_scale = reader.depth_scale();
        let mut plan = Vec::new();
        let mut pending = Vec::new();
        for (k, entry) in reader.entries().iter().enumerate().step_by(cfg.stride().max(1)) {
            if cfg.max_frames > 0 && plan.len() >= cfg.max_frames {
                break;
            }
            match &entry.gt_pose {
                Err(why) => pending.push(format!("{}: {why}; frame {} skipped", entry.source, entry.index)),
                Ok(_) => plan.push(Planned { entry: k, skipped: std::mem::take(&mut pending) }),
            }
        }
        Ok(IngestStage {
            source: Source::Recorded { reader: Box::new(reader), plan, trailing: pending, next: 0 },
            emitted: 0,
            skipped: 0,
            foxglove: cfg.foxglove,
            foxglove_images: cfg.foxglove && cfg.foxglove_images,
            pixel_filter: cfg.pixel_filter,
            depth_scale,
            ports: ports(cfg),
            describe: format!("{} {}", cfg.kind().as_str(), cfg.path().unwrap_or(std::path::Path::new("")).display()),
        })
    }

    /// The reader underneath (entries, intrinsics, depth scale); none for
    /// a live stream.
    pub fn reader(&self) -> Option<&Reader> {
        match &self.source {
            Source::Recorded { reader, .. } => Some(reader),
            Source::Live { .. } => None,
        }
    }

    /// The next frame (with the skip warnings before it), none yet, or the end.
    fn next_frame(&mut self) -> Result<Next> {
        match &mut self.source {
            Source::Recorded { reader, plan, trailing, next } => {
                let Some(planned) = plan.get(*next).cloned() else {
                    for w in std::mem::take(trailing) {
                        log::warn!("{w}");
                        self.skipped += 1;
                    }
                    return Ok(Next::End);
                };
                *next += 1;
                for w in &planned.skipped {
                    log::warn!("{w}");
                }
                self.skipped += planned.skipped.len() as u64;
                let entry = &reader.entries()[planned.entry];
                let frame = reader.load(entry).map_err(|e| DataflowError::stage(NAME, e))?;
                Ok(Next::Frame(Box::new(frame), planned.skipped))
            }
            Source::Live { live, max_frames } => {
                if *max_frames > 0 && self.emitted >= *max_frames as u64 {
                    log::info!("ingest: {} frames, as max_frames asks; the stream ends here", self.emitted);
                    return Ok(Next::End);
                }
                match live.next(LIVE_POLL).map_err(|e| DataflowError::stage(NAME, e))? {
                    Some(frame) => {
                        self.skipped = live.unpaired();
                        Ok(Next::Frame(Box::new(frame), Vec::new()))
                    }
                    None if live.ended() => {
                        log::info!(
                            "ingest: nothing from {} for stages.ingest.idle_timeout_s: the stream ends after {} frames ({} colour images had no depth within max_dt; {} messages dropped while mapping was behind the camera by more than live_buffer_mb)",
                            self.describe,
                            self.emitted,
                            live.unpaired(),
                            live.dropped()
                        );
                        Ok(Next::End)
                    }
                    None => Ok(Next::Idle),
                }
            }
        }
    }
}

/// How long a live source waits before letting the runtime check for a stop.
const LIVE_POLL: std::time::Duration = std::time::Duration::from_millis(200);

/// What [`IngestStage::next_frame`] found.
enum Next {
    Frame(Box<Frame>, Vec<String>),
    /// A live stream with nothing new yet.
    Idle,
    End,
}

/// What ingest of `cfg` publishes (it consumes nothing).
pub fn ports(cfg: &IngestConfig) -> Ports {
    let mut outputs = vec![topics::INGEST_FRAMES.topic(), topics::INGEST_STATUS.topic()];
    if cfg.foxglove && cfg.foxglove_images {
        outputs.extend([topics::INGEST_IMAGE.topic(), topics::INGEST_DEPTH.topic()]);
    }
    if cfg.foxglove {
        outputs.extend([topics::INGEST_CALIBRATION.topic(), topics::INGEST_GT_POSE.topic()]);
    }
    Ports { inputs: Vec::new(), outputs }
}

impl Stage for IngestStage {
    fn name(&self) -> &str {
        NAME
    }

    fn inputs(&self) -> Vec<Topic> {
        self.ports.inputs.clone()
    }

    fn outputs(&self) -> Vec<Topic> {
        self.ports.outputs.clone()
    }

    fn role(&mut self) -> StageRole<'_> {
        StageRole::Source(self)
    }

    /// A data set on disk: where it is. A live stream cannot be rewound,
    /// so it keeps no state to resume from.
    fn state(&mut self) -> Option<&mut dyn Stateful> {
        match self.source {
            Source::Recorded { .. } => Some(self),
            Source::Live { .. } => None,
        }
    }
}

impl newton_dataflow::Source for IngestStage {
    fn produce(&mut self, out: &mut Outbox) -> Result<Produced> {
        let (frame, warnings) = match self.next_frame()? {
            Next::Frame(frame, warnings) => (*frame, warnings),
            Next::Idle => return Ok(Produced::Idle),
            Next::End => return Ok(Produced::Exhausted),
        };
        let stamp = frame.stamp_ns;
        out.set_clock(stamp);
        self.emitted += 1;

        let camera = pb::Camera::from_camera(&frame.camera);
        let gt_pose = frame.gt_pose.as_ref().map(pb::Pose::from_pose);
        let (fox_color, fox_depth) = if self.foxglove_images {
            (
                Some(foxglove_msgs::color_image(stamp, &camera, &frame.rgb)),
                Some(foxglove_msgs::depth_image(stamp, &camera, &depth_to_bytes(&frame.depth))),
            )
        } else {
            (None, None)
        };
        // Depth as the sensor gave it when it reads back exactly (16 bits),
        // else f32 metres (resized, or an f32 source).
        let (depth, depth_u16, depth_scale) = match pack_depth(&frame.depth, self.depth_scale) {
            Some(units) => (Vec::new(), units, self.depth_scale),
            None => (depth_to_bytes(&frame.depth), Vec::new(), 0.0),
        };
        let mut message = pb::RgbdFrame {
            header: None,
            frame_index: frame.index,
            camera: Some(camera),
            rgb: frame.rgb,
            depth,
            gt_pose,
            source: frame.source,
            depth_u16,
            depth_scale,
            pixel_filter: pb::PixelFilter::None as i32,
        };
        if self.pixel_filter == PixelFilter::Up {
            codec::filter_frame_up(&mut message);
        }
        out.emit(topics::INGEST_FRAMES, |header| pb::RgbdFrame { header: Some(header), ..message })?;
        let (emitted, skipped) = (self.emitted, self.skipped);
        out.emit(topics::INGEST_STATUS, |header| pb::IngestStatus {
            header: Some(header),
            frames_emitted: emitted,
            frames_skipped: skipped,
            source: self.describe.clone(),
            warnings,
        })?;
        if let (Some(c), Some(d)) = (fox_color, fox_depth) {
            out.emit_plain(topics::INGEST_IMAGE, &c)?;
            out.emit_plain(topics::INGEST_DEPTH, &d)?;
        }
        if self.foxglove {
            out.emit_plain(topics::INGEST_CALIBRATION, &foxglove_msgs::calibration(stamp, &camera))?;
            if let Some(p) = &gt_pose {
                out.emit_plain(
                    topics::INGEST_GT_POSE,
                    &foxglove_msgs::frame_transform(stamp, foxglove_msgs::CAMERA_FRAME, p),
                )?;
            }
        }
        Ok(Produced::Step)
    }

    fn expected_steps(&self) -> Option<u64> {
        match &self.source {
            Source::Recorded { plan, .. } => Some(plan.len() as u64),
            Source::Live { max_frames, .. } => (*max_frames > 0).then_some(*max_frames as u64),
        }
    }
}

impl Stateful for IngestStage {
    /// Where a data set on disk is: the next planned frame, the counts and
    /// how many frames it plans (`next emitted skipped planned`, as text).
    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<()> {
        let Source::Recorded { next, plan, .. } = &self.source else {
            return Err(DataflowError::stage(NAME, "a live stream keeps no state to save"));
        };
        write!(into, "{next} {} {} {}", self.emitted, self.skipped, plan.len())?;
        Ok(())
    }

    fn restore_from(&mut self, from: &mut dyn std::io::Read) -> Result<()> {
        let bad = |why: &str| DataflowError::stage(NAME, format!("cannot restore: {why}"));
        let Source::Recorded { plan, next, .. } = &mut self.source else {
            return Err(bad("a live stream cannot be resumed"));
        };
        let mut text = String::new();
        from.read_to_string(&mut text).map_err(|_| bad("the saved position is not text"))?;
        let numbers: Vec<u64> = text
            .split(' ')
            .map(str::parse)
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| bad("the saved position is malformed"))?;
        let [at, emitted, skipped, planned] = numbers[..] else {
            return Err(bad("the saved position is malformed"));
        };
        if planned != plan.len() as u64 || at > planned {
            return Err(bad(&format!(
                "it was at frame {at} of {planned}, but this data set has {} frames: not the same data (a relative stages.ingest.path resumed from another folder?)",
                plan.len()
            )));
        }
        *next = at as usize;
        self.emitted = emitted;
        self.skipped = skipped;
        Ok(())
    }
}
