//! Live ROS 2 camera topics over zenoh (ingest kind `ros2`): the same CDR
//! messages as a bag ([`super::ros2`]), subscribed to on a zenoh router
//! that a robot publishes to.
//!
//! Two key layouts, `ros2_keys`:
//! - `rmw-zenoh` (ROS 2's zenoh middleware): `<domain_id>/<topic>/<type>/<hash>`,
//!   e.g. `0/camera/color/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_…`;
//!   the type segment says whether an image is compressed.
//! - `bridge` (zenoh-bridge-ros2dds): the topic name itself as the key; a
//!   topic ending in `/compressed` or `/compressedDepth` is taken as a
//!   `sensor_msgs/msg/CompressedImage`.
//!
//! Colour and depth are paired by header stamp within `max_dt`, online: a
//! colour image is paired once a depth image at or after its stamp has
//! arrived (no later one can be closer), and dropped, with a count, once
//! depth has moved more than `max_dt` past it unpaired. Intrinsics come
//! from `stages.ingest.intrinsics`, else the first message of
//! `camera_info_topic` (frames wait for it). The stream ends after
//! `max_frames` frames, or when nothing has arrived for `idle_timeout_s`.
//! Live frames carry no ground truth (no /tf is read here).

use super::ros2::{self, CameraInfo};
use super::{Format, KeyGroups};
use crate::config::{IngestConfig, Ros2Input, Ros2Keys, FILE_KEYS, FRAME_KEYS, LIVE_KEYS, TOPIC_KEYS};
use crate::reader::{apply_crop, apply_resize, Frame, IngestError, RawFrame, Reader};
use newton_geom::Camera;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Messages kept per stream while waiting for a partner.
const QUEUE: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stream {
    Color,
    Depth,
    Info,
}

struct Arrival {
    stream: Stream,
    compressed: bool,
    bytes: Vec<u8>,
}

/// Camera messages taken from zenoh at once and held, up to a byte budget,
/// until ingest reads them. zenoh's callback must not wait: a subscriber
/// that holds its link back makes the router hold the camera back, and a
/// camera's zenoh closes a link that waited 5 s and loses what it queued,
/// silently. So the callback never blocks; past the budget the oldest
/// messages are dropped, and counted.
struct Inbox {
    state: Mutex<Held>,
    arrived: Condvar,
}

struct Held {
    queue: VecDeque<Arrival>,
    bytes: usize,
    budget: usize,
    dropped: u64,
    last_arrival: Instant,
}

impl Inbox {
    fn new(budget: usize) -> Inbox {
        let held = Held { queue: VecDeque::new(), bytes: 0, budget, dropped: 0, last_arrival: Instant::now() };
        Inbox { state: Mutex::new(held), arrived: Condvar::new() }
    }

    fn push(&self, a: Arrival) {
        let Ok(mut held) = self.state.lock() else { return };
        held.bytes += a.bytes.len();
        held.queue.push_back(a);
        held.last_arrival = Instant::now();
        while held.bytes > held.budget && held.queue.len() > 1 {
            if let Some(old) = held.queue.pop_front() {
                held.bytes -= old.bytes.len();
                held.dropped += 1;
                if held.dropped == 1 {
                    log::warn!(
                        "ingest: mapping is behind the camera by more than stages.ingest.live_buffer_mb of messages; dropping the oldest (counted in the stream's end)"
                    );
                }
            }
        }
        self.arrived.notify_one();
    }

    /// The oldest message held, waiting up to `wait` for one.
    fn pop(&self, wait: Duration) -> Option<Arrival> {
        let deadline = Instant::now() + wait;
        let mut held = self.state.lock().ok()?;
        loop {
            if let Some(a) = held.queue.pop_front() {
                held.bytes -= a.bytes.len();
                return Some(a);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            held = self.arrived.wait_timeout(held, left).ok()?.0;
        }
    }

    fn dropped(&self) -> u64 {
        self.state.lock().map_or(0, |h| h.dropped)
    }

    /// Whether nothing is held and nothing has arrived for `idle`.
    fn idle_for(&self, idle: Duration) -> bool {
        self.state.lock().map_or(true, |h| h.queue.is_empty() && h.last_arrival.elapsed() >= idle)
    }
}

struct Pending {
    stamp: u64,
    /// Position on its topic, from 0.
    index: u64,
    compressed: bool,
    bytes: Vec<u8>,
}

/// An open subscription to a robot's camera topics.
pub struct Live {
    _session: zenoh::Session,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    inbox: Arc<Inbox>,
    colors: VecDeque<Pending>,
    depths: VecDeque<Pending>,
    counts: [u64; 3],
    intrinsics: Option<[f64; 4]>,
    color_topic: String,
    depth_topic: String,
    info_topic: Option<String>,
    keys: Vec<String>,
    max_dt_ns: u64,
    depth_scale: f64,
    crop: u32,
    resize: Option<[u32; 2]>,
    idle: Duration,
    last_notice: Instant,
    unpaired: u64,
    next_index: u64,
}

/// Live ROS 2 camera topics: a stream the stage subscribes to ([`Live`]),
/// not a sequence a [`Reader`] lists.
pub(crate) struct Ros2Live;

impl Format for Ros2Live {
    /// Only used for `16UC1` depth, millimetres by ROS convention.
    fn default_depth_scale(&self) -> f64 {
        0.001
    }

    /// The file keys are let be (and logged as unread) so that the default
    /// pipeline, which names its recording, switches to a live camera with
    /// one `--set`.
    fn keys(&self) -> KeyGroups {
        &[FRAME_KEYS, FILE_KEYS, TOPIC_KEYS, LIVE_KEYS]
    }

    fn open(&self, _cfg: &IngestConfig) -> Result<Reader, IngestError> {
        Err(IngestError::Config(
            "stages.ingest.kind: \"ros2\" is a live stream, read by `newton run` only; record it (`newton run` writes run.mcap) and read that, or a bag, with kind \"mcap\"".into(),
        ))
    }
}

/// The key expression of `topic` in layout `keys`.
fn key_of(keys: Ros2Keys, domain: u32, topic: &str) -> String {
    let t = topic.trim_start_matches('/');
    match keys {
        Ros2Keys::RmwZenoh => format!("{domain}/{t}/*/*"),
        Ros2Keys::Bridge => t.to_string(),
    }
}

/// Whether a message on `key` is a `CompressedImage`.
fn is_compressed(keys: Ros2Keys, key: &str) -> bool {
    match keys {
        Ros2Keys::RmwZenoh => key.contains("CompressedImage_"),
        Ros2Keys::Bridge => key.ends_with("/compressed") || key.ends_with("/compressedDepth"),
    }
}

impl Live {
    /// Connects and subscribes; frames are read by [`Live::next`].
    pub fn open(cfg: &IngestConfig, input: &Ros2Input) -> Result<Live, IngestError> {
        for (key, topic) in [("color_topic", &input.color_topic), ("depth_topic", &input.depth_topic)] {
            if topic.trim().is_empty() {
                return Err(IngestError::Config(format!(
                    "stages.ingest.{key}: kind \"ros2\" subscribes to named topics; set {key} (e.g. \"/camera/color/image_raw\")"
                )));
            }
        }
        let (color_topic, depth_topic) = (input.color_topic.clone(), input.depth_topic.clone());
        if cfg.intrinsics.is_none() && input.camera_info_topic.is_none() {
            return Err(IngestError::Config(
                "stages.ingest.camera_info_topic: kind \"ros2\" needs intrinsics: set camera_info_topic (e.g. \"/camera/color/camera_info\") or intrinsics = [fx, fy, cx, cy]".into(),
            ));
        }
        let info_topic = if cfg.intrinsics.is_none() { input.camera_info_topic.clone() } else { None };
        let mut z = zenoh::Config::default();
        let set = |z: &mut zenoh::Config, k: &str, v: String| {
            z.insert_json5(k, &v).map_err(|e| IngestError::Config(format!("stages.ingest.connect: {k} = {v}: {e}")))
        };
        set(&mut z, "mode", "\"client\"".into())?;
        set(&mut z, "scouting/multicast/enabled", "false".into())?;
        set(&mut z, "connect/endpoints", serde_json::to_string(&input.connect).unwrap_or_else(|_| "[]".into()))?;
        set(&mut z, "connect/timeout_ms", ((input.idle_timeout_s * 1000.0) as u64).to_string())?;
        let session = zenoh::open(z).wait().map_err(|e| {
            IngestError::Config(format!(
                "stages.ingest.connect: cannot reach the ROS 2 zenoh router at {:?} ({e}); is it running (`zenohd`, or rmw_zenoh's `ros2 run rmw_zenoh_cpp rmw_zenohd`)?",
                input.connect
            ))
        })?;
        let inbox = Arc::new(Inbox::new((input.live_buffer_mb * 1e6) as usize));
        let mut subscribers = Vec::new();
        let mut keys = Vec::new();
        let streams = [(Stream::Color, &color_topic), (Stream::Depth, &depth_topic)];
        let info = info_topic.as_ref().map(|t| (Stream::Info, t));
        for (stream, topic) in streams.into_iter().chain(info) {
            let key = key_of(input.keys, input.domain_id, topic);
            let inbox = inbox.clone();
            let layout = input.keys;
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let compressed = stream != Stream::Info && is_compressed(layout, sample.key_expr().as_str());
                    inbox.push(Arrival { stream, compressed, bytes: sample.payload().to_bytes().into_owned() });
                })
                .wait()
                .map_err(|e| {
                    IngestError::Config(format!("stages.ingest.color_topic: cannot subscribe to {key}: {e}"))
                })?;
            subscribers.push(sub);
            keys.push(key);
        }
        log::info!("ingest: subscribed to {} on {:?}", keys.join(", "), input.connect);
        Ok(Live {
            _session: session,
            _subscribers: subscribers,
            inbox,
            colors: VecDeque::new(),
            depths: VecDeque::new(),
            counts: [0; 3],
            intrinsics: cfg.intrinsics,
            color_topic,
            depth_topic,
            info_topic,
            keys,
            max_dt_ns: (input.max_dt * 1e9).round() as u64,
            depth_scale: cfg.depth_scale,
            crop: cfg.crop,
            resize: cfg.resize,
            idle: Duration::from_secs_f64(input.idle_timeout_s),
            last_notice: Instant::now(),
            unpaired: 0,
            next_index: 0,
        })
    }

    fn topic(&self, stream: Stream) -> &str {
        match stream {
            Stream::Color => &self.color_topic,
            Stream::Depth => &self.depth_topic,
            Stream::Info => self.info_topic.as_deref().unwrap_or("camera_info"),
        }
    }

    fn take(&mut self, a: Arrival) -> Result<(), IngestError> {
        let slot = a.stream as usize;
        let index = self.counts[slot];
        self.counts[slot] += 1;
        let topic = self.topic(a.stream).to_string();
        let bad = |why: String| IngestError::Config(format!("ROS 2 topic {topic} message {index}: {why}"));
        if a.stream == Stream::Info {
            if self.intrinsics.is_none() {
                let info = CameraInfo::decode(&a.bytes).map_err(bad)?;
                self.intrinsics = Some(ros2::pinhole(&info, &topic)?);
                log::info!("ingest: intrinsics from {topic}: {:?}", self.intrinsics);
            }
            return Ok(());
        }
        let header = ros2::image_header(a.compressed, &a.bytes).map_err(bad)?;
        let queue = if a.stream == Stream::Color { &mut self.colors } else { &mut self.depths };
        if queue.back().is_some_and(|p| p.stamp >= header.stamp_ns) {
            log::warn!("ingest: ROS 2 topic {topic} message {index} is not newer than the one before; dropped");
            return Ok(());
        }
        if queue.len() == QUEUE {
            queue.pop_front();
            self.unpaired += 1;
        }
        queue.push_back(Pending { stamp: header.stamp_ns, index, compressed: a.compressed, bytes: a.bytes });
        Ok(())
    }

    /// The next colour image and the depth image paired with it, if ready.
    fn pair(&mut self) -> Option<(Pending, Pending)> {
        self.intrinsics?;
        loop {
            let c = self.colors.front()?;
            let newest_depth = self.depths.back()?.stamp;
            let best = self.depths.iter().enumerate().min_by_key(|(_, d)| d.stamp.abs_diff(c.stamp));
            match best {
                Some((j, d)) if d.stamp.abs_diff(c.stamp) < self.max_dt_ns && newest_depth >= c.stamp => {
                    // Older depth images cannot be closer to any later colour one.
                    let depth = self.depths.drain(..=j).next_back()?;
                    let color = self.colors.pop_front()?;
                    return Some((color, depth));
                }
                _ if newest_depth >= c.stamp.saturating_add(self.max_dt_ns) => {
                    self.colors.pop_front();
                    self.unpaired += 1;
                }
                _ => return None,
            }
        }
    }

    fn frame(&mut self, color: Pending, depth: Pending) -> Result<Frame, IngestError> {
        let at = |topic: &str, p: &Pending, why: String| {
            IngestError::Config(format!("ROS 2 topic {topic} message {}: {why}", p.index))
        };
        let (w, h, rgb) =
            ros2::decode_color(color.compressed, &color.bytes).map_err(|e| at(&self.color_topic, &color, e))?;
        let (dw, dh, depth_m) = ros2::decode_depth(depth.compressed, &depth.bytes, self.depth_scale)
            .map_err(|e| at(&self.depth_topic, &depth, e))?;
        if (w, h) != (dw, dh) {
            return Err(at(&self.depth_topic, &depth, format!("depth is {dw}x{dh} but its colour image is {w}x{h}")));
        }
        let [fx, fy, cx, cy] = self.intrinsics.unwrap_or_default();
        let source = format!("{} message {}", self.color_topic, color.index);
        let raw = RawFrame {
            camera: Camera { width: w, height: h, fx, fy, cx, cy },
            rgb,
            depth: depth_m,
            path: PathBuf::from(&source),
        };
        let raw = apply_crop(raw, self.crop)?;
        let raw = match self.resize {
            Some([nw, nh]) => apply_resize(raw, nw, nh),
            None => raw,
        };
        let index = self.next_index;
        self.next_index += 1;
        Ok(Frame {
            index,
            stamp_ns: color.stamp,
            camera: raw.camera,
            rgb: raw.rgb,
            depth: raw.depth,
            gt_pose: None,
            source,
        })
    }

    /// Waits up to `wait` for the next paired frame: `Ok(Some)` a frame,
    /// `Ok(None)` none yet, `Err` a malformed message or the end of the
    /// stream ([`Live::ended`]).
    pub fn next(&mut self, wait: Duration) -> Result<Option<Frame>, IngestError> {
        let deadline = Instant::now() + wait;
        loop {
            if let Some((c, d)) = self.pair() {
                return self.frame(c, d).map(Some);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.inbox.pop(left) {
                Some(a) => self.take(a)?,
                None => {
                    if self.counts == [0; 3] && self.last_notice.elapsed() > Duration::from_secs(5) {
                        self.last_notice = Instant::now();
                        log::info!("ingest: waiting for ROS 2 messages on {}", self.keys.join(", "));
                    }
                    return Ok(None);
                }
            }
        }
    }

    /// Whether nothing is held and nothing has arrived for `idle_timeout_s`
    /// (time ingest spent behind the camera does not count).
    pub fn ended(&self) -> bool {
        self.inbox.idle_for(self.idle)
    }

    /// Colour images left out: no depth within `max_dt`, or queues full.
    pub fn unpaired(&self) -> u64 {
        self.unpaired
    }

    /// Messages (colour, depth, camera info) dropped because mapping was
    /// behind the camera by more than `live_buffer_mb`.
    pub fn dropped(&self) -> u64 {
        self.inbox.dropped()
    }

    /// What the stage's status says it reads.
    pub fn describe(&self) -> String {
        format!("ros2 {}", self.keys.join(" "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arrival(bytes: usize) -> Arrival {
        Arrival { stream: Stream::Color, compressed: false, bytes: vec![0; bytes] }
    }

    #[test]
    fn the_inbox_never_waits_and_drops_the_oldest_past_its_budget() {
        let inbox = Inbox::new(250);
        for n in [100, 101, 102] {
            inbox.push(arrival(n));
        }
        assert_eq!(inbox.dropped(), 1, "303 bytes past a 250-byte budget: the oldest goes");
        assert_eq!(inbox.pop(Duration::ZERO).map(|a| a.bytes.len()), Some(101));
        assert_eq!(inbox.pop(Duration::ZERO).map(|a| a.bytes.len()), Some(102));
        assert!(inbox.pop(Duration::from_millis(10)).is_none());
        assert!(!inbox.idle_for(Duration::from_secs(60)), "something arrived just now");
        assert!(inbox.idle_for(Duration::ZERO));
        inbox.push(arrival(1000));
        assert_eq!(inbox.dropped(), 1, "one message over the budget is kept");
        assert!(!inbox.idle_for(Duration::ZERO), "a message held is not idle");
    }

    #[test]
    fn key_layouts() {
        assert_eq!(key_of(Ros2Keys::RmwZenoh, 3, "/camera/color/image_raw"), "3/camera/color/image_raw/*/*");
        assert_eq!(key_of(Ros2Keys::Bridge, 3, "/camera/color/image_raw"), "camera/color/image_raw");
        assert!(is_compressed(Ros2Keys::RmwZenoh, "0/c/x/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_ab"));
        assert!(!is_compressed(Ros2Keys::RmwZenoh, "0/c/compressed/sensor_msgs::msg::dds_::Image_/RIHS01_ab"));
        assert!(is_compressed(Ros2Keys::Bridge, "c/image_raw/compressedDepth"));
    }
}
