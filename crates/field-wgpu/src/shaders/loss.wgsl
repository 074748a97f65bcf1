// Per-ray losses and their gradients (`loss::squared_error`,
// `loss::abs_error`): squared colour error with gradient 2 (C - C_gt) ·
// rgb_scale, and where the target depth is valid (finite and > 0) the
// absolute depth error with gradient sign(D - D_gt) · depth_scale (0 at the
// kink). The scales carry the batch means and the loss weights; the
// per-ray values are summed on the host (in f64, as the CPU).

struct Params {
    rays: u32,
    rgb_scale: f32,
    depth_scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
// Per ray: r, g, b, depth, accumulation (the renderer's output).
@group(0) @binding(1) var<storage, read> out: array<f32>;
@group(0) @binding(2) var<storage, read> target_rgb: array<f32>;
@group(0) @binding(3) var<storage, read> target_depth: array<f32>;
// Per ray: ∂L/∂(r, g, b), ∂L/∂depth.
@group(0) @binding(4) var<storage, read_write> ray_grad: array<f32>;
// Per ray: Σ_c (C_c - C_gt,c)², |D - D_gt| (0 without a valid depth).
@group(0) @binding(5) var<storage, read_write> ray_loss: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.rays {
        return;
    }
    let d0 = out[5u * r] - target_rgb[3u * r];
    let d1 = out[5u * r + 1u] - target_rgb[3u * r + 1u];
    let d2 = out[5u * r + 2u] - target_rgb[3u * r + 2u];
    ray_loss[2u * r] = d0 * d0 + d1 * d1 + d2 * d2;
    ray_grad[4u * r] = 2.0 * d0 * p.rgb_scale;
    ray_grad[4u * r + 1u] = 2.0 * d1 * p.rgb_scale;
    ray_grad[4u * r + 2u] = 2.0 * d2 * p.rgb_scale;
    let td = target_depth[r];
    var abs_err = 0.0;
    var gd = 0.0;
    if is_finite(td) && td > 0.0 {
        let dd = out[5u * r + 3u] - td;
        abs_err = abs(dd);
        if dd > 0.0 {
            gd = p.depth_scale;
        } else if dd < 0.0 {
            gd = -p.depth_scale;
        }
    }
    ray_loss[2u * r + 1u] = abs_err;
    ray_grad[4u * r + 3u] = gd;
}
