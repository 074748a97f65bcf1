#import sphere
// The samples of rays to render (`Field::render`'s, without jitter): the
// host sends the bins' midpoints t and lengths δ, either one list every ray
// shares (evenly spaced bins) or one value per sample of the chunk (bins
// drawn per ray from a proposal network's weights); invocation (ray, i)
// writes the sample's spherical coordinates (`sphere.wgsl`), its t and δ,
// and whether its occupancy cell is marked (1 when no grid is given).

struct Params {
    // Rays of this chunk.
    rays: u32,
    samples: u32,
    // Index of the chunk's first ray in origins / dirs.
    first_ray: u32,
    // Whether `occupancy` holds a grid (else every sample is kept).
    masked: u32,
    // Whether t_bins / delta_bins hold one value per sample of the chunk
    // (else `samples` values every ray shares).
    per_sample: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> origins: array<f32>;
@group(0) @binding(2) var<storage, read> dirs: array<f32>;
@group(0) @binding(3) var<storage, read> t_bins: array<f32>;
@group(0) @binding(4) var<storage, read> delta_bins: array<f32>;
// 4096 bits, cell c at bit c % 32 of word c / 32.
@group(0) @binding(5) var<storage, read> occupancy: array<u32>;
@group(0) @binding(6) var<storage, read_write> coords: array<f32>;
@group(0) @binding(7) var<storage, read_write> t: array<f32>;
@group(0) @binding(8) var<storage, read_write> delta: array<f32>;
@group(0) @binding(9) var<storage, read_write> keep: array<u32>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let id = linear_index(wid, nwg, lid, WG);
    if id >= p.rays * p.samples {
        return;
    }
    let r = p.first_ray + id / p.samples;
    let i = id % p.samples;
    let o = vec3<f32>(origins[3u * r], origins[3u * r + 1u], origins[3u * r + 2u]);
    let d = vec3<f32>(dirs[3u * r], dirs[3u * r + 1u], dirs[3u * r + 2u]);
    let k = select(i, id, p.per_sample != 0u);
    let ti = t_bins[k];
    let c = to_spherical(ray_point(o, d, ti));
    coords[3u * id] = c.x;
    coords[3u * id + 1u] = c.y;
    coords[3u * id + 2u] = c.z;
    t[id] = ti;
    delta[id] = delta_bins[k];
    var kept = 1u;
    if p.masked != 0u {
        let cell = cell_of(c);
        kept = (occupancy[cell / 32u] >> (cell % 32u)) & 1u;
    }
    keep[id] = kept;
}
