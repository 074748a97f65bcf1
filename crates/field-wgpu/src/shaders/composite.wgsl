// Front-to-back compositing of one ray (`render::render_forward`), shared
// by `render_forward.wgsl` and `march_forward.wgsl` (imported): τ_i =
// σ_i δ_i, T_i = exp(-Σ_{j<i} τ_j), α_i = -expm1(-τ_i), w_i = T_i α_i;
// colour Σ w c + (1 - Σ w) bg, depth Σ w t, accumulation Σ w. A sample
// with σ = 0, or behind a transmittance that is exactly 0, has weight
// exactly 0 and changes nothing.

struct Composite {
    // Σ τ of the samples so far.
    cum: f32,
    c: vec3<f32>,
    depth: f32,
    acc: f32,
}

fn composite_new() -> Composite {
    return Composite(0.0, vec3<f32>(0.0), 0.0, 0.0);
}

// Adds the sample (σ, δ, t, colour) behind those so far; returns its weight.
fn composite_add(s: ptr<function, Composite>, sigma: f32, delta: f32, t: f32, rgb: vec3<f32>) -> f32 {
    let tau = sigma * delta;
    let w = exp(-(*s).cum) * -expm1(-tau);
    (*s).c += w * rgb;
    (*s).depth += w * t;
    (*s).acc += w;
    (*s).cum += tau;
    return w;
}

// The ray's colour over the background `bg`.
fn composite_rgb(s: Composite, bg: vec3<f32>) -> vec3<f32> {
    let rest = 1.0 - s.acc;
    return s.c + rest * bg;
}
