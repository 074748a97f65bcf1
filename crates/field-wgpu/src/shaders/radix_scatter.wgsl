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
// Per (digit, sub-block of 16 keys): the count, then the count in the
// block's earlier sub-blocks.
var<workgroup> sub: array<u32, 256>;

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
    // The rank among the block's earlier keys of the same digit, in two
    // levels (sub-blocks of 16) rather than by scanning all earlier keys.
    let dg = lid / 16u;
    let sb = lid % 16u;
    var c = 0u;
    for (var j = 0u; j < 16u; j++) {
        if digits[sb * 16u + j] == dg {
            c += 1u;
        }
    }
    sub[dg * 16u + sb] = c;
    workgroupBarrier();
    if lid < 16u {
        var run = 0u;
        for (var k = 0u; k < 16u; k++) {
            let v = sub[lid * 16u + k];
            sub[lid * 16u + k] = run;
            run += v;
        }
    }
    workgroupBarrier();
    if valid {
        let mine = lid / 16u;
        var rank = sub[d * 16u + mine];
        for (var j = mine * 16u; j < lid; j++) {
            if digits[j] == d {
                rank += 1u;
            }
        }
        let dst = hist[d * p.blocks + block] + rank;
        keys_out[dst] = key;
        vals_out[dst] = vals_in[i];
    }
}
