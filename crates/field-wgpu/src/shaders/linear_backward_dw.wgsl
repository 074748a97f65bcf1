// Dense layer backward to its parameters, stage 1 of 2: the batch is cut
// into chunks of `chunk` samples and invocation (c, q) sums parameter q's
// gradient over chunk c in sample order: dW[o, i] = Σ_b g[b, o] x[b, i]
// (fused multiply-adds, as the CPU), dbias[o] = Σ_b g[b, o]. Stage 2
// (`reduce_partials.wgsl`) adds the chunks in chunk order: a fixed order,
// so deterministic; with one chunk it is the CPU's order exactly.

struct Params {
    n: u32,
    inputs: u32,
    outputs: u32,
    chunk: u32,
    chunks: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> g: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
// chunks × (outputs · inputs + outputs).
@group(0) @binding(3) var<storage, read_write> partial: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let id = linear_index(wid, nwg, lid, WG);
    let weights = p.outputs * p.inputs;
    let count = weights + p.outputs;
    if id >= p.chunks * count {
        return;
    }
    let c = id / count;
    let q = id % count;
    let b0 = c * p.chunk;
    let b1 = min(b0 + p.chunk, p.n);
    var acc = 0.0;
    if q < weights {
        let o = q / p.inputs;
        let i = q % p.inputs;
        for (var b = b0; b < b1; b++) {
            acc = fma(g[b * p.outputs + o], x[b * p.inputs + i], acc);
        }
    } else {
        let o = q - weights;
        for (var b = b0; b < b1; b++) {
            acc += g[b * p.outputs + o];
        }
    }
    partial[id] = acc;
}
