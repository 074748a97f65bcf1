//! The renderer's state as bytes ([`Stateful::snapshot`] and
//! [`Stateful::restore`]): the frames waiting for the tracker, every
//! keyframe's camera and pose, the models' anchors and their latest
//! fields (each as a full field snapshot: lossless, so a delta the trainer
//! sends after a resume applies to it), the test views and the round
//! bookkeeping. A magic word, then bincode of [`SavedRenderer`] and of each
//! model in turn (written as they are encoded, never all at once).
//!
//! [`Stateful::snapshot`]: newton_dataflow::Stateful::snapshot
//! [`Stateful::restore`]: newton_dataflow::Stateful::restore

use std::collections::BTreeMap;
use std::io::{Read, Write};

use newton_dataflow::{DataflowError, Result};
use newton_dataflow::{PendingFrames, SavedFrames};
use newton_field::OccupancyGrid;
use newton_field::{Field, SamplerConfig, SnapshotBase};
use newton_geom::{Camera, Pose};
use serde::{Deserialize, Serialize};

use crate::{RendererStage, Snapshot, NAME, PENDING_FRAMES};

const MAGIC: &[u8; 8] = b"NTRENDR\0";
/// Bumped whenever [`SavedRenderer`] changes.
const FORMAT: u32 = 1;

#[derive(Serialize, Deserialize)]
struct SavedRenderer {
    format: u32,
    frames: SavedFrames,
    /// Keyframe -> its camera and frame index.
    cameras: BTreeMap<u64, (Camera, u64)>,
    /// In TUM order (`Pose::to_tum`).
    poses: BTreeMap<u64, [f64; 7]>,
    anchors: BTreeMap<u64, u64>,
    /// `(model, SavedSnapshot)`s that follow.
    models: u64,
    test_views: Vec<u64>,
    round_due: bool,
    rounds: u64,
    inputs_this_step: usize,
}

#[derive(Serialize, Deserialize)]
struct SavedSnapshot {
    iteration: u64,
    field: Vec<u8>,
    occupancy: Option<Vec<u8>>,
    views: Vec<u64>,
    sampler: SamplerConfig,
}

impl RendererStage {
    pub(crate) fn save_state(&self, into: &mut dyn Write) -> Result<()> {
        let fail = |e: &dyn std::fmt::Display| DataflowError::stage(NAME, format!("cannot save its state: {e}"));
        let head = SavedRenderer {
            format: FORMAT,
            frames: self.frames.save(),
            cameras: self.cameras.clone(),
            poses: self.poses.iter().map(|(&k, p)| (k, p.to_tum())).collect(),
            anchors: self.anchors.clone(),
            models: self.models.len() as u64,
            test_views: self.test_views.clone(),
            round_due: self.round_due,
            rounds: self.rounds,
            inputs_this_step: self.inputs_this_step,
        };
        into.write_all(MAGIC).map_err(|e| fail(&e))?;
        bincode::serialize_into(&mut *into, &head).map_err(|e| fail(&e))?;
        for (&id, s) in &self.models {
            let field = s.model.field().map_err(|e| fail(&e))?;
            let saved = SavedSnapshot {
                iteration: s.iteration,
                // Seed 0's initial values are not the model's: every row
                // differs and is stored, so the copy is exact.
                field: field.snapshot(0, SnapshotBase::Initial),
                occupancy: s.occupancy.as_ref().map(OccupancyGrid::to_bytes),
                views: s.views.clone(),
                sampler: s.sampler.clone(),
            };
            bincode::serialize_into(&mut *into, &(id, saved)).map_err(|e| fail(&e))?;
        }
        Ok(())
    }

    pub(crate) fn restore_state(&mut self, from: &mut dyn Read) -> Result<()> {
        let bad = |why: String| DataflowError::stage(NAME, format!("cannot restore: {why}"));
        let mut magic = [0u8; 8];
        if from.read_exact(&mut magic).is_err() || &magic != MAGIC {
            return Err(bad("this is not a saved renderer state".to_string()));
        }
        let mut body = from;
        let damaged = |e: bincode::Error| bad(format!("the saved state is damaged ({e})"));
        let saved: SavedRenderer = bincode::deserialize_from(&mut body).map_err(damaged)?;
        if saved.format != FORMAT {
            return Err(bad(format!("saved in format {}, this newton reads format {FORMAT}", saved.format)));
        }
        let mut models = BTreeMap::new();
        for _ in 0..saved.models {
            let (id, s): (u64, SavedSnapshot) = bincode::deserialize_from(&mut body).map_err(damaged)?;
            let field = Field::from_bytes(&s.field).map_err(|e| bad(format!("model {id}: {e}")))?;
            let mut model = self.backends.make();
            model.load(field, None).map_err(|e| bad(format!("model {id}: {e}")))?;
            let occupancy = s
                .occupancy
                .map(|b| OccupancyGrid::from_bytes(&b))
                .transpose()
                .map_err(|e| bad(format!("model {id}: {e}")))?;
            models
                .insert(id, Snapshot { iteration: s.iteration, model, occupancy, views: s.views, sampler: s.sampler });
        }
        if body.read(&mut [0u8; 1]).map_err(|e| bad(e.to_string()))? > 0 {
            return Err(bad("more bytes follow the saved state".to_string()));
        }
        self.frames = PendingFrames::restore(PENDING_FRAMES, saved.frames);
        self.cameras = saved.cameras;
        self.poses = saved.poses.iter().map(|(&k, p)| (k, Pose::from_tum_exact(*p))).collect();
        self.anchors = saved.anchors;
        self.models = models;
        self.test_views = saved.test_views;
        self.round_due = saved.round_due;
        self.rounds = saved.rounds;
        self.inputs_this_step = saved.inputs_this_step;
        Ok(())
    }
}
