//! `newton fit`: one field trained on generated frames renders a held-out
//! view well, and the JSON summary and images are written.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;

#[test]
fn fit_reaches_25_db_on_a_held_out_generated_view() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = small_room(tmp.path());
    let out = tmp.path().join("fit");
    let v = fit_json(&rec, &out);
    let psnr = v["psnr"].as_f64().unwrap();
    eprintln!("held-out PSNR {psnr:.2} dB, SSIM {}, L1 depth {}", v["ssim"], v["l1_depth"]);
    assert!(psnr > 25.0, "held-out PSNR {psnr}");
    assert!(v["l1_depth"].as_f64().unwrap() < 0.1);
    assert!(v["lpips"].is_null(), "LPIPS is absent without weights, never a number");
    for f in ["0005_render.png", "0005_gt.png", "0005_depth_render.png", "0005_depth_gt.png"] {
        assert!(out.join(f).exists(), "{f}");
    }
    let o = newton().args(["fit", "--source", "nope:x", "--holdout", "1", "--out"]).arg(&out).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("unknown kind"), "{}", stderr(&o));
}
