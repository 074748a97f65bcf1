//! Multiresolution hash encoding (instant-NGP) over the spherical
//! coordinates `(θ, φ, u)`.
//!
//! Level `l` has `res_l = floor(base · g^l)` cells per axis, with the growth
//! factor `g = exp((ln top - ln base) / (L - 1))` (nerfstudio's
//! `HashEncoding`). A coordinate `c` in `[0, 1]` lies in cell
//! `i = min(floor(c · res), res - 1)` at fraction `c · res - i`, between
//! grid corners `i` and `i + 1`. θ is periodic: its corner index is taken
//! modulo `res`, so corner `res` is corner 0 and the grid has no seam.
//!
//! A level whose `(res + 1)^3` corners fit in `2^T` entries is *dense*:
//! corner `(x, y, z)` (θ, φ, u) is row `x + y (res+1) + z (res+1)^2`,
//! collision-free, and the level stores exactly `(res + 1)^3` rows. Finer
//! levels are *hashed* into `2^T` rows:
//! `(x · 1) ⊕ (y · 2654435761) ⊕ (z · 805459861) mod 2^T` (u32 wrapping
//! products, θ wrapped first). Features are trilinearly interpolated from
//! the 8 corners; the encoding of a point is the `L · F` features,
//! level-major.
//!
//! The table is one `Vec` of rows (`F` values each); level `l` owns rows
//! `offset_l .. offset_l + rows_l`.

use serde::{Deserialize, Serialize};

use crate::real::{as_f32, as_f32_mut, has_avx2_fma, Real};
use crate::FieldError;

/// The hash grid's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConfig {
    /// L, the number of levels.
    pub levels: usize,
    /// F, features per level.
    pub features: usize,
    /// T: each hashed level has 2^T rows.
    pub log2_table: u32,
    /// Cells per axis of the coarsest level.
    pub base_resolution: u32,
    /// Cells per axis of the finest level.
    pub top_resolution: u32,
}

impl GridConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        let bad = |m: String| Err(FieldError::InvalidConfig(format!("grid: {m}")));
        if self.levels == 0 || self.levels > 64 {
            return bad(format!("levels must be in 1..=64, got {}", self.levels));
        }
        if self.features == 0 || self.features > 16 {
            return bad(format!("features must be in 1..=16, got {}", self.features));
        }
        if !(4..=26).contains(&self.log2_table) {
            return bad(format!("log2_table must be in 4..=26, got {}", self.log2_table));
        }
        if self.base_resolution < 1 || self.top_resolution < self.base_resolution || self.top_resolution > 1 << 20 {
            return bad(format!(
                "need 1 <= base_resolution <= top_resolution <= 2^20, got {} and {}",
                self.base_resolution, self.top_resolution
            ));
        }
        Ok(())
    }
}

/// One level's place in the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Level {
    /// Cells per axis.
    pub resolution: u32,
    /// Stored densely (no hashing, no collisions).
    pub dense: bool,
    /// First row of this level in the table.
    pub offset: usize,
    /// Rows of this level.
    pub rows: usize,
}

/// Where the 8 corners of a point's cell are, and their trilinear weights.
/// Corner `k` takes the upper neighbour in θ if bit 0 of `k` is set, in φ
/// for bit 1, in u for bit 2.
#[derive(Debug, Clone, Copy)]
pub struct Corners<T> {
    /// Rows, relative to the level's offset.
    pub rows: [u32; 8],
    pub weights: [T; 8],
}

pub(crate) const PRIME_Y: u32 = 2_654_435_761;
pub(crate) const PRIME_Z: u32 = 805_459_861;

/// The table layout of a [`GridConfig`].
#[derive(Debug, Clone, PartialEq)]
pub struct GridLayout {
    pub config: GridConfig,
    pub levels: Vec<Level>,
    /// Rows in all levels.
    pub total_rows: usize,
}

impl GridLayout {
    pub fn new(config: &GridConfig) -> Result<GridLayout, FieldError> {
        config.validate()?;
        let table = 1usize << config.log2_table;
        let base = config.base_resolution as f64;
        let top = config.top_resolution as f64;
        let growth = if config.levels > 1 { ((top.ln() - base.ln()) / (config.levels - 1) as f64).exp() } else { 1.0 };
        let mut levels = Vec::with_capacity(config.levels);
        let mut offset = 0;
        for l in 0..config.levels {
            // The small epsilon keeps e.g. 16 · 2^(1/1) from flooring to 31.
            let res = ((base * growth.powi(l as i32)) * (1.0 + 1e-12)).floor().max(1.0) as u32;
            let side = res as usize + 1;
            let dense_rows = side * side * side;
            let dense = dense_rows <= table;
            let rows = if dense { dense_rows } else { table };
            levels.push(Level { resolution: res, dense, offset, rows });
            offset += rows;
        }
        Ok(GridLayout { config: config.clone(), levels, total_rows: offset })
    }

    /// Encoding width, `L · F`.
    pub fn output_dim(&self) -> usize {
        self.config.levels * self.config.features
    }

    /// Number of table values, `rows · F`.
    pub fn param_count(&self) -> usize {
        self.total_rows * self.config.features
    }

    /// The corners and weights of point `x = (θ, φ, u)` at level `l`.
    #[inline(always)]
    pub fn corners<T: Real>(&self, l: usize, x: [T; 3]) -> Corners<T> {
        let mut rows = [[0u32; 1]; 8];
        let mut weights = [[T::ZERO; 1]; 8];
        corners_block::<T, 1>(&self.levels[l], &[x], &mut rows, &mut weights);
        Corners { rows: rows.map(|r| r[0]), weights: weights.map(|w| w[0]) }
    }

    /// Encodes one point: writes `L · F` features to `out`.
    #[inline]
    pub fn encode<T: Real>(&self, table: &[T], x: [T; 3], out: &mut [T]) {
        let f = self.config.features;
        for (l, level) in self.levels.iter().enumerate() {
            let c = self.corners(l, x);
            let o = &mut out[l * f..(l + 1) * f];
            o.fill(T::ZERO);
            let lt = &table[level.offset * f..(level.offset + level.rows) * f];
            for k in 0..8 {
                let row = &lt[c.rows[k] as usize * f..(c.rows[k] as usize + 1) * f];
                let w = c.weights[k];
                for (oj, &rj) in o.iter_mut().zip(row) {
                    *oj += w * rj;
                }
            }
        }
    }

    /// Encodes `n` points (`xs`) into `out` (`L · F` per point), level by
    /// level (each level's table stays in cache). Same values as
    /// [`GridLayout::encode`].
    pub fn encode_batch<T: Real>(&self, table: &[T], xs: &[[T; 3]], out: &mut [T]) {
        #[cfg(target_arch = "x86_64")]
        if let (true, Some(table), Some(xs), Some(out)) =
            (self.config.features == 2 && has_avx2_fma(), as_f32(table), as_f32(xs), as_f32_mut(out))
        {
            let e = self.output_dim();
            for (l, level) in self.levels.iter().enumerate() {
                let lt = &table[level.offset * 2..(level.offset + level.rows) * 2];
                // SAFETY: the CPU has AVX2 and FMA (checked above).
                unsafe { crate::encoding_avx2::encode_level(level, l, lt, xs, out, e) };
            }
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU has the features this is compiled for.
            unsafe { self.encode_batch_avx2(table, xs, out) };
            return;
        }
        self.encode_batch_any(table, xs, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn encode_batch_avx2<T: Real>(&self, table: &[T], xs: &[[T; 3]], out: &mut [T]) {
        self.encode_batch_any(table, xs, out)
    }

    #[inline(always)]
    fn encode_batch_any<T: Real>(&self, table: &[T], xs: &[[T; 3]], out: &mut [T]) {
        match self.config.features {
            1 => self.encode_batch_f::<T, 1>(table, xs, out),
            2 => self.encode_batch_f::<T, 2>(table, xs, out),
            4 => self.encode_batch_f::<T, 4>(table, xs, out),
            8 => self.encode_batch_f::<T, 8>(table, xs, out),
            _ => {
                let d = self.output_dim();
                for (x, o) in xs.iter().zip(out.chunks_exact_mut(d)) {
                    self.encode(table, *x, o);
                }
            }
        }
    }

    #[inline(always)]
    fn encode_batch_f<T: Real, const F: usize>(&self, table: &[T], xs: &[[T; 3]], out: &mut [T]) {
        let e = self.output_dim();
        for l in 0..self.levels.len() {
            self.encode_level_f::<T, F>(table, l, xs, out, e, l * F);
        }
    }

    /// Level `l` of every point of `xs` into `out[i · e + col ..][..F]`.
    #[inline(always)]
    fn encode_level_f<T: Real, const F: usize>(
        &self,
        table: &[T],
        l: usize,
        xs: &[[T; 3]],
        out: &mut [T],
        e: usize,
        col: usize,
    ) {
        let n = xs.len().min(out.len() / e.max(1));
        let level = &self.levels[l];
        let lt = &table[level.offset * F..(level.offset + level.rows) * F];
        let mut rows = [[0u32; BLOCK]; 8];
        let mut weights = [[T::ZERO; BLOCK]; 8];
        let mut s0 = 0;
        while s0 < n {
            let nb = (n - s0).min(BLOCK);
            // A short last block repeats its last point.
            let xb: [[T; 3]; BLOCK] = std::array::from_fn(|s| xs[s0 + s.min(nb - 1)]);
            corners_block(level, &xb, &mut rows, &mut weights);
            for s in 0..nb {
                let mut acc = [T::ZERO; F];
                for k in 0..8 {
                    let r = rows[k][s] as usize * F;
                    let row = &lt[r..r + F];
                    for j in 0..F {
                        acc[j] += weights[k][s] * row[j];
                    }
                }
                out[(s0 + s) * e + col..(s0 + s) * e + col + F].copy_from_slice(&acc[..F]);
            }
            s0 += BLOCK;
        }
    }

    /// Level `l`'s `F` features of every point of `xs` into `out` (point
    /// `i` at `out[i · F ..]`): the same values as [`GridLayout::encode_batch`]
    /// gives that level. Encoding a whole batch one level at a time keeps
    /// the level's table in cache.
    pub fn encode_level_batch<T: Real>(&self, table: &[T], l: usize, xs: &[[T; 3]], out: &mut [T]) {
        let f = self.config.features;
        #[cfg(target_arch = "x86_64")]
        if let (true, Some(table), Some(xs), Some(out)) =
            (f == 2 && has_avx2_fma(), as_f32(table), as_f32(xs), as_f32_mut(out))
        {
            let level = &self.levels[l];
            let lt = &table[level.offset * 2..(level.offset + level.rows) * 2];
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            unsafe { crate::encoding_avx2::encode_level(level, 0, lt, xs, out, 2) };
            return;
        }
        match f {
            1 => self.encode_level_f::<T, 1>(table, l, xs, out, 1, 0),
            2 => self.encode_level_f::<T, 2>(table, l, xs, out, 2, 0),
            4 => self.encode_level_f::<T, 4>(table, l, xs, out, 4, 0),
            8 => self.encode_level_f::<T, 8>(table, l, xs, out, 8, 0),
            _ => {
                let mut all = vec![T::ZERO; self.output_dim()];
                for (x, o) in xs.iter().zip(out.chunks_exact_mut(f)) {
                    self.encode(table, *x, &mut all);
                    o.copy_from_slice(&all[l * f..(l + 1) * f]);
                }
            }
        }
    }

    /// Backward of [`GridLayout::encode`] for level `l` only: adds
    /// `∂loss/∂features` (`d_out`, the `F` values of this level) times the
    /// corner weights to the level's gradient rows `grad` (this level's
    /// slice of the table gradient) and marks each corner row in
    /// `touched`.
    #[inline]
    pub fn backward_level<T: Real>(&self, l: usize, x: [T; 3], d_out: &[T], grad: &mut [T], touched: &mut Touched) {
        let f = self.config.features;
        let c = self.corners(l, x);
        for k in 0..8 {
            let r = c.rows[k] as usize;
            touched.touch(r as u32);
            let w = c.weights[k];
            for (g, &d) in grad[r * f..(r + 1) * f].iter_mut().zip(d_out) {
                *g += w * d;
            }
        }
    }

    /// [`GridLayout::backward_level`] for a batch: sample `i` at `xs[i]`
    /// with gradient `d_enc[i · stride + l · F ..][..F]`, in batch order
    /// (same values and marks as calling it point by point).
    pub fn backward_level_batch<T: Real>(
        &self,
        l: usize,
        xs: &[[T; 3]],
        d_enc: &[T],
        stride: usize,
        grad: &mut [T],
        touched: &mut Touched,
    ) {
        #[cfg(target_arch = "x86_64")]
        if let (true, Some(xs), Some(d_enc), Some(grad)) =
            (self.config.features == 2 && has_avx2_fma(), as_f32(xs), as_f32(d_enc), as_f32_mut(grad))
        {
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            unsafe { crate::encoding_avx2::backward_level(&self.levels[l], l, xs, d_enc, stride, grad, touched) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: the CPU has the features this is compiled for.
            unsafe { self.backward_level_batch_avx2(l, xs, d_enc, stride, grad, touched) };
            return;
        }
        self.backward_level_batch_any(l, xs, d_enc, stride, grad, touched)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_level_batch_avx2<T: Real>(
        &self,
        l: usize,
        xs: &[[T; 3]],
        d_enc: &[T],
        stride: usize,
        grad: &mut [T],
        touched: &mut Touched,
    ) {
        self.backward_level_batch_any(l, xs, d_enc, stride, grad, touched)
    }

    #[inline(always)]
    fn backward_level_batch_any<T: Real>(
        &self,
        l: usize,
        xs: &[[T; 3]],
        d_enc: &[T],
        stride: usize,
        grad: &mut [T],
        touched: &mut Touched,
    ) {
        match self.config.features {
            1 => self.backward_level_batch_f::<T, 1>(l, xs, d_enc, stride, grad, touched),
            2 => self.backward_level_batch_f::<T, 2>(l, xs, d_enc, stride, grad, touched),
            4 => self.backward_level_batch_f::<T, 4>(l, xs, d_enc, stride, grad, touched),
            8 => self.backward_level_batch_f::<T, 8>(l, xs, d_enc, stride, grad, touched),
            f => {
                for (i, x) in xs.iter().enumerate() {
                    self.backward_level(l, *x, &d_enc[i * stride + l * f..i * stride + (l + 1) * f], grad, touched);
                }
            }
        }
    }

    #[inline(always)]
    fn backward_level_batch_f<T: Real, const F: usize>(
        &self,
        l: usize,
        xs: &[[T; 3]],
        d_enc: &[T],
        stride: usize,
        grad: &mut [T],
        touched: &mut Touched,
    ) {
        let level = &self.levels[l];
        let n = xs.len();
        let mut rows = [[0u32; BLOCK]; 8];
        let mut weights = [[T::ZERO; BLOCK]; 8];
        let mut s0 = 0;
        while s0 < n {
            let nb = (n - s0).min(BLOCK);
            let xb: [[T; 3]; BLOCK] = std::array::from_fn(|s| xs[s0 + s.min(nb - 1)]);
            corners_block(level, &xb, &mut rows, &mut weights);
            for s in 0..nb {
                let i = s0 + s;
                let ds = &d_enc[i * stride + l * F..i * stride + (l + 1) * F];
                let d: [T; F] = std::array::from_fn(|j| ds[j]);
                for k in 0..8 {
                    let r = rows[k][s] as usize;
                    touched.touch(r as u32);
                    let w = weights[k][s];
                    let g = &mut grad[r * F..(r + 1) * F];
                    for j in 0..F {
                        g[j] += w * d[j];
                    }
                }
            }
            s0 += BLOCK;
        }
    }
}

/// Samples per block of the vectorised corner computation.
const BLOCK: usize = 8;

/// Corners of `B` points at one level, as `[corner][point]` arrays, so the
/// index and weight arithmetic vectorises across points. The cell index is
/// `floor(clamp(c · res, 0, res - 1))`, which equals
/// `clamp(floor(c · res), 0, res - 1)`.
#[inline(always)]
fn corners_block<T: Real, const B: usize>(
    level: &Level,
    xs: &[[T; 3]; B],
    rows: &mut [[u32; B]; 8],
    weights: &mut [[T; B]; 8],
) {
    let res = level.resolution as i32;
    let rf = T::from_i32(res);
    let top = T::from_i32(res - 1);
    // Points as [axis][point], so each loop below runs across points.
    let xt: [[T; B]; 3] = std::array::from_fn(|d| std::array::from_fn(|s| xs[s][d]));
    let mut lo = [[0u32; B]; 3];
    let mut hi = [[0u32; B]; 3];
    let mut w1 = [[T::ZERO; B]; 3];
    for d in 0..3 {
        for s in 0..B {
            let p = xt[d][s] * rf;
            let i = p.floor_clamped_i32(top);
            w1[d][s] = p - T::from_i32(i);
            lo[d][s] = i as u32;
            hi[d][s] = i as u32 + 1;
        }
    }
    // θ wraps: corner `res` is corner 0.
    for h in hi[0].iter_mut() {
        if *h == res as u32 {
            *h = 0;
        }
    }
    if level.dense {
        let side = res as u32 + 1;
        for s in 0..B {
            lo[1][s] *= side;
            hi[1][s] *= side;
            lo[2][s] *= side * side;
            hi[2][s] *= side * side;
        }
        for (k, row) in rows.iter_mut().enumerate() {
            let (a, b, c) = (
                if k & 1 != 0 { &hi[0] } else { &lo[0] },
                if k & 2 != 0 { &hi[1] } else { &lo[1] },
                if k & 4 != 0 { &hi[2] } else { &lo[2] },
            );
            for s in 0..B {
                row[s] = a[s] + b[s] + c[s];
            }
        }
    } else {
        let mask = (level.rows as u64).wrapping_sub(1) as u32;
        for s in 0..B {
            lo[1][s] = lo[1][s].wrapping_mul(PRIME_Y);
            hi[1][s] = hi[1][s].wrapping_mul(PRIME_Y);
            lo[2][s] = lo[2][s].wrapping_mul(PRIME_Z);
            hi[2][s] = hi[2][s].wrapping_mul(PRIME_Z);
        }
        for (k, row) in rows.iter_mut().enumerate() {
            let (a, b, c) = (
                if k & 1 != 0 { &hi[0] } else { &lo[0] },
                if k & 2 != 0 { &hi[1] } else { &lo[1] },
                if k & 4 != 0 { &hi[2] } else { &lo[2] },
            );
            for s in 0..B {
                row[s] = (a[s] ^ b[s] ^ c[s]) & mask;
            }
        }
    }
    let mut w0 = [[T::ZERO; B]; 3];
    for d in 0..3 {
        for s in 0..B {
            w0[d][s] = T::ONE - w1[d][s];
        }
    }
    for (k, wk) in weights.iter_mut().enumerate() {
        let (a, b, c) = (
            if k & 1 != 0 { &w1[0] } else { &w0[0] },
            if k & 2 != 0 { &w1[1] } else { &w0[1] },
            if k & 4 != 0 { &w1[2] } else { &w0[2] },
        );
        for s in 0..B {
            wk[s] = a[s] * b[s] * c[s];
        }
    }
}

/// The rows of one level that received gradient: a mark per row.
///
/// Marking is a plain store with no branch and no list: keeping a
/// first-touch list cost a compare, a branch and a push per corner, half
/// the table-gradient accumulation's time on the default job (measured
/// with `bench-field --profile-only`). The rows are read back by scanning
/// the marks eight at a time, in ascending order, which every reader
/// (Adam's per-row update, clearing) may use since each row's work is its
/// own.
#[derive(Debug, Clone, Default)]
pub struct Touched {
    mark: Vec<bool>,
}

impl Touched {
    pub fn new(rows: usize) -> Touched {
        Touched { mark: vec![false; rows] }
    }

    /// Marks `row` as touched.
    #[inline(always)]
    pub fn touch(&mut self, row: u32) {
        self.mark[row as usize] = true;
    }

    /// [`Touched::touch`] without the bounds check, for kernels whose rows
    /// are in range by construction (masked by the table size or a dense
    /// level's corner index).
    ///
    /// # Safety
    /// `row` must be less than [`Touched::level_rows`].
    #[inline(always)]
    pub(crate) unsafe fn touch_unchecked(&mut self, row: u32) {
        debug_assert!((row as usize) < self.mark.len());
        *self.mark.get_unchecked_mut(row as usize) = true;
    }

    /// Rows of the level.
    pub fn level_rows(&self) -> usize {
        self.mark.len()
    }

    pub fn is_touched(&self, row: u32) -> bool {
        self.mark.get(row as usize).copied().unwrap_or(false)
    }

    /// The per-row marks.
    pub fn marks(&self) -> &[bool] {
        &self.mark
    }

    /// Number of touched rows.
    pub fn count(&self) -> usize {
        let words = self.mark.chunks_exact(8);
        let tail = words.remainder().iter().filter(|&&m| m).count();
        // A bool is one byte holding 0 or 1: a word's set bits count its marks.
        words.map(|w| mark_word(w).count_ones() as usize).sum::<usize>() + tail
    }

    /// Whether so many rows are touched that a sequential sweep over the
    /// level beats visiting only the touched ones (on the default job most
    /// rows of a level are touched every iteration).
    pub fn is_dense(&self) -> bool {
        self.count() * 8 >= self.mark.len()
    }

    /// Calls `f` once per touched row, in ascending order: for work whose
    /// result does not depend on the order (each row's own update).
    #[inline]
    pub fn for_each_row(&self, mut f: impl FnMut(usize)) {
        let mut words = self.mark.chunks_exact(8);
        for (i, w) in words.by_ref().enumerate() {
            let mut bits = mark_word(w);
            while bits != 0 {
                f(8 * i + (bits.trailing_zeros() / 8) as usize);
                bits &= bits - 1;
            }
        }
        let base = self.mark.len() - words.remainder().len();
        for (j, &m) in words.remainder().iter().enumerate() {
            if m {
                f(base + j);
            }
        }
    }

    /// The touched rows in ascending order (allocates; for inspection and tests).
    pub fn rows(&self) -> Vec<u32> {
        let mut rows = Vec::new();
        self.for_each_row(|r| rows.push(r as u32));
        rows
    }

    /// Unmarks every row.
    pub fn clear(&mut self) {
        self.mark.fill(false);
    }
}

/// Eight marks as one word, mark `j` in byte `j` (bit `8 j`).
#[inline(always)]
fn mark_word(w: &[bool]) -> u64 {
    u64::from_le_bytes(std::array::from_fn(|j| w[j] as u8))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::check::{derivative, rel_error, FLOOR, TOLERANCE};
    use newton_rng::{uniform, Purpose};

    fn small() -> GridConfig {
        GridConfig { levels: 4, features: 2, log2_table: 10, base_resolution: 4, top_resolution: 32 }
    }

    fn random_table(n: usize, seed: u64) -> Vec<f64> {
        (0..n).map(|i| uniform(seed, Purpose::Init, [i as u64, 0, 0]) * 2.0 - 1.0).collect()
    }

    #[test]
    fn layout_dense_then_hashed() {
        let g = GridLayout::new(&small()).unwrap();
        let res: Vec<u32> = g.levels.iter().map(|l| l.resolution).collect();
        assert_eq!(res, vec![4, 8, 16, 32]);
        // (4+1)^3 = 125, 9^3 = 729 fit in 1024; 17^3 does not.
        let dense: Vec<bool> = g.levels.iter().map(|l| l.dense).collect();
        assert_eq!(dense, vec![true, true, false, false]);
        assert_eq!(g.levels[0].rows, 125);
        assert_eq!(g.levels[2].offset, 125 + 729);
        assert_eq!(g.total_rows, 125 + 729 + 1024 + 1024);
        // nerfstudio's paper profile: 16 levels from 16 to 2048.
        let p = GridLayout::new(&GridConfig {
            levels: 16,
            features: 2,
            log2_table: 19,
            base_resolution: 16,
            top_resolution: 2048,
        })
        .unwrap();
        assert_eq!(p.levels[0].resolution, 16);
        assert_eq!(p.levels[15].resolution, 2048);
        assert!(p.levels[4].dense && !p.levels[5].dense, "{:?}", &p.levels[..6]);
    }

    #[test]
    fn weights_partition_unity_and_theta_wraps() {
        let g = GridLayout::new(&small()).unwrap();
        for l in 0..4 {
            for &x in &[[0.1, 0.2, 0.3], [0.999, 1.0, 0.0], [0.0, 0.0, 1.0]] {
                let c = g.corners::<f64>(l, x);
                let s: f64 = c.weights.iter().sum();
                assert!((s - 1.0).abs() < 1e-12);
                assert!(c.rows.iter().all(|&r| (r as usize) < g.levels[l].rows));
            }
        }
        // No seam: θ just below 1 and θ = 0 give the same features.
        let table = random_table(g.param_count(), 3);
        let mut a = vec![0.0; g.output_dim()];
        let mut b = vec![0.0; g.output_dim()];
        g.encode(&table, [1.0 - 1e-12, 0.4, 0.6], &mut a);
        g.encode(&table, [0.0, 0.4, 0.6], &mut b);
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-9, "{a:?} {b:?}");
        }
        // Dense level 0 at a grid corner returns exactly that corner's row.
        let res = g.levels[0].resolution as usize;
        let (cx, cy, cz) = (2usize, 1usize, 3usize);
        let x = [cx as f64 / res as f64, cy as f64 / res as f64, cz as f64 / res as f64];
        g.encode(&table, x, &mut a);
        let row = cx + (res + 1) * (cy + (res + 1) * cz);
        assert!((a[0] - table[row * 2]).abs() < 1e-12 && (a[1] - table[row * 2 + 1]).abs() < 1e-12);
    }

    /// Gradient check (f64): loss = Σ g · enc(x) over a few points, for a
    /// fixed random g; perturb table entries that the backward touched.
    #[test]
    fn gradient_matches_finite_differences() {
        let g = GridLayout::new(&small()).unwrap();
        let f = g.config.features;
        let table = random_table(g.param_count(), 5);
        let points: Vec<[f64; 3]> = (0..19)
            .map(|i| {
                [
                    uniform(1, Purpose::Init, [i, 0, 0]),
                    uniform(1, Purpose::Init, [i, 1, 0]),
                    uniform(1, Purpose::Init, [i, 2, 0]),
                ]
            })
            .collect();
        let dout: Vec<f64> =
            (0..points.len() * g.output_dim()).map(|i| uniform(2, Purpose::Init, [i as u64, 0, 0]) - 0.5).collect();
        let loss = |t: &[f64]| {
            let mut out = vec![0.0; points.len() * g.output_dim()];
            g.encode_batch(t, &points, &mut out);
            out.iter().zip(&dout).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut grad = vec![0.0; g.param_count()];
        let mut touched: Vec<Touched> = g.levels.iter().map(|l| Touched::new(l.rows)).collect();
        for (p, x) in points.iter().enumerate() {
            for (l, level) in g.levels.iter().enumerate() {
                let d = &dout[p * g.output_dim() + l * f..p * g.output_dim() + (l + 1) * f];
                let gl = &mut grad[level.offset * f..(level.offset + level.rows) * f];
                g.backward_level(l, *x, d, gl, &mut touched[l]);
            }
        }
        // The batched backward gives the same bits.
        let mut grad_b = vec![0.0; g.param_count()];
        for (l, level) in g.levels.iter().enumerate() {
            let mut t = Touched::new(level.rows);
            g.backward_level_batch(
                l,
                &points,
                &dout,
                g.output_dim(),
                &mut grad_b[level.offset * f..(level.offset + level.rows) * f],
                &mut t,
            );
            assert_eq!(t.marks(), touched[l].marks());
        }
        assert_eq!(grad, grad_b);
        // And the batched forward the same as the per-point one.
        let mut out_a = vec![0.0; points.len() * g.output_dim()];
        g.encode_batch(&table, &points, &mut out_a);
        for (p, x) in points.iter().enumerate() {
            let mut o = vec![0.0; g.output_dim()];
            g.encode(&table, *x, &mut o);
            assert_eq!(o[..], out_a[p * g.output_dim()..(p + 1) * g.output_dim()]);
        }
        let mut worst = 0.0f64;
        let mut checked = 0;
        for (l, level) in g.levels.iter().enumerate() {
            let rows = touched[l].rows();
            assert!(!rows.is_empty());
            for &r in rows.iter().take(5) {
                for j in 0..f {
                    let idx = (level.offset + r as usize) * f + j;
                    let mut t = table.clone();
                    let num = derivative(
                        |v| {
                            t[idx] = v;
                            loss(&t)
                        },
                        table[idx],
                    );
                    worst = worst.max(rel_error(num, grad[idx], FLOOR));
                    checked += 1;
                }
            }
        }
        // Untouched rows have zero gradient.
        for (l, level) in g.levels.iter().enumerate() {
            for r in 0..level.rows {
                if !touched[l].is_touched(r as u32) {
                    assert!(grad[(level.offset + r) * f..(level.offset + r + 1) * f].iter().all(|&v| v == 0.0));
                }
            }
        }
        assert!(checked > 20);
        eprintln!("gradcheck hash encoding: worst relative error {worst:e}");
        assert!(worst < TOLERANCE, "worst relative error {worst:e}");
    }

    /// The AVX2 kernels (f32, two features) give the portable code's bits,
    /// forward and backward, with the same touched rows: on dense and hashed
    /// levels, at the edges of the unit cube (θ = 0 and just below 1), with
    /// NaN and out-of-range points, and with a short last block.
    #[test]
    fn avx2_kernels_give_the_portable_bits() {
        if !has_avx2_fma() {
            eprintln!("no AVX2+FMA here: nothing to compare");
            return;
        }
        let g = GridLayout::new(&GridConfig {
            levels: 6,
            features: 2,
            log2_table: 11,
            base_resolution: 3,
            top_resolution: 90,
        })
        .unwrap();
        assert!(g.levels.iter().any(|l| l.dense) && g.levels.iter().any(|l| !l.dense));
        let table: Vec<f32> = random_table(g.param_count(), 11).iter().map(|&v| v as f32).collect();
        let mut points: Vec<[f32; 3]> =
            (0..203).map(|i| [0, 1, 2].map(|d| uniform(12, Purpose::Init, [i, d, 0]) as f32)).collect();
        points.extend([
            [0.0, 0.0, 0.0],
            [1.0 - f32::EPSILON, 1.0, 1.0],
            [f32::NAN, 0.5, 0.5],
            [-0.2, 1.7, 0.5],
            [0.999_999, 0.5, 1e-9],
        ]);
        let e = g.output_dim();
        let mut fast = vec![0f32; points.len() * e];
        let mut portable = vec![0f32; points.len() * e];
        g.encode_batch(&table, &points, &mut fast);
        g.encode_batch_any(&table, &points, &mut portable);
        assert_eq!(
            fast.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            portable.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let d_enc: Vec<f32> =
            (0..points.len() * e).map(|i| uniform(13, Purpose::Init, [i as u64, 0, 0]) as f32 - 0.5).collect();
        for (l, level) in g.levels.iter().enumerate() {
            let rows = level.offset * 2..(level.offset + level.rows) * 2;
            let (mut ga, mut gb) = (vec![0f32; rows.len()], vec![0f32; rows.len()]);
            let (mut ta, mut tb) = (Touched::new(level.rows), Touched::new(level.rows));
            g.backward_level_batch(l, &points, &d_enc, e, &mut ga, &mut ta);
            g.backward_level_batch_any(l, &points, &d_enc, e, &mut gb, &mut tb);
            assert_eq!(ta.marks(), tb.marks(), "level {l}");
            assert_eq!(
                ga.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                gb.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "level {l}"
            );
        }
    }

    /// The word-at-a-time scan finds exactly the marked rows, in ascending
    /// order, across word boundaries and in a ragged tail.
    #[test]
    fn touched_rows_are_the_marked_ones_in_order() {
        let marked = [0u32, 7, 8, 9, 63, 64, 100, 101, 102];
        let mut t = Touched::new(103);
        for &r in marked.iter().rev().chain(&[8, 8]) {
            t.touch(r);
        }
        assert_eq!(t.rows(), marked);
        assert_eq!(t.count(), marked.len());
        assert!(t.is_touched(64) && !t.is_touched(65) && !t.is_touched(1000));
        assert!(!t.is_dense(), "9 of 103 rows is sparse");
        t.clear();
        assert_eq!((t.count(), t.rows().len()), (0, 0));
    }
}
