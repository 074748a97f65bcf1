#import grid
#import encode_level
#import sphere
#import field_common
#import composite
// Fused ray marching for rendering (`Field::render_occupied`'s forward):
// one invocation marches one ray. For each of its samples it places the
// point at the bin's midpoint (`sphere.wgsl`), skips it when the
// occupancy grid marks its cell empty, evaluates the hash encoding
// (`encode_level.wgsl`), the density network, σ, the colour network on
// [h_1..h_G, SH_4(direction)] (`field_common.wgsl`; the SH once per ray)
// and composites it front to back (`composite.wgsl`), keeping everything
// in registers; it writes only the ray's outputs. The march stops once
// the transmittance is exactly 0. Both shortcuts are exact: such samples
// have weight exactly 0 on the unfused path (a skipped sample has σ = 0
// there), so the values are the unfused kernels' (the same arithmetic in
// the same order).
//
// Storage traffic saved per sample, against the unfused render (which
// already fuses the encoding into the density network), 4 bytes per value
// written and read back: the sample's coordinates (3), t and δ (2) and
// occupancy flag (1) from `render_samples.wgsl`, every density layer's
// output (D values in all: each written, then read by the next layer or
// the colour input), σ (1), the colour input (G + 16), every colour
// layer's output (C values, the last one being the rgb the compositing
// reads), each written and read once; and the sample's weight (written,
// not read): 60 + 8·(D + G + 16 + C) bytes per sample (1100 for the
// tests' field: D = 32 + 8, G = 7, C = 32 + 32 + 3; 1996 for
// density [64, 16] and colour [64, 64, 3] with G = 15). `march.rs`
// computes it per shape (`traffic_saved_per_sample`) and writes it into
// the generated header. Samples in empty cells or behind an opaque
// prefix read nothing from the table or the networks.
//
// `march.rs` completes this file for one grid and pair of networks: the
// lines `//@...` are replaced by generated code (the feature count, one
// `encode_level` call per level, and both networks' layers as in
// `fused.rs`, with their outputs in private arrays).

//@features

struct Params {
    // Rays of this chunk.
    rays: u32,
    samples: u32,
    // Index of the chunk's first ray in origins / dirs / out.
    first_ray: u32,
    // Whether `occupancy` holds a grid (else every sample is kept).
    masked: u32,
    // Whether t_bins / delta_bins hold one value per sample of the chunk
    // (else `samples` values every ray shares).
    per_sample: u32,
    bg_r: f32,
    bg_g: f32,
    bg_b: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
@group(0) @binding(2) var<storage, read> table: array<f32>;
// The density and the colour network's parameters.
@group(0) @binding(3) var<storage, read> w: array<f32>;
@group(0) @binding(4) var<storage, read> wc: array<f32>;
// 3 per ray (the whole call's rays); unit directions.
@group(0) @binding(5) var<storage, read> origins: array<f32>;
@group(0) @binding(6) var<storage, read> dirs: array<f32>;
// The bins' midpoints and lengths.
@group(0) @binding(7) var<storage, read> t_bins: array<f32>;
@group(0) @binding(8) var<storage, read> delta_bins: array<f32>;
// 4096 bits, cell c at bit c % 32 of word c / 32 (read only when masked).
@group(0) @binding(9) var<storage, read> occupancy: array<u32>;
// Per ray of the call: r, g, b, depth, accumulation, samples evaluated.
@group(0) @binding(10) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let ray_j = linear_index(wid, nwg, lid, WG);
    if ray_j >= p.rays {
        return;
    }
    let ray_r = p.first_ray + ray_j;
    let orig = vec3<f32>(origins[3u * ray_r], origins[3u * ray_r + 1u], origins[3u * ray_r + 2u]);
    let dir = vec3<f32>(dirs[3u * ray_r], dirs[3u * ray_r + 1u], dirs[3u * ray_r + 2u]);
    let sh = sh4(dir);
    var ray = composite_new();
    var evaluated = 0u;
    for (var i = 0u; i < p.samples; i++) {
        if exp(-ray.cum) == 0.0 {
            break;
        }
        let k = select(i, ray_j * p.samples + i, p.per_sample != 0u);
        let ti = t_bins[k];
        let x = to_spherical(ray_point(orig, dir, ti));
        if p.masked != 0u {
            let cell = cell_of(x);
            if ((occupancy[cell / 32u] >> (cell % 32u)) & 1u) == 0u {
                continue;
            }
        }
        evaluated += 1u;
//@encode
//@density
//@color
    }
    let c = composite_rgb(ray, vec3<f32>(p.bg_r, p.bg_g, p.bg_b));
    let base = 6u * ray_r;
    out[base] = c.x;
    out[base + 1u] = c.y;
    out[base + 2u] = c.z;
    out[base + 3u] = ray.depth;
    out[base + 4u] = ray.acc;
    out[base + 5u] = f32(evaluated);
}
