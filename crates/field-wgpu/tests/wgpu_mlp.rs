//! The MLP kernels against `newton_field::mlp`, on the shapes of the
//! field's density (encoding → 64 → 1 + G, no output activation) and colour
//! (G + 16 → 64 → 64 → 3, sigmoid) networks and an odd-sized one.
//!
//! Tolerances: relative error with a floor of a tenth of the largest value
//! (sums of many terms cancel; their rounding is that of the partial
//! sums): forward 1e-5, input gradient 2e-5, parameter gradient 2e-5 with
//! one chunk (the CPU's order) and 1e-4 with chunks of 128 samples (the
//! batch sum reordered). The sums run in the CPU's order with fused
//! multiply-adds; lavapipe and the CPU still differ by an ulp here and
//! there (where one side fuses and the other does not).

mod common;

use common::{assert_close, rand_vec};
use newton_field::mlp::{Activation, Linear, Mlp, MlpActs, MlpLayout};
use newton_field_wgpu::mlp::{MlpBuffers, MlpKernels};

#[test]
fn wgpu_linear_forward_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_linear_forward_matches_cpu");
    let k = MlpKernels::new(&gpu).unwrap();
    for (t, &(n, ni, no)) in [(500usize, 32usize, 64usize), (333, 31, 17), (77, 64, 3)].iter().enumerate() {
        let l = Linear { inputs: ni, outputs: no };
        let params = rand_vec(seed, 1 + t as u64, l.param_count(), -0.5, 0.5);
        let x = rand_vec(seed, 10 + t as u64, n * ni, -1.0, 1.0);
        let mut lin = vec![0.0f32; n * no];
        l.forward(&params, &x, &mut lin, n);
        let pb = gpu.upload_f32("params", &params);
        let xb = gpu.upload_f32("x", &x);
        for act in [Activation::None, Activation::Relu, Activation::Sigmoid] {
            let want: Vec<f32> = lin.iter().map(|&v| act.apply(v)).collect();
            let y = gpu.zeros("y", n * no);
            let mut enc = gpu.encoder();
            k.record_linear_forward(&gpu, &mut enc, l, 0, act, &pb, &xb, &y, n).unwrap();
            gpu.submit(enc).unwrap();
            let got = gpu.read_f32(&y, n * no).unwrap();
            assert_close(&format!("linear {ni}->{no} {act:?}"), &got, &want, 1e-5, 0.1 * common::scale(&want), seed);
        }
    }
}

#[test]
fn wgpu_mlp_forward_and_backward_match_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_mlp_forward_and_backward_match_cpu");
    let mut k = MlpKernels::new(&gpu).unwrap();
    let layouts = [MlpLayout::new(32, 64, 1, 16, Activation::None), MlpLayout::new(31, 64, 2, 3, Activation::Sigmoid), MlpLayout::new(9, 20, 3, 5, Activation::None)];
    for (t, layout) in layouts.iter().enumerate() {
        let n = 700 + 131 * t;
        let mut mlp: Mlp<f32> = Mlp::init(layout.clone(), seed, t as u64);
        // Non-zero biases so they matter.
        let jitter = rand_vec(seed, 40 + t as u64, mlp.params.len(), -0.05, 0.05);
        for (p, j) in mlp.params.iter_mut().zip(&jitter) {
            *p += j;
        }
        let x = rand_vec(seed, 50 + t as u64, n * layout.inputs(), -1.0, 1.0);
        let d_out = rand_vec(seed, 60 + t as u64, n * layout.outputs(), -1.0, 1.0);
        let mut acts = MlpActs::default();
        mlp.forward(&x, n, &mut acts);
        let want_out = acts.output().to_vec();
        let mut want_dp = vec![0.0f32; mlp.params.len()];
        let mut want_dx = vec![0.0f32; n * layout.inputs()];
        mlp.backward(&x, n, &mut acts, &d_out, Some(&mut want_dx), &mut want_dp);

        let pb = gpu.upload_f32("params", &mlp.params);
        let xb = gpu.upload_f32("x", &x);
        let db = gpu.upload_f32("d_out", &d_out);
        let mut bufs = MlpBuffers::new(&gpu, layout, n);
        for (chunk, tol_dp) in [(0usize, 2e-5), (128, 1e-4)] {
            k.chunk = chunk;
            let dp = gpu.zeros("dparams", mlp.params.len());
            let dx = gpu.zeros("dx", n * layout.inputs());
            let t0 = std::time::Instant::now();
            let mut enc = gpu.encoder();
            k.record_forward(&gpu, &mut enc, layout, &pb, &xb, n, &bufs).unwrap();
            k.record_backward(&gpu, &mut enc, layout, &pb, &xb, n, &mut bufs, &db, Some(&dx), &dp).unwrap();
            gpu.submit(enc).unwrap();
            let got_out = gpu.read_f32(bufs.output().unwrap(), n * layout.outputs()).unwrap();
            eprintln!("layout {t}, {n} samples, chunk {chunk}: forward + backward {:?}", t0.elapsed());
            assert_close(&format!("mlp {t} forward"), &got_out, &want_out, 1e-5, 0.1 * common::scale(&want_out), seed);
            let got_dx = gpu.read_f32(&dx, n * layout.inputs()).unwrap();
            assert_close(&format!("mlp {t} dx"), &got_dx, &want_dx, 2e-5, 0.1 * common::scale(&want_dx), seed);
            let got_dp = gpu.read_f32(&dp, mlp.params.len()).unwrap();
            assert_close(&format!("mlp {t} dparams (chunk {chunk})"), &got_dp, &want_dp, tol_dp, 0.1 * common::scale(&want_dp), seed);
        }
    }
}
