// Adam (`newton_field::adam`, tiny-cuda-nn's form):
// m ← β1 m + (1-β1) g, v ← β2 v + (1-β2) g², p ← p - lr_k m / (sqrt(v) + ε),
// with lr_k = lr · sqrt(1-β2^k) / (1-β1^k). Each update clears the
// gradient it used (the CPU's `FieldGrads::clear`).
//
// adam_dense: every value of an MLP, k the global step (lr is lr_k,
// computed on the host in f64 as the CPU does).
// adam_rows: lazy sparse update of a hash table: only rows flagged
// touched move, each with its own step count k (incremented here) and
// lr_k = lr · corr[k - 1] (corr from the host in f64, rounded to f32).

struct Params {
    // Values (dense) or rows (rows).
    count: u32,
    // Values per row (rows).
    features: u32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    lr: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read_write> m: array<f32>;
@group(0) @binding(3) var<storage, read_write> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad: array<f32>;
@group(0) @binding(5) var<storage, read_write> touched: array<u32>;
@group(0) @binding(6) var<storage, read_write> row_steps: array<u32>;
// sqrt(1 - β2^k) / (1 - β1^k) at index k - 1.
@group(0) @binding(7) var<storage, read> corr: array<f32>;

fn update(i: u32, lr: f32) {
    let g = grad[i];
    let mi = p.beta1 * m[i] + (1.0 - p.beta1) * g;
    let vi = p.beta2 * v[i] + (1.0 - p.beta2) * g * g;
    m[i] = mi;
    v[i] = vi;
    param[i] -= lr * mi / (sqrt(vi) + p.eps);
    grad[i] = 0.0;
}

@compute @workgroup_size(WG)
fn adam_dense(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, WG);
    if i >= p.count {
        return;
    }
    update(i, p.lr);
}

@compute @workgroup_size(WG)
fn adam_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.count || touched[r] == 0u {
        return;
    }
    let k = row_steps[r] + 1u;
    row_steps[r] = k;
    touched[r] = 0u;
    let lr = p.lr * corr[k - 1u];
    for (var j = 0u; j < p.features; j++) {
        update(r * p.features + j, lr);
    }
}
