//! Compact, versioned (de)serialisation of a trained [`Field`] (the
//! payload of `trainer/snapshot` messages).
//!
//! Format version 1, all integers and floats little-endian:
//!
//! | bytes | content |
//! |---|---|
//! | 4 | magic `b"NWTF"` |
//! | 4 | format version (`u32`, [`FORMAT_VERSION`]) |
//! | 40 | [`FieldConfig`]: `levels, features, log2_table, base_resolution, top_resolution, density_width, density_layers, geo_features, color_width, color_layers` (10 × `u32`) |
//! | 24 | parameter counts: hash table, density MLP, colour MLP (3 × `u64`) |
//! | 4 · n | the parameters as `f32`: table (level by level, row-major, `F` per row), density MLP, colour MLP (each as [`crate::mlp::Mlp::params`]) |
//! | 4 | CRC-32 (IEEE) of everything before it |
//!
//! The counts are redundant with the configuration; the reader checks they
//! agree (a size mismatch is an error, not a reinterpretation). The anchor
//! pose is not part of the field: the message carries it beside the bytes.
//! Decoding never panics: every malformed input is a [`FieldError::Snapshot`].

use crate::encoding::GridConfig;
use crate::field::{Field, FieldConfig};
use crate::FieldError;

/// First four bytes of a snapshot.
pub const MAGIC: [u8; 4] = *b"NWTF";
/// The version [`Field::to_bytes`] writes and the only one read.
pub const FORMAT_VERSION: u32 = 1;
/// Bytes before the parameters.
pub const HEADER_BYTES: usize = 4 + 4 + 10 * 4 + 3 * 8;
/// Bytes after the parameters (the CRC).
pub const TRAILER_BYTES: usize = 4;

fn err<V>(m: String) -> Result<V, FieldError> {
    Err(FieldError::Snapshot(m))
}

fn u32_at(b: &[u8], i: usize) -> u32 {
    // Callers check the length first; a short slice reads as 0 rather than panicking.
    match b.get(4 * i..4 * i + 4) {
        Some(w) => u32::from_le_bytes([w[0], w[1], w[2], w[3]]),
        None => 0,
    }
}

impl Field<f32> {
    /// Size in bytes of [`Field::to_bytes`]'s output.
    pub fn snapshot_len(&self) -> usize {
        HEADER_BYTES + 4 * self.param_count() + TRAILER_BYTES
    }

    /// Serialises the configuration and parameters (format above).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.snapshot_len());
        out.extend_from_slice(&MAGIC);
        let c = &self.config;
        let g = &c.grid;
        let words: [u32; 11] = [
            FORMAT_VERSION,
            g.levels as u32,
            g.features as u32,
            g.log2_table,
            g.base_resolution,
            g.top_resolution,
            c.density_width as u32,
            c.density_layers as u32,
            c.geo_features as u32,
            c.color_width as u32,
            c.color_layers as u32,
        ];
        for w in words {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for n in [self.table.len(), self.density.params.len(), self.color.params.len()] {
            out.extend_from_slice(&(n as u64).to_le_bytes());
        }
        for v in self.table.iter().chain(&self.density.params).chain(&self.color.params) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Reads what [`Field::to_bytes`] wrote. Errors (never panics) on a bad
    /// magic, an unknown version, a truncated or over-long buffer, an
    /// invalid configuration, parameter counts that do not match it, or a
    /// checksum mismatch.
    pub fn from_bytes(bytes: &[u8]) -> Result<Field<f32>, FieldError> {
        if bytes.len() < 8 {
            return err(format!("truncated: {} bytes, shorter than the 8-byte magic and version", bytes.len()));
        }
        if bytes[..4] != MAGIC {
            return err(format!("bad magic {:?}, expected {:?} (\"NWTF\")", &bytes[..4], MAGIC));
        }
        let version = u32_at(bytes, 1);
        if version != FORMAT_VERSION {
            return err(format!("unknown format version {version}, this build reads version {FORMAT_VERSION}"));
        }
        if bytes.len() < HEADER_BYTES + TRAILER_BYTES {
            return err(format!("truncated: {} bytes, shorter than the {}-byte header and checksum", bytes.len(), HEADER_BYTES + TRAILER_BYTES));
        }
        let w = |i: usize| u32_at(bytes, 2 + i);
        let config = FieldConfig {
            grid: GridConfig { levels: w(0) as usize, features: w(1) as usize, log2_table: w(2), base_resolution: w(3), top_resolution: w(4) },
            density_width: w(5) as usize,
            density_layers: w(6) as usize,
            geo_features: w(7) as usize,
            color_width: w(8) as usize,
            color_layers: w(9) as usize,
        };
        config.validate().map_err(|e| FieldError::Snapshot(format!("bad configuration in header: {e}")))?;
        let count = |i: usize| u32_at(bytes, 12 + 2 * i) as u64 | (u32_at(bytes, 13 + 2 * i) as u64) << 32;
        let counts = [count(0), count(1), count(2)];
        // Sizes the configuration implies (cheap: no allocation of parameters).
        let grid = crate::encoding::GridLayout::new(&config.grid).map_err(|e| FieldError::Snapshot(format!("bad grid in header: {e}")))?;
        let expected = [grid.param_count(), config.density_layout().param_count(), config.color_layout().param_count()];
        if counts != expected.map(|v| v as u64) {
            return err(format!(
                "size mismatch: header says {counts:?} table/density/colour parameters, its configuration implies {expected:?}"
            ));
        }
        let n: usize = expected.iter().sum();
        let want = HEADER_BYTES + 4 * n + TRAILER_BYTES;
        if bytes.len() < want {
            return err(format!("truncated: {} bytes, the header implies {want}", bytes.len()));
        }
        if bytes.len() > want {
            return err(format!("size mismatch: {} bytes, the header implies {want} ({} trailing)", bytes.len(), bytes.len() - want));
        }
        let body = &bytes[..want - TRAILER_BYTES];
        let stored = u32_at(bytes, (want - TRAILER_BYTES) / 4);
        let crc = crc32fast::hash(body);
        if crc != stored {
            return err(format!("checksum mismatch: stored CRC-32 {stored:#010x}, computed {crc:#010x} (corrupted data)"));
        }
        let mut field = Field::<f32>::new(config, 0).map_err(|e| FieldError::Snapshot(format!("bad configuration: {e}")))?;
        let mut vals = body[HEADER_BYTES..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
        for p in field.table.iter_mut().chain(field.density.params.iter_mut()).chain(field.color.params.iter_mut()) {
            match vals.next() {
                Some(v) => *p = v,
                None => return err("truncated parameters".into()),
            }
        }
        Ok(field)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::field::PassConfig;
    use crate::loss::LossConfig;
    use crate::sampler::{SamplerConfig, Spacing};
    use crate::train::TrainConfig;

    fn tiny() -> Field<f32> {
        let cfg = FieldConfig {
            grid: GridConfig { levels: 4, features: 2, log2_table: 9, base_resolution: 3, top_resolution: 24 },
            density_width: 16,
            density_layers: 1,
            geo_features: 7,
            color_width: 16,
            color_layers: 2,
        };
        let mut f = Field::<f32>::new(cfg, 3).unwrap();
        // Non-trivial values everywhere (as after training).
        for (i, v) in f.table.iter_mut().enumerate() {
            *v = ((i * 37 % 101) as f32 - 50.0) * 0.01;
        }
        for (i, v) in f.density.params.iter_mut().chain(f.color.params.iter_mut()).enumerate() {
            *v += ((i % 13) as f32 - 6.0) * 1e-3;
        }
        f
    }

    fn with_crc(mut b: Vec<u8>) -> Vec<u8> {
        let n = b.len() - TRAILER_BYTES;
        let crc = crc32fast::hash(&b[..n]);
        b[n..].copy_from_slice(&crc.to_le_bytes());
        b
    }

    fn message(b: &[u8]) -> String {
        match Field::from_bytes(b) {
            Ok(_) => panic!("decoded corrupted data"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn round_trip_renders_bit_identically() {
        let f = tiny();
        let bytes = f.to_bytes();
        assert_eq!(bytes.len(), f.snapshot_len());
        assert_eq!(bytes.len(), HEADER_BYTES + 4 * f.param_count() + TRAILER_BYTES);
        let g = Field::from_bytes(&bytes).unwrap();
        assert_eq!(g, f);
        assert_eq!(g.to_bytes(), bytes);
        let pass = PassConfig { sampler: SamplerConfig { near: 0.2, far: 6.0, samples: 16, spacing: Spacing::Disparity }, loss: LossConfig::default(), chunk_rays: 4 };
        let origins: Vec<[f32; 3]> = (0..9).map(|i| [0.1 * i as f32, -0.05, 0.02]).collect();
        let dirs: Vec<[f32; 3]> = (0..9)
            .map(|i| {
                let a = 0.3 * i as f32;
                [a.sin() * 0.6, 0.1, 0.8]
            })
            .map(|d: [f32; 3]| {
                let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                [d[0] / l, d[1] / l, d[2] / l]
            })
            .collect();
        let bits = |f: &Field<f32>| -> Vec<u32> {
            f.render(&origins, &dirs, &pass.sampler, [0.0; 3], 4).iter().flat_map(|o| o.rgb.into_iter().chain([o.depth, o.acc])).map(f32::to_bits).collect()
        };
        assert_eq!(bits(&f), bits(&g));
    }

    #[test]
    fn every_corruption_is_an_error() {
        let f = tiny();
        let good = f.to_bytes();
        // Every truncation.
        for n in 0..good.len() {
            let m = message(&good[..n]);
            assert!(m.contains("truncated"), "{n}: {m}");
        }
        // Trailing bytes.
        let mut long = good.clone();
        long.push(0);
        assert!(message(&long).contains("size mismatch"));
        // Bad magic.
        let mut b = good.clone();
        b[0] = b'X';
        assert!(message(&b).contains("bad magic"));
        // Unknown version.
        let mut b = good.clone();
        b[4..8].copy_from_slice(&2u32.to_le_bytes());
        assert!(message(&b).contains("unknown format version 2"));
        // Every single-bit flip after the version is caught (config, counts, parameters, CRC).
        for i in (8..good.len()).step_by(7) {
            for bit in [0, 5] {
                let mut b = good.clone();
                b[i] ^= 1 << bit;
                assert!(Field::from_bytes(&b).is_err(), "flip at byte {i} bit {bit} accepted");
            }
        }
        // A parameter changed: checksum.
        let mut b = good.clone();
        b[HEADER_BYTES + 10] ^= 0x40;
        assert!(message(&b).contains("checksum mismatch"));
        // A config size changed with a valid CRC: size mismatch.
        let mut b = good.clone();
        b[8 + 5 * 4..8 + 6 * 4].copy_from_slice(&17u32.to_le_bytes()); // density_width 16 -> 17
        assert!(message(&with_crc(b)).contains("size mismatch"));
        // Counts disagree with the config.
        let mut b = good.clone();
        let c = u32_at(&b, 14) + 1; // low word of the density count
        b[56..60].copy_from_slice(&c.to_le_bytes());
        assert!(message(&with_crc(b)).contains("size mismatch"));
        // An invalid config (0 features).
        let mut b = good.clone();
        b[12..16].copy_from_slice(&0u32.to_le_bytes());
        assert!(message(&with_crc(b)).contains("bad configuration"));
        // Huge sizes are rejected without allocating.
        let mut b = good.clone();
        b[16..20].copy_from_slice(&26u32.to_le_bytes());
        assert!(Field::from_bytes(&with_crc(b)).is_err());
    }

    /// Snapshot sizes of the two profiles (computed, no parameters allocated).
    #[test]
    fn profile_sizes() {
        for (name, cfg) in [("cpu", TrainConfig::cpu()), ("paper", TrainConfig::paper())] {
            let grid = crate::encoding::GridLayout::new(&cfg.field.grid).unwrap();
            let n = grid.param_count() + cfg.field.density_layout().param_count() + cfg.field.color_layout().param_count();
            let bytes = HEADER_BYTES + 4 * n + TRAILER_BYTES;
            eprintln!("snapshot {name}: {n} parameters, {bytes} bytes ({:.2} MiB)", bytes as f64 / (1 << 20) as f64);
            assert!(bytes > 4 * n);
        }
    }
}
