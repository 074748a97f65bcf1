//! AVX2 kernels of the hash encoding for `f32` fields with two features
//! per level (every profile's), eight points at a time: the cell, the
//! trilinear weights and the eight corner rows of a level computed in
//! vector registers, the forward's row reads as 64-bit gathers.
//!
//! Every value is computed with the same operations in the same order as
//! the portable code in [`crate::encoding`] (no fused multiply-adds, the
//! corners summed 0 to 7), so both paths give the same bits; the tests in
//! `encoding.rs` hold them to that. Callers check for AVX2 and FMA at run
//! time ([`crate::real::has_avx2_fma`]).

use std::arch::x86_64::*;

use crate::encoding::{Level, Touched, PRIME_Y, PRIME_Z};

/// Points per block.
const B: usize = 8;

/// Loads the coordinates of points `s0 ..` of `xs` as three vectors
/// (θ, φ, u); a short last block repeats its last point.
#[inline(always)]
unsafe fn load_block(xs: &[[f32; 3]], s0: usize) -> [__m256; 3] {
    let nb = (xs.len() - s0).min(B);
    let mut t = [[0f32; B]; 3];
    for s in 0..B {
        let p = xs[s0 + s.min(nb - 1)];
        t[0][s] = p[0];
        t[1][s] = p[1];
        t[2][s] = p[2];
    }
    [_mm256_loadu_ps(t[0].as_ptr()), _mm256_loadu_ps(t[1].as_ptr()), _mm256_loadu_ps(t[2].as_ptr())]
}

/// Rows (relative to the level) and trilinear weights of the 8 corners of
/// 8 points: `corners_block` of `encoding.rs`, lane for lane.
#[inline(always)]
unsafe fn corners(level: &Level, x: [__m256; 3]) -> ([__m256i; 8], [__m256; 8]) {
    let res = level.resolution as i32;
    let rf = _mm256_set1_ps(res as f32);
    let top = _mm256_set1_ps((res - 1) as f32);
    let zero = _mm256_setzero_ps();
    let one_i = _mm256_set1_epi32(1);
    let mut lo = [_mm256_setzero_si256(); 3];
    let mut hi = [_mm256_setzero_si256(); 3];
    let mut w1 = [zero; 3];
    for d in 0..3 {
        let p = _mm256_mul_ps(x[d], rf);
        // max(p, 0) returns 0 for a NaN p, as f32::max does.
        let c = _mm256_min_ps(_mm256_max_ps(p, zero), top);
        let i = _mm256_cvttps_epi32(c);
        w1[d] = _mm256_sub_ps(p, _mm256_cvtepi32_ps(i));
        lo[d] = i;
        hi[d] = _mm256_add_epi32(i, one_i);
    }
    // θ wraps: corner `res` is corner 0.
    hi[0] = _mm256_andnot_si256(_mm256_cmpeq_epi32(hi[0], _mm256_set1_epi32(res)), hi[0]);
    let pick = |k: usize, d: usize| if k & (1 << d) != 0 { d + 3 } else { d };
    let ax = [lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]];
    let mut ax = ax;
    let mut rows = [_mm256_setzero_si256(); 8];
    if level.dense {
        let side = res + 1;
        for d in [1usize, 4] {
            ax[d] = _mm256_mullo_epi32(ax[d], _mm256_set1_epi32(side));
        }
        for d in [2usize, 5] {
            ax[d] = _mm256_mullo_epi32(ax[d], _mm256_set1_epi32(side.wrapping_mul(side)));
        }
        for (k, r) in rows.iter_mut().enumerate() {
            *r = _mm256_add_epi32(_mm256_add_epi32(ax[pick(k, 0)], ax[pick(k, 1)]), ax[pick(k, 2)]);
        }
    } else {
        let mask = _mm256_set1_epi32((level.rows as u64).wrapping_sub(1) as u32 as i32);
        for d in [1usize, 4] {
            ax[d] = _mm256_mullo_epi32(ax[d], _mm256_set1_epi32(PRIME_Y as i32));
        }
        for d in [2usize, 5] {
            ax[d] = _mm256_mullo_epi32(ax[d], _mm256_set1_epi32(PRIME_Z as i32));
        }
        for (k, r) in rows.iter_mut().enumerate() {
            *r = _mm256_and_si256(
                _mm256_xor_si256(_mm256_xor_si256(ax[pick(k, 0)], ax[pick(k, 1)]), ax[pick(k, 2)]),
                mask,
            );
        }
    }
    let one = _mm256_set1_ps(1.0);
    let w = [_mm256_sub_ps(one, w1[0]), _mm256_sub_ps(one, w1[1]), _mm256_sub_ps(one, w1[2]), w1[0], w1[1], w1[2]];
    let mut weights = [zero; 8];
    for (k, wk) in weights.iter_mut().enumerate() {
        *wk = _mm256_mul_ps(_mm256_mul_ps(w[pick(k, 0)], w[pick(k, 1)]), w[pick(k, 2)]);
    }
    (rows, weights)
}

/// Forward of level `level` (table slice `lt`, 2 values a row): writes
/// point `i`'s two features to `out[i · e + 2 l ..]`.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn encode_level(level: &Level, l: usize, lt: &[f32], xs: &[[f32; 3]], out: &mut [f32], e: usize) {
    let n = xs.len().min(out.len() / e.max(1));
    debug_assert!(lt.len() >= level.rows * 2);
    let base = lt.as_ptr() as *const i64;
    // Lane pairs: point p's weight for both of its features.
    let lo_pairs = _mm256_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3);
    let hi_pairs = _mm256_setr_epi32(4, 4, 5, 5, 6, 6, 7, 7);
    // Software-pipelined: the next block's corner rows are prefetched
    // before this block's are gathered, so the gathers find them in cache
    // instead of each block waiting on its own misses.
    let xs = &xs[..n];
    let mut next = if n > 0 { Some(corners(level, load_block(xs, 0))) } else { None };
    let mut s0 = 0;
    while s0 < n {
        let nb = (n - s0).min(B);
        let Some((rows, weights)) = next else { break };
        next = if s0 + B < n {
            let c = corners(level, load_block(xs, s0 + B));
            prefetch(lt.as_ptr(), &c.0);
            Some(c)
        } else {
            None
        };
        let mut acc_lo = _mm256_setzero_ps();
        let mut acc_hi = _mm256_setzero_ps();
        for k in 0..8 {
            // Rows are < level.rows <= lt.len() / 2 (masked or dense).
            let g_lo = _mm256_castsi256_ps(_mm256_i32gather_epi64::<8>(base, _mm256_castsi256_si128(rows[k])));
            let g_hi = _mm256_castsi256_ps(_mm256_i32gather_epi64::<8>(base, _mm256_extracti128_si256::<1>(rows[k])));
            let w_lo = _mm256_permutevar8x32_ps(weights[k], lo_pairs);
            let w_hi = _mm256_permutevar8x32_ps(weights[k], hi_pairs);
            acc_lo = _mm256_add_ps(acc_lo, _mm256_mul_ps(w_lo, g_lo));
            acc_hi = _mm256_add_ps(acc_hi, _mm256_mul_ps(w_hi, g_hi));
        }
        let mut v = [0f32; 2 * B];
        _mm256_storeu_ps(v.as_mut_ptr(), acc_lo);
        _mm256_storeu_ps(v.as_mut_ptr().add(B), acc_hi);
        for s in 0..nb {
            let o = (s0 + s) * e + 2 * l;
            out[o] = v[2 * s];
            out[o + 1] = v[2 * s + 1];
        }
        s0 += B;
    }
}

/// Asks the cache for the rows `rows` (two `f32` each) of the table at
/// `base`: a hint, with no effect on any value.
#[inline(always)]
unsafe fn prefetch(base: *const f32, rows: &[__m256i; 8]) {
    let mut idx = [0u32; 8 * B];
    for (k, r) in rows.iter().enumerate() {
        _mm256_storeu_si256(idx.as_mut_ptr().add(k * B) as *mut __m256i, *r);
    }
    for &i in &idx {
        // A prefetch never faults, whatever the address.
        _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(2 * i as usize) as *const i8);
    }
}

/// Backward of level `level`: adds `w_k · d` to the gradient rows of
/// every corner, point by point in batch order and corners 0 to 7 (the
/// portable code's order), and marks their rows touched. (It runs over the
/// whole batch one level at a time, so the level's rows stay in cache:
/// prefetching them as the forward does was measured slower here.)
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn backward_level(
    level: &Level,
    l: usize,
    xs: &[[f32; 3]],
    d_enc: &[f32],
    stride: usize,
    grad: &mut [f32],
    touched: &mut Touched,
) {
    let n = xs.len();
    assert!(
        touched.level_rows() == level.rows && grad.len() >= 2 * level.rows,
        "level {l}: gradient or marks shorter than the level"
    );
    let mut rows = [[0u32; B]; 8];
    let mut weights = [[0f32; B]; 8];
    let mut s0 = 0;
    while s0 < n {
        let nb = (n - s0).min(B);
        let (r, w) = corners(level, load_block(xs, s0));
        for k in 0..8 {
            _mm256_storeu_si256(rows[k].as_mut_ptr() as *mut __m256i, r[k]);
            _mm256_storeu_ps(weights[k].as_mut_ptr(), w[k]);
        }
        for s in 0..nb {
            let i = s0 + s;
            let d0 = d_enc[i * stride + 2 * l];
            let d1 = d_enc[i * stride + 2 * l + 1];
            for k in 0..8 {
                // Rows are < level.rows (masked or dense), the length of
                // `touched` and half that of `grad` (checked on entry).
                let r = rows[k][s] as usize;
                touched.touch_unchecked(r as u32);
                let w = weights[k][s];
                let g = grad.as_mut_ptr().add(2 * r);
                *g += w * d0;
                *g.add(1) += w * d1;
            }
        }
        s0 += B;
    }
}
