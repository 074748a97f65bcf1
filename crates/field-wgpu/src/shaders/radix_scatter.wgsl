// Radix step 3 of 3: each key moves to its digit's slot for its block plus
// its rank among the earlier keys of the block with the same digit, so
// equal digits keep their order (the sort is stable).

struct Params {
    n: u32,
    shift: u32,
    blocks: u32,
}

const RADIX_WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
@group(0) @binding(2) var<storage, read> vals_in: array<u32>;
// Scanned histogram.
@group(0) @binding(3) var<storage, read> hist: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> vals_out: array<u32>;

var<workgroup> digits: array<u32, 256>;

@compute @workgroup_size(RADIX_WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let block = wid.y * nwg.x + wid.x;
    let i = block * RADIX_WG + lid;
    let valid = block < p.blocks && i < p.n;
    var key = 0u;
    // 16 marks a slot past the end: it matches no digit.
    var d = 16u;
    if valid {
        key = keys_in[i];
        d = (key >> p.shift) & 15u;
    }
    digits[lid] = d;
    workgroupBarrier();
    if valid {
        var rank = 0u;
        for (var j = 0u; j < lid; j++) {
            if digits[j] == d {
                rank += 1u;
            }
        }
        let dst = hist[d * p.blocks + block] + rank;
        keys_out[dst] = key;
        vals_out[dst] = vals_in[i];
    }
}
