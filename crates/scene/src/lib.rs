//! Procedural RGB-D scenes for NEWTON. This crate owns the scene model
//! (textured axis-aligned boxes and planes with lights), the procedural
//! `room` and `building` layouts, a ray tracer that renders RGB8 colour and
//! *exact* z-depth through a [`newton_geom::Camera`] at a
//! [`newton_geom::Pose`] (world_from_camera, OpenCV axes), a configurable
//! RGB-D sensor model (depth noise `k z^2`, dropouts at grazing angles,
//! occlusion edges and long range, colour noise, exposure drift) and smooth
//! hand-held loop trajectories. Everything is deterministic from a seed via
//! `newton-rng`'s counter-based draws keyed by (seed, purpose, index), independent of
//! thread count and call order. It must not know about messages, the bus,
//! MCAP or files other than its textures: tools turn [`GeneratedFrame`]s
//! into recordings.
//!
//! World frame: metres, z up, floor at z = 0. Frame `i` is taken at
//! `t = i / rate_hz` seconds (`stamp_ns` is that time in nanoseconds,
//! rounded). Trajectories are periodic, so with the default frame count
//! (`frames: None`, one full loop plus one frame) the last frame's pose
//! equals the first.
//!
//! ```
//! use newton_scene::{Generator, SceneConfig, SceneKind};
//! let cfg = SceneConfig { scene: SceneKind::Room, width: 32, height: 24, frames: Some(2), ..Default::default() };
//! let gen = Generator::new(cfg)?;
//! let f = gen.render(1)?;
//! assert_eq!(f.depth.len(), 32 * 24);
//! assert_eq!(f.rgb.len(), 3 * 32 * 24);
//! # Ok::<(), newton_scene::SceneError>(())
//! ```

pub mod builders;
mod render;
mod scene;
mod sensor;
mod texture;
mod trajectory;
mod truth;

use std::path::PathBuf;

use newton_geom::{Camera, Pose};
use serde::{Deserialize, Serialize};

pub use render::{RawView, RenderOptions, NO_SURFACE};
pub use scene::{Hit, Light, Material, Plane, Scene, SceneBox};
pub use sensor::NoiseConfig;
pub use texture::{TextureId, Textures, DEFAULT_TEXTURE_DIR};
pub use trajectory::{camera_rotation, Trajectory};
pub use truth::observed_surface;

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("invalid scene config: {0}")]
    InvalidConfig(String),
    #[error("invalid scene: {0}")]
    InvalidScene(String),
    #[error("invalid texture: {0}")]
    InvalidTexture(String),
    #[error("cannot decode texture {name}: {source}")]
    TextureDecode { name: String, source: image::ImageError },
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("frame {index} out of range (sequence has {count} frames)")]
    FrameOutOfRange { index: usize, count: usize },
}

/// Which procedural scene (and its trajectory) to generate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    /// A 6 m x 5 m x 2.7 m room; 20 s loop around its centre.
    #[default]
    Room,
    /// A 24 m x 16 m corridor loop with rooms; 70 s walk around it.
    Building,
}

/// What to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    pub scene: SceneKind,
    /// Seeds the layout, the trajectory wobble and all sensor noise.
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view (degrees); square pixels, principal point at
    /// the image centre.
    pub hfov_deg: f64,
    /// Number of frames; None = one loop, `round(duration * rate_hz) + 1`
    /// frames, the last at the start pose. More frames than that go round
    /// again.
    pub frames: Option<usize>,
    pub rate_hz: f64,
    /// 2x2 supersampled colour.
    pub supersample: bool,
    /// Render threads; 0 = all cores. Results do not depend on it.
    pub threads: usize,
    pub noise: NoiseConfig,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            scene: SceneKind::Room,
            seed: 0,
            width: 160,
            height: 120,
            hfov_deg: 65.0,
            frames: None,
            rate_hz: 20.0,
            supersample: true,
            threads: 0,
            noise: NoiseConfig::default(),
        }
    }
}

impl SceneConfig {
    fn validate(&self) -> Result<(), SceneError> {
        let bad = |m: String| Err(SceneError::InvalidConfig(m));
        if self.width == 0 || self.height == 0 || self.width > 8192 || self.height > 8192 {
            return bad(format!("width and height must be in 1..=8192, got {}x{}", self.width, self.height));
        }
        if !(self.hfov_deg.is_finite() && self.hfov_deg > 1.0 && self.hfov_deg < 170.0) {
            return bad(format!("hfov_deg must be in (1, 170), got {}", self.hfov_deg));
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return bad(format!("rate_hz must be > 0, got {}", self.rate_hz));
        }
        if self.frames == Some(0) {
            return bad("frames must be >= 1".into());
        }
        self.noise.validate().map_err(SceneError::InvalidConfig)
    }

    /// The pinhole camera: fx = fy = (width / 2) / tan(hfov / 2), principal
    /// point at ((width - 1) / 2, (height - 1) / 2) (pixel centres at whole
    /// coordinates).
    pub fn camera(&self) -> Camera {
        let f = (self.width as f64 / 2.0) / (self.hfov_deg.to_radians() / 2.0).tan();
        Camera {
            width: self.width,
            height: self.height,
            fx: f,
            fy: f,
            cx: (self.width as f64 - 1.0) / 2.0,
            cy: (self.height as f64 - 1.0) / 2.0,
        }
    }
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GeneratedFrame {
    pub index: usize,
    pub stamp_ns: u64,
    /// world_from_camera ground truth.
    pub pose: Pose,
    pub width: u32,
    pub height: u32,
    /// RGB8, row-major, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    /// z-depth in metres, row-major; 0 = no measurement.
    pub depth: Vec<f32>,
}

/// Renders a sequence: a scene, a trajectory, a camera and a sensor model.
#[derive(Debug, Clone)]
pub struct Generator {
    cfg: SceneConfig,
    scene: Scene,
    trajectory: Trajectory,
    camera: Camera,
    frames: usize,
}

impl Generator {
    /// The procedural scene and trajectory named by `cfg.scene`, textured
    /// with the embedded textures.
    pub fn new(cfg: SceneConfig) -> Result<Generator, SceneError> {
        Generator::with_textures(cfg, Textures::embedded()?)
    }

    /// As [`Generator::new`] with the given textures (e.g.
    /// [`Textures::from_dir`]).
    pub fn with_textures(cfg: SceneConfig, textures: Textures) -> Result<Generator, SceneError> {
        cfg.validate()?;
        let (scene, trajectory) = match cfg.scene {
            SceneKind::Room => (builders::room(cfg.seed, textures)?, Trajectory::room_loop(cfg.seed)),
            SceneKind::Building => (builders::building(cfg.seed, textures)?, Trajectory::corridor_loop(cfg.seed)),
        };
        Generator::from_parts(cfg, scene, trajectory)
    }

    /// Any scene and trajectory; `cfg.scene` is ignored.
    pub fn from_parts(cfg: SceneConfig, scene: Scene, trajectory: Trajectory) -> Result<Generator, SceneError> {
        cfg.validate()?;
        let frames = cfg.frames.unwrap_or_else(|| (trajectory.duration() * cfg.rate_hz).round() as usize + 1);
        let camera = cfg.camera();
        log::debug!(
            "scene generator: {:?} seed {} {}x{} {} frames at {} Hz, {} boxes",
            cfg.scene,
            cfg.seed,
            cfg.width,
            cfg.height,
            frames,
            cfg.rate_hz,
            scene.boxes().len()
        );
        Ok(Generator { cfg, scene, trajectory, camera, frames })
    }

    pub fn config(&self) -> &SceneConfig {
        &self.cfg
    }

    pub fn frame_count(&self) -> usize {
        self.frames
    }

    pub fn camera(&self) -> Camera {
        self.camera
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    /// Time of frame `index` (s).
    pub fn time_of(&self, index: usize) -> f64 {
        index as f64 / self.cfg.rate_hz
    }

    /// Stamp of frame `index` (ns).
    pub fn stamp_ns(&self, index: usize) -> u64 {
        (index as f64 * 1e9 / self.cfg.rate_hz).round() as u64
    }

    fn check(&self, index: usize) -> Result<(), SceneError> {
        if index >= self.frames {
            return Err(SceneError::FrameOutOfRange { index, count: self.frames });
        }
        Ok(())
    }

    /// Ground-truth world_from_camera pose of frame `index`.
    pub fn pose(&self, index: usize) -> Result<Pose, SceneError> {
        self.check(index)?;
        Ok(self.trajectory.pose_at(self.time_of(index)))
    }

    /// All ground-truth poses.
    pub fn poses(&self) -> Vec<Pose> {
        (0..self.frames).map(|i| self.trajectory.pose_at(self.time_of(i))).collect()
    }

    fn render_options(&self) -> RenderOptions {
        RenderOptions { supersample: self.cfg.supersample, threads: self.cfg.threads, ..RenderOptions::default() }
    }

    /// Frame `index` without the sensor model.
    pub fn render_raw(&self, index: usize) -> Result<RawView, SceneError> {
        let pose = self.pose(index)?;
        Ok(self.scene.trace(&self.camera, &pose, &self.render_options()))
    }

    /// Frame `index` through the sensor model.
    pub fn render(&self, index: usize) -> Result<GeneratedFrame, SceneError> {
        let pose = self.pose(index)?;
        let raw = self.scene.trace(&self.camera, &pose, &self.render_options());
        let (rgb, depth) = self.cfg.noise.apply(self.cfg.seed, index as u64, self.time_of(index), &raw);
        Ok(GeneratedFrame {
            index,
            stamp_ns: self.stamp_ns(index),
            pose,
            width: self.camera.width,
            height: self.camera.height,
            rgb,
            depth,
        })
    }
}
