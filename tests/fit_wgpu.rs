#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `newton fit --backend wgpu`: the same short fit on the GPU backend
//! (lavapipe where there is no GPU) and on the CPU reaches the same
//! held-out PSNR within 0.5 dB (same seed, iterations and batches; the
//! device matches the CPU to ~1e-6 per step, so in practice the two agree
//! to a few thousandths of a dB); a missing adapter is a clear error. The
//! pipeline's `backend = "wgpu"` maps like the CPU.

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
fn fit_wgpu_without_an_adapter_says_what_to_install() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x");
    let base = [
        "fit",
        "--source",
        "mcap:recordings/room.mcap",
        "--holdout",
        "3",
        "--iters",
        "1",
        "--backend",
        "wgpu",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = newton()
        .args(base)
        .args(["--profile", "small"])
        .env("NEWTON_WGPU_ADAPTER", "no such adapter")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("no wgpu adapter") && e.contains("mesa-vulkan-drivers"), "{e}");
}

/// `backend = "wgpu"` in pipeline.toml: the trainer and the renderer run
/// on the GPU (lavapipe here) and map as well as on the CPU.
#[test]
fn pipeline_with_wgpu_backend_maps_like_the_cpu() {
    let short = ["stages.ingest.max_frames=60"];
    let cpu = tempfile::tempdir().unwrap();
    run_default(cpu.path(), &short);
    let gpu = tempfile::tempdir().unwrap();
    run_default(gpu.path(), &[short[0], "stages.trainer.backend=wgpu", "stages.renderer.backend=wgpu"]);
    let metrics = |d: &std::path::Path| -> serde_json::Value {
        let s: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("summary.json")).unwrap()).unwrap();
        s["metrics"].clone()
    };
    let (mc, mg) = (metrics(cpu.path()), metrics(gpu.path()));
    let (pc, pg) = (mc["psnr"].as_f64().unwrap(), mg["psnr"].as_f64().unwrap());
    eprintln!("pipeline PSNR: cpu {pc:.4} dB, wgpu {pg:.4} dB");
    assert!(mc["views_evaluated"].as_u64().unwrap() > 0, "{mc}");
    assert!((pc - pg).abs() < 0.5, "cpu {mc} wgpu {mg}");
    // No adapter: the error names the key.
    let o = newton()
        .args(["run", "--out", gpu.path().join("x").to_str().unwrap(), "--set", "stages.trainer.backend=wgpu"])
        .env("NEWTON_WGPU_ADAPTER", "no such adapter")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("stages.trainer.backend") && e.contains("mesa-vulkan-drivers"), "{e}");
}
