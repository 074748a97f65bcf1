//! Compact, versioned (de)serialisation of a trained [`Field`] (the
//! payload of `trainer/snapshot` messages), full or incremental.
//!
//! Format version 4, all integers and floats little-endian:
//!
//! | bytes | content |
//! |---|---|
//! | 4 | magic `b"NWTF"` |
//! | 4 | format version (`u32`, [`FORMAT_VERSION`]) |
//! | 40 | [`FieldConfig`]: `levels, features, log2_table, base_resolution, top_resolution, density_width, density_layers, geo_features, color_width, color_layers` (10 × `u32`) |
//! | 32 | [`ProposalConfig`]: `present (0 or 1), levels, features, log2_table, base_resolution, top_resolution, width, layers` (8 × `u32`, all 0 when absent) |
//! | 40 | parameter counts: hash table, density MLP, colour MLP, proposal table, proposal MLP (5 × `u64`; the last two 0 without a proposal) |
//! | 4 | kind (`u32`): bits 0-7 0 full, 1 delta; bit 8 set: the values are f16 (lossy, [`Field::snapshot_f16`]) |
//! | 8 | seed of the field's initial parameters (`u64`) |
//! | 8 | delta: the iteration of the snapshot it builds on; full: 0 (`u64`) |
//! | 4 | CRC-32 (IEEE) of the parameters it rebuilds, as consecutive `f32`s |
//! | ⌈R/8⌉ | which of the hash table's R rows are stored: bit `r % 8` of byte `r / 8` |
//! | ⌈P/8⌉ | the same for the proposal table's P rows (none without a proposal) |
//! | 4 · m | the m stored values as four byte planes (byte 0, least significant, of every value, then bytes 1, 2 and 3; f16: 2 · m, two planes): the stored table rows (`F` values each, in row order), density MLP, colour MLP, stored proposal rows, proposal MLP |
//! | 4 | CRC-32 (IEEE) of everything before it |
//!
//! A table row that is not stored keeps its base value: a full snapshot's
//! base is the field's initial parameters (regenerated from the seed, so
//! the rows training never reached cost nothing), a delta's is the model's
//! previous snapshot (only the rows the optimiser updated since travel).
//! The MLPs are small and always stored. The byte planes are for the
//! recorder's compressor: like bytes together let zstd find the repeated
//! sign and exponent bytes. Lossless: the reader gets the trainer's bits,
//! and the parameters' CRC proves it (a delta applied to the wrong base is
//! an error, never a silently different field).
//!
//! The optional f16 values (off by default) halve the bytes at a measured
//! cost in rendering quality: the consumer holds every row stored since the
//! model's last full snapshot rounded to f16 (values past ±65504 clamped),
//! the others at their initial value, and the parameters' CRC is of that.
//!
//! Version 3 (every parameter, as byte planes, no kind/seed/base/mask
//! words), version 2 (the same as consecutive `f32`s) and version 1
//! (version 2 without the proposal words and the last two counts) are
//! still read. Decoding never panics: every malformed input is a
//! [`FieldError::Snapshot`].

use crate::adam::ChangedRows;
use crate::encoding::{GridConfig, GridLayout};
use crate::field::{Field, FieldConfig};
use crate::proposal::ProposalConfig;
use crate::rows::RowSet;
use crate::FieldError;

/// Bit of the kind word: the values are f16.
const F16_VALUES: u32 = 1 << 8;

/// First four bytes of a snapshot.
pub const MAGIC: [u8; 4] = *b"NWTF";
/// The version [`Field::snapshot`] writes.
pub const FORMAT_VERSION: u32 = 4;
/// Bytes before the parameters in versions 2 and 3 (version 4's fixed
/// header, before its kind, seed, base and CRC words).
pub const HEADER_BYTES: usize = 4 + 4 + 10 * 4 + 8 * 4 + 5 * 8;
/// Bytes before the parameters in version 1.
pub const HEADER_BYTES_V1: usize = 4 + 4 + 10 * 4 + 3 * 8;
/// Version 4's words after [`HEADER_BYTES`]: kind, seed, base iteration,
/// parameter CRC.
const DELTA_WORDS_BYTES: usize = 4 + 8 + 8 + 4;
/// Bytes after the parameters (the CRC).
pub const TRAILER_BYTES: usize = 4;

/// What a snapshot is written against.
#[derive(Debug, Clone, Copy)]
pub enum SnapshotBase<'a> {
    /// Self-contained: the rows still at their initial value are left out.
    Initial,
    /// Only `changed` rows, over the model's snapshot at `iteration`.
    Since { iteration: u64, changed: &'a ChangedRows },
}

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

fn u64_at_byte(b: &[u8], at: usize) -> u64 {
    match b.get(at..at + 8) {
        Some(w) => u64::from_le_bytes([w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]]),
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

/// The five parameter blocks in snapshot order.
fn blocks(f: &Field<f32>) -> [&[f32]; 5] {
    let (pt, pm): (&[f32], &[f32]) = match &f.proposal {
        Some(p) => (&p.table, &p.mlp.params),
        None => (&[], &[]),
    };
    [&f.table, &f.density.params, &f.color.params, pt, pm]
}

fn blocks_mut(f: &mut Field<f32>) -> [&mut [f32]; 5] {
    let Field { table, density, color, proposal, .. } = f;
    let (pt, pm): (&mut [f32], &mut [f32]) = match proposal {
        Some(p) => (&mut p.table, &mut p.mlp.params),
        None => (&mut [], &mut []),
    };
    [table, &mut density.params, &mut color.params, pt, pm]
}

/// CRC-32 of a field's parameters as consecutive little-endian `f32`s.
pub fn parameters_crc(f: &Field<f32>) -> u32 {
    let mut h = crc32fast::Hasher::new();
    let mut buf = [0u8; 4096];
    for block in blocks(f) {
        for chunk in block.chunks(buf.len() / 4) {
            for (b, v) in buf.chunks_exact_mut(4).zip(chunk) {
                b.copy_from_slice(&v.to_le_bytes());
            }
            h.update(&buf[..4 * chunk.len()]);
        }
    }
    h.finalize()
}

/// Rows (of `width` values) of `now` that differ bitwise from `base`.
fn rows_differing(now: &[f32], base: &[f32], width: usize) -> RowSet {
    fn row(v: &[f32], r: usize, width: usize) -> impl Iterator<Item = u32> + '_ {
        v.get(r * width..(r + 1) * width).unwrap_or(&[]).iter().map(|x| x.to_bits())
    }
    RowSet::from_fn(now.len().min(base.len()) / width, |r| row(now, r, width).ne(row(base, r, width)))
}

fn mask_bit(mask: &[u8], row: usize) -> bool {
    mask.get(row / 8).is_some_and(|b| b >> (row % 8) & 1 == 1)
}

/// The sizes a snapshot's header declares, checked against its configuration.
struct Header {
    version: u32,
    config: FieldConfig,
    /// Values of the five blocks.
    counts: [usize; 5],
    /// Bytes before the parameters (or, in version 4, before the masks).
    len: usize,
}

fn parse_header(bytes: &[u8]) -> Result<Header, FieldError> {
    if bytes.len() < 8 {
        return err(format!("truncated: {} bytes, shorter than the 8-byte magic and version", bytes.len()));
    }
    if bytes[..4] != MAGIC {
        return err(format!("bad magic {:?}, expected {:?} (\"NWTF\")", &bytes[..4], MAGIC));
    }
    let version = u32_at(bytes, 1);
    let len = match version {
        1 => HEADER_BYTES_V1,
        2 | 3 => HEADER_BYTES,
        FORMAT_VERSION => HEADER_BYTES + DELTA_WORDS_BYTES,
        _ => return err(format!("unknown format version {version}, this build reads versions 1 to {FORMAT_VERSION}")),
    };
    if bytes.len() < len + TRAILER_BYTES {
        return err(format!(
            "truncated: {} bytes, shorter than the {}-byte header and checksum",
            bytes.len(),
            len + TRAILER_BYTES
        ));
    }
    let fixed = if version == 1 { HEADER_BYTES_V1 } else { HEADER_BYTES };
    let w: Vec<u32> = (2..fixed / 4).map(|i| u32_at(bytes, i)).collect();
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
    let grid = GridLayout::new(&config.grid).map_err(|e| FieldError::Snapshot(format!("bad grid in header: {e}")))?;
    let mut expected =
        [grid.param_count(), config.density_layout().param_count(), config.color_layout().param_count(), 0, 0];
    if let Some(p) = &config.proposal {
        let pg =
            GridLayout::new(&p.grid).map_err(|e| FieldError::Snapshot(format!("bad proposal grid in header: {e}")))?;
        expected[3] = pg.param_count();
        expected[4] = p.layout().param_count();
    }
    let declared = if version == 1 { &expected[..3] } else { &expected[..] };
    if counts != declared.iter().map(|&v| v as u64).collect::<Vec<u64>>() {
        return err(format!("size mismatch: header says {counts:?} parameters (table, density, colour, proposal table, proposal MLP), its configuration implies {declared:?}"));
    }
    Ok(Header { version, config, counts: expected, len })
}

/// Checks `bytes` is exactly `want` long and its trailing CRC holds.
fn check_length_and_crc(bytes: &[u8], want: usize) -> Result<(), FieldError> {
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
    let t = &bytes[want - TRAILER_BYTES..want];
    let stored = u32::from_le_bytes([t[0], t[1], t[2], t[3]]);
    let crc = crc32fast::hash(&bytes[..want - TRAILER_BYTES]);
    if crc != stored {
        return err(format!("checksum mismatch: stored CRC-32 {stored:#010x}, computed {crc:#010x} (corrupted data)"));
    }
    Ok(())
}

/// The iteration a delta snapshot builds on, `None` for a self-contained
/// one (full, or an older version). Reads only the header.
pub fn delta_base(bytes: &[u8]) -> Result<Option<u64>, FieldError> {
    let h = parse_header(bytes)?;
    if h.version != FORMAT_VERSION {
        return Ok(None);
    }
    match u32_at(bytes, HEADER_BYTES / 4) & !F16_VALUES {
        0 => Ok(None),
        1 => Ok(Some(u64_at_byte(bytes, HEADER_BYTES + 12))),
        k => err(format!("unknown snapshot kind {k} (0 full, 1 delta)")),
    }
}

impl Field<f32> {
    /// Serialises the field (format above): against its initial
    /// parameters of `seed` (self-contained), or as the rows `changed`
    /// since the snapshot of the model at an earlier iteration.
    pub fn snapshot(&self, seed: u64, base: SnapshotBase<'_>) -> Vec<u8> {
        self.write_snapshot(seed, base, None)
    }

    /// [`Field::snapshot`] with the values rounded to f16: lossy, about half
    /// the bytes. `rounded` is the writer's record of the table rows the
    /// consumer holds rounded (start from [`ChangedRows::none`] and pass the
    /// same one for every snapshot of the model); it is kept up to date here.
    pub fn snapshot_f16(&self, seed: u64, base: SnapshotBase<'_>, rounded: &mut ChangedRows) -> Vec<u8> {
        self.write_snapshot(seed, base, Some(rounded))
    }

    fn write_snapshot(&self, seed: u64, base: SnapshotBase<'_>, mut rounded: Option<&mut ChangedRows>) -> Vec<u8> {
        let features = self.grid.config.features;
        let p_features = self.proposal.as_ref().map_or(1, |p| p.grid.config.features);
        let rows = self.table.len() / features;
        let p_rows = self.proposal.as_ref().map_or(0, |p| p.table.len() / p_features);
        let delta = match base {
            SnapshotBase::Since { iteration, changed }
                if changed.table.len() == rows && changed.proposal.len() == p_rows =>
            {
                Some((iteration, changed))
            }
            _ => None,
        };
        let (kind, base_iteration, table_rows, proposal_rows) = match delta {
            Some((iteration, changed)) => (1u32, iteration, changed.table.clone(), changed.proposal.clone()),
            None => match Field::<f32>::new(self.config.clone(), seed) {
                Ok(init) => {
                    let p = match (&self.proposal, &init.proposal) {
                        (Some(a), Some(b)) => rows_differing(&a.table, &b.table, p_features),
                        _ => RowSet::new(0),
                    };
                    (0, 0, rows_differing(&self.table, &init.table, features), p)
                }
                // Unreachable for a field that exists (its configuration is
                // valid); storing every row keeps the snapshot correct anyway.
                Err(_) => (0, 0, RowSet::all(rows), RowSet::all(p_rows)),
            },
        };
        // f16: which rows the consumer will hold rounded after this snapshot.
        if let Some(r) = rounded.as_deref_mut() {
            if kind == 0 || r.table.len() != rows || r.proposal.len() != p_rows {
                *r = ChangedRows { table: table_rows.clone(), proposal: proposal_rows.clone() };
            } else {
                r.table.union_with(&table_rows);
                r.proposal.union_with(&proposal_rows);
            }
        }
        let params_crc = match rounded.as_deref() {
            None => parameters_crc(self),
            Some(r) => parameters_crc(&self.rounded_as(r)),
        };
        let mut out = Vec::new();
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
        let [table, density, color, pt, pm] = blocks(self);
        for block in [table, density, color, pt, pm] {
            out.extend_from_slice(&(block.len() as u64).to_le_bytes());
        }
        let kind_word = kind | if rounded.is_some() { F16_VALUES } else { 0 };
        out.extend_from_slice(&kind_word.to_le_bytes());
        out.extend_from_slice(&seed.to_le_bytes());
        out.extend_from_slice(&base_iteration.to_le_bytes());
        out.extend_from_slice(&params_crc.to_le_bytes());
        table_rows.push_mask(&mut out);
        proposal_rows.push_mask(&mut out);
        let stored_rows = |values: &'_ [f32], width: usize, rows: &RowSet| -> Vec<f32> {
            let kept = values.chunks_exact(width).enumerate().filter(|&(r, _)| rows.contains(r));
            kept.flat_map(|(_, row)| row.iter().copied()).collect()
        };
        let t = stored_rows(table, features, &table_rows);
        let p = stored_rows(pt, p_features, &proposal_rows);
        let values = [&t[..], density, color, &p[..], pm];
        let m: usize = values.iter().map(|v| v.len()).sum();
        let start = out.len();
        let width = if rounded.is_some() { 2 } else { 4 };
        out.resize(start + width * m, 0);
        let planes = &mut out[start..];
        for (i, &v) in values.iter().flat_map(|v| v.iter()).enumerate() {
            // The low `width` bytes: an f32's four, or an f16's two.
            let bytes = if width == 2 { u32::from(f16_bits(v)) } else { v.to_bits() }.to_le_bytes();
            for (k, &b) in bytes[..width].iter().enumerate() {
                planes[k * m + i] = b;
            }
        }
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Reads a self-contained snapshot (version 4 full, or versions 1 to 3).
    pub fn from_bytes(bytes: &[u8]) -> Result<Field<f32>, FieldError> {
        Field::from_snapshot(bytes, None)
    }

    /// Reads what [`Field::snapshot`] wrote, or versions 1 to 3; a delta
    /// needs `base`, the field its model's previous snapshot rebuilt (see
    /// [`delta_base`]). Errors (never panics) on a bad magic, an unknown
    /// version, a truncated or over-long buffer, an invalid configuration,
    /// parameter counts that do not match it, a checksum mismatch, a delta
    /// without its base, or parameters whose CRC differs from the writer's.
    pub fn from_snapshot(bytes: &[u8], base: Option<&Field<f32>>) -> Result<Field<f32>, FieldError> {
        let h = parse_header(bytes)?;
        if h.version != FORMAT_VERSION {
            return read_complete(bytes, h);
        }
        let kind_word = u32_at(bytes, HEADER_BYTES / 4);
        let (kind, f16) = (kind_word & !F16_VALUES, kind_word & F16_VALUES != 0);
        let width = if f16 { 2 } else { 4 };
        let seed = u64_at_byte(bytes, HEADER_BYTES + 4);
        let base_iteration = u64_at_byte(bytes, HEADER_BYTES + 12);
        let params_crc = u32_at(bytes, (HEADER_BYTES + 20) / 4);
        let features = h.config.grid.features;
        let p_features = h.config.proposal.as_ref().map_or(1, |p| p.grid.features);
        let (rows, p_rows) = (h.counts[0] / features, h.counts[3] / p_features);
        let (mask_len, p_mask_len) = (rows.div_ceil(8), p_rows.div_ceil(8));
        let masks_end = h.len + mask_len + p_mask_len;
        if bytes.len() < masks_end + TRAILER_BYTES {
            return err(format!(
                "truncated: {} bytes, shorter than the header and row masks ({masks_end})",
                bytes.len()
            ));
        }
        let mask = &bytes[h.len..h.len + mask_len];
        let p_mask = &bytes[h.len + mask_len..masks_end];
        let ones = |m: &[u8]| m.iter().map(|b| b.count_ones() as usize).sum::<usize>();
        let (stored, p_stored) = (ones(mask), ones(p_mask));
        if stored > rows || p_stored > p_rows {
            return err("row mask marks rows past the table's end".into());
        }
        let m = stored * features + h.counts[1] + h.counts[2] + p_stored * p_features + h.counts[4];
        check_length_and_crc(bytes, masks_end + width * m + TRAILER_BYTES)?;
        let mut field = match (kind, base) {
            (0, _) => Field::<f32>::new(h.config, seed)
                .map_err(|e| FieldError::Snapshot(format!("bad configuration: {e}")))?,
            (1, Some(b)) if b.config == h.config => b.clone(),
            (1, Some(_)) => {
                return err(format!("a delta over iteration {base_iteration} of a field with another configuration"))
            }
            (1, None) => {
                return err(format!("a delta over iteration {base_iteration}, read without that snapshot's field"))
            }
            (k, _) => return err(format!("unknown snapshot kind {k} (0 full, 1 delta)")),
        };
        let planes = &bytes[masks_end..masks_end + width * m];
        let mut vals = (0..m).map(|i| {
            if f16 {
                f32_of_f16(u16::from_le_bytes([planes[i], planes[m + i]]))
            } else {
                f32::from_le_bytes([planes[i], planes[m + i], planes[2 * m + i], planes[3 * m + i]])
            }
        });
        let [table, density, color, pt, pm] = blocks_mut(&mut field);
        fill_rows(table, features, mask, &mut vals);
        // The MLPs are stored whole.
        density.iter_mut().chain(color.iter_mut()).zip(vals.by_ref()).for_each(|(p, v)| *p = v);
        fill_rows(pt, p_features, p_mask, &mut vals);
        pm.iter_mut().zip(vals.by_ref()).for_each(|(p, v)| *p = v);
        let crc = parameters_crc(&field);
        if crc != params_crc {
            let what = if kind == 1 {
                format!("the base field is not the snapshot of iteration {base_iteration} this delta was made against")
            } else {
                "the initial parameters of its seed differ from the writer's".into()
            };
            return err(format!(
                "rebuilt parameters have CRC-32 {crc:#010x}, the writer's had {params_crc:#010x}: {what}"
            ));
        }
        Ok(field)
    }
}

impl Field<f32> {
    /// This field as an f16 consumer holds it: the rows `rounded` marks and
    /// the MLPs rounded to f16, the other rows as they are.
    fn rounded_as(&self, rounded: &ChangedRows) -> Field<f32> {
        let mut g = self.clone();
        let features = g.grid.config.features;
        let p_features = g.proposal.as_ref().map_or(1, |p| p.grid.config.features);
        let round = |v: &mut f32| *v = f32_of_f16(f16_bits(*v));
        let [table, density, color, pt, pm] = blocks_mut(&mut g);
        for (_, row) in table.chunks_exact_mut(features).enumerate().filter(|&(r, _)| rounded.table.contains(r)) {
            row.iter_mut().for_each(round);
        }
        for (_, row) in pt.chunks_exact_mut(p_features).enumerate().filter(|&(r, _)| rounded.proposal.contains(r)) {
            row.iter_mut().for_each(round);
        }
        density.iter_mut().chain(color.iter_mut()).chain(pm.iter_mut()).for_each(round);
        g
    }
}

/// IEEE binary16 bits of `x`, rounded to nearest even; beyond the largest
/// finite f16 (65504) clamped to it, NaN kept a NaN.
pub fn f16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let sign = ((b >> 16) & 0x8000) as u16;
    let exp = ((b >> 23) & 0xff) as i32;
    let man = b & 0x007f_ffff;
    if exp == 0xff {
        return if man != 0 { sign | 0x7e00 } else { sign | 0x7bff };
    }
    let e = exp - 127 + 15;
    let round = |value: u32, rem: u32, halfway: u32| -> u32 {
        if rem > halfway || (rem == halfway && value & 1 == 1) {
            value + 1
        } else {
            value
        }
    };
    let h = if e >= 0x1f {
        0x7bff
    } else if e <= 0 {
        if e < -10 {
            0
        } else {
            // Subnormal: the value in units of 2^-24.
            let m = man | 0x0080_0000;
            let shift = (14 - e) as u32;
            round(m >> shift, m & ((1 << shift) - 1), 1 << (shift - 1))
        }
    } else {
        round(((e as u32) << 10) | (man >> 13), man & 0x1fff, 0x1000)
    };
    sign | h.min(0x7bff) as u16
}

/// The f32 of IEEE binary16 bits (exact).
pub fn f32_of_f16(h: u16) -> f32 {
    let sign = u32::from(h & 0x8000) << 16;
    let exp = u32::from((h >> 10) & 0x1f);
    let man = u32::from(h & 0x3ff);
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, _) => {
            // Subnormal: normalise.
            let shift = man.leading_zeros() - 21; // brings the top set bit to bit 10
            sign | ((127 - 15 + 1 - shift) << 23) | (((man << shift) & 0x3ff) << 13)
        }
        (0x1f, _) => sign | 0x7f80_0000 | (man << 13),
        _ => sign | ((exp + 127 - 15) << 23) | (man << 13),
    };
    f32::from_bits(bits)
}

/// Overwrites the rows of `values` (`width` values each) that `mask` marks.
fn fill_rows(values: &mut [f32], width: usize, mask: &[u8], vals: &mut impl Iterator<Item = f32>) {
    for (r, row) in values.chunks_exact_mut(width).enumerate() {
        if mask_bit(mask, r) {
            row.iter_mut().zip(vals.by_ref()).for_each(|(p, v)| *p = v);
        }
    }
}

/// Versions 1 to 3: every parameter, planar (3) or consecutive (1, 2).
fn read_complete(bytes: &[u8], h: Header) -> Result<Field<f32>, FieldError> {
    let n: usize = if h.version == 1 { h.counts[..3].iter().sum() } else { h.counts.iter().sum() };
    check_length_and_crc(bytes, h.len + 4 * n + TRAILER_BYTES)?;
    let mut field =
        Field::<f32>::new(h.config, 0).map_err(|e| FieldError::Snapshot(format!("bad configuration: {e}")))?;
    let params = &bytes[h.len..h.len + 4 * n];
    let planar = h.version == 3;
    let mut vals = (0..n).map(|i| {
        let b = if planar {
            [params[i], params[n + i], params[2 * n + i], params[3 * n + i]]
        } else {
            [params[4 * i], params[4 * i + 1], params[4 * i + 2], params[4 * i + 3]]
        };
        f32::from_le_bytes(b)
    });
    for p in blocks_mut(&mut field).into_iter().flat_map(|b| b.iter_mut()) {
        match vals.next() {
            Some(v) => *p = v,
            None => return err("truncated parameters".into()),
        }
    }
    Ok(field)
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

    /// `tiny_with`'s fields start from seed 3.
    const SEED: u64 = 3;

    fn full(f: &Field<f32>) -> Vec<u8> {
        f.snapshot(SEED, SnapshotBase::Initial)
    }

    /// Version 3: every parameter as byte planes (the writer before deltas).
    fn v3_bytes(f: &Field<f32>) -> Vec<u8> {
        let v4 = full(f);
        let mut b = v4[..HEADER_BYTES].to_vec();
        b[4..8].copy_from_slice(&3u32.to_le_bytes());
        let values: Vec<f32> = blocks(f).into_iter().flatten().copied().collect();
        let n = values.len();
        for k in 0..4 {
            b.extend(values.iter().map(|v| v.to_le_bytes()[k]));
        }
        assert_eq!(b.len(), HEADER_BYTES + 4 * n);
        b.extend_from_slice(&[0; TRAILER_BYTES]);
        with_crc(b)
    }

    /// The version-1 bytes of a field without a proposal network.
    /// Version 2: the parameters as consecutive floats.
    fn v2_bytes(f: &Field<f32>) -> Vec<u8> {
        let v3 = v3_bytes(f);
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

    #[test]
    fn reads_versions_2_and_3() {
        let f = tiny_with(true);
        for b in [v2_bytes(&f), v3_bytes(&f)] {
            assert_eq!(Field::from_bytes(&b).unwrap(), f);
            assert_eq!(delta_base(&b).unwrap(), None);
            let mut c = b.clone();
            c[HEADER_BYTES + 2] ^= 1;
            assert!(message(&c).contains("checksum mismatch"));
        }
    }

    /// A full snapshot stores the rows that left their initial value, as
    /// byte planes: a fresh field stores no table row at all.
    #[test]
    fn full_snapshots_leave_out_initial_rows() {
        let fresh = Field::<f32>::new(tiny().config, SEED).unwrap();
        let mlps =
            fresh.density.params.len() + fresh.color.params.len() + fresh.proposal.as_ref().unwrap().mlp.params.len();
        let rows = fresh.grid.total_rows;
        let p_rows = fresh.proposal.as_ref().unwrap().grid.total_rows;
        let masks = rows.div_ceil(8) + p_rows.div_ceil(8);
        let b = full(&fresh);
        assert_eq!(b.len(), HEADER_BYTES + DELTA_WORDS_BYTES + masks + 4 * mlps + TRAILER_BYTES);
        assert_eq!(Field::from_bytes(&b).unwrap(), fresh);
        // One row moved: it alone is stored, planar (its first value's low byte opens the planes).
        let mut f = fresh.clone();
        f.table[2 * 7] = 0.25;
        let b = full(&f);
        let m = 2 + mlps;
        let start = HEADER_BYTES + DELTA_WORDS_BYTES + masks;
        assert_eq!(b.len(), start + 4 * m + TRAILER_BYTES);
        assert_eq!(b[HEADER_BYTES + DELTA_WORDS_BYTES], 0x80, "row 7 alone: bit 7 of the first mask byte");
        let v = 0.25f32.to_le_bytes();
        assert_eq!((b[start], b[start + 3 * m]), (v[0], v[3]));
        assert_eq!(Field::from_bytes(&b).unwrap(), f);
        // Read with another seed's initial values, the parameters' CRC fails.
        let mut c = b.clone();
        c[HEADER_BYTES + 4] ^= 1;
        let c = with_crc(c);
        assert!(message(&c).contains("initial parameters"), "{}", message(&c));
    }

    /// The f16 rounding equals numpy's `astype(np.float16)` (values printed by
    /// numpy 2 and pasted here) and every finite f16 converts both ways.
    #[test]
    fn f16_conversion_matches_numpy() {
        let numpy: [(u32, u16); 16] = [
            (0x3f800000, 0x3c00),
            (0x38d1b717, 0x068e),
            (0xc0490fd0, 0xc248),
            (0x477fe000, 0x7bff),
            (0x477fef00, 0x7bff),
            (0x387fda40, 0x03ff),
            (0x337ffae5, 0x0001),
            (0x32fffae5, 0x0000),
            (0x33006b66, 0x0001),
            (0x3f802000, 0x3c01),
            (0x3f801000, 0x3c00),
            (0x3f801800, 0x3c01),
            (0x80000000, 0x8000),
            (0x3eaaaaab, 0x3555),
            (0x33d6bf95, 0x0002),
            (0x36eae18b, 0x0075),
        ];
        for (x, h) in numpy {
            assert_eq!(f16_bits(f32::from_bits(x)), h, "{}", f32::from_bits(x));
        }
        for h in 0..=u16::MAX {
            if h & 0x7c00 != 0x7c00 {
                assert_eq!(f16_bits(f32_of_f16(h)), h, "{h:#06x}");
            }
        }
        assert_eq!(f16_bits(1e9), 0x7bff, "clamped");
        assert_eq!(f16_bits(f32::NEG_INFINITY), 0xfbff);
    }

    /// f16 snapshots: the consumer holds the stored rows rounded, the rest
    /// at their initial value or last rounded value, and the CRC agrees.
    #[test]
    fn f16_snapshots_rebuild_the_rounded_field() {
        let init = Field::<f32>::new(tiny().config, SEED).unwrap();
        let mut now = init.clone();
        for row in [1usize, 30] {
            now.table[2 * row] = 0.123_456_79;
        }
        now.density.params[0] = 1.0 / 3.0;
        let mut rounded = ChangedRows::none(&now);
        let b = now.snapshot_f16(SEED, SnapshotBase::Initial, &mut rounded);
        assert!(b.len() < full(&now).len());
        let got = Field::from_bytes(&b).unwrap();
        assert_eq!(got.table[2], f32_of_f16(f16_bits(0.123_456_79)));
        assert_eq!(got.table[0], init.table[0], "an untouched row keeps its exact initial value");
        assert_eq!(got.density.params[0], f32_of_f16(f16_bits(1.0 / 3.0)));
        assert_eq!((rounded.table.contains(1), rounded.table.contains(30), rounded.count()), (true, true, 2));
        // A delta changing row 30 only: row 1 stays as held (rounded).
        let mut later = now.clone();
        later.table[2 * 30 + 1] = -2.5e-3;
        let mut changed = ChangedRows::none(&later);
        changed.table.insert(30);
        let d = later.snapshot_f16(SEED, SnapshotBase::Since { iteration: 4, changed: &changed }, &mut rounded);
        let again = Field::from_snapshot(&d, Some(&got)).unwrap();
        assert_eq!(again.table[2], got.table[2]);
        assert_eq!(again.table[61], f32_of_f16(f16_bits(-2.5e-3)));
        assert_eq!(again, later.rounded_as(&rounded));
    }

    /// A delta carries the changed rows; read over its base it rebuilds
    /// the field bit for bit, over anything else it is an error.
    #[test]
    fn deltas_rebuild_exactly_over_their_base() {
        let base = tiny();
        let mut now = base.clone();
        let mut changed = ChangedRows::none(&now);
        for row in [0usize, 5, 6, 40, now.grid.total_rows - 1] {
            now.table[2 * row + 1] += 0.5;
            changed.table.insert(row);
        }
        now.proposal.as_mut().unwrap().table[2 * 3] -= 0.125;
        changed.proposal.insert(3);
        now.density.params[1] += 1e-3;
        now.color.params[0] -= 1e-3;
        let d = now.snapshot(SEED, SnapshotBase::Since { iteration: 17, changed: &changed });
        assert!(d.len() < full(&now).len() / 4, "{} vs {}", d.len(), full(&now).len());
        assert_eq!(delta_base(&d).unwrap(), Some(17));
        assert_eq!(Field::from_snapshot(&d, Some(&base)).unwrap(), now);
        assert!(message(&d).contains("read without that snapshot's field"));
        // Over another field: the rebuilt CRC differs.
        let mut other = base.clone();
        other.table[2 * 9] += 1.0;
        let e = Field::from_snapshot(&d, Some(&other)).unwrap_err().to_string();
        assert!(e.contains("is not the snapshot of iteration 17"), "{e}");
        // A changed row the delta does not mark is caught the same way.
        changed.proposal.clear();
        let d = now.snapshot(SEED, SnapshotBase::Since { iteration: 17, changed: &changed });
        assert!(Field::from_snapshot(&d, Some(&base)).is_err());
        // Rows of another size: written full.
        let wrong = ChangedRows { table: RowSet::all(3), proposal: RowSet::new(0) };
        let d = now.snapshot(SEED, SnapshotBase::Since { iteration: 17, changed: &wrong });
        assert_eq!(delta_base(&d).unwrap(), None);
        assert_eq!(Field::from_bytes(&d).unwrap(), now);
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
        let bytes = full(&f);
        let g = Field::from_bytes(&bytes).unwrap();
        assert_eq!(g, f);
        assert_eq!(full(&g), bytes);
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
        let good = full(&f);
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
        b[4..8].copy_from_slice(&5u32.to_le_bytes());
        assert!(message(&b).contains("unknown format version 5"));
        // Unknown kind.
        let mut b = good.clone();
        b[HEADER_BYTES..HEADER_BYTES + 4].copy_from_slice(&2u32.to_le_bytes());
        assert!(message(&with_crc(b)).contains("unknown snapshot kind 2"));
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
        let n = b.len();
        b[n - 10] ^= 0x40;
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
            let bytes = HEADER_BYTES + DELTA_WORDS_BYTES + 4 * n + TRAILER_BYTES;
            eprintln!("snapshot {name}: {n} parameters, {bytes} bytes ({:.2} MiB)", bytes as f64 / (1 << 20) as f64);
            assert!(bytes > 4 * n);
        }
    }
}
