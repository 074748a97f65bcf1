//! The trainer's state as bytes ([`Stateful::snapshot`] and
//! [`Stateful::restore`]): what a run resumed after a crash, or a trainer
//! process started again, continues from. Everything that decides what the
//! trainer publishes next is saved: each model's field (a full snapshot,
//! lossless), its optimiser whole (moments, row counts, the rows changed
//! since its last published snapshot), its occupancy and counters; the
//! keyframes' poses and pixels (read back from the cache's file where
//! written out); the frames waiting for the tracker; the schedule's
//! counters. A restored trainer publishes, step for step, what the saved
//! one would have.
//!
//! The encoding is a magic word, then bincode of [`SavedTrainer`] (with a
//! format number, so a stale or foreign file is refused, not misread),
//! then each model and each keyframe view in turn: written as they are
//! read from the backends and the cache, so a trainer of many models never
//! holds a second copy of them all. A keyframe's pixels never change: in
//! a run's checkpoints ([`Stateful::snapshot_with`]) they are stored once
//! beside them and named, so a checkpoint grows with the models, not with
//! the stream.
//!
//! [`Stateful::snapshot_with`]: newton_dataflow::Stateful::snapshot_with
//!
//! [`Stateful::snapshot`]: newton_dataflow::Stateful::snapshot
//! [`Stateful::restore`]: newton_dataflow::Stateful::restore

use std::collections::{BTreeMap, BTreeSet};
use std::io::{Read, Write};

use newton_dataflow::{Blobs, DataflowError, Result};
use newton_dataflow::{PendingFrames, SavedFrames};
use newton_geom::{Camera, Pose};
use serde::{Deserialize, Serialize};

use crate::model::SavedModel;
use crate::{KeyframeBook, KeyframeView, Model, TrainerStage, PENDING_FRAMES};
use newton_viewstore::{Pixels, ViewStore};

/// The first bytes of a saved trainer.
const MAGIC: &[u8; 8] = b"NTTRAIN\0";
/// Bumped whenever [`SavedTrainer`] changes.
const FORMAT: u32 = 1;

#[derive(Serialize, Deserialize)]
struct SavedTrainer {
    format: u32,
    /// The worker that saved it (0: unsplit).
    instance: u16,
    frames: SavedFrames,
    poses: BTreeMap<u64, SavedPose>,
    test: BTreeSet<u64>,
    all_models: BTreeMap<u64, u64>,
    created: BTreeSet<u64>,
    awaiting: BTreeMap<u64, u64>,
    latest: Vec<u64>,
    iteration: u64,
    keyframes: u64,
    snapshot_due: bool,
    published: BTreeMap<u64, u64>,
    inputs_this_step: usize,
    /// [`SavedModel`]s that follow, then `(keyframe, SavedView)`s.
    models: u64,
    views: u64,
}

/// A pose in TUM order (`Pose::to_tum`).
type SavedPose = [f64; 7];

#[derive(Serialize, Deserialize)]
struct SavedView {
    frame_index: u64,
    camera: Camera,
    pose: SavedPose,
    pixels: SavedPixels,
}

/// A keyframe's pixels, in the checkpoint or, since they never change,
/// stored once beside the checkpoints and named.
#[derive(Serialize, Deserialize)]
enum SavedPixels {
    Here { rgb: Vec<u8>, depth: Vec<f32> },
    Blob(String),
}

impl SavedView {
    fn of(v: &KeyframeView, pixels: SavedPixels) -> SavedView {
        SavedView { frame_index: v.frame_index, camera: v.camera, pose: v.pose.to_tum(), pixels }
    }

    fn view(self, blobs: Option<&dyn Blobs>) -> std::io::Result<(KeyframeView, Pixels)> {
        let (rgb, depth) = match self.pixels {
            SavedPixels::Here { rgb, depth } => (rgb, depth),
            SavedPixels::Blob(name) => {
                let blobs =
                    blobs.ok_or_else(|| std::io::Error::other("its pixels are stored beside the checkpoint"))?;
                bincode::deserialize(&blobs.get(&name)?).map_err(std::io::Error::other)?
            }
        };
        let view =
            KeyframeView { frame_index: self.frame_index, camera: self.camera, pose: Pose::from_tum_exact(self.pose) };
        Ok((view, Pixels { rgb, depth }))
    }
}

impl TrainerStage {
    /// Writes the state between two steps into `into` (see the module
    /// docs); the keyframes' pixels into `blobs`, when given, once each.
    pub(crate) fn save_state(&self, into: &mut dyn Write, blobs: Option<&dyn Blobs>) -> Result<()> {
        let fail = |e: &dyn std::fmt::Display| DataflowError::stage(&self.name, format!("cannot save its state: {e}"));
        let head = SavedTrainer {
            format: FORMAT,
            instance: self.instance,
            frames: self.frames.save(),
            poses: self.book.poses.iter().map(|(&k, p)| (k, p.to_tum())).collect(),
            test: self.book.test.clone(),
            all_models: self.all_models.clone(),
            created: self.created.clone(),
            awaiting: self.awaiting.clone(),
            latest: self.latest.clone(),
            iteration: self.iteration,
            keyframes: self.keyframes,
            snapshot_due: self.snapshot_due,
            published: self.published.clone(),
            inputs_this_step: self.inputs_this_step,
            models: self.models.len() as u64,
            views: self.book.views.len() as u64,
        };
        into.write_all(MAGIC).map_err(|e| fail(&e))?;
        bincode::serialize_into(&mut *into, &head).map_err(|e| fail(&e))?;
        for m in self.models.values() {
            let saved = m.save().map_err(|e| self.model_error(m.id, &e))?;
            bincode::serialize_into(&mut *into, &saved).map_err(|e| fail(&e))?;
        }
        let views = &self.book.views;
        for k in views.ids() {
            let Some(view) = views.meta(k) else { continue };
            let name = format!("keyframe-{k}-frame-{}", view.frame_index);
            let pixels = match blobs {
                Some(b) if b.has(&name) => SavedPixels::Blob(name),
                Some(b) => {
                    let pixels = views.pixels(k).map_err(|e| self.cache_error(&e))?;
                    let pixels = (&pixels.rgb, &pixels.depth);
                    b.put(&name, &bincode::serialize(&pixels).map_err(|e| fail(&e))?).map_err(|e| fail(&e))?;
                    SavedPixels::Blob(name)
                }
                None => {
                    let Pixels { rgb, depth } = views.pixels(k).map_err(|e| self.cache_error(&e))?.into_owned();
                    SavedPixels::Here { rgb, depth }
                }
            };
            bincode::serialize_into(&mut *into, &(k, SavedView::of(view, pixels))).map_err(|e| fail(&e))?;
        }
        Ok(())
    }

    /// Replaces this trainer's state with what [`TrainerStage::save_state`]
    /// saved (its configuration and backends stay this stage's own).
    pub(crate) fn restore_state(&mut self, from: &mut dyn Read, blobs: Option<&dyn Blobs>) -> Result<()> {
        let bad = |why: String| DataflowError::stage(&self.name, format!("cannot restore: {why}"));
        let mut magic = [0u8; 8];
        if from.read_exact(&mut magic).is_err() || &magic != MAGIC {
            return Err(bad("this is not a saved trainer state".to_string()));
        }
        let mut body = from;
        let damaged = |e: bincode::Error| bad(format!("the saved state is damaged ({e})"));
        let saved: SavedTrainer = bincode::deserialize_from(&mut body).map_err(damaged)?;
        if saved.format != FORMAT {
            return Err(bad(format!("saved in format {}, this newton reads format {FORMAT}", saved.format)));
        }
        if saved.instance != self.instance {
            return Err(bad(format!("saved by trainer worker {}, not this one ({})", saved.instance, self.instance)));
        }
        let mut models = BTreeMap::new();
        for _ in 0..saved.models {
            let m: SavedModel = bincode::deserialize_from(&mut body).map_err(damaged)?;
            let model = Model::restore(m, self.backends.make()).map_err(|e| bad(e.to_string()))?;
            models.insert(model.id, model);
        }
        let mut views = ViewStore::new((self.cfg.keyframe_cache_mb * 1e6) as usize);
        for _ in 0..saved.views {
            let (k, v): (u64, SavedView) = bincode::deserialize_from(&mut body).map_err(damaged)?;
            let (view, pixels) = v.view(blobs).map_err(|e| bad(format!("keyframe {k}: {e}")))?;
            views.insert(k, view, pixels);
            // Within the budget as they come.
            views.make_resident(&[]).map_err(|e| self.cache_error(&e))?;
        }
        if body.read(&mut [0u8; 1]).map_err(|e| bad(e.to_string()))? > 0 {
            return Err(bad("more bytes follow the saved state".to_string()));
        }
        self.book = KeyframeBook {
            poses: saved.poses.iter().map(|(&k, p)| (k, Pose::from_tum_exact(*p))).collect(),
            views,
            test: saved.test,
        };
        self.frames = PendingFrames::restore(PENDING_FRAMES, saved.frames);
        self.all_models = saved.all_models;
        self.models = models;
        self.created = saved.created;
        self.awaiting = saved.awaiting;
        self.latest = saved.latest;
        self.iteration = saved.iteration;
        self.keyframes = saved.keyframes;
        self.snapshot_due = saved.snapshot_due;
        self.published = saved.published;
        self.inputs_this_step = saved.inputs_this_step;
        Ok(())
    }
}
