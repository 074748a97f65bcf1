// Encoding backward, last step: one invocation per row of the level sums
// its run of sorted pairs in order (sample, then corner: the CPU's order),
// weight times the sample's encoding gradient, adds the sums to the table
// gradient and marks the row touched. No float atomics; a row hit by many
// samples is summed serially by one invocation.

struct Params {
    // Rows of the level.
    rows: u32,
    features: u32,
    // First row of the level in the table.
    offset: u32,
    // The level.
    level: u32,
    // Values per sample in d_enc (L·F).
    stride: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> start: array<u32>;
@group(0) @binding(2) var<storage, read> end: array<u32>;
// Pair indices 8s + k, sorted by row.
@group(0) @binding(3) var<storage, read> vals: array<u32>;
@group(0) @binding(4) var<storage, read> weights: array<f32>;
@group(0) @binding(5) var<storage, read> d_enc: array<f32>;
@group(0) @binding(6) var<storage, read_write> grad: array<f32>;
// One flag per table row.
@group(0) @binding(7) var<storage, read_write> touched: array<u32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.rows {
        return;
    }
    let a = start[r];
    let b = end[r];
    if b <= a {
        return;
    }
    let f = p.features;
    let row = p.offset + r;
    for (var j = 0u; j < f; j++) {
        var acc = 0.0;
        for (var i = a; i < b; i++) {
            let pair = vals[i];
            acc += weights[pair] * d_enc[(pair / 8u) * p.stride + p.level * f + j];
        }
        grad[row * f + j] += acc;
    }
    touched[row] = 1u;
}
