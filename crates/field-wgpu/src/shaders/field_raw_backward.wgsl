// Backward of `field_color_input.wgsl` into the density network's raw
// output: ∂L/∂h_0 = ∂L/∂σ · σ (trunc_exp's backward, exp(min(h_0 - 1, 15)),
// is σ itself), ∂L/∂h_{1..G} = the colour input's gradient (the SH part
// is a constant).

struct Params {
    n: u32,
    geo: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> d_sigma: array<f32>;
@group(0) @binding(2) var<storage, read> sigma: array<f32>;
@group(0) @binding(3) var<storage, read> d_col_in: array<f32>;
@group(0) @binding(4) var<storage, read_write> d_raw: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, WG);
    if i >= p.n {
        return;
    }
    let dout = 1u + p.geo;
    let cin = p.geo + 16u;
    d_raw[i * dout] = d_sigma[i] * sigma[i];
    for (var c = 0u; c < p.geo; c++) {
        d_raw[i * dout + 1u + c] = d_col_in[i * cin + c];
    }
}
