// Dense layer forward (`mlp::Linear::forward` then the activation):
// y[b, o] = act(Σ_i W[o, i] x[b, i] + bias[o]), one invocation per (sample,
// output). The sum runs over i in order with fused multiply-adds, as the
// CPU's AVX2/FMA kernel; the bias is added last. W (outputs × inputs,
// row-major) then the bias sit at `offset` in the network's parameters.

struct Params {
    n: u32,
    inputs: u32,
    outputs: u32,
    // 0 none, 1 ReLU, 2 sigmoid.
    act: u32,
    offset: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> params: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let id = linear_index(wid, nwg, lid, WG);
    if id >= p.n * p.outputs {
        return;
    }
    let b = id / p.outputs;
    let o = id % p.outputs;
    let w = p.offset + o * p.inputs;
    let xb = b * p.inputs;
    var acc = 0.0;
    for (var i = 0u; i < p.inputs; i++) {
        acc = fma(params[w + i], x[xb + i], acc);
    }
    var v = acc + params[p.offset + p.inputs * p.outputs + o];
    if p.act == 1u {
        v = max(v, 0.0);
    } else if p.act == 2u {
        v = 1.0 / (1.0 + exp(-v));
    }
    y[id] = v;
}
