//! `newton export` and `newton eval-mesh`: a run's map comes out as a mesh
//! and a point cloud that a third-party reader (Python `plyfile`) loads,
//! and is scored against the true surface `newton generate --mesh` wrote.

#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;
use common::*;

fn eval(gt: &std::path::Path, est: &std::path::Path) -> serde_json::Value {
    let o = run_ok(&["eval-mesh", gt.to_str().unwrap(), est.to_str().unwrap(), "--samples", "50000", "--json"]);
    serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap()
}

#[test]
fn a_run_exports_a_mesh_that_scores_against_the_true_surface() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt.ply");
    let rec = generated_room(tmp.path(), 40, &["--mesh", gt.to_str().unwrap()]);
    let run = tmp.path().join("run");
    let path = format!("stages.ingest.path={}", rec.display());
    run_default(&run, &[&path]);
    let (mesh, points) = (tmp.path().join("mesh.ply"), tmp.path().join("points.ply"));
    run_ok(&[
        "export",
        run.join("run.mcap").to_str().unwrap(),
        "--mesh",
        mesh.to_str().unwrap(),
        "--points",
        points.to_str().unwrap(),
        "--resolution",
        "0.03",
        "--truth",
        gt.to_str().unwrap(),
    ]);

    let o = python().arg(repo().join("tests/python/read_ply.py")).args([&gt, &mesh, &points]).output().unwrap();
    assert!(o.status.success(), "plyfile: {}", stderr(&o));
    let files: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    let ours = newton_geom::mesh::Mesh::read_ply(&mesh).unwrap();
    let m = &files[mesh.to_str().unwrap()];
    assert_eq!(
        (m["vertices"].as_u64(), m["faces"].as_u64()),
        (Some(ours.vertices.len() as u64), Some(ours.faces.len() as u64))
    );
    assert!(ours.faces.len() > 1000, "{} triangles", ours.faces.len());
    let p = &files[points.to_str().unwrap()];
    assert_eq!((p["vertices"].as_u64(), p["faces"].as_u64()), (Some(ours.vertices.len() as u64), Some(0)));
    for f in [&files[gt.to_str().unwrap()], m, p] {
        assert_eq!((f["finite"].as_bool(), f["colours"].as_bool()), (Some(true), Some(true)), "{f}");
    }

    // The truth against itself, then the map: near it, and partly complete
    // (few training steps; the default job's figures are in the README).
    let same = eval(&gt, &gt);
    // (Mean distances include the samples' own spacing: about 3 cm for 50000 on 48 m2.)
    assert!(same["fscore"].as_f64().unwrap() > 99.5 && same["accuracy_cm"].as_f64().unwrap() < 2.5, "{same}");
    let map = eval(&gt, &mesh);
    eprintln!("map against the true surface: {map}");
    assert!(map["fscore"].as_f64().unwrap() > 5.0, "{map}");
    assert!(map["accuracy_cm"].as_f64().unwrap() < 60.0, "{map}");

    // --truth put the same scoring (200000 samples) into the run's report.
    let map_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("map.json")).unwrap()).unwrap();
    let full = {
        let o = run_ok(&["eval-mesh", gt.to_str().unwrap(), mesh.to_str().unwrap(), "--json"]);
        serde_json::from_str::<serde_json::Value>(stdout(&o).lines().last().unwrap()).unwrap()
    };
    assert_eq!(map_json["metrics"], full, "map.json holds what eval-mesh says");
    let plan = image::open(run.join("map.png")).unwrap().to_rgb8();
    let painted = plan.pixels().filter(|p| p.0 != [255, 255, 255] && p.0 != [200, 200, 200]).count();
    assert!(painted > 5_000, "the plan view shows the map: {painted} pixels");
    let html = std::fs::read_to_string(run.join("report.html")).unwrap();
    assert!(html.contains("<h2>Map</h2><img src=map.png>"), "the report shows the map");
    assert!(html.contains(&format!("{:.1}%", full["fscore"].as_f64().unwrap())), "the report shows the F-score");
    assert!(html.contains("Peak resident memory"), "the run's memory stays in the rewritten report");

    viewer_copy_opens_in_rerun(&run.join("run.mcap"), tmp.path());

    // Bad requests say what to give.
    let o = newton().args(["export", run.join("run.mcap").to_str().unwrap()]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--mesh OUT.ply"), "{}", stderr(&o));
    let o = newton().args(["eval-mesh", points.to_str().unwrap(), mesh.to_str().unwrap()]).output().unwrap();
    assert!(stderr(&o).contains("must be a mesh"), "{}", stderr(&o));
}

/// The run's viewer copy through the Rerun CLI (PyPI `rerun-sdk`, which
/// `tools/test.sh` installs): `rerun mcap convert` then `rerun rrd verify`
/// succeed, and the converted recording has Image entities for the camera
/// and the renders, the camera's Pinhole, and Transform3D for the keyframes.
fn viewer_copy_opens_in_rerun(run: &std::path::Path, dir: &std::path::Path) {
    let (view, rrd) = (dir.join("view.mcap"), dir.join("view.rrd"));
    run_ok(&["export", run.to_str().unwrap(), "--foxglove", view.to_str().unwrap()]);
    // The official Python reader decodes every message, Foxglove's
    // SceneUpdate (with its own descriptor) included: one per model.
    let o = python().arg(repo().join("tests/python/read_mcap.py")).arg(&view).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let read: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let key = |t: &str| format!("newton/default/{t}");
    assert_eq!(read["schemas"][key("allocator/scene")], "foxglove.SceneUpdate");
    assert_eq!(read["counts"][key("allocator/scene")], read["counts"][key("allocator/models")]);
    for t in ["renderer/truth", "tracker/camera_frame"] {
        assert!(read["counts"][key(t)].as_u64().unwrap_or(0) > 0, "nothing on {t}: {read}");
    }
    let rerun = |args: &[&std::ffi::OsStr]| {
        let o = std::process::Command::new("rerun").args(args).output().unwrap_or_else(|e| {
            panic!("cannot run `rerun` ({e}): pip install rerun-sdk==0.46.1 (bash tools/test.sh does)")
        });
        assert!(o.status.success(), "rerun {args:?}: {}", stderr(&o));
        stdout(&o)
    };
    rerun(&["mcap".as_ref(), "convert".as_ref(), view.as_os_str(), "-o".as_ref(), rrd.as_os_str()]);
    rerun(&["rrd".as_ref(), "verify".as_ref(), rrd.as_os_str()]);
    // `rrd print` lists each chunk as `... - <entity> - data columns: [..]`.
    let printed = rerun(&["rrd".as_ref(), "print".as_ref(), rrd.as_os_str()]);
    let has = |entity: &str, column: &str| {
        printed.lines().any(|l| l.contains(&format!(" - /newton/default/{entity} - ")) && l.contains(column))
    };
    for (entity, column) in [
        ("ingest/image", "Image:buffer"),
        ("ingest/depth", "Image:buffer"),
        ("renderer/image", "Image:buffer"),
        ("renderer/depth", "Image:buffer"),
        ("ingest/calibration", "Pinhole:image_from_camera"),
        ("tracker/keyframes", "Transform3D:translation"),
    ] {
        assert!(has(entity, column), "no {column} on /newton/default/{entity} in the converted recording");
    }
}
