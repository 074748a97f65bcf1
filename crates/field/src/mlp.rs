//! Small fully connected networks, forward and backward by hand.
//!
//! A [`Linear`] layer's parameters are one slice: the weights `W`
//! (`outputs × inputs`, row-major, so `W[o][i]` is at `o · inputs + i`)
//! followed by the bias (`outputs`). Batches are row-major too: sample `b`'s
//! input vector is `x[b · inputs ..][..inputs]`.
//!
//! The products run through one register-blocked kernel (4 samples ×
//! 16 outputs of accumulators, vectorised over the outputs). On x86-64 CPUs
//! with AVX2 and FMA (checked at run time) it is compiled for those and uses
//! fused multiply-adds; elsewhere it uses plain multiply-adds. The two give
//! results that differ in the last bits; each is deterministic, and neither
//! depends on threads (a batch is always summed in sample order).

use serde::{Deserialize, Serialize};

use crate::real::{as_f32, as_f32_mut, has_avx2_fma, madd, Real};
use newton_rng::{uniform, Purpose};

/// A dense layer's shape: `y = W x + b`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Linear {
    pub inputs: usize,
    pub outputs: usize,
}

impl Linear {
    pub fn param_count(&self) -> usize {
        self.inputs * self.outputs + self.outputs
    }

    /// `y[n × outputs] = x[n × inputs] Wᵀ + b`.
    pub fn forward<T: Real>(&self, params: &[T], x: &[T], y: &mut [T], n: usize) {
        let (w, b) = params.split_at(self.inputs * self.outputs);
        // Wᵀ (inputs × outputs), so the kernel streams contiguous rows.
        let mut wt = vec![T::ZERO; self.inputs * self.outputs];
        for o in 0..self.outputs {
            for i in 0..self.inputs {
                wt[i * self.outputs + o] = w[o * self.inputs + i];
            }
        }
        gemm(
            &x[..n * self.inputs],
            n,
            self.inputs,
            &wt,
            self.outputs,
            Some(&b[..self.outputs]),
            &mut y[..n * self.outputs],
        );
    }

    /// Backward of [`Linear::forward`]: adds `∂L/∂W = dyᵀ x` and
    /// `∂L/∂b = Σ_b dy` to `dparams` (same layout as the parameters) and, if
    /// asked, writes `dx = dy W`.
    pub fn backward<T: Real>(
        &self,
        params: &[T],
        x: &[T],
        dy: &[T],
        dx: Option<&mut [T]>,
        dparams: &mut [T],
        n: usize,
    ) {
        let (ni, no) = (self.inputs, self.outputs);
        let (dw, db) = dparams.split_at_mut(ni * no);
        gemm_tn(&dy[..n * no], n, no, &x[..n * ni], ni, dw);
        for row in dy[..n * no].chunks_exact(no) {
            for (g, &d) in db[..no].iter_mut().zip(row) {
                *g += d;
            }
        }
        if let Some(dx) = dx {
            gemm(&dy[..n * no], n, no, &params[..ni * no], ni, None, &mut dx[..n * ni]);
        }
    }
}

/// `y[n × m] = x[n × k] · a[k × m] (+ bias)`, all row-major.
fn gemm<T: Real>(x: &[T], n: usize, k: usize, a: &[T], m: usize, bias: Option<&[T]>, y: &mut [T]) {
    if n == 0 || m == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if let (true, Some(x), Some(a), Some(y)) = (has_avx2_fma(), as_f32(x), as_f32(a), as_f32_mut(y)) {
        let bias = bias.and_then(as_f32);
        if m.is_multiple_of(8) {
            // SAFETY: the CPU has AVX2 and FMA; the shapes are checked inside.
            unsafe { crate::mlp_avx2::gemm(x, n, k, a, m, bias, y, m) };
        } else {
            let (ap, bp, mp) = pad_columns(a, k, m, bias, 8);
            // SAFETY: as above.
            unsafe { crate::mlp_avx2::gemm(x, n, k, &ap, mp, bp.as_deref(), y, m) };
        }
        return;
    }
    if !m.is_multiple_of(OB) {
        let (ap, bp, mp) = pad_columns(a, k, m, bias, OB);
        gemm_dispatch(x, n, k, &ap, mp, bp.as_deref(), y, m);
    } else {
        gemm_dispatch(x, n, k, a, m, bias, y, m);
    }
}

/// `a` (`k × m`) and the bias with their columns padded with zeros to a
/// multiple of `to`, so the vector loop is always full (only the `m` real
/// columns are stored), and the padded width.
#[allow(clippy::type_complexity)]
fn pad_columns<T: Real>(a: &[T], k: usize, m: usize, bias: Option<&[T]>, to: usize) -> (Vec<T>, Option<Vec<T>>, usize) {
    let mp = m.div_ceil(to) * to;
    let mut ap = vec![T::ZERO; k * mp];
    for i in 0..k {
        ap[i * mp..i * mp + m].copy_from_slice(&a[i * m..(i + 1) * m]);
    }
    let bp = bias.map(|b| {
        let mut v = vec![T::ZERO; mp];
        v[..m].copy_from_slice(&b[..m]);
        v
    });
    (ap, bp, mp)
}

#[allow(clippy::too_many_arguments)]
fn gemm_dispatch<T: Real>(x: &[T], n: usize, k: usize, a: &[T], m: usize, bias: Option<&[T]>, y: &mut [T], ym: usize) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has the features `gemm_avx2` is compiled for.
        unsafe { gemm_avx2(x, n, k, a, m, bias, y, ym) };
        return;
    }
    gemm_impl::<T, false>(x, n, k, a, m, bias, y, ym)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx2<T: Real>(
    x: &[T],
    n: usize,
    k: usize,
    a: &[T],
    m: usize,
    bias: Option<&[T]>,
    y: &mut [T],
    ym: usize,
) {
    gemm_impl::<T, true>(x, n, k, a, m, bias, y, ym)
}

/// Samples per block.
const SB: usize = 4;
// `gemm_impl` zips exactly four sample rows.
const _: () = assert!(SB == 4);
/// Output columns per block (the vectorised dimension).
const OB: usize = 16;

/// The kernel: `m` is a multiple of [`OB`] (a's row stride), `ym <= m` the
/// columns of `y` stored. For each block of [`SB`] samples and each panel
/// of [`OB`] columns, the inner loop walks the panel's rows of `a` and the
/// samples' rows of `x` together (broadcasting one input of each sample)
/// and keeps the `SB × OB` accumulators in registers; nothing is copied or
/// allocated. A block past the end of the batch repeats the last sample
/// and stores nothing for it.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gemm_impl<T: Real, const FMA: bool>(
    x: &[T],
    n: usize,
    k: usize,
    a: &[T],
    m: usize,
    bias: Option<&[T]>,
    y: &mut [T],
    ym: usize,
) {
    let panels = m / OB;
    let a = &a[..k * m];
    let mut b0 = 0;
    while b0 < n {
        let sb = (n - b0).min(SB);
        let xr: [&[T]; SB] = std::array::from_fn(|s| {
            let b = (b0 + s).min(n - 1);
            &x[b * k..(b + 1) * k]
        });
        for p in 0..panels {
            let o0 = p * OB;
            if o0 >= ym {
                break;
            }
            let mut acc = [[T::ZERO; OB]; SB];
            for ((((row, &x0), &x1), &x2), &x3) in a.chunks_exact(m).zip(xr[0]).zip(xr[1]).zip(xr[2]).zip(xr[3]) {
                let r: [T; OB] = std::array::from_fn(|j| row[o0 + j]);
                let xv = [x0, x1, x2, x3];
                for s in 0..SB {
                    for j in 0..OB {
                        acc[s][j] = madd::<T, FMA>(r[j], xv[s], acc[s][j]);
                    }
                }
            }
            // The bias is added last. Element loops, not copy_from_slice
            // (a runtime-length copy is a memcpy call).
            let w = (ym - o0).min(OB);
            let bb: [T; OB] = match bias {
                Some(b) => std::array::from_fn(|j| b[o0 + j]),
                None => [T::ZERO; OB],
            };
            for (s, accs) in acc.iter().enumerate().take(sb) {
                let base = (b0 + s) * ym + o0;
                for ((d, &v), &bj) in y[base..base + w].iter_mut().zip(accs).zip(&bb) {
                    *d = v + bj;
                }
            }
        }
        b0 += SB;
    }
}

/// `dw[no × ni] += dyᵀ[no × n] · x[n × ni]`, summing over the batch in
/// sample order (so the orientation chosen does not change the result).
fn gemm_tn<T: Real>(dy: &[T], n: usize, no: usize, x: &[T], ni: usize, dw: &mut [T]) {
    if n == 0 || no == 0 || ni == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if let (true, Some(dy), Some(x), Some(dw)) = (has_avx2_fma(), as_f32(dy), as_f32(x), as_f32_mut(dw)) {
        // SAFETY: the CPU has AVX2 and FMA; the shapes are checked inside.
        unsafe { crate::mlp_avx2::gemm_tn(dy, n, no, x, ni, dw) };
        return;
    }
    if ni.is_multiple_of(IB) {
        gemm_tn_dispatch(dy, n, no, x, ni, dw, false);
    } else if no.is_multiple_of(IB) {
        // Vectorise over the outputs instead.
        gemm_tn_dispatch(dy, n, no, x, ni, dw, true);
    } else {
        let np = ni.div_ceil(IB) * IB;
        let mut xp = vec![T::ZERO; n * np];
        for b in 0..n {
            xp[b * np..b * np + ni].copy_from_slice(&x[b * ni..(b + 1) * ni]);
        }
        let mut dwp = vec![T::ZERO; no * np];
        gemm_tn_dispatch(dy, n, no, &xp, np, &mut dwp, false);
        for o in 0..no {
            for (g, &v) in dw[o * ni..(o + 1) * ni].iter_mut().zip(&dwp[o * np..o * np + ni]) {
                *g += v;
            }
        }
    }
}

fn gemm_tn_dispatch<T: Real>(dy: &[T], n: usize, no: usize, x: &[T], ni: usize, dw: &mut [T], over_outputs: bool) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has the features these are compiled for.
        unsafe {
            if over_outputs {
                gemm_tn_o_avx2(dy, n, no, x, ni, dw)
            } else {
                gemm_tn_i_avx2(dy, n, no, x, ni, dw)
            }
        };
        return;
    }
    if over_outputs {
        gemm_tn_o::<T, false>(dy, n, no, x, ni, dw)
    } else {
        gemm_tn_i::<T, false>(dy, n, no, x, ni, dw)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemm_tn_i_avx2<T: Real>(dy: &[T], n: usize, no: usize, x: &[T], ni: usize, dw: &mut [T]) {
    gemm_tn_i::<T, true>(dy, n, no, x, ni, dw)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemm_tn_o_avx2<T: Real>(dy: &[T], n: usize, no: usize, x: &[T], ni: usize, dw: &mut [T]) {
    gemm_tn_o::<T, true>(dy, n, no, x, ni, dw)
}

/// Rows of the non-vectorised dimension per block.
const SO: usize = 4;
/// Width of the vectorised dimension per block.
const IB: usize = 16;

/// Vectorised over inputs: `ni` is a multiple of [`IB`].
#[inline(always)]
fn gemm_tn_i<T: Real, const FMA: bool>(dy: &[T], n: usize, no: usize, x: &[T], ni: usize, dw: &mut [T]) {
    let mut o0 = 0;
    while o0 < no {
        let so = (no - o0).min(SO);
        let oi: [usize; SO] = std::array::from_fn(|s| (o0 + s).min(no - 1));
        let mut i0 = 0;
        while i0 < ni {
            let mut acc = [[T::ZERO; IB]; SO];
            for b in 0..n {
                let xs = &x[b * ni + i0..b * ni + i0 + IB];
                let xv: [T; IB] = std::array::from_fn(|j| xs[j]);
                let drow = &dy[b * no..(b + 1) * no];
                for s in 0..SO {
                    let d = drow[oi[s]];
                    for j in 0..IB {
                        acc[s][j] = madd::<T, FMA>(d, xv[j], acc[s][j]);
                    }
                }
            }
            for (s, accs) in acc.iter().enumerate().take(so) {
                for (g, &v) in dw[(o0 + s) * ni + i0..(o0 + s) * ni + i0 + IB].iter_mut().zip(accs) {
                    *g += v;
                }
            }
            i0 += IB;
        }
        o0 += SO;
    }
}

/// Vectorised over outputs: `no` is a multiple of [`IB`].
#[inline(always)]
fn gemm_tn_o<T: Real, const FMA: bool>(dy: &[T], n: usize, no: usize, x: &[T], ni: usize, dw: &mut [T]) {
    let mut i0 = 0;
    while i0 < ni {
        let si = (ni - i0).min(SO);
        let ii: [usize; SO] = std::array::from_fn(|s| (i0 + s).min(ni - 1));
        let mut o0 = 0;
        while o0 < no {
            let mut acc = [[T::ZERO; IB]; SO];
            for b in 0..n {
                let ds = &dy[b * no + o0..b * no + o0 + IB];
                let dv: [T; IB] = std::array::from_fn(|j| ds[j]);
                let xrow = &x[b * ni..(b + 1) * ni];
                for s in 0..SO {
                    let xv = xrow[ii[s]];
                    for j in 0..IB {
                        acc[s][j] = madd::<T, FMA>(dv[j], xv, acc[s][j]);
                    }
                }
            }
            for (s, accs) in acc.iter().enumerate().take(si) {
                for (j, &v) in accs.iter().enumerate() {
                    dw[(o0 + j) * ni + i0 + s] += v;
                }
            }
            o0 += IB;
        }
        i0 += SO;
    }
}

/// An elementwise activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    None,
    Relu,
    Sigmoid,
}

impl Activation {
    #[inline(always)]
    pub fn apply<T: Real>(self, v: T) -> T {
        match self {
            Activation::None => v,
            Activation::Relu => v.max(T::ZERO),
            Activation::Sigmoid => T::ONE / (T::ONE + (-v).exp()),
        }
    }

    /// The derivative, from the activation's *output* `y`.
    #[inline(always)]
    pub fn grad_from_output<T: Real>(self, y: T) -> T {
        match self {
            Activation::None => T::ONE,
            Activation::Relu => {
                if y > T::ZERO {
                    T::ONE
                } else {
                    T::ZERO
                }
            }
            Activation::Sigmoid => y * (T::ONE - y),
        }
    }
}

/// An MLP's shape: `inputs -> hidden^layers -> outputs`, the hidden
/// activation after every layer but the last.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpLayout {
    pub layers: Vec<Linear>,
    pub hidden: Activation,
    pub output: Activation,
}

impl MlpLayout {
    /// `hidden_layers` hidden layers of width `hidden_width` (ReLU).
    pub fn new(
        inputs: usize,
        hidden_width: usize,
        hidden_layers: usize,
        outputs: usize,
        output: Activation,
    ) -> MlpLayout {
        let mut layers = Vec::with_capacity(hidden_layers + 1);
        let mut prev = inputs;
        for _ in 0..hidden_layers {
            layers.push(Linear { inputs: prev, outputs: hidden_width });
            prev = hidden_width;
        }
        layers.push(Linear { inputs: prev, outputs });
        MlpLayout { layers, hidden: Activation::Relu, output }
    }

    pub fn inputs(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inputs)
    }

    pub fn outputs(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }

    pub fn param_count(&self) -> usize {
        self.layers.iter().map(|l| l.param_count()).sum()
    }

    /// Offset of layer `k`'s parameters.
    pub fn offset(&self, k: usize) -> usize {
        self.layers[..k].iter().map(|l| l.param_count()).sum()
    }

    /// Multiply-adds per sample (forward).
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.inputs * l.outputs).sum()
    }

    fn activation(&self, k: usize) -> Activation {
        if k + 1 == self.layers.len() {
            self.output
        } else {
            self.hidden
        }
    }
}

/// An MLP: a layout and its flat parameter vector (layer by layer).
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp<T> {
    pub layout: MlpLayout,
    pub params: Vec<T>,
}

/// What the forward pass keeps for the backward: each layer's activated
/// output (`n × width`), and scratch for the backward.
#[derive(Debug, Clone, Default)]
pub struct MlpActs<T> {
    pub outs: Vec<Vec<T>>,
    grad_a: Vec<T>,
    grad_b: Vec<T>,
}

impl<T: Real> MlpActs<T> {
    /// The network's output of the last forward pass.
    pub fn output(&self) -> &[T] {
        self.outs.last().map_or(&[], |v| v.as_slice())
    }
}

impl<T: Real> Mlp<T> {
    /// Xavier-uniform weights (`U(±sqrt(6 / (fan_in + fan_out)))`, as
    /// tiny-cuda-nn), zero biases, from the counter RNG keyed by
    /// `(seed, tag)`.
    pub fn init(layout: MlpLayout, seed: u64, tag: u64) -> Mlp<T> {
        let mut params = vec![T::ZERO; layout.param_count()];
        let mut off = 0;
        for (k, l) in layout.layers.iter().enumerate() {
            let s = (6.0 / (l.inputs + l.outputs) as f64).sqrt();
            for (j, p) in params[off..off + l.inputs * l.outputs].iter_mut().enumerate() {
                *p = T::from_f64((uniform(seed, Purpose::Init, [tag, k as u64, j as u64]) * 2.0 - 1.0) * s);
            }
            off += l.param_count();
        }
        Mlp { layout, params }
    }

    pub fn cast<U: Real>(&self) -> Mlp<U> {
        Mlp { layout: self.layout.clone(), params: self.params.iter().map(|&v| U::from_f64(v.to_f64())).collect() }
    }

    /// Forward over `n` samples `x` (`n × inputs`); the output is
    /// `acts.output()` (`n × outputs`).
    pub fn forward(&self, x: &[T], n: usize, acts: &mut MlpActs<T>) {
        let layers = &self.layout.layers;
        acts.outs.resize_with(layers.len(), Vec::new);
        let mut off = 0;
        for (k, l) in layers.iter().enumerate() {
            let p = &self.params[off..off + l.param_count()];
            off += l.param_count();
            let mut out = std::mem::take(&mut acts.outs[k]);
            out.resize(n * l.outputs, T::ZERO);
            {
                let input: &[T] = if k == 0 { x } else { &acts.outs[k - 1] };
                l.forward(p, input, &mut out, n);
            }
            let act = self.layout.activation(k);
            if act != Activation::None {
                for v in out.iter_mut() {
                    *v = act.apply(*v);
                }
            }
            acts.outs[k] = out;
        }
    }

    /// Backward: `d_out` is `∂L/∂output` (`n × outputs`, after the output
    /// activation). Adds the parameter gradient to `dparams` and, if given,
    /// writes `∂L/∂x` to `dx` (`n × inputs`).
    pub fn backward(
        &self,
        x: &[T],
        n: usize,
        acts: &mut MlpActs<T>,
        d_out: &[T],
        dx: Option<&mut [T]>,
        dparams: &mut [T],
    ) {
        let layers = &self.layout.layers;
        let last = layers.len() - 1;
        let mut g = std::mem::take(&mut acts.grad_a);
        let mut next = std::mem::take(&mut acts.grad_b);
        g.clear();
        let out_act = self.layout.output;
        g.extend(
            d_out[..n * layers[last].outputs]
                .iter()
                .zip(&acts.outs[last])
                .map(|(&d, &y)| d * out_act.grad_from_output(y)),
        );
        let mut dx = dx;
        for k in (0..=last).rev() {
            let l = layers[k];
            let off = self.layout.offset(k);
            let p = &self.params[off..off + l.param_count()];
            let dp = &mut dparams[off..off + l.param_count()];
            let input: &[T] = if k == 0 { x } else { &acts.outs[k - 1] };
            if k > 0 {
                next.clear();
                next.resize(n * l.inputs, T::ZERO);
                l.backward(p, input, &g, Some(&mut next), dp, n);
                let act = self.layout.hidden;
                for (d, &y) in next.iter_mut().zip(&acts.outs[k - 1]) {
                    *d *= act.grad_from_output(y);
                }
                std::mem::swap(&mut g, &mut next);
            } else {
                l.backward(p, input, &g, dx.take(), dp, n);
            }
        }
        acts.grad_a = g;
        acts.grad_b = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::check::{derivative, rel_error, FLOOR, TOLERANCE};

    fn rand_vec(n: usize, seed: u64) -> Vec<f64> {
        (0..n).map(|i| uniform(seed, Purpose::Init, [99, i as u64, 0]) * 2.0 - 1.0).collect()
    }

    #[test]
    fn kernel_matches_naive_and_both_paths_agree() {
        for &(n, k, m) in
            &[(7usize, 5usize, 3usize), (8, 32, 64), (13, 31, 17), (4, 64, 16), (9, 31, 32), (5, 32, 3), (1, 16, 16)]
        {
            let x = rand_vec(n * k, 1);
            let a = rand_vec(k * m, 2);
            let bias = rand_vec(m, 3);
            let mut y = vec![0.0; n * m];
            gemm(&x, n, k, &a, m, Some(&bias), &mut y);
            // The portable path (padded as gemm pads).
            let mp = m.div_ceil(OB) * OB;
            let mut ap = vec![0.0; k * mp];
            for i in 0..k {
                ap[i * mp..i * mp + m].copy_from_slice(&a[i * m..(i + 1) * m]);
            }
            let mut bp = bias.clone();
            bp.resize(mp, 0.0);
            let mut y2 = vec![0.0; n * m];
            gemm_impl::<f64, false>(&x, n, k, &ap, mp, Some(&bp), &mut y2, m);
            for b in 0..n {
                for o in 0..m {
                    let want: f64 = bias[o] + (0..k).map(|i| x[b * k + i] * a[i * m + o]).sum::<f64>();
                    assert!((y[b * m + o] - want).abs() < 1e-12 && (y2[b * m + o] - want).abs() < 1e-12);
                }
            }
            let dy = rand_vec(n * m, 4);
            let mut dw = vec![0.5; m * k];
            gemm_tn(&dy, n, m, &x, k, &mut dw);
            // Both orientations where both apply give identical bits.
            let mut dw_i = vec![0.5; m * k];
            let mut dw_o = vec![0.5; m * k];
            if k % IB == 0 && m % IB == 0 {
                gemm_tn_i::<f64, false>(&dy, n, m, &x, k, &mut dw_i);
                gemm_tn_o::<f64, false>(&dy, n, m, &x, k, &mut dw_o);
                assert_eq!(dw_i, dw_o);
            }
            for o in 0..m {
                for i in 0..k {
                    let want: f64 = 0.5 + (0..n).map(|b| dy[b * m + o] * x[b * k + i]).sum::<f64>();
                    assert!((dw[o * k + i] - want).abs() < 1e-12);
                }
            }
        }
    }

    /// Gradient check (f64) of an MLP with ReLU hidden layers and each
    /// output activation: loss = Σ g · mlp(x), for a fixed random g.
    #[test]
    fn gradient_matches_finite_differences() {
        for (t, act) in [Activation::None, Activation::Sigmoid].into_iter().enumerate() {
            let layout = MlpLayout::new(9, 20, 2, 5, act);
            let mut mlp: Mlp<f64> = Mlp::init(layout.clone(), 7, t as u64);
            // Non-zero biases so they matter.
            let nb = mlp.params.len();
            for (i, p) in mlp.params.iter_mut().enumerate() {
                *p += 0.05 * (uniform(3, Purpose::Init, [i as u64, 0, 0]) - 0.5);
            }
            let n = 11;
            let x = rand_vec(n * 9, 5);
            let g = rand_vec(n * 5, 6);
            let loss = |m: &Mlp<f64>, x: &[f64]| {
                let mut acts = MlpActs::default();
                m.forward(x, n, &mut acts);
                acts.output().iter().zip(&g).map(|(a, b)| a * b).sum::<f64>()
            };
            let mut acts = MlpActs::default();
            mlp.forward(&x, n, &mut acts);
            let mut dp = vec![0.0; nb];
            let mut dx = vec![0.0; n * 9];
            mlp.backward(&x, n, &mut acts, &g, Some(&mut dx), &mut dp);
            let mut worst = 0.0f64;
            for i in (0..nb).step_by(3) {
                let mut m = mlp.clone();
                let num = derivative(
                    |v| {
                        m.params[i] = v;
                        loss(&m, &x)
                    },
                    mlp.params[i],
                );
                worst = worst.max(rel_error(num, dp[i], FLOOR));
            }
            for i in 0..x.len() {
                let mut xi = x.clone();
                let num = derivative(
                    |v| {
                        xi[i] = v;
                        loss(&mlp, &xi)
                    },
                    x[i],
                );
                worst = worst.max(rel_error(num, dx[i], FLOOR));
            }
            eprintln!("gradcheck mlp ({act:?} output): worst relative error {worst:e}");
            assert!(worst < TOLERANCE, "{act:?}: worst relative error {worst:e}");
        }
    }

    /// The f32 AVX2 kernel gives the portable FMA path's bits, for widths
    /// that are and are not multiples of 8 and 16 and for short blocks.
    #[test]
    fn avx2_f32_kernel_gives_the_portable_fma_bits() {
        if !has_avx2_fma() {
            eprintln!("no AVX2+FMA here: nothing to compare");
            return;
        }
        for &(n, k, m) in &[
            (7usize, 5usize, 3usize),
            (8, 32, 64),
            (13, 31, 17),
            (4, 64, 16),
            (9, 31, 32),
            (5, 32, 3),
            (1, 16, 16),
            (25, 10, 1),
            (6, 16, 24),
        ] {
            let x: Vec<f32> = rand_vec(n * k, 1).iter().map(|&v| v as f32).collect();
            let a: Vec<f32> = rand_vec(k * m, 2).iter().map(|&v| v as f32).collect();
            let bias: Vec<f32> = rand_vec(m, 3).iter().map(|&v| v as f32).collect();
            for b in [Some(&bias[..]), None] {
                let mut fast = vec![0f32; n * m];
                gemm(&x, n, k, &a, m, b, &mut fast);
                let (ap, bp, mp) = pad_columns(&a, k, m, b, OB);
                let mut portable = vec![0f32; n * m];
                gemm_impl::<f32, true>(&x, n, k, &ap, mp, bp.as_deref(), &mut portable, m);
                assert_eq!(
                    fast.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    portable.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    "{n}x{k}x{m}"
                );
            }
        }
    }

    /// The f32 AVX2 weight-gradient kernel gives the portable FMA path's
    /// bits, for input widths that are and are not multiples of 8 and 16.
    #[test]
    fn avx2_f32_weight_gradient_gives_the_portable_fma_bits() {
        if !has_avx2_fma() {
            eprintln!("no AVX2+FMA here: nothing to compare");
            return;
        }
        for &(n, no, ni) in &[(7usize, 3usize, 32usize), (33, 32, 31), (5, 16, 10), (9, 1, 16), (4, 7, 24), (11, 13, 5)]
        {
            let dy: Vec<f32> = rand_vec(n * no, 4).iter().map(|&v| v as f32).collect();
            let x: Vec<f32> = rand_vec(n * ni, 5).iter().map(|&v| v as f32).collect();
            let start: Vec<f32> = rand_vec(no * ni, 6).iter().map(|&v| v as f32).collect();
            let mut fast = start.clone();
            gemm_tn(&dy, n, no, &x, ni, &mut fast);
            // The portable path, padded to whole vectors as it pads.
            let np = ni.div_ceil(IB) * IB;
            let mut xp = vec![0f32; n * np];
            for b in 0..n {
                xp[b * np..b * np + ni].copy_from_slice(&x[b * ni..(b + 1) * ni]);
            }
            let mut dwp = vec![0f32; no * np];
            gemm_tn_i::<f32, true>(&dy, n, no, &xp, np, &mut dwp);
            let mut portable = start.clone();
            for o in 0..no {
                for (g, &v) in portable[o * ni..(o + 1) * ni].iter_mut().zip(&dwp[o * np..o * np + ni]) {
                    *g += v;
                }
            }
            assert_eq!(
                fast.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                portable.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "{n}x{no}x{ni}"
            );
        }
    }
}
