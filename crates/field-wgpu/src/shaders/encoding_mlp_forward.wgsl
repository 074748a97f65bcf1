#import encode_level
// The hash encoding fused into a network's forward, for rendering
// (`GridLayout::encode_batch` then `Mlp::forward`): one invocation per
// sample encodes it level by level into registers and feeds them straight
// into the network's first layer; the encoded features are never written
// to memory. Unfused, the encoding kernel writes L·F floats per sample
// and the network's first layer reads them back: 8·L·F bytes per sample
// saved (256 bytes at 16 levels × 2 features), and one dispatch, and the
// encoding buffer (L·F floats per sample of a chunk) is not allocated.
//
// `fused_encoding.rs` completes this file for one grid and network: the
// lines `//@...` are replaced by generated code (the feature count, one
// output binding per layer, one `encode_level` call per level, and the
// layers as in `fused.rs`); `encode_level` is `encode_level.wgsl`'s. The
// arithmetic is `encoding_forward.wgsl`'s (per feature the 8 corners in
// order, `acc += w · t`) and the fused MLP forward's, so the values are
// those of the unfused kernels.

//@features

struct Params {
    // Samples.
    n: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
// (θ, φ, u) per sample.
@group(0) @binding(2) var<storage, read> coords: array<f32>;
@group(0) @binding(3) var<storage, read> table: array<f32>;
// The network's parameters.
@group(0) @binding(4) var<storage, read> w: array<f32>;
// Each layer's activated output, y0 at binding 5.
//@outputs

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let b = linear_index(wid, nwg, lid, WG);
    if b >= p.n {
        return;
    }
    let x = vec3<f32>(coords[3u * b], coords[3u * b + 1u], coords[3u * b + 2u]);
//@encode
//@layers
}
