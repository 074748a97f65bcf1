#import grid
// Hash encoding forward (`GridLayout::encode_batch`): one invocation per
// (sample, level) writes that level's F features of the sample, the
// trilinear blend of its 8 corner rows (summed in corner order).

struct Params {
    // Samples.
    n: u32,
    levels: u32,
    features: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
// (θ, φ, u) per sample.
@group(0) @binding(2) var<storage, read> coords: array<f32>;
@group(0) @binding(3) var<storage, read> table: array<f32>;
// L·F per sample, level-major.
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let id = linear_index(wid, nwg, lid, WG);
    if id >= p.n * p.levels {
        return;
    }
    let s = id / p.levels;
    let l = id % p.levels;
    let lv = levels[l];
    let x = vec3<f32>(coords[3u * s], coords[3u * s + 1u], coords[3u * s + 2u]);
    var c = corners(lv, x);
    let f = p.features;
    let base = s * p.levels * f + l * f;
    for (var j = 0u; j < f; j++) {
        var acc = 0.0;
        for (var k = 0u; k < 8u; k++) {
            acc += c.weights[k] * table[(lv.offset + c.rows[k]) * f + j];
        }
        out[base + j] = acc;
    }
}
