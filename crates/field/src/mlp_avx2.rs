//! The AVX2 kernel of the MLPs' products for `f32`: `y = x · a + bias`
//! in blocks of 6 samples × 16 outputs (12 accumulators in registers),
//! broadcasting each sample's input straight from its row, with an
//! 8-wide tail for widths like 3 or 24.
//!
//! Each output is the same chain of fused multiply-adds over the inputs in
//! order, then the bias, as the portable kernel's FMA path in
//! [`crate::mlp`] computes it, so both give the same bits (tested there).

use std::arch::x86_64::*;

/// Samples per block.
const SB: usize = 6;

/// `y[n × ym] = x[n × k] · a[k × m] (+ bias)`: `m` (a's row stride and the
/// bias length) is a multiple of 8, `ym <= m` columns are stored.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm(
    x: &[f32],
    n: usize,
    k: usize,
    a: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ym: usize,
) {
    assert!(
        m.is_multiple_of(8)
            && ym <= m
            && x.len() >= n * k
            && a.len() >= k * m
            && y.len() >= n * ym
            && bias.is_none_or(|b| b.len() >= m)
    );
    let (xp, ap, yp) = (x.as_ptr(), a.as_ptr(), y.as_mut_ptr());
    let mut b0 = 0;
    while b0 < n {
        let sb = (n - b0).min(SB);
        // A short block repeats its last sample and stores nothing for it.
        let rows: [*const f32; SB] = std::array::from_fn(|s| xp.add((b0 + s).min(n - 1) * k));
        let mut o0 = 0;
        while o0 < ym {
            let wide = o0 + 16 <= m;
            let mut acc = [[_mm256_setzero_ps(); 2]; SB];
            for i in 0..k {
                let ar = ap.add(i * m + o0);
                let a0 = _mm256_loadu_ps(ar);
                if wide {
                    let a1 = _mm256_loadu_ps(ar.add(8));
                    for s in 0..SB {
                        let xv = _mm256_broadcast_ss(&*rows[s].add(i));
                        acc[s][0] = _mm256_fmadd_ps(a0, xv, acc[s][0]);
                        acc[s][1] = _mm256_fmadd_ps(a1, xv, acc[s][1]);
                    }
                } else {
                    for s in 0..SB {
                        let xv = _mm256_broadcast_ss(&*rows[s].add(i));
                        acc[s][0] = _mm256_fmadd_ps(a0, xv, acc[s][0]);
                    }
                }
            }
            let lanes = if wide { 16 } else { 8 };
            let w = (ym - o0).min(lanes);
            let bv = match bias {
                Some(b) => [
                    _mm256_loadu_ps(b.as_ptr().add(o0)),
                    if wide { _mm256_loadu_ps(b.as_ptr().add(o0 + 8)) } else { _mm256_setzero_ps() },
                ],
                None => [_mm256_setzero_ps(); 2],
            };
            for (s, a) in acc.iter().enumerate().take(sb) {
                let dst = yp.add((b0 + s) * ym + o0);
                let v = [_mm256_add_ps(a[0], bv[0]), _mm256_add_ps(a[1], bv[1])];
                if w == 16 {
                    _mm256_storeu_ps(dst, v[0]);
                    _mm256_storeu_ps(dst.add(8), v[1]);
                } else if w == 8 && !wide {
                    _mm256_storeu_ps(dst, v[0]);
                } else {
                    let mut tmp = [0f32; 16];
                    _mm256_storeu_ps(tmp.as_mut_ptr(), v[0]);
                    _mm256_storeu_ps(tmp.as_mut_ptr().add(8), v[1]);
                    std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, w);
                }
            }
            o0 += lanes;
        }
        b0 += SB;
    }
}

/// Outputs per block of [`gemm_tn`].
const OB_TN: usize = 6;

/// `dw[no × ni] += dyᵀ[no × n] · x[n × ni]`: for each output, the same
/// chain of fused multiply-adds over the batch in sample order (from 0),
/// then added to `dw`, as the portable kernels compute it. Blocks of 6
/// outputs × 16 inputs (12 accumulators); a last partial block of inputs
/// is read and written through lane masks, so any `ni` works without
/// padding copies.
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn gemm_tn(dy: &[f32], n: usize, no: usize, x: &[f32], ni: usize, dw: &mut [f32]) {
    assert!(dy.len() >= n * no && x.len() >= n * ni && dw.len() >= no * ni);
    if n == 0 || no == 0 || ni == 0 {
        return;
    }
    let (dyp, xp, dwp) = (dy.as_ptr(), x.as_ptr(), dw.as_mut_ptr());
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    // Mask of the lanes of an 8-wide group starting at input `i` that exist.
    let mask_at = |i: usize| _mm256_cmpgt_epi32(_mm256_set1_epi32((ni - i.min(ni)) as i32), lane);
    let mut o0 = 0;
    while o0 < no {
        let so = (no - o0).min(OB_TN);
        // A short block repeats its last output and stores nothing for it.
        let oi: [usize; OB_TN] = std::array::from_fn(|s| (o0 + s).min(no - 1));
        let mut i0 = 0;
        while i0 < ni {
            let (m0, m1) = (mask_at(i0), mask_at(i0 + 8));
            let full = i0 + 16 <= ni;
            let mut acc = [[_mm256_setzero_ps(); 2]; OB_TN];
            for b in 0..n {
                let xr = xp.add(b * ni + i0);
                let (x0, x1) = if full {
                    (_mm256_loadu_ps(xr), _mm256_loadu_ps(xr.add(8)))
                } else {
                    (_mm256_maskload_ps(xr, m0), _mm256_maskload_ps(xr.wrapping_add(8), m1))
                };
                let dr = dyp.add(b * no);
                for s in 0..OB_TN {
                    let d = _mm256_broadcast_ss(&*dr.add(oi[s]));
                    acc[s][0] = _mm256_fmadd_ps(d, x0, acc[s][0]);
                    acc[s][1] = _mm256_fmadd_ps(d, x1, acc[s][1]);
                }
            }
            for (s, a) in acc.iter().enumerate().take(so) {
                let g = dwp.add((o0 + s) * ni + i0);
                if full {
                    _mm256_storeu_ps(g, _mm256_add_ps(_mm256_loadu_ps(g), a[0]));
                    _mm256_storeu_ps(g.add(8), _mm256_add_ps(_mm256_loadu_ps(g.add(8)), a[1]));
                } else {
                    _mm256_maskstore_ps(g, m0, _mm256_add_ps(_mm256_maskload_ps(g, m0), a[0]));
                    let g1 = g.wrapping_add(8);
                    _mm256_maskstore_ps(g1, m1, _mm256_add_ps(_mm256_maskload_ps(g1, m1), a[1]));
                }
            }
            i0 += 16;
        }
        o0 += OB_TN;
    }
}
