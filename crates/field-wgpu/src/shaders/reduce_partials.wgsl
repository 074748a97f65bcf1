// Stage 2 of a chunked reduction: dst[offset + q] += Σ_c partial[c · count
// + q], chunks in order.

struct Params {
    count: u32,
    chunks: u32,
    offset: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> partial: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let q = linear_index(wid, nwg, lid, WG);
    if q >= p.count {
        return;
    }
    var s = 0.0;
    for (var c = 0u; c < p.chunks; c++) {
        s += partial[c * p.count + q];
    }
    dst[p.offset + q] += s;
}
