#import grid
// Encoding backward, fast path (live mode; `Encoding::deterministic` off):
// one invocation per (sample, level) adds its 8 corners' contributions,
// trilinear weight times the sample's encoding gradient, straight into the
// table gradient with atomics, and marks the rows touched; no sort. WGSL
// has no float atomics, so each add is a compare-exchange loop on the
// f32's bits in an `atomic<u32>`. The order of the adds, and so the sum's
// rounding, depends on the schedule: the result varies in its last bits
// from run to run. Zero contributions are skipped (adding 0 changes
// nothing); their rows are still marked touched, as the CPU marks every
// corner's row.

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
// ∂L/∂encoding, L·F per sample, level-major.
@group(0) @binding(3) var<storage, read> d_enc: array<f32>;
// The table gradient's f32 bits.
@group(0) @binding(4) var<storage, read_write> grad: array<atomic<u32>>;
// One flag per table row.
@group(0) @binding(5) var<storage, read_write> touched: array<atomic<u32>>;

// grad[i] += v, atomically.
fn add_f32(i: u32, v: f32) {
    var old = atomicLoad(&grad[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grad[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            return;
        }
        old = r.old_value;
    }
}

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
    for (var k = 0u; k < 8u; k++) {
        let row = lv.offset + c.rows[k];
        if atomicLoad(&touched[row]) == 0u {
            atomicStore(&touched[row], 1u);
        }
        for (var j = 0u; j < f; j++) {
            let v = c.weights[k] * d_enc[base + j];
            if v != 0.0 {
                add_f32(row * f + j, v);
            }
        }
    }
}
