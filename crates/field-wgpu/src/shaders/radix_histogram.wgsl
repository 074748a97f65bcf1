// Stable LSD radix sort of u32 keys with u32 values, 4 bits per pass; step
// 1 of 3 of a pass: each block of 256 keys counts its digits. Integer
// atomics on workgroup memory give exact counts, so this is deterministic.
// hist is digit-major: hist[digit · blocks + block].

struct Params {
    n: u32,
    shift: u32,
    blocks: u32,
}

const RADIX_WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> hist: array<u32>;

var<workgroup> counts: array<atomic<u32>, 16>;

@compute @workgroup_size(RADIX_WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let block = wid.y * nwg.x + wid.x;
    if lid < 16u {
        atomicStore(&counts[lid], 0u);
    }
    workgroupBarrier();
    let i = block * RADIX_WG + lid;
    if block < p.blocks && i < p.n {
        atomicAdd(&counts[(keys[i] >> p.shift) & 15u], 1u);
    }
    workgroupBarrier();
    if block < p.blocks && lid < 16u {
        hist[lid * p.blocks + block] = atomicLoad(&counts[lid]);
    }
}
