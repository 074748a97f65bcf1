//! The device opens and buffers round-trip through a kernel.

mod common;

use newton_field_wgpu::kernels::Fill;
use newton_field_wgpu::{Kernel, FILL_WGSL};

#[test]
fn wgpu_context_round_trips_buffers() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_context_round_trips_buffers");
    // More than 65535 workgroups of 64: exercises the 2-D grid.
    let n = 65_536 * 64 + 77;
    let a = common::rand_vec(seed, 0, n, -1.0, 1.0);
    let buf = gpu.upload_f32("a", &a);
    let out = gpu.zeros("out", n);
    let k = Kernel::new(&gpu, "fill", FILL_WGSL, "main", 64).unwrap();
    let mut enc = gpu.encoder();
    k.record(&gpu, &mut enc, &Fill { n: n as u32, scale: 3.0 }, &[&buf, &out], n as u64).unwrap();
    gpu.submit(enc).unwrap();
    let got = gpu.read_f32(&out, n).unwrap();
    for i in 0..n {
        assert_eq!(got[i], a[i] * 3.0 + i as f32, "at {i}; seed {seed}");
    }
    assert_eq!(gpu.read_f32(&buf, n).unwrap(), a);
    let u = gpu.upload_u32("u", &[1, 2, 3]);
    assert_eq!(gpu.read_u32(&u, 3).unwrap(), vec![1, 2, 3]);
}

#[test]
fn wgpu_shader_errors_are_reported_not_panics() {
    let gpu = common::gpu();
    let err = Kernel::new(&gpu, "broken", "fn main( {", "main", 64).err().expect("a broken shader must fail");
    eprintln!("{err}");
    assert!(err.to_string().contains("broken"));
}
