#import sphere
// Training's occupancy statistic (`FieldGrads::cell_max`): per occupancy
// cell the largest volume-rendering weight of the batch's samples whose
// midpoint falls in it (samples of weight 0 are ignored, as the CPU's). The
// weights are non-negative, so their bits order as the values do, and an
// integer atomicMax gives the exact maximum in any order: deterministic.

struct Params {
    // Samples.
    n: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> coords: array<f32>;
@group(0) @binding(2) var<storage, read> weights: array<f32>;
// 4096 cells, the bits of an f32 each.
@group(0) @binding(3) var<storage, read_write> cells: array<atomic<u32>>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = linear_index(wid, nwg, lid, WG);
    if i >= p.n {
        return;
    }
    let w = weights[i];
    if w > 0.0 {
        let c = vec3<f32>(coords[3u * i], coords[3u * i + 1u], coords[3u * i + 2u]);
        atomicMax(&cells[cell_of(c)], bitcast<u32>(w));
    }
}
