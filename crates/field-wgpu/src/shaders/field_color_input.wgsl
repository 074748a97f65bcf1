// Between the field's two networks (`Field::network_forward`): from the
// density network's raw output h (1 + G per sample) the density
// σ = exp(min(h_0 - 1, 15)) (nerfstudio's trunc_exp, clamped as the CPU),
// and the colour network's input [h_1..h_G, SH_4(ray direction)] with
// tiny-cuda-nn's degree-4 spherical harmonics (`sh::sh4`, same constants
// and order). When rendering with an occupancy grid, samples in empty cells
// get σ = 0 (their weight is then exactly 0, as if skipped).

struct Params {
    // Samples.
    n: u32,
    // Samples per ray (sample i is on ray i / samples).
    samples: u32,
    // G.
    geo: u32,
    // Ray of the first sample in `dirs`.
    ray_offset: u32,
    // Whether `keep` masks σ.
    masked: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> raw: array<f32>;
// Unit direction per ray.
@group(0) @binding(2) var<storage, read> dirs: array<f32>;
@group(0) @binding(3) var<storage, read_write> sigma: array<f32>;
// G + 16 per sample.
@group(0) @binding(4) var<storage, read_write> col_in: array<f32>;
// 1 where the sample is kept (read only when masked).
@group(0) @binding(5) var<storage, read> keep: array<u32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, WG);
    if i >= p.n {
        return;
    }
    let dout = 1u + p.geo;
    let cin = p.geo + 16u;
    var sg = exp(min(raw[i * dout] - 1.0, 15.0));
    if p.masked != 0u && keep[i] == 0u {
        sg = 0.0;
    }
    sigma[i] = sg;
    for (var c = 0u; c < p.geo; c++) {
        col_in[i * cin + c] = raw[i * dout + 1u + c];
    }
    let r = p.ray_offset + i / p.samples;
    let x = dirs[3u * r];
    let y = dirs[3u * r + 1u];
    let z = dirs[3u * r + 2u];
    let xy = x * y;
    let xz = x * z;
    let yz = y * z;
    let x2 = x * x;
    let y2 = y * y;
    let z2 = z * z;
    let o = i * cin + p.geo;
    col_in[o] = 0.28209479177387814;
    col_in[o + 1u] = -0.48860251190291987 * y;
    col_in[o + 2u] = 0.48860251190291987 * z;
    col_in[o + 3u] = -0.48860251190291987 * x;
    col_in[o + 4u] = 1.0925484305920792 * xy;
    col_in[o + 5u] = -1.0925484305920792 * yz;
    col_in[o + 6u] = 0.94617469575755997 * z2 - 0.31539156525251999;
    col_in[o + 7u] = -1.0925484305920792 * xz;
    col_in[o + 8u] = 0.54627421529603959 * (x2 - y2);
    col_in[o + 9u] = 0.59004358992664352 * y * (-3.0 * x2 + y2);
    col_in[o + 10u] = 2.8906114426405538 * xy * z;
    col_in[o + 11u] = 0.45704579946446572 * y * (1.0 - 5.0 * z2);
    col_in[o + 12u] = 0.3731763325901154 * z * (5.0 * z2 - 3.0);
    col_in[o + 13u] = 0.45704579946446572 * x * (1.0 - 5.0 * z2);
    col_in[o + 14u] = 1.4453057213202769 * z * (x2 - y2);
    col_in[o + 15u] = 0.59004358992664352 * x * (-x2 + 3.0 * y2);
}
