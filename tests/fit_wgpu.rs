#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `newton fit --backend wgpu`: the same short fit on the GPU backend
//! (lavapipe where there is no GPU) and on the CPU reaches the same
//! held-out PSNR within 0.5 dB (same seed, iterations and batches; the
//! device matches the CPU to ~1e-6 per step, so in practice the two agree
//! to a few thousandths of a dB); profiles the GPU path cannot run are
//! refused naming the setting, and a missing adapter is a clear error.

mod common;
use common::*;

fn fit(backend: &str, out: &std::path::Path) -> serde_json::Value {
    let o = run_ok(&[
        "fit",
        "--source",
        "mcap:recordings/room.mcap",
        "--holdout",
        "20",
        "--profile",
        "small",
        "--iters",
        "30",
        "--rays-per-batch",
        "256",
        "--samples",
        "32",
        "--seed",
        "4",
        "--backend",
        backend,
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap()
}

#[test]
fn fit_wgpu_matches_cpu_psnr() {
    let tmp = tempfile::tempdir().unwrap();
    let t0 = std::time::Instant::now();
    let cpu = fit("cpu", &tmp.path().join("cpu"));
    let t_cpu = t0.elapsed();
    let t0 = std::time::Instant::now();
    let gpu = fit("wgpu", &tmp.path().join("wgpu"));
    let t_gpu = t0.elapsed();
    let (pc, pg) = (cpu["psnr"].as_f64().unwrap(), gpu["psnr"].as_f64().unwrap());
    eprintln!("held-out PSNR: cpu {pc:.4} dB ({t_cpu:?}), wgpu {pg:.4} dB on {} ({t_gpu:?})", gpu["device"]);
    assert!((pc - pg).abs() < 0.5, "PSNR cpu {pc} wgpu {pg}");
    assert!(pc > 12.0, "the fit learned something: {pc} dB");
    assert_eq!(gpu["backend"], "wgpu");
    assert_eq!(cpu["backend"], "cpu");
    assert!(gpu["device"].is_string() && cpu["device"].is_null());
    assert_eq!(gpu["iterations"], 30);
    let (dc, dg) = (cpu["l1_depth"].as_f64().unwrap(), gpu["l1_depth"].as_f64().unwrap());
    assert!((dc - dg).abs() < 0.02, "L1 depth cpu {dc} wgpu {dg}");
    for f in ["0020_render.png", "0020_depth_render.png"] {
        assert!(tmp.path().join("wgpu").join(f).exists(), "{f}");
    }
}

#[test]
fn fit_wgpu_refuses_what_it_lacks() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x");
    let base = ["fit", "--source", "mcap:recordings/room.mcap", "--holdout", "3", "--iters", "1", "--backend", "wgpu", "--out", out.to_str().unwrap()];
    // The cpu profile has a proposal network.
    let o = newton().args(base).args(["--profile", "cpu"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("proposal") && e.contains("--profile small"), "{e}");
    // No adapter matches: the error says what to install.
    let o = newton().args(base).args(["--profile", "small"]).env("NEWTON_WGPU_ADAPTER", "no such adapter").output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("no wgpu adapter") && e.contains("mesa-vulkan-drivers"), "{e}");
}
