#import grid
// One level of the hash encoding into registers, shared by the kernels
// that fuse the encoding into a network (`encoding_mlp_forward.wgsl`,
// `march_forward.wgsl`; it imports `grid.wgsl`). The including kernel
// declares `levels`, `table` and the constant FEATURES. The arithmetic is
// `encoding_forward.wgsl`'s.

// Level `l`'s FEATURES features at `x`: the trilinear blend of its 8
// corner rows, summed in corner order. The loops have constant bounds and
// `acc` a constant size, so compilers unroll them and keep `acc` in
// registers.
fn encode_level(l: u32, x: vec3<f32>) -> array<f32, FEATURES> {
    let lv = levels[l];
    var c = corners(lv, x);
    var acc: array<f32, FEATURES>;
    for (var k = 0u; k < 8u; k++) {
        let r = (lv.offset + c.rows[k]) * FEATURES;
        let wk = c.weights[k];
        for (var j = 0u; j < FEATURES; j++) {
            acc[j] += wk * table[r + j];
        }
    }
    return acc;
}
