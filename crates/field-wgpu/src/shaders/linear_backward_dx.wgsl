// Dense layer backward to its input (`Linear::backward`'s dx = dy W, then
// `Mlp::backward`'s hidden-activation factor): dx[b, i] = (Σ_o g[b, o]
// W[o, i]) · act'(y_prev[b, i]), one invocation per (sample, input), o in
// order with fused multiply-adds as the CPU.

struct Params {
    n: u32,
    inputs: u32,
    outputs: u32,
    offset: u32,
    // Activation whose derivative (from y_prev) multiplies dx: 0 none
    // (y_prev unused), 1 ReLU, 2 sigmoid.
    act: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> params: array<f32>;
// ∂L/∂(pre-activation output), n × outputs.
@group(0) @binding(2) var<storage, read> g: array<f32>;
// The previous layer's activated output (this layer's input), n × inputs.
@group(0) @binding(3) var<storage, read> y_prev: array<f32>;
@group(0) @binding(4) var<storage, read_write> dx: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let id = linear_index(wid, nwg, lid, WG);
    if id >= p.n * p.inputs {
        return;
    }
    let b = id / p.inputs;
    let i = id % p.inputs;
    let gb = b * p.outputs;
    var acc = 0.0;
    for (var o = 0u; o < p.outputs; o++) {
        acc = fma(params[p.offset + o * p.inputs + i], g[gb + o], acc);
    }
    if p.act == 1u {
        acc *= select(0.0, 1.0, y_prev[id] > 0.0);
    } else if p.act == 2u {
        acc *= y_prev[id] * (1.0 - y_prev[id]);
    }
    dx[id] = acc;
}
