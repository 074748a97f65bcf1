#import composite
// Volume rendering forward (`render::render_forward`), one invocation per
// ray walking its samples front to back (`composite.wgsl`, imported),
// writing each sample's weight and the ray's colour, depth and
// accumulation.

struct Params {
    rays: u32,
    // Samples per ray.
    samples: u32,
    bg_r: f32,
    bg_g: f32,
    bg_b: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> sigma: array<f32>;
// 3 per sample.
@group(0) @binding(2) var<storage, read> rgb: array<f32>;
// Distance of each sample along its ray, and its bin length.
@group(0) @binding(3) var<storage, read> t: array<f32>;
@group(0) @binding(4) var<storage, read> delta: array<f32>;
@group(0) @binding(5) var<storage, read_write> weights: array<f32>;
// Per ray: r, g, b, depth, accumulation.
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let r = linear_index(wid, nwg, lid, WG);
    if r >= p.rays {
        return;
    }
    let n = p.samples;
    var ray = composite_new();
    for (var i = 0u; i < n; i++) {
        let j = r * n + i;
        weights[j] = composite_add(&ray, sigma[j], delta[j], t[j], vec3<f32>(rgb[3u * j], rgb[3u * j + 1u], rgb[3u * j + 2u]));
    }
    let c = composite_rgb(ray, vec3<f32>(p.bg_r, p.bg_g, p.bg_b));
    out[5u * r] = c.x;
    out[5u * r + 1u] = c.y;
    out[5u * r + 2u] = c.z;
    out[5u * r + 3u] = ray.depth;
    out[5u * r + 4u] = ray.acc;
}
