//! Kind `groundtruth`: each frame's ground-truth pose, drifted and with
//! simulated loop closure as configured (the crate doc says how).

use super::{FrameIn, FrameKind};
use crate::{GroundtruthConfig, PoseKeyframer, SavedTracker, Tracked};
use newton_dataflow::{Blobs, DataflowError, Result};

pub(crate) struct GroundTruth(pub PoseKeyframer);

impl GroundTruth {
    pub(crate) fn new(cfg: &GroundtruthConfig) -> Self {
        GroundTruth(PoseKeyframer::groundtruth(cfg))
    }
}

impl FrameKind for GroundTruth {
    fn track(&mut self, frame: &FrameIn) -> Result<Option<Tracked>> {
        let gt = frame.gt.ok_or_else(|| {
            DataflowError::stage(
                "tracker",
                format!(
                    "frame {} ({}) has no valid ground-truth pose; the groundtruth tracker needs one per frame",
                    frame.frame.frame_index, frame.frame.source
                ),
            )
        })?;
        Ok(Some(self.0.track_groundtruth(gt, &frame.camera, &frame.depth())))
    }

    fn keyframes(&self) -> usize {
        self.0.keyframes()
    }

    fn loops(&self) -> u64 {
        self.0.loops()
    }

    fn save(&self, saved: &mut SavedTracker, _blobs: Option<&dyn Blobs>) -> Result<()> {
        self.0.save_state(saved);
        Ok(())
    }

    fn restore(&mut self, saved: SavedTracker, _blobs: Option<&dyn Blobs>) -> std::result::Result<(), String> {
        self.0.restore_state(saved)
    }
}
