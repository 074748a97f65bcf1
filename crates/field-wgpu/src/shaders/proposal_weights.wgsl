// The proposal network's densities and volume-rendering weights
// (`Proposal::forward`'s activation, then `render::weights_forward`), one
// invocation per ray walking its samples front to back: from the network's
// raw output h (one per sample), σ_i = exp(min(h_i - 1, 15)) (0 for samples
// in cells the occupancy grid marks empty, when masked, as the CPU's
// `proposal_sigma` skips them), τ_i = σ_i δ_i and
// w_i = exp(-Σ_{j<i} τ_j) · -expm1(-τ_i).

struct Params {
    rays: u32,
    // Proposal samples per ray.
    samples: u32,
    // Whether `keep` masks σ.
    masked: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> raw: array<f32>;
@group(0) @binding(2) var<storage, read> delta: array<f32>;
// 1 where the sample is kept (read only when masked).
@group(0) @binding(3) var<storage, read> keep: array<u32>;
@group(0) @binding(4) var<storage, read_write> sigma: array<f32>;
@group(0) @binding(5) var<storage, read_write> weights: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.rays {
        return;
    }
    var cum = 0.0;
    for (var i = 0u; i < p.samples; i++) {
        let j = r * p.samples + i;
        var sg = exp(min(raw[j] - 1.0, 15.0));
        if p.masked != 0u && keep[j] == 0u {
            sg = 0.0;
        }
        sigma[j] = sg;
        let tau = sg * delta[j];
        weights[j] = exp(-cum) * -expm1(-tau);
        cum += tau;
    }
}
