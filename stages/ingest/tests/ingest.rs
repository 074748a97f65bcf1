//! Readers and the stage against real data (`../shared/data`) and small
//! data sets written here with known values.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use newton_dataflow::{DataflowError, Envelope, Outbox, Produced, Source, Stage};
use newton_ingest::{Frame, IngestConfig, IngestKind, IngestStage, Input, Reader};
use newton_msgs::{codec::frame_depth, pb, topics};
use std::path::{Path, PathBuf};

fn data_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    assert!(
        dir.is_dir(),
        "real test data not found at {} (the project expects ../shared/data beside it, see DESIGN.md section 8)",
        dir.display()
    );
    dir
}

const SLAMBOOK_K: [f64; 4] = [518.0, 519.0, 325.5, 253.5];

fn slambook_cfg() -> IngestConfig {
    let mut cfg = IngestConfig::new(IngestKind::Folder, data_dir().join("slambook-joinmap"));
    cfg.intrinsics = Some(SLAMBOOK_K);
    cfg
}

fn read_all(cfg: &IngestConfig) -> Vec<Frame> {
    let reader = Reader::open(cfg).unwrap();
    reader.collect::<Result<Vec<_>, _>>().unwrap()
}

fn open_err(cfg: &IngestConfig) -> String {
    match Reader::open(cfg) {
        Ok(_) => panic!("{:?} opened", cfg.path()),
        Err(e) => e.to_string(),
    }
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// Raw 16-bit samples of a binary PGM, parsed independently of the crate.
fn pgm_samples(path: &Path) -> Vec<u16> {
    let b = std::fs::read(path).unwrap();
    let header = b"P5 640 480 65535\n";
    assert_eq!(&b[..header.len()], header, "{}", path.display());
    b[header.len()..].chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect()
}

fn assert_pose(p: &newton_geom::Pose, want: [f64; 7], what: &str) {
    let got = p.to_tum();
    let n = (want[3] * want[3] + want[4] * want[4] + want[5] * want[5] + want[6] * want[6]).sqrt();
    for k in 0..7 {
        let w = if k < 3 { want[k] } else { want[k] / n };
        assert!((got[k] - w).abs() < 1e-9, "{what}: component {k} is {} not {w}", got[k]);
    }
}

// ---------------------------------------------------------------- folder

#[test]
fn folder_reads_the_slambook_frames() {
    let dir = data_dir().join("slambook-joinmap");
    let frames = read_all(&slambook_cfg());
    assert_eq!(frames.len(), 5);
    let poses: Vec<[f64; 7]> = std::fs::read_to_string(dir.join("pose.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
            v.try_into().unwrap()
        })
        .collect();
    assert_eq!(poses.len(), 5);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index, i as u64);
        assert_eq!(f.stamp_ns, i as u64 * 50_000_000, "20 Hz virtual clock");
        assert_eq!(f.source, format!("color/{}.png", i + 1));
        let c = f.camera;
        assert_eq!((c.width, c.height), (640, 480));
        assert_eq!([c.fx, c.fy, c.cx, c.cy], SLAMBOOK_K);
        assert_eq!(f.rgb.len(), 640 * 480 * 3);
        assert_eq!(f.depth.len(), 640 * 480);
        // Millimetres, 16 bits kept: every pixel is its raw value / 1000.
        let raw = pgm_samples(&dir.join(format!("depth/{}.pgm", i + 1)));
        for (d, r) in f.depth.iter().zip(&raw) {
            assert_eq!(*d, (f64::from(*r) * 0.001) as f32);
        }
        let valid: Vec<f32> = f.depth.iter().copied().filter(|&d| d > 0.0).collect();
        assert!(valid.len() > 640 * 480 / 2, "frame {i}: only {} valid depth pixels", valid.len());
        assert!(valid.iter().any(|&d| d > 0.256), "frame {i}: depth looks 8-bit");
        let m = median(valid);
        assert!((0.5..5.0).contains(&m), "frame {i}: median depth {m} m");
        assert_pose(f.gt_pose.as_ref().unwrap(), poses[i], &format!("frame {i}"));
    }
    // Colour really is an image (not constant), and frames differ.
    assert!(frames[0].rgb.iter().any(|&b| b != frames[0].rgb[0]));
    assert_ne!(frames[0].rgb, frames[1].rgb);
}

fn write_rgb_png(path: &Path, w: u32, h: u32, seed: u8) -> Vec<u8> {
    let data: Vec<u8> = (0..w * h * 3).map(|k| (k as u8).wrapping_mul(7).wrapping_add(seed)).collect();
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbImage::from_raw(w, h, data.clone()).unwrap().save(path).unwrap();
    data
}

fn write_depth_png(path: &Path, w: u32, h: u32, values: &[u16]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, values.to_vec()).unwrap().save(path).unwrap();
}

fn write_depth_pgm(path: &Path, w: u32, h: u32, values: &[u16]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut b = format!("P5\n{w} {h}\n65535\n").into_bytes();
    b.extend(values.iter().flat_map(|v| v.to_be_bytes()));
    std::fs::write(path, b).unwrap();
}

/// A 3-frame folder with 4x3 images; depth of frame n is n metres.
fn synthetic_folder(root: &Path, poses: &str) -> PathBuf {
    let dir = root.join("plain");
    for n in 1..=3u16 {
        write_rgb_png(&dir.join(format!("color/{n}.png")), 4, 3, n as u8);
        write_depth_pgm(&dir.join(format!("depth/{n}.pgm")), 4, 3, &[1000 * n; 12]);
    }
    std::fs::write(dir.join("pose.txt"), poses).unwrap();
    dir
}

const THREE_POSES: &str = "0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n2 0 0 0 0 0 1\n";

#[test]
fn folder_intrinsics_from_camera_json_or_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = synthetic_folder(tmp.path(), THREE_POSES);
    let mut cfg = IngestConfig::new(IngestKind::Folder, &dir);
    let e = open_err(&cfg);
    assert!(e.contains("stages.ingest.intrinsics = [fx, fy, cx, cy]"), "{e}");
    assert!(e.contains("camera.json"), "{e}");

    std::fs::write(dir.join("camera.json"), r#"{"fx": 100.0, "fy": 101.0, "cx": 1.5, "cy": 1.0}"#).unwrap();
    let frames = read_all(&cfg);
    assert_eq!(frames.len(), 3);
    let c = frames[0].camera;
    assert_eq!([c.width as f64, c.height as f64, c.fx, c.fy, c.cx, c.cy], [4.0, 3.0, 100.0, 101.0, 1.5, 1.0]);
    for (n, f) in frames.iter().enumerate() {
        assert!(f.depth.iter().all(|&d| d == (n + 1) as f32), "frame {n}: {:?}", f.depth);
    }
    // The config wins over camera.json; rate_hz sets the virtual clock.
    cfg.intrinsics = Some([1.0, 2.0, 3.0, 4.0]);
    cfg.files_mut().unwrap().rate_hz = 30.0;
    let frames = read_all(&cfg);
    assert_eq!(frames[0].camera.fx, 1.0);
    assert_eq!(frames.iter().map(|f| f.stamp_ns).collect::<Vec<_>>(), vec![0, 33_333_333, 66_666_667]);

    std::fs::write(dir.join("camera.json"), r#"{"fx": 100.0}"#).unwrap();
    cfg.intrinsics = None;
    let e = open_err(&cfg);
    assert!(e.contains("camera.json") && e.contains("missing field"), "{e}");
}

#[test]
fn folder_skips_a_non_finite_pose_and_counts_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = synthetic_folder(tmp.path(), "0 0 0 0 0 0 1\nnan 0 0 0 0 0 1\n2 0 0 0 0 0 1\n");
    let mut cfg = IngestConfig::new(IngestKind::Folder, &dir);
    cfg.intrinsics = Some([10.0, 10.0, 2.0, 1.5]);
    let mut reader = Reader::open(&cfg).unwrap();
    let frames: Vec<Frame> = reader.by_ref().collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.iter().map(|f| f.index).collect::<Vec<_>>(), vec![0, 2]);
    assert_eq!(reader.skipped(), 1);
    assert_eq!(frames[1].gt_pose.unwrap().translation.x, 2.0);
    assert_eq!(frames[1].stamp_ns, 100_000_000, "the stamp stays that of index 2");

    let mut stage = IngestStage::new(&cfg).unwrap();
    assert_eq!(stage.expected_steps(), Some(2));
    let out = run_stage(&mut stage);
    let status: Vec<pb::IngestStatus> = decode_all(&out, topics::INGEST_STATUS.topic());
    assert_eq!(status.iter().map(|s| (s.frames_emitted, s.frames_skipped)).collect::<Vec<_>>(), vec![(1, 0), (2, 1)]);
    assert!(status[0].warnings.is_empty());
    assert_eq!(status[1].warnings.len(), 1);
    assert!(status[1].warnings[0].contains("pose.txt line 2"), "{:?}", status[1].warnings);
}

#[test]
fn folder_errors_name_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    // Missing folder.
    let missing = tmp.path().join("no-such-folder");
    let mut cfg = IngestConfig::new(IngestKind::Folder, &missing);
    cfg.intrinsics = Some([10.0, 10.0, 2.0, 1.5]);
    let e = open_err(&cfg);
    assert!(e.contains("no-such-folder") && e.contains("not found"), "{e}");
    match IngestStage::new(&cfg) {
        Err(DataflowError::Config(m)) => assert!(m.contains("no-such-folder"), "{m}"),
        Err(e) => panic!("not a config error: {e}"),
        Ok(_) => panic!("opened a missing folder"),
    }

    // A frame listed in pose.txt without its depth file.
    let dir = synthetic_folder(tmp.path(), &format!("{THREE_POSES}3 0 0 0 0 0 1\n"));
    cfg.files_mut().unwrap().path = dir.clone();
    write_rgb_png(&dir.join("color/4.png"), 4, 3, 0);
    let e = open_err(&cfg);
    assert!(e.contains("depth/4.pgm") && e.contains("missing"), "{e}");

    // Colour/depth size mismatch: found when the frame is read.
    write_depth_pgm(&dir.join("depth/4.pgm"), 5, 3, &[7; 15]);
    let mut reader = Reader::open(&cfg).unwrap();
    let e = reader.nth(3).unwrap().unwrap_err().to_string();
    assert!(e.contains("depth/4.pgm") && e.contains("5x3") && e.contains("4x3"), "{e}");
    let mut stage = IngestStage::new(&cfg).unwrap();
    let mut out = Outbox::new("ingest", stage.outputs());
    for _ in 0..3 {
        assert_eq!(stage.produce(&mut out).unwrap(), Produced::Step);
    }
    match stage.produce(&mut out) {
        Err(DataflowError::Stage { stage, reason }) => {
            assert_eq!(stage, "ingest");
            assert!(reason.contains("depth/4.pgm"), "{reason}");
        }
        other => panic!("expected a stage error, got {other:?}"),
    }

    // An unreadable (not an image) colour file.
    std::fs::write(dir.join("color/4.png"), b"not a png").unwrap();
    let e = Reader::open(&cfg).unwrap().nth(3).unwrap().unwrap_err().to_string();
    assert!(e.contains("color/4.png") && e.contains("colour image"), "{e}");

    // A malformed pose line names file and line.
    std::fs::write(dir.join("pose.txt"), "0 0 0 0 0 0 1\n1 2 3\n").unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("pose.txt:2") && e.contains("expected 7 numbers"), "{e}");
}

#[test]
fn config_defaults_checks_and_unknown_keys() {
    let cfg: IngestConfig = serde_json::from_str(r#"{"kind": "tum", "path": "data/x"}"#).unwrap();
    assert_eq!((cfg.kind(), cfg.max_frames, cfg.stride(), cfg.foxglove), (IngestKind::Tum, 0, 1, true));
    assert_eq!((cfg.intrinsics, cfg.depth_scale), (None, 1.0 / 5000.0));
    assert_eq!(IngestConfig::new(IngestKind::Folder, "x").depth_scale, 0.001);
    let cfg: IngestConfig = serde_json::from_str(r#"{"kind": "folder", "path": "data/x"}"#).unwrap();
    let Input::Files(f) = &cfg.input else { panic!("{cfg:?}") };
    assert_eq!(f.rate_hz, 20.0);
    let e = serde_json::from_str::<IngestConfig>(r#"{"kind": "folder", "path": "x", "strde": 2}"#).unwrap_err();
    assert!(e.to_string().contains("strde"), "{e}");
    assert!(serde_json::from_str::<IngestConfig>(r#"{"kind": "kitti", "path": "x"}"#).is_err());

    let error = |json: &str| serde_json::from_str::<IngestConfig>(json).unwrap_err().to_string();
    let e = error(r#"{"kind": "folder", "path": "x", "stride": 0}"#);
    assert!(e.contains("stages.ingest.stride") && e.contains("must be at least 1"), "{e}");
    assert!(error(r#"{"kind": "folder", "path": "x", "rate_hz": 0.0}"#).contains("stages.ingest.rate_hz"));
    assert!(error(r#"{"kind": "folder", "path": "x", "depth_scale": -1.0}"#).contains("stages.ingest.depth_scale"));
    let e = error(r#"{"kind": "folder", "path": "x", "intrinsics": [0.0, 1.0, 1.0, 1.0]}"#);
    assert!(e.contains("stages.ingest.intrinsics"), "{e}");
    // A key of another kind is refused, naming who reads it.
    let e = error(r#"{"kind": "tum", "path": "x", "rate_hz": 30.0}"#);
    assert!(e.contains("stages.ingest.rate_hz") && e.contains("kinds folder, replica, scannet and icl-nuim do"), "{e}");
}

// ---------------------------------------------------------------- TUM

fn write_list(path: &Path, header: &str, rows: &[(&str, String)]) {
    let mut s = format!("# {header}\n# timestamp filename\n");
    for (t, f) in rows {
        s.push_str(&format!("{t} {f}\n"));
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn tum_reads_the_real_single_frame() {
    let single = data_dir().join("rgbd-frames/single-frames");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tum-single");
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    let (rgb_name, depth_name) = ("rgb/1305031102.175304.png", "depth/1305031102.160407.png");
    std::fs::copy(single.join("TUM_color.png"), dir.join(rgb_name)).unwrap();
    std::fs::copy(single.join("TUM_depth.png"), dir.join(depth_name)).unwrap();
    write_list(&dir.join("rgb.txt"), "color images", &[("1305031102.175304", rgb_name.into())]);
    write_list(&dir.join("depth.txt"), "depth maps", &[("1305031102.160407", depth_name.into())]);
    std::fs::write(
        dir.join("groundtruth.txt"),
        "# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n\
         1305031102.1700 1.3405 0.6266 1.6575 0.6574 0.6126 -0.2949 -0.3248\n\
         1305031102.1800 1.3397 0.6264 1.6572 0.6579 0.6122 -0.2950 -0.3245\n",
    )
    .unwrap();

    let mut cfg = IngestConfig::new(IngestKind::Tum, &dir);
    cfg.intrinsics = Some([517.3, 516.5, 318.6, 255.3]);
    let frames = read_all(&cfg);
    assert_eq!(frames.len(), 1);
    let f = &frames[0];
    assert_eq!((f.camera.width, f.camera.height), (640, 480));
    assert_eq!(f.stamp_ns, 1_305_031_102_175_304_000);
    assert_eq!(f.source, rgb_name);
    assert_eq!(f.rgb, image::open(single.join("TUM_color.png")).unwrap().into_rgb8().into_raw());
    let raw = match image::open(single.join("TUM_depth.png")).unwrap() {
        image::DynamicImage::ImageLuma16(b) => b.into_raw(),
        other => panic!("TUM_depth.png is {:?}", other.color()),
    };
    assert!(raw.iter().any(|&v| v > 255), "TUM depth should use 16 bits");
    let mut valid = Vec::new();
    for (d, &r) in f.depth.iter().zip(&raw) {
        let want = f64::from(r) / 5000.0;
        assert!((f64::from(*d) - want).abs() <= want * 1e-6, "{d} vs {want}");
        if r > 0 {
            valid.push(*d);
        }
    }
    let m = median(valid);
    assert!((0.5..5.0).contains(&m), "median depth {m} m");
    // Nearest ground truth: .1800 is 4.7 ms away, .1700 5.3 ms.
    assert_pose(f.gt_pose.as_ref().unwrap(), [1.3397, 0.6264, 1.6572, 0.6579, 0.6122, -0.2950, -0.3245], "gt");
}

/// rgb at 1.000, 1.0333, 1.0667, 2.0; depth at 0.995 (1 m), 1.030 (2 m),
/// 1.040 (3 m), 1.070 (4 m), 1.5 (5 m); ground truth at 0.999, 1.034, 1.2.
fn synthetic_tum(root: &Path, name: &str) -> (PathBuf, Vec<Vec<u8>>) {
    let dir = root.join(name);
    let rgb_t = ["1.000000", "1.033300", "1.066700", "2.000000"];
    let depth_t = ["0.995000", "1.030000", "1.040000", "1.070000", "1.500000"];
    let mut colours = Vec::new();
    let mut rows = Vec::new();
    for (k, t) in rgb_t.iter().enumerate() {
        let f = format!("rgb/{t}.png");
        colours.push(write_rgb_png(&dir.join(&f), 4, 3, 10 * k as u8));
        rows.push((*t, f));
    }
    write_list(&dir.join("rgb.txt"), "color images", &rows);
    let mut rows = Vec::new();
    for (k, t) in depth_t.iter().enumerate() {
        let f = format!("depth/{t}.png");
        // Pixel 0 has no depth, pixel 1 a value that needs 16 bits.
        let mut v = vec![5000 * (k as u16 + 1); 12];
        v[0] = 0;
        v[1] = 12345;
        write_depth_png(&dir.join(&f), 4, 3, &v);
        rows.push((*t, f));
    }
    write_list(&dir.join("depth.txt"), "depth maps", &rows);
    std::fs::write(
        dir.join("groundtruth.txt"),
        "# timestamp tx ty tz qx qy qz qw\n0.9990 1 0 0 0 0 0 1\n1.0340 2 0 0 0 0 0 1\n1.2000 3 0 0 0 0 0 1\n",
    )
    .unwrap();
    (dir, colours)
}

#[test]
fn tum_associates_depth_and_ground_truth_and_scales_depth() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, colours) = synthetic_tum(tmp.path(), "rgbd_dataset_freiburg2_synthetic");
    let cfg = IngestConfig::new(IngestKind::Tum, &dir);
    let frames = read_all(&cfg);
    // rgb 2.0 has no depth within 0.02 s: left out.
    assert_eq!(frames.len(), 3);
    assert_eq!(
        frames.iter().map(|f| f.stamp_ns).collect::<Vec<_>>(),
        vec![1_000_000_000, 1_033_300_000, 1_066_700_000]
    );
    assert_eq!(frames.iter().map(|f| f.index).collect::<Vec<_>>(), vec![0, 1, 2]);
    // Intrinsics guessed from "freiburg2" in the folder name.
    let c = frames[0].camera;
    assert_eq!([c.fx, c.fy, c.cx, c.cy], [520.9, 521.0, 325.1, 249.7]);
    assert_eq!((c.width, c.height), (4, 3));
    // Depth: frame 1 takes the 1.030 image (3.3 ms) over 1.040 (6.7 ms),
    // frame 2 the 1.070 one; metres = value / 5000.
    for (f, metres) in frames.iter().zip([1.0f32, 2.0, 4.0]) {
        assert_eq!(f.depth[0], 0.0);
        assert!((f.depth[1] - 2.469).abs() < 1e-6, "{}", f.depth[1]);
        assert!(f.depth[2..].iter().all(|&d| (d - metres).abs() < 1e-6), "{}: {:?}", f.source, f.depth);
    }
    for (f, c) in frames.iter().zip(&colours) {
        assert_eq!(&f.rgb, c, "{}", f.source);
    }
    // Ground truth within 0.02 s, else none.
    let gt: Vec<Option<f64>> = frames.iter().map(|f| f.gt_pose.map(|p| p.translation.x)).collect();
    assert_eq!(gt, vec![Some(1.0), Some(2.0), None]);

    // depth_scale overrides the TUM default.
    let mut cfg2 = cfg.clone();
    cfg2.depth_scale = 0.001;
    assert!((read_all(&cfg2)[0].depth[5] - 5.0).abs() < 1e-6);

    // Other folder names (fr1/fr3 guesses: `tum.rs`'s tests), else an error naming the key.
    let (plain, _) = synthetic_tum(tmp.path(), "my_sequence");
    let e = open_err(&IngestConfig::new(IngestKind::Tum, &plain));
    assert!(e.contains("stages.ingest.intrinsics") && e.contains("my_sequence"), "{e}");
}

#[test]
fn tum_rejects_out_of_order_timestamps_and_missing_files() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _) = synthetic_tum(tmp.path(), "fr1_bad");
    let cfg = IngestConfig::new(IngestKind::Tum, &dir);
    assert_eq!(read_all(&cfg).len(), 3);

    // Line 5 (after two comment lines) goes back in time.
    write_list(
        &dir.join("rgb.txt"),
        "color images",
        &[
            ("1.000000", "rgb/1.000000.png".into()),
            ("1.066700", "rgb/1.066700.png".into()),
            ("1.033300", "rgb/1.033300.png".into()),
        ],
    );
    let e = open_err(&cfg);
    assert!(e.contains("rgb.txt:5") && e.contains("out of order"), "{e}");

    write_list(
        &dir.join("rgb.txt"),
        "color images",
        &[("1.000000", "rgb/1.000000.png".into()), ("1.040000", "rgb/missing.png".into())],
    );
    let e = open_err(&cfg);
    assert!(e.contains("rgb/missing.png") && e.contains("rgb.txt line 4"), "{e}");

    std::fs::write(dir.join("groundtruth.txt"), "1.0 0 0 0 0 0 0 1\n0.9 0 0 0 0 0 0 1\n").unwrap();
    write_list(&dir.join("rgb.txt"), "color images", &[("1.000000", "rgb/1.000000.png".into())]);
    let e = open_err(&cfg);
    assert!(e.contains("groundtruth.txt:2") && e.contains("out of order"), "{e}");

    // A repeated ground-truth stamp (real fr2/desk has one) is accepted.
    std::fs::write(dir.join("groundtruth.txt"), "1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n").unwrap();
    assert_eq!(read_all(&cfg).len(), 1);

    let e = open_err(&IngestConfig::new(IngestKind::Tum, tmp.path().join("fr1_nothing")));
    assert!(e.contains("fr1_nothing") && e.contains("not found"), "{e}");
    std::fs::remove_file(dir.join("depth.txt")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("depth.txt"), "{e}");
}

// ---------------------------------------------------------------- stage

fn run_stage(stage: &mut IngestStage) -> Vec<Envelope> {
    let mut out = Outbox::new(stage.name(), stage.outputs());
    let mut all = Vec::new();
    let mut steps = 0;
    while let Produced::Step = stage.produce(&mut out).unwrap() {
        steps += 1;
        let step = out.take();
        assert!(!step.is_empty());
        assert!(step.iter().all(|e| e.stamp_ns == step[0].stamp_ns), "one stamp per step");
        all.extend(step);
        assert!(steps < 10_000);
    }
    assert_eq!(Some(steps), stage.expected_steps());
    assert!(out.take().is_empty());
    all
}

fn decode_all<M: newton_msgs::Message>(out: &[Envelope], topic: newton_msgs::Topic) -> Vec<M> {
    out.iter()
        .filter(|e| e.topic == topic)
        .map(|e| newton_msgs::decode::<M>(&topic.name(), &e.payload).unwrap())
        .collect()
}

#[test]
fn stage_publishes_the_slambook_frames() {
    // By default each frame is stored once: no pixel mirrors.
    let plain = IngestStage::new(&slambook_cfg()).unwrap();
    assert_eq!(
        plain.outputs(),
        vec![
            topics::INGEST_FRAMES.topic(),
            topics::INGEST_STATUS.topic(),
            topics::INGEST_CALIBRATION.topic(),
            topics::INGEST_GT_POSE.topic()
        ]
    );
    let mut cfg = slambook_cfg();
    cfg.foxglove_images = true;
    let mut stage = IngestStage::new(&cfg).unwrap();
    assert_eq!(stage.name(), "ingest");
    assert!(stage.inputs().is_empty());
    assert_eq!(
        stage.outputs(),
        vec![
            topics::INGEST_FRAMES.topic(),
            topics::INGEST_STATUS.topic(),
            topics::INGEST_IMAGE.topic(),
            topics::INGEST_DEPTH.topic(),
            topics::INGEST_CALIBRATION.topic(),
            topics::INGEST_GT_POSE.topic()
        ]
    );
    assert_eq!(stage.expected_steps(), Some(5));
    let out = run_stage(&mut stage);
    let frames: Vec<pb::RgbdFrame> = decode_all(&out, topics::INGEST_FRAMES.topic());
    let reference = read_all(&slambook_cfg());
    assert_eq!(frames.len(), 5);
    for (i, (m, f)) in frames.iter().zip(&reference).enumerate() {
        let h = m.header.as_ref().unwrap();
        assert_eq!((h.seq, h.stamp_ns, h.stage.as_str()), (i as u64, i as u64 * 50_000_000, "ingest"));
        assert!(h.consumed.is_empty(), "a source consumes nothing");
        assert_eq!(m.frame_index, i as u64);
        assert_eq!(m.source, format!("color/{}.png", i + 1));
        let c = m.camera.as_ref().unwrap();
        assert_eq!((c.width, c.height, c.fx, c.fy, c.cx, c.cy), (640, 480, 518.0, 519.0, 325.5, 253.5));
        assert_eq!(m.rgb, f.rgb);
        assert_eq!(frame_depth(m), f.depth);
        assert!(m.depth.is_empty() && m.depth_scale == 0.001, "16-bit millimetres travel as 16 bits");
        let p = m.gt_pose.as_ref().unwrap();
        assert_eq!([p.tx, p.ty, p.tz, p.qx, p.qy, p.qz, p.qw], f.gt_pose.unwrap().to_tum());
    }
    let status: Vec<pb::IngestStatus> = decode_all(&out, topics::INGEST_STATUS.topic());
    assert_eq!(status.iter().map(|s| s.frames_emitted).collect::<Vec<_>>(), vec![1, 2, 3, 4, 5]);
    assert!(status.iter().all(|s| s.frames_skipped == 0 && s.source.contains("slambook-joinmap")));
    for t in [
        topics::INGEST_IMAGE.topic(),
        topics::INGEST_DEPTH.topic(),
        topics::INGEST_CALIBRATION.topic(),
        topics::INGEST_GT_POSE.topic(),
    ] {
        let seqs: Vec<u64> = out.iter().filter(|e| e.topic == t).map(|e| e.seq).collect();
        assert_eq!(seqs, vec![0, 1, 2, 3, 4], "{}", t.name());
    }
    let img = out.iter().find(|e| e.topic == topics::INGEST_DEPTH).unwrap();
    let img = <newton_msgs::foxglove::RawImage as prost::Message>::decode(&img.payload[..]).unwrap();
    assert_eq!((img.encoding.as_str(), img.width, img.step, img.data.len()), ("32FC1", 640, 2560, 640 * 480 * 4));
    let tf = out.iter().rfind(|e| e.topic == topics::INGEST_GT_POSE).unwrap();
    let tf = <newton_msgs::foxglove::FrameTransform as prost::Message>::decode(&tf.payload[..]).unwrap();
    assert_eq!((tf.parent_frame_id.as_str(), tf.child_frame_id.as_str()), ("world", "camera"));
    assert_eq!(tf.timestamp.unwrap().nanos, 200_000_000);

    // Deterministic: a second run publishes the same bytes.
    let again = run_stage(&mut IngestStage::new(&cfg).unwrap());
    assert_eq!(out, again);
}

#[test]
fn stage_applies_stride_max_frames_and_foxglove_off() {
    let mut cfg = slambook_cfg();
    cfg.files_mut().unwrap().stride = 2;
    cfg.foxglove = false;
    let mut stage = IngestStage::new(&cfg).unwrap();
    assert_eq!(stage.outputs(), vec![topics::INGEST_FRAMES.topic(), topics::INGEST_STATUS.topic()]);
    let out = run_stage(&mut stage);
    assert!(out.iter().all(|e| e.topic == topics::INGEST_FRAMES || e.topic == topics::INGEST_STATUS));
    let frames: Vec<pb::RgbdFrame> = decode_all(&out, topics::INGEST_FRAMES.topic());
    let got: Vec<(u64, u64, u64)> = frames
        .iter()
        .map(|m| (m.header.as_ref().unwrap().seq, m.frame_index, m.header.as_ref().unwrap().stamp_ns))
        .collect();
    assert_eq!(got, vec![(0, 0, 0), (1, 2, 100_000_000), (2, 4, 200_000_000)]);

    cfg.max_frames = 2;
    let frames: Vec<pb::RgbdFrame> =
        decode_all(&run_stage(&mut IngestStage::new(&cfg).unwrap()), topics::INGEST_FRAMES.topic());
    assert_eq!(frames.iter().map(|m| m.frame_index).collect::<Vec<_>>(), vec![0, 2]);
}

#[test]
fn stage_stamps_tum_frames_with_their_timestamps() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, _) = synthetic_tum(tmp.path(), "rgbd_dataset_freiburg3_synthetic");
    let mut stage = IngestStage::new(&IngestConfig::new(IngestKind::Tum, &dir)).unwrap();
    let out = run_stage(&mut stage);
    let frames: Vec<pb::RgbdFrame> = decode_all(&out, topics::INGEST_FRAMES.topic());
    let stamps: Vec<u64> = frames.iter().map(|m| m.header.as_ref().unwrap().stamp_ns).collect();
    assert_eq!(stamps, vec![1_000_000_000, 1_033_300_000, 1_066_700_000]);
    assert_eq!(frames[1].source, "rgb/1.033300.png");
    // Two frames have ground truth, so two transforms.
    assert_eq!(out.iter().filter(|e| e.topic == topics::INGEST_GT_POSE).count(), 2);
    assert!(frames[2].gt_pose.is_none());
}
