//! The tracker's kinds (`[stages.tracker] kind`), one module each. The
//! three that track `ingest/frames` (`groundtruth`, `trajectory`, `rgbd`)
//! are each a [`FrameKind`]; the stage publishes what they give in the same
//! messages, so nothing downstream knows which ran. `external` tracks no
//! frame: it republishes another process's keyframes ([`External`]).
//! Adding a kind is a module here, its variant of `TrackerConfig`
//! (`config.rs`, with the keys it reads) and its line of [`frame_kind`].

mod external;
mod given_poses;
mod groundtruth;
pub(crate) mod rgbd;
pub(crate) mod rgbd_odometry;
pub(crate) mod trajectory;

pub(crate) use external::External;
pub use given_poses::PoseKeyframer;

use crate::{SavedTracker, Tracked, TrackerConfig};
use newton_dataflow::{Blobs, Result};
use newton_geom::{Camera, Pose};
use newton_msgs::pb;

/// One `ingest/frames` frame, decoded, as a kind sees it.
pub(crate) struct FrameIn<'a> {
    pub frame: &'a pb::RgbdFrame,
    pub camera: Camera,
    /// Its ground truth, when the data set has a valid one.
    pub gt: Option<Pose>,
    /// Its stamp (the frame's header, else the message's).
    pub stamp_ns: u64,
}

impl FrameIn<'_> {
    /// Its depth in metres (decoded on each call: kinds that skip a frame
    /// never pay for it).
    pub fn depth(&self) -> Vec<f32> {
        newton_msgs::codec::frame_depth(self.frame)
    }
}

/// A kind that gives frames their poses and decides keyframes.
pub(crate) trait FrameKind: Send {
    /// Tracks one frame: its pose and keyframe decision, or `None` when the
    /// kind has no pose for it (the frame is not tracked).
    fn track(&mut self, frame: &FrameIn) -> Result<Option<Tracked>>;
    /// Keyframes made so far.
    fn keyframes(&self) -> usize;
    /// Loops closed so far.
    fn loops(&self) -> u64;
    /// Frames it had no pose for.
    fn untracked(&self) -> u64 {
        0
    }
    /// Logs what it did, at the stream's end (`frames` were tracked).
    fn finish(&self, _frames: u64) {}
    /// Writes its part of the stage's saved state (`blobs`: where large
    /// parts may go, once each).
    fn save(&self, saved: &mut SavedTracker, blobs: Option<&dyn Blobs>) -> Result<()>;
    /// Takes its part of a saved state, whole or not at all; the error says
    /// what is malformed.
    fn restore(&mut self, saved: SavedTracker, blobs: Option<&dyn Blobs>) -> std::result::Result<(), String>;
}

/// The frame kind `cfg` configures (`None` for `external`).
pub(crate) fn frame_kind(cfg: &TrackerConfig) -> Option<Box<dyn FrameKind>> {
    Some(match cfg {
        TrackerConfig::Groundtruth(g) => Box::new(groundtruth::GroundTruth::new(g)),
        TrackerConfig::Trajectory(t) => Box::new(trajectory::FollowTrajectory::new(t)),
        TrackerConfig::Rgbd(r) => Box::new(rgbd::RgbdTracker::new(r.clone())),
        TrackerConfig::External => return None,
    })
}
