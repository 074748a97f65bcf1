// The proposal loss of each ray and its backward into the proposal
// network's raw output (`Field::proposal_backward`), one invocation per
// ray, the CPU's arithmetic and order:
// 1. `loss::interlevel`: Σ_i max(0, w_i - W_i)² / (w_i + ε) over the field's
//    bins i (edges fine_s, weights fine_w, held constant), W_i the sum of
//    the proposal weights over the proposal bins from the one holding the
//    bin's start to the one holding its end; the prefix sums of the
//    proposal weights are kept as two running sums (cum[lo], cum[hi + 1]),
//    which add the same values in the same order as the CPU's table. The
//    gradient scale · ∂/∂W_i is spread over bins lo..=hi by a difference
//    array (in d_w) and a running sum.
// 2. `render::weights_backward`: ∂L/∂σ_k = (g_k T_{k+1} - Σ_{i>k} g_i w_i) δ_k.
// 3. trunc_exp's backward: ∂L/∂h = ∂L/∂σ · σ.
// Writes d_w (∂L/∂w of the proposal weights), d_raw, and each ray's
// unscaled loss.

struct Params {
    rays: u32,
    // The field's samples per ray (n).
    samples: u32,
    // The proposal's samples per ray (m).
    prop: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
// n + 1 edges and n weights per ray.
@group(0) @binding(1) var<storage, read> fine_s: array<f32>;
@group(0) @binding(2) var<storage, read> fine_w: array<f32>;
// m + 1 edges and m weights, densities and bin lengths per ray.
@group(0) @binding(3) var<storage, read> prop_s: array<f32>;
@group(0) @binding(4) var<storage, read> prop_w: array<f32>;
@group(0) @binding(5) var<storage, read> sigma: array<f32>;
@group(0) @binding(6) var<storage, read> delta: array<f32>;
@group(0) @binding(7) var<storage, read_write> d_w: array<f32>;
@group(0) @binding(8) var<storage, read_write> d_raw: array<f32>;
@group(0) @binding(9) var<storage, read_write> value: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.rays {
        return;
    }
    let n = p.samples;
    let m = p.prop;
    let f0 = r * (n + 1u);
    let q0 = r * (m + 1u);
    let w0 = r * m;
    for (var j = 0u; j < m; j++) {
        d_w[w0 + j] = 0.0;
    }
    var lo = 0u;
    var hi = 0u;
    // cum[lo] and cum[hi + 1], cum[j] = Σ_{k<j} w_k.
    var c_lo = 0.0;
    var c_hi = prop_w[w0];
    var total = 0.0;
    for (var i = 0u; i < n; i++) {
        let a = fine_s[f0 + i];
        let b = fine_s[f0 + i + 1u];
        while lo + 1u < m && prop_s[q0 + lo + 1u] <= a {
            c_lo += prop_w[w0 + lo];
            lo++;
        }
        while hi + 1u < m && prop_s[q0 + hi + 1u] <= b {
            hi++;
            c_hi += prop_w[w0 + hi];
        }
        var hi_c = hi;
        var top = c_hi;
        if lo > hi {
            hi_c = lo;
            top = c_lo + prop_w[w0 + lo];
        }
        let bound = top - c_lo;
        let w = fine_w[r * n + i];
        let excess = max(w - bound, 0.0);
        let denom = w + 1e-7;
        total += excess * excess / denom;
        let g = -2.0 * excess / denom * p.scale;
        d_w[w0 + lo] += g;
        if hi_c + 1u < m {
            d_w[w0 + hi_c + 1u] -= g;
        }
    }
    value[r] = total;
    var run = 0.0;
    for (var j = 0u; j < m; j++) {
        run += d_w[w0 + j];
        d_w[w0 + j] = run;
    }
    // T_{k+1} into d_raw, then back to front.
    var cum = 0.0;
    for (var j = 0u; j < m; j++) {
        cum += sigma[w0 + j] * delta[w0 + j];
        d_raw[w0 + j] = exp(-cum);
    }
    var suffix = 0.0;
    for (var i = 0u; i < m; i++) {
        let j = w0 + (m - 1u - i);
        let g = d_w[j];
        let d_sigma = (g * d_raw[j] - suffix) * delta[j];
        suffix += g * prop_w[j];
        d_raw[j] = d_sigma * sigma[j];
    }
}
