//! Volume rendering and the losses against `crates/field/src/render.rs` and
//! `crates/field/src/loss.rs`.
//!
//! Tolerances: render forward 2e-5 (weights) and 5e-5 (colour, depth,
//! accumulation: sums over 48 samples) relative with a floor of 1e-3 of the
//! largest value; render backward
//! (∂L/∂σ, ∂L/∂c) 1e-4 relative with a floor of a tenth of the largest
//! value (the suffix sums cancel); losses and their gradients 1e-6
//! relative (a handful of operations, the same ones as the CPU). The
//! exponentials are the device's `exp` (Vulkan allows a few ulps) and our
//! own `expm1`. Distortion: value and gradient 2e-5 relative with a floor
//! of 1e-3 of the largest value (prefix sums over 48 bins that cancel).

mod common;

use common::{assert_close, rand, rand_vec, scale};
use newton_field::{reference::abs_error, reference::distortion, reference::squared_error};
use newton_field::{reference::render_backward, reference::render_forward, reference::RayGrad};
use newton_field_wgpu::kernels::{valid_depth, Distortion, Loss, LossScales};
use newton_field_wgpu::kernels::{RaySamples, Render, RAY_GRAD, RAY_OUT};

struct Batch {
    rays: usize,
    n: usize,
    sigma: Vec<f32>,
    rgb: Vec<f32>,
    t: Vec<f32>,
    delta: Vec<f32>,
}

/// Densities from empty to opaque (some exactly 0, some tiny so τ ≪ 1,
/// some huge), colours in [0, 1], ascending bins.
fn batch(seed: u64, rays: usize, n: usize) -> Batch {
    let mut sigma = rand_vec(seed, 1, rays * n, 0.0, 4.0);
    for (i, s) in sigma.iter_mut().enumerate() {
        match i % 17 {
            0 => *s = 0.0,
            1 => *s = 1e-6,
            2 => *s *= 300.0,
            _ => {}
        }
    }
    let delta = rand_vec(seed, 2, rays * n, 0.01, 0.3);
    let mut t = vec![0.0f32; rays * n];
    for r in 0..rays {
        let mut edge = rand(seed, 3, r as u64, 0.1, 0.5);
        for i in 0..n {
            let j = r * n + i;
            t[j] = edge + 0.5 * delta[j];
            edge += delta[j];
        }
    }
    Batch { rays, n, sigma, rgb: rand_vec(seed, 4, rays * n * 3, 0.0, 1.0), t, delta }
}

#[test]
fn wgpu_render_forward_and_backward_match_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_render_forward_and_backward_match_cpu");
    let k = Render::new(&gpu).unwrap();
    let (rays, n) = (600, 48);
    let b = batch(seed, rays, n);
    let bg = [rand(seed, 5, 0, 0.0, 1.0), rand(seed, 5, 1, 0.0, 1.0), rand(seed, 5, 2, 0.0, 1.0)];
    let ray_grad = rand_vec(seed, 6, rays * RAY_GRAD, -1.0, 1.0);
    let d_w = rand_vec(seed, 7, rays * n, -0.5, 0.5);
    // CPU.
    let mut w_cpu = vec![0.0f32; rays * n];
    let mut out_cpu = Vec::with_capacity(rays * RAY_OUT);
    let (mut ds_cpu, mut dc_cpu) = (vec![0.0f32; rays * n], vec![0.0f32; rays * n * 3]);
    let (mut ds_cpu_nw, mut dc_cpu_nw) = (vec![0.0f32; rays * n], vec![0.0f32; rays * n * 3]);
    for r in 0..rays {
        let s = r * n..(r + 1) * n;
        let c = r * n * 3..(r + 1) * n * 3;
        let o = render_forward(
            &b.sigma[s.clone()],
            &b.rgb[c.clone()],
            &b.t[s.clone()],
            &b.delta[s.clone()],
            bg,
            &mut w_cpu[s.clone()],
        );
        out_cpu.extend([o.rgb[0], o.rgb[1], o.rgb[2], o.depth, o.acc]);
        let g =
            RayGrad { rgb: [ray_grad[4 * r], ray_grad[4 * r + 1], ray_grad[4 * r + 2]], depth: ray_grad[4 * r + 3] };
        let args = (&b.sigma[s.clone()], &b.rgb[c.clone()], &b.t[s.clone()], &b.delta[s.clone()]);
        render_backward(
            args.0,
            args.1,
            args.2,
            args.3,
            bg,
            &w_cpu[s.clone()],
            g,
            Some(&d_w[s.clone()]),
            &mut ds_cpu[s.clone()],
            &mut dc_cpu[c.clone()],
        );
        render_backward(
            args.0,
            args.1,
            args.2,
            args.3,
            bg,
            &w_cpu[s.clone()],
            g,
            None,
            &mut ds_cpu_nw[s.clone()],
            &mut dc_cpu_nw[c],
        );
    }
    // GPU.
    let (sigma, rgb, t, delta) = (
        gpu.upload_f32("sigma", &b.sigma),
        gpu.upload_f32("rgb", &b.rgb),
        gpu.upload_f32("t", &b.t),
        gpu.upload_f32("delta", &b.delta),
    );
    let s = RaySamples { rays: b.rays, samples: b.n, sigma: &sigma, rgb: &rgb, t: &t, delta: &delta };
    let weights = gpu.zeros("weights", rays * n);
    let out = gpu.zeros("out", rays * RAY_OUT);
    let rg = gpu.upload_f32("ray grad", &ray_grad);
    let dw = gpu.upload_f32("d_w", &d_w);
    let (ds, dc) = (gpu.zeros("d_sigma", rays * n), gpu.zeros("d_rgb", rays * n * 3));
    let (ds_nw, dc_nw) = (gpu.zeros("d_sigma", rays * n), gpu.zeros("d_rgb", rays * n * 3));
    let t0 = std::time::Instant::now();
    let mut enc = gpu.encoder();
    k.record_forward(&gpu, &mut enc, &s, bg, &weights, &out).unwrap();
    k.record_backward(&gpu, &mut enc, &s, bg, &weights, &rg, Some(&dw), &ds, &dc).unwrap();
    k.record_backward(&gpu, &mut enc, &s, bg, &weights, &rg, None, &ds_nw, &dc_nw).unwrap();
    gpu.submit(enc).unwrap();
    gpu.wait().unwrap();
    eprintln!("render forward + 2 backward, {rays} rays x {n}: {:?}", t0.elapsed());
    let w_gpu = gpu.read_f32(&weights, rays * n).unwrap();
    assert_close("render weights", &w_gpu, &w_cpu, 2e-5, 1e-3 * scale(&w_cpu), seed);
    assert_close(
        "render rgb/depth/acc",
        &gpu.read_f32(&out, rays * RAY_OUT).unwrap(),
        &out_cpu,
        5e-5,
        1e-3 * scale(&out_cpu),
        seed,
    );
    for (name, gb, cb) in [
        ("d_sigma", &ds, &ds_cpu),
        ("d_rgb", &dc, &dc_cpu),
        ("d_sigma (no dw)", &ds_nw, &ds_cpu_nw),
        ("d_rgb (no dw)", &dc_nw, &dc_cpu_nw),
    ] {
        let got = gpu.read_f32(gb, cb.len()).unwrap();
        assert_close(&format!("render backward {name}"), &got, cb, 1e-4, 0.1 * scale(cb), seed);
    }
}

#[test]
fn wgpu_losses_match_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_losses_match_cpu");
    let k = Loss::new(&gpu).unwrap();
    let rays = 1000;
    let mut out = rand_vec(seed, 1, rays * RAY_OUT, 0.0, 1.0);
    let target = rand_vec(seed, 2, rays * 3, 0.0, 1.0);
    let mut depth = rand_vec(seed, 3, rays, 0.2, 5.0);
    for r in 0..rays {
        out[RAY_OUT * r + 3] = rand(seed, 4, r as u64, 0.0, 6.0);
        match r % 11 {
            0 => depth[r] = 0.0,
            1 => depth[r] = -1.0,
            2 => depth[r] = f32::NAN,
            3 => depth[r] = f32::INFINITY,
            // At the kink: gradient 0.
            4 => depth[r] = out[RAY_OUT * r + 3],
            _ => {}
        }
    }
    let depth_rays = depth.iter().filter(|&&d| valid_depth(d)).count();
    let scales = LossScales::for_batch(rays, depth_rays, 0.5);
    let (mut grad_cpu, mut loss_cpu) = (Vec::new(), Vec::new());
    for r in 0..rays {
        let o = &out[RAY_OUT * r..RAY_OUT * (r + 1)];
        let (sq, mut gc) = squared_error([o[0], o[1], o[2]], [target[3 * r], target[3 * r + 1], target[3 * r + 2]]);
        for v in gc.iter_mut() {
            *v *= scales.rgb;
        }
        let (a, gd) = if valid_depth(depth[r]) {
            let (a, g) = abs_error(o[3], depth[r]);
            (a, g * scales.depth)
        } else {
            (0.0, 0.0)
        };
        grad_cpu.extend([gc[0], gc[1], gc[2], gd]);
        loss_cpu.extend([sq, a]);
    }
    let ob = gpu.upload_f32("out", &out);
    let tb = gpu.upload_f32("target", &target);
    let db = gpu.upload_f32("depth", &depth);
    let (gb, lb) = (gpu.zeros("grad", rays * 4), gpu.zeros("loss", rays * 2));
    let mut enc = gpu.encoder();
    k.record(&gpu, &mut enc, rays, scales, &ob, &tb, &db, &gb, &lb).unwrap();
    gpu.submit(enc).unwrap();
    assert_close("loss gradients", &gpu.read_f32(&gb, rays * 4).unwrap(), &grad_cpu, 1e-6, 1e-30, seed);
    assert_close("per-ray losses", &gpu.read_f32(&lb, rays * 2).unwrap(), &loss_cpu, 1e-6, 1e-30, seed);
}

#[test]
fn wgpu_distortion_matches_cpu() {
    let gpu = common::gpu();
    let seed = common::seed("wgpu_distortion_matches_cpu");
    let k = Distortion::new(&gpu).unwrap();
    let (rays, n) = (700, 48);
    let b = batch(seed, rays, n);
    let mut w = vec![0.0f32; rays * n];
    // Weights from a real render, and ascending jittered edges in [0, 1].
    for r in 0..rays {
        let s = r * n..(r + 1) * n;
        render_forward(
            &b.sigma[s.clone()],
            &b.rgb[r * n * 3..(r + 1) * n * 3],
            &b.t[s.clone()],
            &b.delta[s.clone()],
            [0.0; 3],
            &mut w[s],
        );
    }
    let mut edges = vec![0.0f32; rays * (n + 1)];
    for r in 0..rays {
        for k in 0..=n {
            let jit = if k == 0 || k == n { 0.0 } else { rand(seed, 8, (r * (n + 1) + k) as u64, -0.4, 0.4) };
            edges[r * (n + 1) + k] = ((k as f64 + jit as f64) / n as f64) as f32;
        }
    }
    let scale_v = 0.37f32;
    let (mut dw_cpu, mut v_cpu) = (vec![0.0f32; rays * n], vec![0.0f32; rays]);
    for r in 0..rays {
        v_cpu[r] = distortion(
            &w[r * n..(r + 1) * n],
            &edges[r * (n + 1)..(r + 1) * (n + 1)],
            scale_v,
            &mut dw_cpu[r * n..(r + 1) * n],
        );
    }
    let (wb, eb) = (gpu.upload_f32("w", &w), gpu.upload_f32("edges", &edges));
    let (dwb, vb) = (gpu.zeros("dw", rays * n), gpu.zeros("value", rays));
    let mut enc = gpu.encoder();
    k.record(&gpu, &mut enc, rays, n, scale_v, &wb, &eb, &dwb, &vb).unwrap();
    gpu.submit(enc).unwrap();
    assert_close("distortion value", &gpu.read_f32(&vb, rays).unwrap(), &v_cpu, 2e-5, 1e-3 * scale(&v_cpu), seed);
    assert_close(
        "distortion gradient",
        &gpu.read_f32(&dwb, rays * n).unwrap(),
        &dw_cpu,
        2e-5,
        1e-3 * scale(&dw_cpu),
        seed,
    );
}
