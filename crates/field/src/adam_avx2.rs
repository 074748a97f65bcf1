//! The AVX2 kernel of Adam's lazy table update for `f32` tables with two
//! features per row (every profile's), on a level most of whose rows were
//! touched: a sequential sweep of four rows (eight values) at a time, the
//! untouched rows' values blended back unchanged.
//!
//! Every value is computed with the same operations in the same order as
//! the portable `update` in [`crate::adam`] (separate multiplies and adds,
//! IEEE square root and division, the row's rate rounded from `f64` to
//! `f32` once), so both paths give the same bits; the test in `adam.rs`
//! holds them to that. Callers check for AVX2 at run time
//! ([`crate::real::has_avx2_fma`]).

use std::arch::x86_64::*;

/// The level's state, its gradient and its touched marks (row `r`'s values
/// at `2r` and `2r + 1`).
pub(crate) struct Level<'a> {
    pub table: &'a mut [f32],
    pub m: &'a mut [f32],
    pub v: &'a mut [f32],
    pub steps: &'a mut [u16],
    pub grad: &'a [f32],
    pub marks: &'a [bool],
}

/// Adam's constants; `lr · correction[k - 1]` is the rate of a row's
/// `k`-th update.
pub(crate) struct Constants<'a> {
    pub lr: f64,
    pub correction: &'a [f64],
    pub b1: f32,
    pub b2: f32,
    pub eps: f32,
}

/// Updates every marked row of `level`; `scalar(row)` updates one row the
/// portable way (the tail of fewer than four rows).
///
/// # Safety
/// The CPU must have AVX2. Every row's step count after this update (which
/// stops at `u16::MAX`) must be at most `c.correction.len()`.
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn update_level_f2(
    level: Level<'_>,
    c: &Constants<'_>,
    mut scalar: impl FnMut(usize, &mut Level<'_>),
) {
    let mut level = level;
    let rows = level.marks.len();
    debug_assert!(level.table.len() == 2 * rows && level.m.len() == 2 * rows && level.v.len() == 2 * rows);
    debug_assert!(level.grad.len() == 2 * rows && level.steps.len() == rows);
    let (b1, b2) = (_mm256_set1_ps(c.b1), _mm256_set1_ps(c.b2));
    let (nb1, nb2) = (_mm256_set1_ps(1.0 - c.b1), _mm256_set1_ps(1.0 - c.b2));
    let eps = _mm256_set1_ps(c.eps);
    let lr = _mm256_set1_pd(c.lr);
    let one = _mm_set1_epi32(1);
    let touched_lanes = _mm_set1_epi16(1);
    let blocks = rows / 4;
    for blk in 0..blocks {
        let r = 4 * blk;
        // SAFETY (all loads and stores): rows r..r+4 are in bounds (r + 4 <= rows).
        let marks = u32::from_le_bytes([
            level.marks[r] as u8,
            level.marks[r + 1] as u8,
            level.marks[r + 2] as u8,
            level.marks[r + 3] as u8,
        ]);
        if marks == 0 {
            continue;
        }
        let touched = _mm_cvtepu8_epi32(_mm_cvtsi32_si128(marks as i32));
        // Four 16-bit counts: add 1 where touched, saturating as the
        // portable `saturating_add` does.
        let sp = level.steps.as_mut_ptr().add(r).cast::<__m128i>();
        let add = _mm_and_si128(_mm_cvtepu8_epi16(_mm_cvtsi32_si128(marks as i32)), touched_lanes);
        let steps16 = _mm_adds_epu16(_mm_loadl_epi64(sp), add);
        _mm_storel_epi64(sp, steps16);
        let steps = _mm_cvtepu16_epi32(steps16);
        // Untouched rows may be at step 0: their (discarded) rate reads entry 0.
        let index = _mm_sub_epi32(_mm_max_epu32(steps, one), one);
        let rate4 = _mm256_cvtpd_ps(_mm256_mul_pd(lr, _mm256_i32gather_pd::<8>(c.correction.as_ptr(), index)));
        let rate = _mm256_set_m128(_mm_unpackhi_ps(rate4, rate4), _mm_unpacklo_ps(rate4, rate4));
        let keep4 = _mm_castsi128_ps(_mm_cmpgt_epi32(touched, _mm_setzero_si128()));
        let keep = _mm256_set_m128(_mm_unpackhi_ps(keep4, keep4), _mm_unpacklo_ps(keep4, keep4));

        let (pp, mp, vp) =
            (level.table.as_mut_ptr().add(2 * r), level.m.as_mut_ptr().add(2 * r), level.v.as_mut_ptr().add(2 * r));
        let g = _mm256_loadu_ps(level.grad.as_ptr().add(2 * r));
        let (p0, m0, v0) = (_mm256_loadu_ps(pp), _mm256_loadu_ps(mp), _mm256_loadu_ps(vp));
        let m1 = _mm256_add_ps(_mm256_mul_ps(b1, m0), _mm256_mul_ps(nb1, g));
        let v1 = _mm256_add_ps(_mm256_mul_ps(b2, v0), _mm256_mul_ps(_mm256_mul_ps(nb2, g), g));
        let p1 = _mm256_sub_ps(p0, _mm256_div_ps(_mm256_mul_ps(rate, m1), _mm256_add_ps(_mm256_sqrt_ps(v1), eps)));
        _mm256_storeu_ps(pp, _mm256_blendv_ps(p0, p1, keep));
        _mm256_storeu_ps(mp, _mm256_blendv_ps(m0, m1, keep));
        _mm256_storeu_ps(vp, _mm256_blendv_ps(v0, v1, keep));
    }
    for r in 4 * blocks..rows {
        if level.marks[r] {
            scalar(r, &mut level);
        }
    }
}
