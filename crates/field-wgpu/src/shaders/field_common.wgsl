// The field's activation and direction encoding (`Field::network_forward`),
// shared by `field_color_input.wgsl` and `march_forward.wgsl` (imported):
// the density σ = exp(min(h_0 - 1, 15)) from the density network's first
// raw output (nerfstudio's trunc_exp, clamped as the CPU), and the degree-4
// spherical harmonics of a unit direction with tiny-cuda-nn's constants
// and order (`sh::sh4`).

fn density_sigma(h0: f32) -> f32 {
    return exp(min(h0 - 1.0, 15.0));
}

fn sh4(d: vec3<f32>) -> array<f32, 16> {
    let x = d.x;
    let y = d.y;
    let z = d.z;
    let xy = x * y;
    let xz = x * z;
    let yz = y * z;
    let x2 = x * x;
    let y2 = y * y;
    let z2 = z * z;
    var s: array<f32, 16>;
    s[0] = 0.28209479177387814;
    s[1] = -0.48860251190291987 * y;
    s[2] = 0.48860251190291987 * z;
    s[3] = -0.48860251190291987 * x;
    s[4] = 1.0925484305920792 * xy;
    s[5] = -1.0925484305920792 * yz;
    s[6] = 0.94617469575755997 * z2 - 0.31539156525251999;
    s[7] = -1.0925484305920792 * xz;
    s[8] = 0.54627421529603959 * (x2 - y2);
    s[9] = 0.59004358992664352 * y * (-3.0 * x2 + y2);
    s[10] = 2.8906114426405538 * xy * z;
    s[11] = 0.45704579946446572 * y * (1.0 - 5.0 * z2);
    s[12] = 0.3731763325901154 * z * (5.0 * z2 - 3.0);
    s[13] = 0.45704579946446572 * x * (1.0 - 5.0 * z2);
    s[14] = 1.4453057213202769 * z * (x2 - y2);
    s[15] = 0.59004358992664352 * x * (-x2 + 3.0 * y2);
    return s;
}
