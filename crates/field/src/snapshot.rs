//! Compact, versioned (de)serialisation of a trained [`Field`] (the
//! payload of `trainer/snapshot` messages).
//!
//! Format version 3, all integers and floats little-endian:
//!
//! | bytes | content |
//! |---|---|
//! | 4 | magic `b"NWTF"` |
//! | 4 | format version (`u32`, [`FORMAT_VERSION`]) |
//! | 40 | [`FieldConfig`]: `levels, features, log2_table, base_resolution, top_resolution, density_width, density_layers, geo_features, color_width, color_layers` (10 × `u32`) |
//! | 32 | [`ProposalConfig`]: `present (0 or 1), levels, features, log2_table, base_resolution, top_resolution, width, layers` (8 × `u32`, all 0 when absent) |
//! | 40 | parameter counts: hash table, density MLP, colour MLP, proposal table, proposal MLP (5 × `u64`; the last two 0 without a proposal) |
//! | 4 · n | the n parameters as `f32`, in that order (tables level by level, row-major, `F` per row; MLPs as [`crate::mlp::Mlp::params`]), as four byte planes: byte 0 (least significant) of every value, then byte 1, 2 and 3 |
//! | 4 | CRC-32 (IEEE) of everything before it |
//!
//! The byte planes are for the recorder's compressor: the sign and
//! exponent bytes of trained parameters repeat, the low mantissa bytes do
//! not, and zstd finds the repetition only when like bytes are together
//! (on the default job's 22 snapshots: 87.1 MB compressed as plain floats,
//! 79.4 MB as planes). Lossless: the reader gets the trainer's bits.
//!
//! Version 2 is version 3 with the parameters as plain consecutive `f32`s;
//! version 1 (written before the proposal network existed) is version 2
//! without the proposal words and the last two counts. Both are still
//! read, version 1 as a field without a proposal network.
//!
//! The counts are redundant with the configuration; the reader checks they
//! agree (a size mismatch is an error, not a reinterpretation). The anchor
//! pose is not part of the field: the message carries it beside the bytes.
//! Decoding never panics: every malformed input is a [`FieldError::Snapshot`].

use crate::encoding::{GridConfig, GridLayout};
use crate::field::{Field, FieldConfig};
use crate::proposal::ProposalConfig;
use crate::FieldError;

/// First four bytes of a snapshot.
pub const MAGIC: [u8; 4] = *b"NWTF";
/// The version [`Field::to_bytes`] writes.
pub const FORMAT_VERSION: u32 = 3;
/// Bytes before the parameters (versions 2 and 3).
pub const HEADER_BYTES: usize = 4 + 4 + 10 * 4 + 8 * 4 + 5 * 8;
/// Bytes before the parameters in version 1.
pub const HEADER_BYTES_V1: usize = 4 + 4 + 10 * 4 + 3 * 8;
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

fn grid_words(g: &GridConfig) -> [u32; 5] {
    [g.levels as u32, g.features as u32, g.log2_table, g.base_resolution, g.top_resolution]
}

fn grid_from(w: &[u32]) -> GridConfig {
    GridConfig {
        levels: w[0] as usize,
        features: w[1] as usize,
        log2_table: w[2],
        base_resolution: w[3],
        top_resolution: w[4],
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
        let mut words = vec![FORMAT_VERSION];
        words.extend(grid_words(&c.grid));
        words.extend([
            c.density_width as u32,
            c.density_layers as u32,
            c.geo_features as u32,
            c.color_width as u32,
            c.color_layers as u32,
        ]);
        match &c.proposal {
            Some(p) => {
                words.push(1);
                words.extend(grid_words(&p.grid));
                words.extend([p.width as u32, p.layers as u32]);
            }
            None => words.extend([0; 8]),
        }
        for w in words {
            out.extend_from_slice(&w.to_le_bytes());
        }
        let (pt, pm): (&[f32], &[f32]) = match &self.proposal {
            Some(p) => (&p.table, &p.mlp.params),
            None => (&[], &[]),
        };
        for n in [self.table.len(), self.density.params.len(), self.color.params.len(), pt.len(), pm.len()] {
            out.extend_from_slice(&(n as u64).to_le_bytes());
        }
        let n = self.param_count();
        let start = out.len();
        out.resize(start + 4 * n, 0);
        let planes = &mut out[start..];
        let values = self.table.iter().chain(&self.density.params).chain(&self.color.params).chain(pt).chain(pm);
        for (i, v) in values.enumerate() {
            for (k, b) in v.to_le_bytes().into_iter().enumerate() {
                planes[k * n + i] = b;
            }
        }
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Reads what [`Field::to_bytes`] wrote (version 3), or versions 1 and 2.
    /// Errors (never panics) on a bad magic, an unknown version, a
    /// truncated or over-long buffer, an invalid configuration, parameter
    /// counts that do not match it, or a checksum mismatch.
    pub fn from_bytes(bytes: &[u8]) -> Result<Field<f32>, FieldError> {
        if bytes.len() < 8 {
            return err(format!("truncated: {} bytes, shorter than the 8-byte magic and version", bytes.len()));
        }
        if bytes[..4] != MAGIC {
            return err(format!("bad magic {:?}, expected {:?} (\"NWTF\")", &bytes[..4], MAGIC));
        }
        let version = u32_at(bytes, 1);
        let header = match version {
            1 => HEADER_BYTES_V1,
            2 | FORMAT_VERSION => HEADER_BYTES,
            _ => {
                return err(format!(
                    "unknown format version {version}, this build reads versions 1 to {FORMAT_VERSION}"
                ))
            }
        };
        if bytes.len() < header + TRAILER_BYTES {
            return err(format!(
                "truncated: {} bytes, shorter than the {}-byte header and checksum",
                bytes.len(),
                header + TRAILER_BYTES
            ));
        }
        let w: Vec<u32> = (2..header / 4).map(|i| u32_at(bytes, i)).collect();
        let (proposal, count_words) = if version == 1 {
            (None, &w[10..])
        } else {
            let p = &w[10..18];
            let proposal = match p[0] {
                0 if p[1..].iter().all(|&v| v == 0) => None,
                1 => Some(ProposalConfig { grid: grid_from(&p[1..6]), width: p[6] as usize, layers: p[7] as usize }),
                _ => return err(format!("bad proposal words in header: {p:?}")),
            };
            (proposal, &w[18..])
        };
        let config = FieldConfig {
            grid: grid_from(&w[0..5]),
            density_width: w[5] as usize,
            density_layers: w[6] as usize,
            geo_features: w[7] as usize,
            color_width: w[8] as usize,
            color_layers: w[9] as usize,
            proposal,
        };
        config.validate().map_err(|e| FieldError::Snapshot(format!("bad configuration in header: {e}")))?;
        let counts: Vec<u64> = count_words.chunks_exact(2).map(|c| c[0] as u64 | (c[1] as u64) << 32).collect();
        // Sizes the configuration implies (cheap: no allocation of parameters).
        let grid =
            GridLayout::new(&config.grid).map_err(|e| FieldError::Snapshot(format!("bad grid in header: {e}")))?;
        let mut expected =
            vec![grid.param_count(), config.density_layout().param_count(), config.color_layout().param_count()];
        if version != 1 {
            match &config.proposal {
                Some(p) => {
                    let pg = GridLayout::new(&p.grid)
                        .map_err(|e| FieldError::Snapshot(format!("bad proposal grid in header: {e}")))?;
                    expected.extend([pg.param_count(), p.layout().param_count()]);
                }
                None => expected.extend([0, 0]),
            }
        }
        if counts != expected.iter().map(|&v| v as u64).collect::<Vec<u64>>() {
            return err(format!("size mismatch: header says {counts:?} parameters (table, density, colour, proposal table, proposal MLP), its configuration implies {expected:?}"));
        }
        let n: usize = expected.iter().sum();
        let want = header + 4 * n + TRAILER_BYTES;
        if bytes.len() < want {
            return err(format!("truncated: {} bytes, the header implies {want}", bytes.len()));
        }
        if bytes.len() > want {
            return err(format!(
                "size mismatch: {} bytes, the header implies {want} ({} trailing)",
                bytes.len(),
                bytes.len() - want
            ));
        }
        let body = &bytes[..want - TRAILER_BYTES];
        let stored = u32_at(bytes, (want - TRAILER_BYTES) / 4);
        let crc = crc32fast::hash(body);
        if crc != stored {
            return err(format!(
                "checksum mismatch: stored CRC-32 {stored:#010x}, computed {crc:#010x} (corrupted data)"
            ));
        }
        let mut field =
            Field::<f32>::new(config, 0).map_err(|e| FieldError::Snapshot(format!("bad configuration: {e}")))?;
        let params = &body[header..];
        let planar = version == FORMAT_VERSION;
        let mut vals = (0..n).map(|i| {
            let b = if planar {
                [params[i], params[n + i], params[2 * n + i], params[3 * n + i]]
            } else {
                [params[4 * i], params[4 * i + 1], params[4 * i + 2], params[4 * i + 3]]
            };
            f32::from_le_bytes(b)
        });
        let Field { table, density, color, proposal, .. } = &mut field;
        let (pt, pm): (&mut [f32], &mut [f32]) = match proposal {
            Some(p) => (&mut p.table, &mut p.mlp.params),
            None => (&mut [], &mut []),
        };
        for p in table
            .iter_mut()
            .chain(density.params.iter_mut())
            .chain(color.params.iter_mut())
            .chain(pt.iter_mut())
            .chain(pm.iter_mut())
        {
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

    fn tiny_with(proposal: bool) -> Field<f32> {
        let cfg = FieldConfig {
            grid: GridConfig { levels: 4, features: 2, log2_table: 9, base_resolution: 3, top_resolution: 24 },
            density_width: 16,
            density_layers: 1,
            geo_features: 7,
            color_width: 16,
            color_layers: 2,
            proposal: proposal.then_some(ProposalConfig {
                grid: GridConfig { levels: 3, features: 2, log2_table: 8, base_resolution: 2, top_resolution: 10 },
                width: 8,
                layers: 1,
            }),
        };
        let mut f = Field::<f32>::new(cfg, 3).unwrap();
        // Non-trivial values everywhere (as after training).
        for (i, v) in f.table.iter_mut().enumerate() {
            *v = ((i * 37 % 101) as f32 - 50.0) * 0.01;
        }
        for (i, v) in f.density.params.iter_mut().chain(f.color.params.iter_mut()).enumerate() {
            *v += ((i % 13) as f32 - 6.0) * 1e-3;
        }
        if let Some(p) = &mut f.proposal {
            for (i, v) in p.table.iter_mut().chain(p.mlp.params.iter_mut()).enumerate() {
                *v += ((i * 29 % 97) as f32 - 48.0) * 0.01;
            }
        }
        f
    }

    fn tiny() -> Field<f32> {
        tiny_with(true)
    }

    /// The version-1 bytes of a field without a proposal network.
    /// Version 2: the parameters as consecutive floats.
    fn v2_bytes(f: &Field<f32>) -> Vec<u8> {
        let v3 = f.to_bytes();
        let n = f.param_count();
        let mut b = v3[..HEADER_BYTES].to_vec();
        b[4..8].copy_from_slice(&2u32.to_le_bytes());
        let planes = &v3[HEADER_BYTES..HEADER_BYTES + 4 * n];
        for i in 0..n {
            b.extend((0..4).map(|k| planes[k * n + i]));
        }
        b.extend_from_slice(&[0; TRAILER_BYTES]);
        with_crc(b)
    }

    fn v1_bytes(f: &Field<f32>) -> Vec<u8> {
        assert!(f.proposal.is_none());
        let v2 = v2_bytes(f);
        let mut b = v2[..8 + 40].to_vec();
        b[4..8].copy_from_slice(&1u32.to_le_bytes());
        b.extend_from_slice(&v2[8 + 40 + 32..8 + 40 + 32 + 24]);
        b.extend_from_slice(&v2[HEADER_BYTES..]);
        with_crc(b)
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
        for proposal in [true, false] {
            round_trip(tiny_with(proposal));
        }
    }

    /// Version 1 is read as a field without a proposal network.
    #[test]
    fn reads_version_2_and_writes_byte_planes() {
        let f = tiny_with(true);
        let b = v2_bytes(&f);
        assert_eq!(Field::from_bytes(&b).unwrap(), f);
        let v3 = f.to_bytes();
        assert_eq!(v3.len(), b.len());
        // The first parameter's low byte opens the planes, its high byte the last.
        let (n, p0) = (f.param_count(), f.table[0].to_le_bytes());
        assert_eq!((v3[HEADER_BYTES], v3[HEADER_BYTES + 3 * n]), (p0[0], p0[3]));
        let mut c = b.clone();
        c[HEADER_BYTES + 2] ^= 1;
        assert!(message(&c).contains("checksum mismatch"));
    }

    #[test]
    fn reads_version_1() {
        let f = tiny_with(false);
        let b = v1_bytes(&f);
        assert_eq!(b.len(), HEADER_BYTES_V1 + 4 * f.param_count() + TRAILER_BYTES);
        assert_eq!(Field::from_bytes(&b).unwrap(), f);
        // Its corruptions are caught too.
        for n in (0..b.len()).step_by(5) {
            assert!(message(&b[..n]).contains("truncated"));
        }
        let mut c = b.clone();
        c[HEADER_BYTES_V1 + 3] ^= 1;
        assert!(message(&c).contains("checksum mismatch"));
    }

    fn round_trip(f: Field<f32>) {
        let bytes = f.to_bytes();
        assert_eq!(bytes.len(), f.snapshot_len());
        assert_eq!(bytes.len(), HEADER_BYTES + 4 * f.param_count() + TRAILER_BYTES);
        let g = Field::from_bytes(&bytes).unwrap();
        assert_eq!(g, f);
        assert_eq!(g.to_bytes(), bytes);
        let pass = PassConfig {
            sampler: SamplerConfig {
                near: 0.2,
                far: 6.0,
                samples: 16,
                spacing: Spacing::Disparity,
                proposal_samples: 24,
                ..Default::default()
            },
            loss: LossConfig::default(),
            chunk_rays: 4,
        };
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
            f.render(&origins, &dirs, &pass.sampler, [0.0; 3], 4)
                .iter()
                .flat_map(|o| o.rgb.into_iter().chain([o.depth, o.acc]))
                .map(f32::to_bits)
                .collect()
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
        b[4..8].copy_from_slice(&4u32.to_le_bytes());
        assert!(message(&b).contains("unknown format version 4"));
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
        let c = u32_at(&b, 22) + 1; // low word of the density count
        b[88..92].copy_from_slice(&c.to_le_bytes());
        assert!(message(&with_crc(b)).contains("size mismatch"));
        // The proposal's width changed: size mismatch; its flag not 0/1.
        let mut b = good.clone();
        b[8 + 40 + 24..8 + 40 + 28].copy_from_slice(&9u32.to_le_bytes());
        assert!(message(&with_crc(b)).contains("size mismatch"));
        let mut b = good.clone();
        b[48..52].copy_from_slice(&2u32.to_le_bytes());
        assert!(message(&with_crc(b)).contains("bad proposal words"));
        // A proposal's invalid config (0 width).
        let mut b = good.clone();
        b[8 + 40 + 24..8 + 40 + 28].copy_from_slice(&0u32.to_le_bytes());
        assert!(message(&with_crc(b)).contains("bad configuration"));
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
            let grid = GridLayout::new(&cfg.field.grid).unwrap();
            let prop = cfg
                .field
                .proposal
                .as_ref()
                .map_or(0, |p| GridLayout::new(&p.grid).unwrap().param_count() + p.layout().param_count());
            let n = grid.param_count()
                + cfg.field.density_layout().param_count()
                + cfg.field.color_layout().param_count()
                + prop;
            let bytes = HEADER_BYTES + 4 * n + TRAILER_BYTES;
            eprintln!("snapshot {name}: {n} parameters, {bytes} bytes ({:.2} MiB)", bytes as f64 / (1 << 20) as f64);
            assert!(bytes > 4 * n);
        }
    }
}
