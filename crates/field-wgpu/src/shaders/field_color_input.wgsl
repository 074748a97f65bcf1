#import field_common
// Between the field's two networks (`Field::network_forward`): from the
// density network's raw output h (1 + G per sample) the density σ, and
// the colour network's input [h_1..h_G, SH_4(ray direction)]
// (`field_common.wgsl`, imported). When rendering with an occupancy
// grid, samples in empty cells get σ = 0 (their weight is then exactly 0,
// as if skipped).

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
    var sg = density_sigma(raw[i * dout]);
    if p.masked != 0u && keep[i] == 0u {
        sg = 0.0;
    }
    sigma[i] = sg;
    for (var c = 0u; c < p.geo; c++) {
        col_in[i * cin + c] = raw[i * dout + 1u + c];
    }
    let r = p.ray_offset + i / p.samples;
    let sh = sh4(vec3<f32>(dirs[3u * r], dirs[3u * r + 1u], dirs[3u * r + 2u]));
    let o = i * cin + p.geo;
    for (var k = 0u; k < 16u; k++) {
        col_in[o + k] = sh[k];
    }
}
