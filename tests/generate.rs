//! `newton generate`: deterministic, regenerates the shipped default
//! recording byte for byte, and its TUM export reads back.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;
use newton_ingest::{IngestConfig, IngestKind, Reader};
use std::fs;

fn generate(out: &std::path::Path, extra: &[&str]) {
    let mut args = vec!["generate", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    run_ok(&args);
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (tmp.path().join("a.mcap"), tmp.path().join("b/b.mcap"), tmp.path().join("c.mcap"));
    generate(&a, &["--seed", "7", "--frames", "6"]);
    generate(&b, &["--seed", "7", "--frames", "6"]);
    generate(&c, &["--seed", "8", "--frames", "6"]);
    assert_eq!(fs::read(&a).unwrap(), fs::read(&b).unwrap());
    assert_ne!(fs::read(&a).unwrap(), fs::read(&c).unwrap());
}

#[test]
fn the_default_recording_regenerates_byte_for_byte() {
    let manifest = fs::read_to_string(repo().join("recordings/README.md")).unwrap();
    let cmd = manifest
        .lines()
        .skip_while(|l| !l.starts_with("cargo run --release -- generate"))
        .take(2)
        .collect::<Vec<_>>()
        .join(" ");
    let args: Vec<String> = cmd.split_whitespace().skip(4).filter(|a| *a != "\\").map(str::to_string).collect();
    assert!(args.contains(&"--scene".to_string()), "manifest command not found: {cmd}");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("room.mcap");
    let mut argv: Vec<String> = Vec::new();
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--out" | "--contact-sheet" => {
                it.next();
            }
            _ => argv.push(a),
        }
    }
    argv.extend(["--out".to_string(), out.display().to_string()]);
    let refs: Vec<&str> = argv.iter().map(String::as_str).collect();
    run_ok(&refs);
    assert!(
        fs::read(&out).unwrap() == fs::read(repo().join("recordings/room.mcap")).unwrap(),
        "regenerating gives other bytes than recordings/room.mcap"
    );
}

#[test]
fn tum_export_reads_back_with_the_same_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("g.mcap");
    let tum = tmp.path().join("tum");
    generate(&rec, &["--seed", "3", "--frames", "5", "--tum", tum.to_str().unwrap()]);
    let from_mcap: Vec<_> =
        Reader::open(&IngestConfig::new(IngestKind::Mcap, &rec)).unwrap().map(|f| f.unwrap()).collect();
    let c = from_mcap[0].camera;
    let mut cfg = IngestConfig::new(IngestKind::Tum, &tum);
    cfg.intrinsics = Some([c.fx, c.fy, c.cx, c.cy]);
    let from_tum: Vec<_> = Reader::open(&cfg).unwrap().map(|f| f.unwrap()).collect();
    assert_eq!(from_tum.len(), 5);
    for (a, b) in from_mcap.iter().zip(&from_tum) {
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.stamp_ns / 1000, b.stamp_ns / 1000);
        // TUM depth is metres x 5000 in 16 bits: within 0.1 mm.
        let worst = a.depth.iter().zip(&b.depth).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "depth differs by {worst} m");
        let (dt, dr) = a.gt_pose.unwrap().distance_to(&b.gt_pose.unwrap());
        assert!(dt < 1e-9 && dr < 1e-9);
    }
}
