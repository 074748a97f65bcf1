// The spherical parameterisation (`newton_field::sphere::to_spherical`):
// θ = atan2(z, x) / 2π wrapped into [0, 1), φ = asin(y / r) / π + 1/2,
// u = 1 / (1 + r); (0, 1/2, 1) at the origin. WGSL's atan2 and asin may be
// as coarse as 4096 ulp on Vulkan, a fifth of a cell of the finest grid
// level, so both are Cephes' single-precision polynomials here (about 2
// ulp where division and sqrt are exact).

const SPH_PI: f32 = 3.14159265358979323846;

// atan(x) for any x (Cephes atanf).
fn atan_acc(x: f32) -> f32 {
    let a = abs(x);
    var y = 0.0;
    var t = a;
    if a > 2.414213562373095 {
        y = 0.5 * SPH_PI;
        t = -1.0 / a;
    } else if a > 0.4142135623730950 {
        y = 0.25 * SPH_PI;
        t = (a - 1.0) / (a + 1.0);
    }
    let z = t * t;
    y += (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z * t + t;
    return select(y, -y, x < 0.0);
}

fn atan2_acc(y: f32, x: f32) -> f32 {
    if x == 0.0 {
        if y > 0.0 {
            return 0.5 * SPH_PI;
        }
        if y < 0.0 {
            return -0.5 * SPH_PI;
        }
        return 0.0;
    }
    let a = atan_acc(y / x);
    if x > 0.0 {
        return a;
    }
    return select(a - SPH_PI, a + SPH_PI, y >= 0.0);
}

// asin(x) for x in [-1, 1] (Cephes asinf).
fn asin_acc(x: f32) -> f32 {
    let a = abs(x);
    var z: f32;
    var t: f32;
    let big = a > 0.5;
    if big {
        z = 0.5 * (1.0 - a);
        t = sqrt(z);
    } else {
        z = a * a;
        t = a;
    }
    var r = ((((4.2163199048e-2 * z + 2.4181311049e-2) * z + 4.5470025998e-2) * z + 7.4953002686e-2) * z + 1.6666752422e-1) * z * t + t;
    if big {
        r = 0.5 * SPH_PI - (r + r);
    }
    return select(r, -r, x < 0.0);
}

// The point at distance t along the ray (o, d), per component as the CPU.
fn ray_point(o: vec3<f32>, d: vec3<f32>, t: f32) -> vec3<f32> {
    return vec3<f32>(o.x + d.x * t, o.y + d.y * t, o.z + d.z * t);
}

fn to_spherical(p: vec3<f32>) -> vec3<f32> {
    let r2 = p.x * p.x + p.y * p.y + p.z * p.z;
    if r2 <= 0.0 {
        return vec3<f32>(0.0, 0.5, 1.0);
    }
    let r = sqrt(r2);
    var theta = atan2_acc(p.z, p.x) / (2.0 * SPH_PI);
    if theta < 0.0 {
        theta += 1.0;
    }
    if theta >= 1.0 {
        theta = 0.0;
    }
    let s = clamp(p.y / r, -1.0, 1.0);
    let phi = asin_acc(s) / SPH_PI + 0.5;
    return vec3<f32>(theta, phi, 1.0 / (1.0 + r));
}

// The occupancy cell of spherical coordinates (`occupancy::cell_of`):
// min(floor(16 c), 15) per axis, cell i + 16 j + 256 k.
fn cell_of(c: vec3<f32>) -> u32 {
    let i = u32(clamp(c.x * 16.0, 0.0, 15.0));
    let j = u32(clamp(c.y * 16.0, 0.0, 15.0));
    let k = u32(clamp(c.z * 16.0, 0.0, 15.0));
    return i + 16u * (j + 16u * k);
}
