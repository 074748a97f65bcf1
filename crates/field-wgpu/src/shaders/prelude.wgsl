// Shared by every kernel (prepended by `Kernel::new`).

// Invocations per workgroup of the elementwise kernels (`context::WG`).
const WG: u32 = 64u;

// The linear index of an invocation over a 2-D grid of workgroups of
// `size` invocations (one grid dimension holds at most 65535 groups).
fn linear_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32, size: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * size + lid;
}

// WGSL has no isFinite: the exponent bits are all ones for inf and NaN.
fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// e^x - 1, accurate near 0 (WGSL has no expm1): a Taylor series for
// |x| < 0.5 (truncation below 3e-10 relative), exp(x) - 1 elsewhere.
fn expm1(x: f32) -> f32 {
    if abs(x) < 0.5 {
        var s = 1.0 + x / 10.0;
        s = 1.0 + x / 9.0 * s;
        s = 1.0 + x / 8.0 * s;
        s = 1.0 + x / 7.0 * s;
        s = 1.0 + x / 6.0 * s;
        s = 1.0 + x / 5.0 * s;
        s = 1.0 + x / 4.0 * s;
        s = 1.0 + x / 3.0 * s;
        s = 1.0 + x / 2.0 * s;
        return x * s;
    }
    return exp(x) - 1.0;
}
