// Volume rendering backward (`render::render_backward`), one invocation per
// ray: with g_k = ∂L/∂w_k (through colour, depth and an optional direct
// ∂L/∂w), ∂L/∂σ_k = (g_k T_{k+1} - Σ_{i>k} g_i w_i) δ_k, the suffix summed
// back to front; ∂L/∂c_k = w_k ∂L/∂C.

struct Params {
    rays: u32,
    samples: u32,
    bg_r: f32,
    bg_g: f32,
    bg_b: f32,
    // Whether d_weights holds a direct ∂L/∂w (else it is not read).
    has_dw: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> sigma: array<f32>;
@group(0) @binding(2) var<storage, read> rgb: array<f32>;
@group(0) @binding(3) var<storage, read> t: array<f32>;
@group(0) @binding(4) var<storage, read> delta: array<f32>;
@group(0) @binding(5) var<storage, read> weights: array<f32>;
// Per ray: ∂L/∂(r, g, b), ∂L/∂depth.
@group(0) @binding(6) var<storage, read> ray_grad: array<f32>;
@group(0) @binding(7) var<storage, read> d_weights: array<f32>;
@group(0) @binding(8) var<storage, read_write> d_sigma: array<f32>;
@group(0) @binding(9) var<storage, read_write> d_rgb: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.rays {
        return;
    }
    let n = p.samples;
    let gc = vec3<f32>(ray_grad[4u * r], ray_grad[4u * r + 1u], ray_grad[4u * r + 2u]);
    let gd = ray_grad[4u * r + 3u];
    let bg = vec3<f32>(p.bg_r, p.bg_g, p.bg_b);
    // T_{k+1} = exp(-Σ_{j<=k} τ_j), front to back as the forward.
    var cum = 0.0;
    for (var i = 0u; i < n; i++) {
        let j = r * n + i;
        cum += sigma[j] * delta[j];
        d_sigma[j] = exp(-cum);
    }
    var suffix = 0.0;
    for (var i = 0u; i < n; i++) {
        let j = r * n + (n - 1u - i);
        let w = weights[j];
        var g = gd * t[j];
        for (var c = 0u; c < 3u; c++) {
            g += gc[c] * (rgb[3u * j + c] - bg[c]);
            d_rgb[3u * j + c] = w * gc[c];
        }
        if p.has_dw != 0u {
            g += d_weights[j];
        }
        let t_next = d_sigma[j];
        d_sigma[j] = (g * t_next - suffix) * delta[j];
        suffix += g * w;
    }
}
