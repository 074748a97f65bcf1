// Exclusive prefix sum of n u32 values in place, by one workgroup walking
// the array in chunks of 256 (a Hillis-Steele scan per chunk plus a running
// carry). Radix step 2 of 3: turns the digit-major histogram into each
// (digit, block)'s first output slot.

struct Params {
    n: u32,
}

const SCAN_WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;

var<workgroup> tmp: array<u32, 256>;
var<workgroup> carry: u32;

@compute @workgroup_size(SCAN_WG)
fn main(@builtin(local_invocation_index) lid: u32) {
    if lid == 0u {
        carry = 0u;
    }
    workgroupBarrier();
    let chunks = (p.n + SCAN_WG - 1u) / SCAN_WG;
    for (var c = 0u; c < chunks; c++) {
        let i = c * SCAN_WG + lid;
        var v = 0u;
        if i < p.n {
            v = data[i];
        }
        tmp[lid] = v;
        workgroupBarrier();
        for (var off = 1u; off < SCAN_WG; off <<= 1u) {
            var t = 0u;
            if lid >= off {
                t = tmp[lid - off];
            }
            workgroupBarrier();
            tmp[lid] += t;
            workgroupBarrier();
        }
        let base = carry;
        if i < p.n {
            data[i] = base + tmp[lid] - v;
        }
        workgroupBarrier();
        if lid == SCAN_WG - 1u {
            carry = base + tmp[lid];
        }
        workgroupBarrier();
    }
}
