// After the sort: where each key's run of pairs starts and ends
// (start[key] = first index, end[key] = one past the last; both stay 0 for
// keys that do not occur, as the buffers are cleared first).

struct Params {
    n: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> start: array<u32>;
@group(0) @binding(3) var<storage, read_write> end: array<u32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, WG);
    if i >= p.n {
        return;
    }
    let k = keys[i];
    if i == 0u || keys[i - 1u] != k {
        start[k] = i;
    }
    if i == p.n - 1u || keys[i + 1u] != k {
        end[k] = i + 1u;
    }
}
