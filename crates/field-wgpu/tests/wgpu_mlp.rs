//! The MLP kernels against `crates/field/src/mlp.rs`, on the shapes of the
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
use newton_field::{
    reference::Activation, reference::Linear, reference::Mlp, reference::MlpActs, reference::MlpLayout,
};
use newton_field_wgpu::kernels::{MlpBuffers, MlpKernels};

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
    let layouts = [
        MlpLayout::new(32, 64, 1, 16, Activation::None),
        MlpLayout::new(31, 64, 2, 3, Activation::Sigmoid),
        MlpLayout::new(9, 20, 3, 5, Activation::None),
    ];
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
            assert_close(
                &format!("mlp {t} dparams (chunk {chunk})"),
                &got_dp,
                &want_dp,
                tol_dp,
                0.1 * common::scale(&want_dp),
                seed,
            );
        }
    }
}

/// The generated fused forward (`fused.rs`) against the CPU and against
/// the layer-by-layer kernels, every layer's activations: the same
/// arithmetic in the same order, so the same tolerance as the layer kernels
/// against the CPU, and the same bits as the layer kernels where the device
/// compiles both alike (reported, not required).
#[test]
fn wgpu_fused_mlp_forward_matches_cpu() {
    use newton_field_wgpu::kernels::{mlp_fusable, FusedMlp};
    let gpu = common::gpu();
    let seed = common::seed("wgpu_fused_mlp_forward_matches_cpu");
    let k = MlpKernels::new(&gpu).unwrap();
    let layouts = [
        MlpLayout::new(32, 64, 1, 16, Activation::None),
        MlpLayout::new(31, 64, 2, 3, Activation::Sigmoid),
        MlpLayout::new(9, 20, 3, 5, Activation::None),
    ];
    for (t, layout) in layouts.iter().enumerate() {
        assert!(mlp_fusable(layout));
        let n = 300 + 77 * t;
        let mut mlp: Mlp<f32> = Mlp::init(layout.clone(), seed, t as u64);
        let jitter = rand_vec(seed, 40 + t as u64, mlp.params.len(), -0.05, 0.05);
        for (p, j) in mlp.params.iter_mut().zip(&jitter) {
            *p += j;
        }
        let x = rand_vec(seed, 50 + t as u64, n * layout.inputs(), -1.0, 1.0);
        let mut acts = MlpActs::default();
        mlp.forward(&x, n, &mut acts);
        let want_out = acts.output().to_vec();
        let (pb, xb) = (gpu.upload_f32("params", &mlp.params), gpu.upload_f32("x", &x));
        let layered = MlpBuffers::new(&gpu, layout, n);
        let fused_bufs = MlpBuffers::new(&gpu, layout, n);
        let last_only = MlpBuffers::forward_only(&gpu, layout, n);
        let f = FusedMlp::new(&gpu, layout).unwrap();
        let mut enc = gpu.encoder();
        k.record_forward(&gpu, &mut enc, layout, &pb, &xb, n, &layered).unwrap();
        f.record_forward(&gpu, &mut enc, &pb, &xb, n, &fused_bufs).unwrap();
        f.record_forward(&gpu, &mut enc, &pb, &xb, n, &last_only).unwrap();
        gpu.submit(enc).unwrap();
        let mut same = true;
        for (l, lin) in layout.layers.iter().enumerate() {
            let a = gpu.read_f32(&layered.outs[l], n * lin.outputs).unwrap();
            let b = gpu.read_f32(&fused_bufs.outs[l], n * lin.outputs).unwrap();
            assert_close(
                &format!("fused mlp {t} layer {l} against the layer kernel"),
                &b,
                &a,
                1e-5,
                0.1 * common::scale(&a),
                seed,
            );
            same &= a == b;
        }
        let got = gpu.read_f32(fused_bufs.output().unwrap(), n * layout.outputs()).unwrap();
        assert_close(&format!("fused mlp {t} forward"), &got, &want_out, 1e-5, 0.1 * common::scale(&want_out), seed);
        let got_last = gpu.read_f32(last_only.output().unwrap(), n * layout.outputs()).unwrap();
        assert_close(
            &format!("fused mlp {t} forward (last layer only)"),
            &got_last,
            &want_out,
            1e-5,
            0.1 * common::scale(&want_out),
            seed,
        );
        eprintln!("fused mlp {t}: bit-identical to the layer kernels: {same}");
    }
}

/// The generated fused backward (`fused.rs`: ∂L/∂x through every layer in
/// one kernel, then the layer kernels' chunked weight gradients) against
/// the CPU, with the layer-by-layer path's tolerances, and against that
/// path (bit-identity reported).
#[test]
fn wgpu_fused_mlp_backward_matches_cpu() {
    use newton_field_wgpu::kernels::FusedMlp;
    let gpu = common::gpu();
    let seed = common::seed("wgpu_fused_mlp_backward_matches_cpu");
    let mut k = MlpKernels::new(&gpu).unwrap();
    let layouts = [
        MlpLayout::new(32, 64, 1, 16, Activation::None),
        MlpLayout::new(31, 64, 2, 3, Activation::Sigmoid),
        MlpLayout::new(9, 20, 3, 5, Activation::None),
    ];
    for (t, layout) in layouts.iter().enumerate() {
        let n = 500 + 97 * t;
        let mut mlp: Mlp<f32> = Mlp::init(layout.clone(), seed, t as u64);
        let jitter = rand_vec(seed, 40 + t as u64, mlp.params.len(), -0.05, 0.05);
        for (p, j) in mlp.params.iter_mut().zip(&jitter) {
            *p += j;
        }
        let x = rand_vec(seed, 50 + t as u64, n * layout.inputs(), -1.0, 1.0);
        let d_out = rand_vec(seed, 60 + t as u64, n * layout.outputs(), -1.0, 1.0);
        let mut acts = MlpActs::default();
        mlp.forward(&x, n, &mut acts);
        let mut want_dp = vec![0.0f32; mlp.params.len()];
        let mut want_dx = vec![0.0f32; n * layout.inputs()];
        mlp.backward(&x, n, &mut acts, &d_out, Some(&mut want_dx), &mut want_dp);
        let f = FusedMlp::new(&gpu, layout).unwrap();
        assert!(f.has_backward(), "lavapipe binds enough storage buffers");
        let (pb, xb, db) =
            (gpu.upload_f32("params", &mlp.params), gpu.upload_f32("x", &x), gpu.upload_f32("d_out", &d_out));
        for (chunk, tol_dp) in [(0usize, 2e-5), (128, 1e-4)] {
            k.chunk = chunk;
            let (mut fused, mut layered) = (MlpBuffers::new(&gpu, layout, n), MlpBuffers::new(&gpu, layout, n));
            let (dp_f, dx_f) = (gpu.zeros("dp", mlp.params.len()), gpu.zeros("dx", n * layout.inputs()));
            let (dp_l, dx_l) = (gpu.zeros("dp", mlp.params.len()), gpu.zeros("dx", n * layout.inputs()));
            let dp_nodx = gpu.zeros("dp", mlp.params.len());
            let mut enc = gpu.encoder();
            f.record_forward(&gpu, &mut enc, &pb, &xb, n, &fused).unwrap();
            f.record_backward(&gpu, &mut enc, &k, &pb, &xb, n, &mut fused, &db, Some(&dx_f), &dp_f).unwrap();
            f.record_backward(&gpu, &mut enc, &k, &pb, &xb, n, &mut fused, &db, None, &dp_nodx).unwrap();
            k.record_forward(&gpu, &mut enc, layout, &pb, &xb, n, &layered).unwrap();
            k.record_backward(&gpu, &mut enc, layout, &pb, &xb, n, &mut layered, &db, Some(&dx_l), &dp_l).unwrap();
            gpu.submit(enc).unwrap();
            let (gdx, gdp) =
                (gpu.read_f32(&dx_f, n * layout.inputs()).unwrap(), gpu.read_f32(&dp_f, mlp.params.len()).unwrap());
            assert_close(&format!("fused mlp {t} dx"), &gdx, &want_dx, 2e-5, 0.1 * common::scale(&want_dx), seed);
            assert_close(
                &format!("fused mlp {t} dparams (chunk {chunk})"),
                &gdp,
                &want_dp,
                tol_dp,
                0.1 * common::scale(&want_dp),
                seed,
            );
            assert_eq!(
                gpu.read_f32(&dp_nodx, mlp.params.len()).unwrap(),
                gdp,
                "the parameter gradient does not depend on dx being asked for"
            );
            let same = gdx == gpu.read_f32(&dx_l, n * layout.inputs()).unwrap()
                && gdp == gpu.read_f32(&dp_l, mlp.params.len()).unwrap();
            eprintln!("fused mlp {t} backward (chunk {chunk}): bit-identical to the layer kernels: {same}");
        }
    }
}
