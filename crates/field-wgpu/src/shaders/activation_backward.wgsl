// Through an activation, from its output y (`Activation::grad_from_output`):
// g = d · act'(y): none 1, ReLU [y > 0], sigmoid y (1 - y).

struct Params {
    n: u32,
    // 0 none, 1 ReLU, 2 sigmoid.
    act: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> d: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> g: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, WG);
    if i >= p.n {
        return;
    }
    var s = 1.0;
    if p.act == 1u {
        s = select(0.0, 1.0, y[i] > 0.0);
    } else if p.act == 2u {
        s = y[i] * (1.0 - y[i]);
    }
    g[i] = d[i] * s;
}
