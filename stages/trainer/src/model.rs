//! One local model as the trainer holds it: the field in its anchor's
//! frame, its optimiser state, and the keyframes it trains on.
//!
//! Poses live outside ([`crate::KeyframeBook`]): a loop closure changes
//! the anchor's and the views' world poses, and with them only the
//! anchor-frame rays this model is trained on next; the field is untouched.

use newton_field::pixel_ray;
use newton_field::Backend;
use newton_field::{Adam, ChangedRows, Field, FieldError, LossStats, Rays, SnapshotBase, TrainConfig};
use newton_field::{OccupancyGrid, OccupancyTracker};
use newton_geom::{Camera, Pose};
use newton_rng::{below, Purpose};

use crate::KeyframeBook;

/// A local field being trained.
pub struct Model {
    pub id: u64,
    pub anchor_keyframe: u64,
    /// Holds the field and its optimiser.
    backend: Box<dyn Backend + Send>,
    /// Seed of this model's ray and jitter streams.
    seed: u64,
    /// Training keyframes, in the order they joined.
    pub views: Vec<u64>,
    /// Iterations this model has taken.
    pub iteration: u64,
    occupancy: OccupancyTracker,
    /// Iteration of the last snapshot published on `trainer/snapshot`, and
    /// the deltas published since the last full one.
    published: Option<u64>,
    deltas: u32,
    /// f16 snapshots: the table rows the consumers hold rounded.
    rounded: Option<ChangedRows>,
    /// Times the parameters were set outside training (propagation): the
    /// next snapshot is full, and an untrained model is published again.
    edits: u64,
}

/// A [`Model`] as data, for the trainer's checkpoint: everything it holds,
/// the field as a full snapshot (lossless) and the optimiser whole.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct SavedModel {
    id: u64,
    anchor_keyframe: u64,
    seed: u64,
    views: Vec<u64>,
    iteration: u64,
    occupancy_config: newton_field::OccupancyConfig,
    occupancy_values: Vec<f32>,
    occupancy_grid: Vec<u8>,
    published: Option<u64>,
    deltas: u32,
    rounded: Option<ChangedRows>,
    edits: u64,
    field: Vec<u8>,
    adam: Option<Adam<f32>>,
}

impl Model {
    /// Everything this model holds ([`Model::restore`] continues it exactly).
    pub fn save(&self) -> Result<SavedModel, FieldError> {
        let (field, adam) = self.backend.download()?;
        Ok(SavedModel {
            id: self.id,
            anchor_keyframe: self.anchor_keyframe,
            seed: self.seed,
            views: self.views.clone(),
            iteration: self.iteration,
            occupancy_config: self.occupancy.config.clone(),
            occupancy_values: self.occupancy.values().to_vec(),
            occupancy_grid: self.occupancy.grid().to_bytes(),
            published: self.published,
            deltas: self.deltas,
            rounded: self.rounded.clone(),
            edits: self.edits,
            field: field.snapshot(self.seed, SnapshotBase::Initial),
            adam,
        })
    }

    /// The model [`Model::save`] saved, trained on `backend`.
    pub fn restore(saved: SavedModel, mut backend: Box<dyn Backend + Send>) -> Result<Model, FieldError> {
        let field = Field::from_bytes(&saved.field)?;
        backend.load(field, saved.adam)?;
        let grid = OccupancyGrid::from_bytes(&saved.occupancy_grid)?;
        let occupancy = OccupancyTracker::restore(saved.occupancy_config, saved.occupancy_values, grid)?;
        Ok(Model {
            id: saved.id,
            anchor_keyframe: saved.anchor_keyframe,
            backend,
            seed: saved.seed,
            views: saved.views,
            iteration: saved.iteration,
            occupancy,
            published: saved.published,
            deltas: saved.deltas,
            rounded: saved.rounded,
            edits: saved.edits,
        })
    }

    /// A fresh field for model `id`, trained on `backend`.
    pub fn new(
        id: u64,
        anchor_keyframe: u64,
        config: &TrainConfig,
        seed: u64,
        mut backend: Box<dyn Backend + Send>,
    ) -> Result<Model, FieldError> {
        let seed = newton_rng::bits(seed, newton_rng::Purpose::ModelSeed, [id]);
        let field = Field::new(config.field.clone(), seed)?;
        let adam = Adam::new(config.adam.clone(), &field);
        backend.load(field, Some(adam))?;
        let occupancy = OccupancyTracker::new(config.occupancy.clone());
        Ok(Model {
            id,
            anchor_keyframe,
            backend,
            seed,
            views: Vec::new(),
            iteration: 0,
            occupancy,
            published: None,
            deltas: 0,
            rounded: None,
            edits: 0,
        })
    }

    /// The field's parameters as they stand.
    pub fn field(&self) -> Result<&Field<f32>, FieldError> {
        self.backend.field()
    }

    /// The parameters, to set outside the optimiser (feature propagation):
    /// the next snapshot is full.
    pub fn edit_parameters(&mut self) -> Result<&mut Field<f32>, FieldError> {
        self.edits += 1;
        self.published = None;
        self.backend.edit()
    }

    /// How often [`Model::edit_parameters`] was called.
    pub fn edits(&self) -> u64 {
        self.edits
    }

    /// The parameters to publish on `trainer/snapshot` now: a delta over the
    /// last published snapshot (the rows the optimiser updated since) while
    /// fewer than `max_deltas` followed the last full one, else full.
    /// Consumers that saw every snapshot rebuild the exact parameters (with
    /// `f16`, the values rounded to half precision).
    pub fn publish_parameters(&mut self, max_deltas: u32, f16: bool) -> Result<Vec<u8>, FieldError> {
        let field = self.backend.field()?;
        let base = match (self.published, self.backend.changed_rows()) {
            (Some(iteration), Some(changed)) if self.deltas < max_deltas => SnapshotBase::Since { iteration, changed },
            _ => SnapshotBase::Initial,
        };
        self.deltas = if matches!(base, SnapshotBase::Since { .. }) { self.deltas + 1 } else { 0 };
        let bytes = if f16 {
            let rounded = self.rounded.get_or_insert_with(|| ChangedRows::none(field));
            field.snapshot_f16(self.seed, base, rounded)
        } else {
            field.snapshot(self.seed, base)
        };
        self.published = Some(self.iteration);
        self.backend.forget_changed_rows();
        Ok(bytes)
    }

    /// A self-contained snapshot of the parameters (query answers,
    /// hand-offs): changes nothing about what is published next.
    pub fn full_parameters(&self) -> Result<Vec<u8>, FieldError> {
        Ok(self.backend.field()?.snapshot(self.seed, SnapshotBase::Initial))
    }

    /// Cells training found density in (rendering skips the others).
    pub fn occupancy(&self) -> &OccupancyGrid {
        self.occupancy.grid()
    }

    pub fn add_view(&mut self, keyframe: u64) {
        if !self.views.contains(&keyframe) {
            self.views.push(keyframe);
        }
    }

    /// The rays of this model's next iteration: ray `j` takes view
    /// `below(seed, TrainView, [iteration, j, 0])` and a pixel of it, through the
    /// views' current poses seen from the anchor's current pose.
    fn sample_rays(&self, book: &KeyframeBook, rays_per_batch: usize) -> Result<Rays<f32>, FieldError> {
        let mut rays = Rays::default();
        let Some(anchor) = book.pose(self.anchor_keyframe) else { return Ok(rays) };
        let anchor_inv = anchor.inverse();
        let views: Vec<_> = self.views.iter().filter_map(|&k| book.view(k).map(|v| (k, v))).collect();
        if views.is_empty() {
            return Ok(rays);
        }
        let anchor_from: Vec<Pose> = views.iter().map(|(_, v)| anchor_inv.compose(&v.pose)).collect();
        for j in 0..rays_per_batch as u64 {
            let v = below(self.seed, Purpose::TrainView, [self.iteration, j, 0], views.len() as u64) as usize;
            let (keyframe, view) = views[v];
            let cam: &Camera = &view.camera;
            let (w, h) = (cam.width as u64, cam.height as u64);
            let p = below(self.seed, Purpose::TrainPixel, [self.iteration, j, 0], w * h) as usize;
            let (px, py) = ((p as u64 % w) as f64, (p as u64 / w) as f64);
            let (o, d, len) = pixel_ray(cam, &anchor_from[v], px, py);
            let (rgb, z) = book
                .pixel(keyframe, p)
                .map_err(|e| FieldError::InvalidInput(format!("keyframe {keyframe} pixel {p}: {e}")))?;
            let rgb = rgb.map(|c| c as f32 / 255.0);
            let depth = if z.is_finite() && z > 0.0 { (z as f64 * len) as f32 } else { 0.0 };
            rays.push(o, d, rgb, depth);
        }
        Ok(rays)
    }

    /// One iteration (sample, forward, backward, occupancy, Adam). None when the
    /// model has no usable view yet.
    pub fn step(&mut self, book: &KeyframeBook, config: &TrainConfig) -> Result<Option<LossStats>, FieldError> {
        let rays = self.sample_rays(book, config.rays_per_batch)?;
        if rays.is_empty() {
            return Ok(None);
        }
        let jitter = Some((self.seed, self.iteration));
        let stats = self.backend.train_step(&rays, &config.pass, jitter, Some(&mut self.occupancy))?;
        self.iteration += 1;
        Ok(Some(stats))
    }
}
