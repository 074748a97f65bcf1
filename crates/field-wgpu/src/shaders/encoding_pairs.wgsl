#import grid
// Encoding backward, step 1 of 4: the (row, contribution) pairs of one
// level. Sample s's corner k is pair i = 8s + k: key = its row (relative to
// the level), value = i, and its trilinear weight at weights[i]. Sorting
// the pairs stably by key leaves each row's contributions in (sample,
// corner) order, the order the CPU adds them in.

struct Params {
    // Samples.
    n: u32,
    // The level.
    level: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
@group(0) @binding(2) var<storage, read> coords: array<f32>;
@group(0) @binding(3) var<storage, read_write> keys: array<u32>;
@group(0) @binding(4) var<storage, read_write> vals: array<u32>;
@group(0) @binding(5) var<storage, read_write> weights: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let s = linear_index(wid, nwg, lid, WG);
    if s >= p.n {
        return;
    }
    let x = vec3<f32>(coords[3u * s], coords[3u * s + 1u], coords[3u * s + 2u]);
    var c = corners(levels[p.level], x);
    for (var k = 0u; k < 8u; k++) {
        let i = 8u * s + k;
        keys[i] = c.rows[k];
        vals[i] = i;
        weights[i] = c.weights[k];
    }
}
