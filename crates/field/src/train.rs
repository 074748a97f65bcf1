//! Training one field on posed RGB-D views, and rendering it from any pose.
//!
//! The field lives in its anchor's camera frame: a view with pose
//! `world_from_camera` is seen through `anchor_from_camera =
//! world_from_anchor⁻¹ · world_from_camera`, so moving the anchor (a loop
//! closure) moves the field rigidly and nothing is retrained.
//!
//! Each iteration draws `rays_per_batch` rays: ray `j` of iteration `i`
//! takes view `below(seed, TrainView, [i, j, 0])` and pixel `below(seed, TrainPixel, [i, j, 0])`
//! (counter RNG), through the pixel centre. Each iteration also folds the
//! batch's sample weights into the occupancy grid ([`crate::occupancy`]),
//! which [`Trainer::render_view`] uses to skip empty space.

use std::ops::Range;

use glam::DVec3;
use newton_geom::{Camera, Pose};
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, AdamConfig};
use crate::backend::{Backend, CpuBackend};
use crate::encoding::GridConfig;
use crate::field::{Field, FieldConfig, LossStats, PassConfig, Phase, PhaseTimes, Rays, Rendered};
use crate::loss::LossConfig;
use crate::occupancy::{OccupancyConfig, OccupancyGrid, OccupancyTracker};
use crate::proposal::ProposalConfig;
use crate::sampler::SamplerConfig;
use crate::FieldError;
use newton_rng::{below, Purpose};

/// Everything a training run is configured by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub field: FieldConfig,
    pub pass: PassConfig,
    pub adam: AdamConfig,
    pub rays_per_batch: usize,
    pub seed: u64,
    /// How training marks the occupancy grid.
    #[serde(default)]
    pub occupancy: OccupancyConfig,
}

impl TrainConfig {
    /// nerfstudio instant-NGP sizes: 16 levels, 2 features, 2^19 table,
    /// resolution 16 to 2048, widths 64, 4096 rays; the proposal network of
    /// [`ProposalConfig::default`] with 64 proposal and 48 field samples
    /// per ray.
    pub fn paper() -> TrainConfig {
        TrainConfig {
            field: FieldConfig {
                grid: GridConfig { levels: 16, features: 2, log2_table: 19, base_resolution: 16, top_resolution: 2048 },
                density_width: 64,
                density_layers: 1,
                geo_features: 15,
                color_width: 64,
                color_layers: 2,
                proposal: Some(ProposalConfig::default()),
            },
            pass: PassConfig { sampler: SamplerConfig::default(), loss: LossConfig::default(), chunk_rays: 16 },
            adam: AdamConfig::default(),
            rays_per_batch: 4096,
            seed: 0,
            occupancy: OccupancyConfig::default(),
        }
    }

    /// Sized for two CPU cores (DESIGN.md: 16 levels, 2^15 table, width
    /// 32, the paper's proposal network). The best held-out PSNR of the
    /// `profile_curve` example (the room, 60 s on 2 cores): 30.3 dB, ahead
    /// of tables of 2^13 (29.9) and 2^17 (29.3), widths 16 (28.9) and 64
    /// (29.6), and the same profile without the proposal network (27.8).
    pub fn cpu() -> TrainConfig {
        let mut c = TrainConfig::paper();
        c.field.grid =
            GridConfig { levels: 16, features: 2, log2_table: 15, base_resolution: 16, top_resolution: 1024 };
        c.field.density_width = 32;
        c.field.color_width = 32;
        c.rays_per_batch = 4096;
        c
    }

    /// A small profile for tests: 8 levels, 2^14 table, widths 32, no
    /// proposal network.
    pub fn small() -> TrainConfig {
        let mut c = TrainConfig::cpu();
        c.field.grid = GridConfig { levels: 8, features: 2, log2_table: 14, base_resolution: 8, top_resolution: 256 };
        c.field.proposal = None;
        c.rays_per_batch = 512;
        c
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        self.field.validate()?;
        self.pass.sampler.validate()?;
        if self.rays_per_batch == 0 || self.pass.chunk_rays == 0 {
            return Err(FieldError::InvalidConfig("rays_per_batch and chunk_rays must be > 0".into()));
        }
        Ok(())
    }
}

/// A posed RGB-D training view.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainView {
    pub camera: Camera,
    pub world_from_camera: Pose,
    /// Row-major, 3 values a pixel in [0, 1].
    pub rgb: Vec<f32>,
    /// Row-major z-depth (m); 0 or not finite where unmeasured. May be
    /// empty (no depth).
    pub depth: Vec<f32>,
}

impl TrainView {
    /// From 8-bit RGB.
    pub fn from_rgb8(
        camera: Camera,
        world_from_camera: Pose,
        rgb: &[u8],
        depth: &[f32],
    ) -> Result<TrainView, FieldError> {
        let n = camera.width as usize * camera.height as usize;
        if rgb.len() != 3 * n || !(depth.is_empty() || depth.len() == n) {
            return Err(FieldError::InvalidInput(format!(
                "view {}x{}: got {} rgb bytes and {} depth values",
                camera.width,
                camera.height,
                rgb.len(),
                depth.len()
            )));
        }
        Ok(TrainView {
            camera,
            world_from_camera,
            rgb: rgb.iter().map(|&v| v as f32 / 255.0).collect(),
            depth: depth.to_vec(),
        })
    }
}

/// The anchor-frame ray through pixel centre `(px, py)` of a camera at
/// `anchor_from_camera`: origin, unit direction, and the factor from
/// z-depth to distance along the ray.
pub fn pixel_ray(camera: &Camera, anchor_from_camera: &Pose, px: f64, py: f64) -> ([f32; 3], [f32; 3], f64) {
    let d = camera.ray(px, py);
    let len = d.length();
    let dir: DVec3 = anchor_from_camera.rotation * (d / len);
    let o = anchor_from_camera.translation;
    ([o.x as f32, o.y as f32, o.z as f32], [dir.x as f32, dir.y as f32, dir.z as f32], len)
}

/// A rendered image.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedView {
    pub width: u32,
    pub height: u32,
    /// 3 values a pixel.
    pub rgb: Vec<f32>,
    /// z-depth (m).
    pub depth: Vec<f32>,
    /// Accumulated opacity.
    pub acc: Vec<f32>,
    /// Samples the networks ran on (fewer than `samples_total` where the
    /// occupancy grid skipped some).
    pub samples_evaluated: usize,
    pub samples_total: usize,
}

/// Trains one field anchored at `world_from_anchor` on a set of views, on
/// backend `B` (the CPU reference unless built with
/// [`Trainer::with_backend`]).
#[derive(Debug, Clone)]
pub struct Trainer<B: Backend = CpuBackend> {
    pub config: TrainConfig,
    pub world_from_anchor: Pose,
    views: Vec<TrainView>,
    anchor_from_views: Vec<Pose>,
    backend: B,
    occupancy: OccupancyTracker,
    iteration: u64,
}

impl Trainer<CpuBackend> {
    pub fn new(config: TrainConfig, world_from_anchor: Pose, views: Vec<TrainView>) -> Result<Trainer, FieldError> {
        Trainer::with_backend(config, world_from_anchor, views, CpuBackend::new())
    }
}

impl Trainer<CpuBackend> {
    /// [`Trainer::step`] with the wall time of each [`Phase`] added to
    /// `times` (a profile; the same bits as `step`).
    pub fn step_timed(&mut self, times: &mut PhaseTimes) -> Result<LossStats, FieldError> {
        let t = std::time::Instant::now();
        let rays = self.sample_rays(self.iteration);
        times.add(Phase::Rays, t.elapsed().as_secs_f64());
        let jitter = Some((self.config.seed, self.iteration));
        let stats =
            self.backend.train_step_timed(&rays, &self.config.pass, jitter, Some(&mut self.occupancy), times)?;
        self.iteration += 1;
        Ok(stats)
    }
}

impl<B: Backend> Trainer<B> {
    pub fn with_backend(
        config: TrainConfig,
        world_from_anchor: Pose,
        views: Vec<TrainView>,
        mut backend: B,
    ) -> Result<Trainer<B>, FieldError> {
        config.validate()?;
        if views.is_empty() {
            return Err(FieldError::InvalidInput("no training views".into()));
        }
        let field = Field::new(config.field.clone(), config.seed)?;
        let adam = Adam::new(config.adam.clone(), &field);
        backend.load(field, Some(adam))?;
        let anchor_inv = world_from_anchor.inverse();
        let anchor_from_views = views.iter().map(|v| anchor_inv.compose(&v.world_from_camera)).collect();
        let occupancy = OccupancyTracker::new(config.occupancy.clone());
        Ok(Trainer { config, world_from_anchor, views, anchor_from_views, backend, occupancy, iteration: 0 })
    }

    pub fn backend(&self) -> &B {
        &self.backend
    }

    pub fn backend_mut(&mut self) -> &mut B {
        &mut self.backend
    }

    /// The field's parameters as they stand.
    pub fn field(&self) -> Result<&Field<f32>, FieldError> {
        self.backend.field()
    }

    /// Iterations done.
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    pub fn views(&self) -> &[TrainView] {
        &self.views
    }

    /// The occupancy grid training has marked so far (every cell occupied
    /// before the first iteration).
    pub fn occupancy(&self) -> &OccupancyGrid {
        self.occupancy.grid()
    }

    /// The rays of iteration `iteration`.
    pub fn sample_rays(&self, iteration: u64) -> Rays<f32> {
        let seed = self.config.seed;
        let b = self.config.rays_per_batch;
        let mut rays = Rays::default();
        for j in 0..b as u64 {
            let v = below(seed, Purpose::TrainView, [iteration, j, 0], self.views.len() as u64) as usize;
            let view = &self.views[v];
            let (w, h) = (view.camera.width as u64, view.camera.height as u64);
            let p = below(seed, Purpose::TrainPixel, [iteration, j, 0], w * h) as usize;
            let (px, py) = ((p as u64 % w) as f64, (p as u64 / w) as f64);
            let (o, d, len) = pixel_ray(&view.camera, &self.anchor_from_views[v], px, py);
            let rgb = [view.rgb[3 * p], view.rgb[3 * p + 1], view.rgb[3 * p + 2]];
            let z = view.depth.get(p).copied().unwrap_or(0.0);
            let depth = if z.is_finite() && z > 0.0 { (z as f64 * len) as f32 } else { 0.0 };
            rays.push(o, d, rgb, depth);
        }
        rays
    }

    /// One iteration (sample, forward, backward, occupancy update, Adam) in
    /// the current rayon pool; the result does not depend on its size.
    pub fn step(&mut self) -> Result<LossStats, FieldError> {
        let rays = self.sample_rays(self.iteration);
        let jitter = Some((self.config.seed, self.iteration));
        let stats = self.backend.train_step(&rays, &self.config.pass, jitter, Some(&mut self.occupancy))?;
        self.iteration += 1;
        Ok(stats)
    }

    /// Renders the field from a camera at `world_from_camera`, skipping the
    /// cells its occupancy grid marks empty.
    pub fn render_view(&mut self, camera: &Camera, world_from_camera: &Pose) -> Result<RenderedView, FieldError> {
        render_view_with(
            &mut self.backend,
            Some(self.occupancy.grid()),
            &self.world_from_anchor,
            &self.config.pass,
            camera,
            world_from_camera,
        )
    }
}

/// Renders `field` (anchored at `world_from_anchor`) from a camera at
/// `world_from_camera` ([`Field::render`]'s samples) on the CPU, skipping
/// samples in cells `occupancy` marks empty (`None`: none skipped).
pub fn render_view(
    field: &Field<f32>,
    occupancy: Option<&OccupancyGrid>,
    world_from_anchor: &Pose,
    pass: &PassConfig,
    camera: &Camera,
    world_from_camera: &Pose,
) -> RenderedView {
    let rays = ViewRays::new(world_from_anchor, camera, world_from_camera, 0..camera.height);
    let bg = pass.loss.background.map(|v| v as f32);
    let r = field.render_occupied(&rays.origins, &rays.dirs, &pass.sampler, bg, pass.chunk_rays, occupancy);
    rays.assemble(camera.width, camera.height, &r)
}

/// [`render_view`] of the field `backend` holds.
pub fn render_view_with<B: Backend + ?Sized>(
    backend: &mut B,
    occupancy: Option<&OccupancyGrid>,
    world_from_anchor: &Pose,
    pass: &PassConfig,
    camera: &Camera,
    world_from_camera: &Pose,
) -> Result<RenderedView, FieldError> {
    render_rows_with(backend, occupancy, world_from_anchor, pass, camera, world_from_camera, 0..camera.height)
}

/// Rows `rows` of [`render_view_with`]'s image, as an image `rows.len()`
/// rows high. Each ray renders alone, so the tiles of a view put together
/// are the whole view bit for bit, in a fraction of its working memory.
pub fn render_rows_with<B: Backend + ?Sized>(
    backend: &mut B,
    occupancy: Option<&OccupancyGrid>,
    world_from_anchor: &Pose,
    pass: &PassConfig,
    camera: &Camera,
    world_from_camera: &Pose,
    rows: Range<u32>,
) -> Result<RenderedView, FieldError> {
    let rays = ViewRays::new(world_from_anchor, camera, world_from_camera, rows.clone());
    let bg = pass.loss.background.map(|v| v as f32);
    let r = backend.render(&rays.origins, &rays.dirs, pass, bg, occupancy)?;
    Ok(rays.assemble(camera.width, rows.len() as u32, &r))
}

/// The rays of every pixel of rows of a view, in the anchor's frame, with
/// each ray's length per unit of z-depth.
struct ViewRays {
    origins: Vec<[f32; 3]>,
    dirs: Vec<[f32; 3]>,
    lens: Vec<f64>,
}

impl ViewRays {
    fn new(world_from_anchor: &Pose, camera: &Camera, world_from_camera: &Pose, rows: Range<u32>) -> ViewRays {
        let anchor_from_camera = world_from_anchor.inverse().compose(world_from_camera);
        let n = (camera.width as usize) * rows.len();
        let mut rays =
            ViewRays { origins: Vec::with_capacity(n), dirs: Vec::with_capacity(n), lens: Vec::with_capacity(n) };
        for py in rows {
            for px in 0..camera.width {
                let (o, d, len) = pixel_ray(camera, &anchor_from_camera, px as f64, py as f64);
                rays.origins.push(o);
                rays.dirs.push(d);
                rays.lens.push(len);
            }
        }
        rays
    }

    /// The image of the rendered rays (depth along the ray turned into z).
    fn assemble(&self, width: u32, height: u32, r: &Rendered<f32>) -> RenderedView {
        let out = &r.rays;
        RenderedView {
            width,
            height,
            rgb: out.iter().flat_map(|o| o.rgb).collect(),
            depth: out.iter().zip(&self.lens).map(|(o, &l)| (o.depth as f64 / l) as f32).collect(),
            acc: out.iter().map(|o| o.acc).collect(),
            samples_evaluated: r.samples_evaluated,
            samples_total: r.samples_total,
        }
    }
}

/// PSNR (dB) between two images with values in [0, 1].
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()).max(1);
    let mse: f64 = a.iter().zip(b).map(|(&x, &y)| ((x.clamp(0.0, 1.0) - y) as f64).powi(2)).sum::<f64>() / n as f64;
    -10.0 * mse.max(1e-20).log10()
}
