// The hash grid's corner lookup, shared by the encoding kernels: exactly
// `newton_field::encoding::corners_block` in f32. Level `l` has `res`
// cells per axis; a coordinate c lies in cell i = floor(clamp(c·res, 0,
// res-1)) at fraction c·res - i; θ (x) wraps, so corner `res` is corner 0.
// Dense levels index corner (x, y, z) as x + y(res+1) + z(res+1)²; hashed
// ones as (x ⊕ y·2654435761 ⊕ z·805459861) mod rows (u32 wrapping
// products). Corner k takes the upper neighbour in θ for bit 0 of k, in φ
// for bit 1, in u for bit 2; its weight is the product of the three 1-D
// weights in the order θ, φ, u (the CPU's order, so the same rounding).

struct Level {
    resolution: u32,
    dense: u32,
    // First row of the level in the table.
    offset: u32,
    rows: u32,
}

const PRIME_Y: u32 = 2654435761u;
const PRIME_Z: u32 = 805459861u;

struct Corners {
    // Rows relative to the level's offset.
    rows: array<u32, 8>,
    weights: array<f32, 8>,
}

fn corners(lv: Level, x: vec3<f32>) -> Corners {
    let res = lv.resolution;
    let rf = f32(res);
    let top = f32(res - 1u);
    var lo: vec3<u32>;
    var hi: vec3<u32>;
    var w1: vec3<f32>;
    for (var d = 0u; d < 3u; d++) {
        let q = x[d] * rf;
        let i = u32(min(max(q, 0.0), top));
        w1[d] = q - f32(i);
        lo[d] = i;
        hi[d] = i + 1u;
    }
    if hi.x == res {
        hi.x = 0u;
    }
    if lv.dense != 0u {
        let side = res + 1u;
        lo.y *= side;
        hi.y *= side;
        lo.z *= side * side;
        hi.z *= side * side;
    } else {
        lo.y *= PRIME_Y;
        hi.y *= PRIME_Y;
        lo.z *= PRIME_Z;
        hi.z *= PRIME_Z;
    }
    let w0 = vec3<f32>(1.0 - w1.x, 1.0 - w1.y, 1.0 - w1.z);
    let mask = lv.rows - 1u;
    var c: Corners;
    for (var k = 0u; k < 8u; k++) {
        let bx = (k & 1u) != 0u;
        let by = (k & 2u) != 0u;
        let bz = (k & 4u) != 0u;
        let a = select(lo.x, hi.x, bx);
        let b = select(lo.y, hi.y, by);
        let e = select(lo.z, hi.z, bz);
        if lv.dense != 0u {
            c.rows[k] = a + b + e;
        } else {
            c.rows[k] = (a ^ b ^ e) & mask;
        }
        c.weights[k] = select(w0.x, w1.x, bx) * select(w0.y, w1.y, by) * select(w0.z, w1.z, bz);
    }
    return c;
}
