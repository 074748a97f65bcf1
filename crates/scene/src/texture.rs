//! Texture images, their mip pyramids and filtered sampling.
//!
//! The seven photographs in `textures/` (see `textures/LICENSE.md`) are
//! embedded into the library with `include_bytes!` (about 430 KB of PNG/JPEG,
//! longest side 256 px). [`Textures::from_dir`] loads the same file names
//! from a folder instead, e.g. full-resolution copies.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::SceneError;

/// The photographs a material can use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TextureId {
    Brick,
    Gravel,
    Grass,
    Chelsea,
    Coffee,
    Astronaut,
    Rocket,
}

impl TextureId {
    pub const ALL: [TextureId; 7] = [
        TextureId::Brick,
        TextureId::Gravel,
        TextureId::Grass,
        TextureId::Chelsea,
        TextureId::Coffee,
        TextureId::Astronaut,
        TextureId::Rocket,
    ];

    pub fn file_name(self) -> &'static str {
        match self {
            TextureId::Brick => "brick.png",
            TextureId::Gravel => "gravel.png",
            TextureId::Grass => "grass.png",
            TextureId::Chelsea => "chelsea.png",
            TextureId::Coffee => "coffee.png",
            TextureId::Astronaut => "astronaut.png",
            TextureId::Rocket => "rocket.jpg",
        }
    }

    fn embedded_bytes(self) -> &'static [u8] {
        match self {
            TextureId::Brick => include_bytes!("../textures/brick.png"),
            TextureId::Gravel => include_bytes!("../textures/gravel.png"),
            TextureId::Grass => include_bytes!("../textures/grass.png"),
            TextureId::Chelsea => include_bytes!("../textures/chelsea.png"),
            TextureId::Coffee => include_bytes!("../textures/coffee.png"),
            TextureId::Astronaut => include_bytes!("../textures/astronaut.png"),
            TextureId::Rocket => include_bytes!("../textures/rocket.jpg"),
        }
    }

    fn slot(self) -> usize {
        self as usize
    }
}

/// Default folder of the texture files (the crate's `textures/`).
pub const DEFAULT_TEXTURE_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/textures");

#[derive(Debug, Clone)]
struct Level {
    width: usize,
    height: usize,
    texels: Vec<[f32; 3]>,
}

impl Level {
    #[inline]
    fn fetch(&self, x: i64, y: i64) -> [f32; 3] {
        let xi = x.rem_euclid(self.width as i64) as usize;
        let yi = y.rem_euclid(self.height as i64) as usize;
        self.texels[yi * self.width + xi]
    }

    /// Bilinear sample with wrap-around at texture coordinates in tiles.
    #[inline]
    fn bilinear(&self, u: f64, v: f64) -> [f32; 3] {
        let (w, h) = (self.width, self.height);
        // Wrap into one tile first so the texel indices stay small.
        let x = (u - u.floor()) * w as f64 - 0.5;
        let y = (v - v.floor()) * h as f64 - 0.5;
        let (x0f, y0f) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0f) as f32, (y - y0f) as f32);
        // x0f is in [-1, w - 1]: wrap without a division.
        let x0 = if x0f < 0.0 { w - 1 } else { (x0f as usize).min(w - 1) };
        let y0 = if y0f < 0.0 { h - 1 } else { (y0f as usize).min(h - 1) };
        let x1 = if x0 + 1 == w { 0 } else { x0 + 1 };
        let y1 = if y0 + 1 == h { 0 } else { y0 + 1 };
        let (r0, r1) = (y0 * w, y1 * w);
        let a = self.texels[r0 + x0];
        let b = self.texels[r0 + x1];
        let c = self.texels[r1 + x0];
        let d = self.texels[r1 + x1];
        let mut out = [0.0f32; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bot = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bot - top) * fy;
        }
        out
    }

    /// Next mip level: 2x2 box filter (wrapping at odd sizes).
    fn halve(&self) -> Level {
        let width = self.width.div_ceil(2).max(1);
        let height = self.height.div_ceil(2).max(1);
        let mut texels = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                let (sx, sy) = (2 * x as i64, 2 * y as i64);
                let mut acc = [0.0f32; 3];
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let t = self.fetch(sx + dx, sy + dy);
                    for k in 0..3 {
                        acc[k] += 0.25 * t[k];
                    }
                }
                texels.push(acc);
            }
        }
        Level { width, height, texels }
    }
}

/// One texture: RGB in [0, 1] and its mip pyramid.
#[derive(Clone)]
pub struct Texture {
    levels: Vec<Level>,
}

impl std::fmt::Debug for Texture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (w, h) = self.size();
        write!(f, "Texture({w}x{h}, {} levels)", self.levels.len())
    }
}

impl Texture {
    /// From a decoded image (grey images become RGB).
    pub fn from_image(img: &image::DynamicImage) -> Result<Texture, SceneError> {
        let rgb = img.to_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        if w == 0 || h == 0 {
            return Err(SceneError::InvalidTexture("empty image".into()));
        }
        let texels = rgb.pixels().map(|p| [p[0] as f32 / 255.0, p[1] as f32 / 255.0, p[2] as f32 / 255.0]).collect();
        let mut levels = vec![Level { width: w, height: h, texels }];
        while let Some(last) = levels.last() {
            if last.width == 1 && last.height == 1 {
                break;
            }
            let next = last.halve();
            levels.push(next);
        }
        Ok(Texture { levels })
    }

    /// Width and height in texels of the finest level.
    pub fn size(&self) -> (usize, usize) {
        self.levels.first().map_or((0, 0), |l| (l.width, l.height))
    }

    /// Height / width of the image.
    pub fn aspect(&self) -> f64 {
        let (w, h) = self.size();
        h as f64 / w.max(1) as f64
    }

    /// Trilinear sample at (u, v) in tiles with wrap-around; `lod` is the
    /// mip level (0 = finest, fractional values blend two levels).
    pub fn sample(&self, u: f64, v: f64, lod: f64) -> [f32; 3] {
        let max = (self.levels.len() - 1) as f64;
        let lod = lod.clamp(0.0, max);
        let l0 = lod.floor() as usize;
        let f = (lod - l0 as f64) as f32;
        let a = self.levels[l0].bilinear(u, v);
        if f <= 0.0 || l0 + 1 >= self.levels.len() {
            return a;
        }
        let b = self.levels[l0 + 1].bilinear(u, v);
        [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f]
    }
}

/// The full set of textures a scene can reference.
#[derive(Debug, Clone)]
pub struct Textures {
    textures: Vec<Texture>,
}

impl Textures {
    /// The downscaled copies embedded in the library.
    pub fn embedded() -> Result<Textures, SceneError> {
        let mut textures = Vec::with_capacity(TextureId::ALL.len());
        for id in TextureId::ALL {
            let img = image::load_from_memory(id.embedded_bytes())
                .map_err(|source| SceneError::TextureDecode { name: id.file_name().into(), source })?;
            textures.push(Texture::from_image(&img)?);
        }
        Ok(Textures { textures })
    }

    /// Loads `brick.png`, ..., `rocket.jpg` (see [`TextureId::file_name`])
    /// from `dir`, e.g. [`DEFAULT_TEXTURE_DIR`].
    pub fn from_dir(dir: &Path) -> Result<Textures, SceneError> {
        let mut textures = Vec::with_capacity(TextureId::ALL.len());
        for id in TextureId::ALL {
            let path = dir.join(id.file_name());
            let bytes = std::fs::read(&path).map_err(|source| SceneError::Io { path: path.clone(), source })?;
            let img = image::load_from_memory(&bytes)
                .map_err(|source| SceneError::TextureDecode { name: path.display().to_string(), source })?;
            textures.push(Texture::from_image(&img)?);
        }
        Ok(Textures { textures })
    }

    pub fn get(&self, id: TextureId) -> &Texture {
        &self.textures[id.slot()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_and_dir_agree_and_sampling_wraps() {
        let a = Textures::embedded().unwrap();
        let b = Textures::from_dir(Path::new(DEFAULT_TEXTURE_DIR)).unwrap();
        for id in TextureId::ALL {
            let (ta, tb) = (a.get(id), b.get(id));
            assert_eq!(ta.size(), tb.size());
            assert!(ta.size().0 <= 256 && ta.size().1 <= 256);
            assert_eq!(ta.sample(0.3, 0.7, 1.5), tb.sample(0.3, 0.7, 1.5));
            // Wrap-around: one tile further is the same colour.
            let p = ta.sample(0.3, 0.7, 0.0);
            let q = ta.sample(1.3, -0.3, 0.0);
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() < 1e-5);
            }
        }
        // The coarsest level is the image mean, roughly grey-ish in [0, 1].
        let m = a.get(TextureId::Brick).sample(0.0, 0.0, 100.0);
        assert!(m[0] > 0.05 && m[0] < 0.95);
    }
}
