// The mip-NeRF 360 distortion loss of each ray (`loss::distortion`), one
// invocation per ray, the CPU's prefix-sum form and order:
// Σ_{i,j} w_i w_j |m_i - m_j| + 1/3 Σ_i w_i² (s_{i+1} - s_i), m_i the bin
// midpoints in the normalised coordinate s. Writes scale · ∂/∂w per sample
// (the render backward's direct weight gradient) and the unscaled value
// per ray.

struct Params {
    rays: u32,
    samples: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> weights: array<f32>;
// n + 1 edges per ray.
@group(0) @binding(2) var<storage, read> s_edges: array<f32>;
@group(0) @binding(3) var<storage, read_write> d_weights: array<f32>;
@group(0) @binding(4) var<storage, read_write> value: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.rays {
        return;
    }
    let n = p.samples;
    let w0 = r * n;
    let e0 = r * (n + 1u);
    let third = 1.0 / 3.0;
    var w_total = 0.0;
    var wm_total = 0.0;
    for (var i = 0u; i < n; i++) {
        let m = 0.5 * (s_edges[e0 + i] + s_edges[e0 + i + 1u]);
        let w = weights[w0 + i];
        w_total += w;
        wm_total += w * m;
    }
    var w_before = 0.0;
    var wm_before = 0.0;
    var pair = 0.0;
    var uni = 0.0;
    for (var i = 0u; i < n; i++) {
        let w = weights[w0 + i];
        let m = 0.5 * (s_edges[e0 + i] + s_edges[e0 + i + 1u]);
        let width = s_edges[e0 + i + 1u] - s_edges[e0 + i];
        let w_after = w_total - w_before - w;
        let wm_after = wm_total - wm_before - w * m;
        let spread = (m * w_before - wm_before) + (wm_after - m * w_after);
        pair += w * (m * w_before - wm_before);
        uni += w * w * width;
        d_weights[w0 + i] = p.scale * (2.0 * spread + 2.0 * third * w * width);
        w_before += w;
        wm_before += w * m;
    }
    value[r] = 2.0 * pair + third * uni;
}
