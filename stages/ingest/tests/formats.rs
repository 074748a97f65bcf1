#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The Replica, ScanNet, ICL-NUIM and MCAP readers, and the crop and resize
//! options: against the real ICL-NUIM frames in `../shared/data` and data
//! sets written here in the exact layouts, with known values.

use newton_dataflow::{Envelope, Outbox, Produced, RecordConfig, RunMode, Source, Stage};
use newton_dataflow::{McapSink, RunInfo};
use newton_geom::{Camera, Pose};
use newton_ingest::{Frame, IngestConfig, IngestKind, IngestStage, Input, Reader};
use newton_msgs::foxglove::{CameraCalibration, RawImage};
use newton_msgs::{foxglove_msgs, pb, topics, Topic};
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

fn icl_dir() -> PathBuf {
    let dir = data_dir().join("rgbd-frames/icl-nuim-5");
    assert!(dir.is_dir(), "ICL-NUIM test frames not found at {}", dir.display());
    dir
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

/// Row-major rotation matrix of a pose's quaternion (computed here, not by the crate).
fn rotation_rows(p: &Pose) -> [[f64; 3]; 3] {
    let q = p.rotation;
    let (x, y, z, w) = (q.x, q.y, q.z, q.w);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

fn assert_pose_matrix(p: &Pose, m: &[f64; 16], what: &str) {
    let r = rotation_rows(p);
    for i in 0..3 {
        for j in 0..3 {
            assert!((r[i][j] - m[4 * i + j]).abs() < 1e-9, "{what}: R[{i}][{j}] is {} not {}", r[i][j], m[4 * i + j]);
        }
    }
    let t = [p.translation.x, p.translation.y, p.translation.z];
    for i in 0..3 {
        assert!((t[i] - m[4 * i + 3]).abs() < 1e-12, "{what}: t[{i}] is {} not {}", t[i], m[4 * i + 3]);
    }
}

fn write_rgb(path: &Path, w: u32, h: u32, px: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&px(x, y));
        }
    }
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbImage::from_raw(w, h, data.clone()).unwrap().save(path).unwrap();
    data
}

fn write_depth_png(path: &Path, w: u32, h: u32, values: &[u16]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, values.to_vec()).unwrap().save(path).unwrap();
}

fn matrix_text(m: &[f64; 16], one_line: bool) -> String {
    let rows: Vec<String> =
        m.chunks(4).map(|r| r.iter().map(|v| format!("{v:.17e}")).collect::<Vec<_>>().join(" ")).collect();
    if one_line {
        rows.join(" ")
    } else {
        rows.join("\n") + "\n"
    }
}

/// world_from_camera: rotation by `deg` about z, then translation `t`.
fn rz(deg: f64, t: [f64; 3]) -> [f64; 16] {
    let (s, c) = deg.to_radians().sin_cos();
    [c, -s, 0.0, t[0], s, c, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0]
}

fn run_stage(stage: &mut IngestStage) -> Vec<Envelope> {
    let mut out = Outbox::new(stage.name(), stage.outputs());
    let mut all = Vec::new();
    while let Produced::Step = stage.produce(&mut out).unwrap() {
        all.extend(out.take());
        assert!(all.len() < 100_000);
    }
    all.extend(out.take());
    all
}

fn decode_all<M: newton_msgs::Message>(out: &[Envelope], topic: Topic) -> Vec<M> {
    out.iter()
        .filter(|e| e.topic == topic)
        .map(|e| newton_msgs::decode::<M>(&topic.name(), &e.payload).unwrap())
        .collect()
}

// ---------------------------------------------------------------- ICL-NUIM

/// `trajectory.log` parsed here: blocks of a metadata line and 4 rows.
fn icl_trajectory(dir: &Path) -> Vec<[f64; 16]> {
    let text = std::fs::read_to_string(dir.join("trajectory.log")).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len() % 5, 0);
    lines
        .chunks(5)
        .enumerate()
        .map(|(k, b)| {
            let meta: Vec<u64> = b[0].split_whitespace().map(|t| t.parse().unwrap()).collect();
            assert_eq!(meta[0], k as u64, "block {k}");
            let v: Vec<f64> =
                b[1..].iter().flat_map(|l| l.split_whitespace().map(|t| t.parse::<f64>().unwrap())).collect();
            v.try_into().unwrap()
        })
        .collect()
}

#[test]
fn icl_nuim_reads_the_real_frames() {
    let dir = icl_dir();
    let cfg = IngestConfig::new(IngestKind::IclNuim, &dir);
    let frames = read_all(&cfg);
    assert_eq!(frames.len(), 5);
    let traj = icl_trajectory(&dir);
    assert_eq!(traj.len(), 5);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index, i as u64);
        assert_eq!(f.stamp_ns, i as u64 * 50_000_000, "20 Hz virtual clock");
        assert_eq!(f.source, format!("color/{i:05}.jpg"));
        let c = f.camera;
        assert_eq!((c.width, c.height), (640, 480));
        assert_eq!([c.fx, c.fy, c.cx, c.cy], [525.0, 525.0, 319.5, 239.5]);
        assert_eq!(f.rgb, image::open(dir.join(format!("color/{i:05}.jpg"))).unwrap().into_rgb8().into_raw());
        // 16-bit millimetres: every pixel is raw / 1000.
        let raw = match image::open(dir.join(format!("depth/{i:05}.png"))).unwrap() {
            image::DynamicImage::ImageLuma16(b) => b.into_raw(),
            other => panic!("depth {i} is {:?}", other.color()),
        };
        assert_eq!(f.depth.len(), raw.len());
        for (d, &r) in f.depth.iter().zip(&raw) {
            assert_eq!(*d, (f64::from(r) * 0.001) as f32);
        }
        let valid: Vec<f32> = f.depth.iter().copied().filter(|&d| d > 0.0).collect();
        assert!(valid.len() > 640 * 480 * 3 / 4, "frame {i}: only {} valid depth pixels", valid.len());
        assert!(valid.iter().all(|&d| (0.3..10.0).contains(&d)), "frame {i}: depth outside a living room");
        let m = median(valid);
        assert!((1.0..4.0).contains(&m), "frame {i}: median depth {m} m");
        assert_pose_matrix(f.gt_pose.as_ref().unwrap(), &traj[i], &format!("frame {i}"));
    }
    assert_ne!(frames[0].rgb, frames[1].rgb);
    assert_ne!(frames[0].gt_pose, frames[4].gt_pose);

    // The stage publishes them, with their ground truth.
    let out = run_stage(&mut IngestStage::new(&cfg).unwrap());
    let msgs: Vec<pb::RgbdFrame> = decode_all(&out, topics::INGEST_FRAMES.topic());
    assert_eq!(msgs.len(), 5);
    assert!(msgs.iter().all(|m| m.gt_pose.is_some() && m.camera.unwrap().fx == 525.0));
}

/// A writable copy of the real ICL-NUIM folder.
fn icl_copy(root: &Path) -> PathBuf {
    let src = icl_dir();
    let dst = root.join("icl");
    for sub in ["color", "depth"] {
        std::fs::create_dir_all(dst.join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dst.join(sub).join(e.file_name())).unwrap();
        }
    }
    for f in ["rgbd.match", "trajectory.log", "camera_primesense.json"] {
        std::fs::copy(src.join(f), dst.join(f)).unwrap();
    }
    dst
}

#[test]
fn icl_nuim_defaults_config_and_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = icl_copy(tmp.path());
    let mut cfg = IngestConfig::new(IngestKind::IclNuim, &dir);

    // The file's intrinsics are column-major: change cx to see it read.
    std::fs::write(
        dir.join("camera_primesense.json"),
        r#"{"width": 640, "height": 480, "intrinsic_matrix": [500.0, 0, 0, 0, 510.0, 0, 320.0, 240.0, 1]}"#,
    )
    .unwrap();
    let r = Reader::open(&cfg).unwrap();
    assert_eq!(r.intrinsics(), [500.0, 510.0, 320.0, 240.0]);
    // Without it, the ICL-NUIM camera; the config wins over both.
    std::fs::remove_file(dir.join("camera_primesense.json")).unwrap();
    assert_eq!(Reader::open(&cfg).unwrap().intrinsics(), [525.0, 525.0, 319.5, 239.5]);
    cfg.intrinsics = Some([1.0, 2.0, 3.0, 4.0]);
    assert_eq!(read_all(&cfg)[0].camera.fx, 1.0);
    cfg.intrinsics = None;

    // A size the intrinsics are not for is an error naming both.
    std::fs::write(
        dir.join("camera_primesense.json"),
        r#"{"width": 320, "height": 240, "intrinsic_matrix": [262.5, 0, 0, 0, 262.5, 0, 159.5, 119.5, 1]}"#,
    )
    .unwrap();
    let e = Reader::open(&cfg).unwrap().next().unwrap().unwrap_err().to_string();
    assert!(e.contains("640x480") && e.contains("320x240") && e.contains("camera_primesense.json"), "{e}");
    std::fs::write(
        dir.join("camera_primesense.json"),
        r#"{"width": 640, "height": 480, "intrinsic_matrix": [525.0, 0, 0]}"#,
    )
    .unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("camera_primesense.json") && e.contains("9"), "{e}");
    std::fs::remove_file(dir.join("camera_primesense.json")).unwrap();

    // A non-finite pose block: that frame is skipped and counted.
    let log = std::fs::read_to_string(dir.join("trajectory.log")).unwrap();
    let mut lines: Vec<String> = log.lines().map(str::to_string).collect();
    lines[6] = "nan nan nan nan".into(); // first row of frame 1's matrix
    std::fs::write(dir.join("trajectory.log"), lines.join("\n")).unwrap();
    let mut reader = Reader::open(&cfg).unwrap();
    let got: Vec<u64> = reader.by_ref().map(|f| f.unwrap().index).collect();
    assert_eq!(got, vec![0, 2, 3, 4]);
    assert_eq!(reader.skipped(), 1);
    lines[6] = "1 2 3".into();
    std::fs::write(dir.join("trajectory.log"), lines.join("\n")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("trajectory.log:7") && e.contains("expected 4 numbers"), "{e}");
    std::fs::write(dir.join("trajectory.log"), log).unwrap();

    // rgbd.match: depth first; a missing file names file and line.
    std::fs::write(dir.join("rgbd.match"), "depth/00000.png color/00000.jpg\ncolor/00001.jpg depth/00001.png\n")
        .unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("rgbd.match:2") && e.contains("depth file comes first"), "{e}");
    std::fs::write(dir.join("rgbd.match"), "depth/00000.png color/00000.jpg\ndepth/00009.png color/00001.jpg\n")
        .unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("depth/00009.png") && e.contains("rgbd.match line 2"), "{e}");
    std::fs::remove_file(dir.join("rgbd.match")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("rgbd.match"), "{e}");
}

// ---------------------------------------------------------------- Replica

/// Replica depth units: metres * 6553.5; 13107 = 2 m exactly.
const REPLICA_2M: u16 = 13107;

fn synthetic_replica(root: &Path, w: u32, h: u32, poses: &[[f64; 16]]) -> PathBuf {
    let dir = root.join("room0");
    for (i, _) in poses.iter().enumerate() {
        let v = 40 * i as u8 + 20;
        write_rgb(&dir.join(format!("results/frame{i:06}.jpg")), w, h, |_, _| [v, 100, 200 - v]);
        let mut depth = vec![REPLICA_2M * (i as u16 + 1); (w * h) as usize];
        depth[0] = 0;
        write_depth_png(&dir.join(format!("results/depth{i:06}.png")), w, h, &depth);
    }
    let traj: Vec<String> = poses.iter().map(|m| matrix_text(m, true)).collect();
    std::fs::write(dir.join("traj.txt"), traj.join("\n") + "\n").unwrap();
    dir
}

#[test]
fn replica_reads_the_nice_slam_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let poses = [rz(0.0, [0.0, 0.0, 0.0]), rz(90.0, [1.0, 2.0, 3.0]), rz(-30.0, [-1.5, 0.25, 0.0])];
    let dir = synthetic_replica(tmp.path(), 8, 6, &poses);
    let mut cfg = IngestConfig::new(IngestKind::Replica, &dir);
    // The default intrinsics are for 1200x680 renders only.
    let e = Reader::open(&cfg).unwrap().next().unwrap().unwrap_err().to_string();
    assert!(
        e.contains("frame000000.jpg")
            && e.contains("8x6")
            && e.contains("1200x680")
            && e.contains("stages.ingest.intrinsics"),
        "{e}"
    );

    cfg.intrinsics = Some([6.0, 6.0, 3.5, 2.5]);
    cfg.files_mut().unwrap().rate_hz = 10.0;
    let frames = read_all(&cfg);
    assert_eq!(frames.len(), 3);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index, i as u64);
        assert_eq!(f.stamp_ns, i as u64 * 100_000_000);
        assert_eq!(f.source, format!("results/frame{i:06}.jpg"));
        assert_eq!((f.camera.width, f.camera.height, f.camera.fx, f.camera.cx), (8, 6, 6.0, 3.5));
        assert_eq!(f.depth[0], 0.0, "0 = no depth");
        let want = 2.0 * (i + 1) as f32;
        assert!(f.depth[1..].iter().all(|&d| (d - want).abs() < 1e-5), "frame {i}: {:?}", &f.depth[..4]);
        // JPEG of a flat colour: within a few levels.
        let v = 40 * i as i32 + 20;
        for px in f.rgb.chunks(3) {
            assert!(
                (px[0] as i32 - v).abs() <= 3
                    && (px[1] as i32 - 100).abs() <= 3
                    && (px[2] as i32 - (200 - v)).abs() <= 3,
                "{px:?}"
            );
        }
        assert_pose_matrix(f.gt_pose.as_ref().unwrap(), &poses[i], &format!("frame {i}"));
    }
    // depth_scale overrides 1/6553.5.
    cfg.depth_scale = 0.001;
    assert!((read_all(&cfg)[0].depth[1] - 13.107).abs() < 1e-4);
    cfg.depth_scale = cfg.kind().default_depth_scale();

    // A bad traj.txt line names file and line; a missing depth names the file.
    let good = std::fs::read_to_string(dir.join("traj.txt")).unwrap();
    std::fs::write(dir.join("traj.txt"), format!("{}\n1 0 0\n", matrix_text(&poses[0], true))).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("traj.txt:2") && e.contains("expected 16 numbers"), "{e}");
    std::fs::write(dir.join("traj.txt"), &good).unwrap();
    std::fs::remove_file(dir.join("results/depth000002.png")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("depth000002.png") && e.contains("missing"), "{e}");
    std::fs::remove_dir_all(dir.join("results")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("results") && e.contains("NICE-SLAM"), "{e}");
}

#[test]
fn replica_default_intrinsics_at_1200x680() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = synthetic_replica(tmp.path(), 1200, 680, &[rz(10.0, [0.5, 0.0, 0.0])]);
    let frames = read_all(&IngestConfig::new(IngestKind::Replica, &dir));
    assert_eq!(frames.len(), 1);
    let c = frames[0].camera;
    assert_eq!([c.width as f64, c.height as f64, c.fx, c.fy, c.cx, c.cy], [1200.0, 680.0, 600.0, 600.0, 599.5, 339.5]);
    assert!((frames[0].depth[5] - 2.0).abs() < 1e-6);
}

// ---------------------------------------------------------------- ScanNet

/// Frames 0, 1, 2, 10 (numeric order), colour 16x12, depth 8x6; frame 2's
/// pose is ScanNet's `-inf` matrix.
fn synthetic_scannet(root: &Path) -> (PathBuf, Vec<[f64; 16]>) {
    let dir = root.join("scene0000_00");
    let numbers = [0u32, 1, 2, 10];
    let poses: Vec<[f64; 16]> = numbers.iter().map(|&n| rz(n as f64 * 5.0, [n as f64, 0.5, -1.0])).collect();
    for (k, &n) in numbers.iter().enumerate() {
        let v = 50 * k as u8 + 30;
        write_rgb(&dir.join(format!("color/{n}.jpg")), 16, 12, |_, _| [v, 255 - v, 128]);
        let mut depth = vec![1000 + 250 * k as u16; 48];
        depth[7] = 0;
        write_depth_png(&dir.join(format!("depth/{n}.png")), 8, 6, &depth);
        let text = if n == 2 { "-inf -inf -inf -inf\n".repeat(4) } else { matrix_text(&poses[k], false) };
        std::fs::create_dir_all(dir.join("pose")).unwrap();
        std::fs::write(dir.join(format!("pose/{n}.txt")), text).unwrap();
    }
    std::fs::create_dir_all(dir.join("intrinsic")).unwrap();
    std::fs::write(dir.join("intrinsic/intrinsic_depth.txt"), "7.5 0 3.75 0\n0 7.25 2.5 0\n0 0 1 0\n0 0 0 1\n")
        .unwrap();
    std::fs::write(dir.join("intrinsic/intrinsic_color.txt"), "15 0 8 0\n0 15 6 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    (dir, poses)
}

#[test]
fn scannet_reads_exported_frames_resizing_colour_and_skipping_inf_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, poses) = synthetic_scannet(tmp.path());
    let cfg = IngestConfig::new(IngestKind::Scannet, &dir);
    let mut reader = Reader::open(&cfg).unwrap();
    assert_eq!(
        reader.entries().iter().map(|e| e.source.as_str()).collect::<Vec<_>>(),
        vec!["color/0.jpg", "color/1.jpg", "color/2.jpg", "color/10.jpg"]
    );
    let frames: Vec<Frame> = reader.by_ref().collect::<Result<_, _>>().unwrap();
    assert_eq!(reader.skipped(), 1, "the -inf frame is skipped and counted");
    assert_eq!(frames.iter().map(|f| f.index).collect::<Vec<_>>(), vec![0, 1, 3]);
    assert_eq!(frames[2].source, "color/10.jpg");
    for (f, k) in frames.iter().zip([0usize, 1, 3]) {
        // Colour brought to the depth size; the depth intrinsics.
        let c = f.camera;
        assert_eq!([c.width as f64, c.height as f64, c.fx, c.fy, c.cx, c.cy], [8.0, 6.0, 7.5, 7.25, 3.75, 2.5]);
        assert_eq!(f.rgb.len(), 8 * 6 * 3);
        let v = 50 * k as i32 + 30;
        for px in f.rgb.chunks(3) {
            assert!(
                (px[0] as i32 - v).abs() <= 3
                    && (px[1] as i32 - (255 - v)).abs() <= 3
                    && (px[2] as i32 - 128).abs() <= 3,
                "{px:?}"
            );
        }
        let want = (1000.0 + 250.0 * k as f32) / 1000.0;
        assert_eq!(f.depth[7], 0.0);
        assert!(f.depth.iter().enumerate().all(|(p, &d)| p == 7 || (d - want).abs() < 1e-6), "{:?}", f.depth);
        assert_pose_matrix(f.gt_pose.as_ref().unwrap(), &poses[k], &f.source);
        assert_eq!(f.stamp_ns, k as u64 * 50_000_000, "the skipped frame keeps its slot on the clock");
    }

    // The stage counts the skip and says why.
    let out = run_stage(&mut IngestStage::new(&cfg).unwrap());
    let status: Vec<pb::IngestStatus> = decode_all(&out, topics::INGEST_STATUS.topic());
    assert_eq!(status.last().map(|s| (s.frames_emitted, s.frames_skipped)), Some((3, 1)));
    let warnings: Vec<&String> = status.iter().flat_map(|s| &s.warnings).collect();
    assert_eq!(warnings.len(), 1);
    assert!(warnings[0].contains("pose/2.txt") && warnings[0].contains("non-finite"), "{warnings:?}");

    // Config intrinsics replace intrinsic_depth.txt; without either, a clear error.
    let mut cfg2 = cfg.clone();
    cfg2.intrinsics = Some([1.0, 1.0, 1.0, 1.0]);
    assert_eq!(read_all(&cfg2)[0].camera.fx, 1.0);
    std::fs::remove_file(dir.join("intrinsic/intrinsic_depth.txt")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("stages.ingest.intrinsics") && e.contains("intrinsic_depth.txt"), "{e}");
    std::fs::write(dir.join("intrinsic/intrinsic_depth.txt"), "7.5 0 3.75\n").unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("intrinsic_depth.txt") && e.contains("16 numbers"), "{e}");
    std::fs::write(dir.join("intrinsic/intrinsic_depth.txt"), "7.5 0 3.75 0\n0 7.25 2.5 0\n0 0 1 0\n0 0 0 1\n")
        .unwrap();

    // A malformed pose file, a missing pose and a missing depth name the file.
    std::fs::write(dir.join("pose/1.txt"), "1 0 0 x\n").unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("pose/1.txt") && e.contains("\"x\""), "{e}");
    std::fs::remove_file(dir.join("pose/1.txt")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("pose/1.txt") && e.contains("missing"), "{e}");
    std::fs::write(dir.join("pose/1.txt"), matrix_text(&poses[1], false)).unwrap();
    assert_eq!(read_all(&cfg).len(), 3);
    std::fs::remove_file(dir.join("depth/10.png")).unwrap();
    let e = open_err(&cfg);
    assert!(e.contains("depth/10.png") && e.contains("missing"), "{e}");
}

// ---------------------------------------------------------------- crop and resize

/// One 8x6 frame: colour encodes (x, y), depth is 1 + x/10 + y metres with
/// holes (0) on a diagonal.
fn synthetic_grid(root: &Path) -> (PathBuf, Vec<u8>, Vec<f32>) {
    let dir = root.join("grid");
    let rgb = write_rgb(&dir.join("color/1.png"), 8, 6, |x, y| [(x * 30) as u8, (y * 40) as u8, 7]);
    let mut raw = Vec::new();
    for y in 0..6u16 {
        for x in 0..8u16 {
            raw.push(if x == y { 0 } else { 1000 + 100 * x + 1000 * y });
        }
    }
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    let mut b = b"P5\n8 6\n65535\n".to_vec();
    b.extend(raw.iter().flat_map(|v| v.to_be_bytes()));
    std::fs::write(dir.join("depth/1.pgm"), b).unwrap();
    std::fs::write(dir.join("pose.txt"), "0 0 0 0 0 0 1\n").unwrap();
    let depth = raw.iter().map(|&v| (f64::from(v) * 0.001) as f32).collect();
    (dir, rgb, depth)
}

const GRID_K: [f64; 4] = [10.0, 11.0, 3.5, 2.5];

#[test]
fn crop_then_resize_sizes_intrinsics_and_depth_holes() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, rgb, depth) = synthetic_grid(tmp.path());
    let mut cfg = IngestConfig::new(IngestKind::Folder, &dir);
    cfg.intrinsics = Some(GRID_K);
    let base = Camera { width: 8, height: 6, fx: 10.0, fy: 11.0, cx: 3.5, cy: 2.5 };
    assert_eq!(read_all(&cfg)[0].camera, base);

    // Crop 1 px from every edge: 6x4, principal point moves by 1, pixels exact.
    cfg.crop = 1;
    let f = &read_all(&cfg)[0];
    assert_eq!(f.camera, Camera { width: 6, height: 4, fx: 10.0, fy: 11.0, cx: 2.5, cy: 1.5 });
    assert_eq!(f.camera, base.cropped(1));
    for y in 0..4 {
        for x in 0..6 {
            let (sx, sy) = (x + 1, y + 1);
            assert_eq!(f.depth[y * 6 + x], depth[sy * 8 + sx]);
            assert_eq!(&f.rgb[(y * 6 + x) * 3..(y * 6 + x) * 3 + 3], &rgb[(sy * 8 + sx) * 3..(sy * 8 + sx) * 3 + 3]);
        }
    }

    // Resize to half: Camera::scaled; depth nearest = the source pixel under
    // the centre, (2x + 1, 2y + 1); holes stay 0 and no depth is invented.
    cfg.crop = 0;
    cfg.resize = Some([4, 3]);
    let f = &read_all(&cfg)[0];
    assert_eq!(f.camera, base.scaled(4, 3));
    assert_eq!([f.camera.fx, f.camera.fy, f.camera.cx, f.camera.cy], [5.0, 5.5, 1.5, 1.0]);
    assert_eq!((f.rgb.len(), f.depth.len()), (4 * 3 * 3, 4 * 3));
    for y in 0..3 {
        for x in 0..4 {
            assert_eq!(f.depth[y * 4 + x], depth[(2 * y + 1) * 8 + 2 * x + 1], "({x}, {y})");
        }
    }
    assert_eq!(f.depth[0], 0.0, "(1, 1) is a hole and stays one");
    // Bilinear colour: blue is 7 everywhere, red grows with x, green with y.
    assert!(f.rgb.chunks(3).all(|p| p[2] == 7));
    assert!(f.rgb[0] < f.rgb[3] && f.rgb[3] < f.rgb[6], "{:?}", &f.rgb[..12]);
    assert!(f.rgb[1] < f.rgb[4 * 3 + 1], "{:?}", f.rgb);

    // Upscale: every depth value is a source value (holes included).
    cfg.resize = Some([16, 12]);
    let f = &read_all(&cfg)[0];
    assert_eq!(f.camera, base.scaled(16, 12));
    assert!(f.depth.iter().all(|d| depth.contains(d)));
    assert_eq!(f.depth.iter().filter(|&&d| d == 0.0).count(), 6 * 4, "each of the 6 holes becomes 2x2");

    // Crop first, then resize.
    cfg.crop = 1;
    cfg.resize = Some([3, 2]);
    let f = &read_all(&cfg)[0];
    assert_eq!(f.camera, base.cropped(1).scaled(3, 2));
    assert_eq!(f.depth.len(), 6);

    // The stage publishes the processed frame and its camera.
    let out = run_stage(&mut IngestStage::new(&cfg).unwrap());
    let m: Vec<pb::RgbdFrame> = decode_all(&out, topics::INGEST_FRAMES.topic());
    let c = m[0].camera.unwrap();
    assert_eq!((c.width, c.height, c.fx), (3, 2, f.camera.fx));
    assert_eq!(newton_msgs::codec::frame_depth(&m[0]), f.depth);

    // A crop that leaves nothing names the key when the frame is read.
    cfg.crop = 3;
    cfg.resize = None;
    let e = Reader::open(&cfg).unwrap().next().unwrap().unwrap_err().to_string();
    assert!(e.starts_with("stages.ingest.crop") && e.contains("8x6"), "{e}");
}

#[test]
fn new_config_keys_parse_and_are_checked() {
    for (name, kind, scale) in [
        ("replica", IngestKind::Replica, 1.0 / 6553.5),
        ("scannet", IngestKind::Scannet, 0.001),
        ("icl-nuim", IngestKind::IclNuim, 0.001),
        ("mcap", IngestKind::Mcap, 0.001),
    ] {
        let cfg: IngestConfig = serde_json::from_str(&format!(r#"{{"kind": "{name}", "path": "x"}}"#)).unwrap();
        assert_eq!((cfg.kind(), cfg.kind().as_str(), cfg.depth_scale), (kind, name, scale));
        assert_eq!((cfg.crop, cfg.resize), (0, None));
        assert_eq!(IngestConfig::new(kind, "x").depth_scale, scale);
    }
    let cfg: IngestConfig =
        serde_json::from_str(r#"{"kind": "mcap", "path": "r.mcap", "crop": 8, "resize": [320, 240], "color_topic": "cam/color", "depth_topic": "cam/depth"}"#).unwrap();
    assert_eq!((cfg.crop, cfg.resize), (8, Some([320, 240])));
    let Input::Mcap(m) = &cfg.input else { panic!("{cfg:?}") };
    assert_eq!((m.color_topic.as_deref(), m.depth_topic.as_deref()), (Some("cam/color"), Some("cam/depth")));
    assert!(serde_json::from_str::<IngestConfig>(r#"{"kind": "icl_nuim", "path": "x"}"#).is_err());

    let error = |json: &str| serde_json::from_str::<IngestConfig>(json).unwrap_err().to_string();
    assert!(error(r#"{"kind": "mcap", "path": "r", "resize": [0, 240]}"#).contains("stages.ingest.resize"));
    assert!(error(r#"{"kind": "mcap", "path": "r", "crop": 100000}"#).contains("stages.ingest.crop"));
    assert!(error(r#"{"kind": "mcap", "path": "r", "depth_topic": " "}"#).contains("stages.ingest.depth_topic"));
    let e = error(r#"{"kind": "tum", "path": "x", "color_topic": "cam"}"#);
    assert!(e.contains("stages.ingest.color_topic") && e.contains("kinds mcap and ros2 do"), "{e}");
}

// ---------------------------------------------------------------- MCAP

fn run_info(run: &str) -> RunInfo {
    RunInfo {
        run: run.into(),
        mode: RunMode::Lockstep,
        seed: 1,
        pipeline_toml: String::new(),
        stages: vec!["ingest".into()],
    }
}

fn record(path: &Path, run: &str, chunk_size: u64, topics: &[Topic], msgs: &[Envelope]) {
    let cfg = RecordConfig { chunk_size, ..RecordConfig::default() };
    let mut sink = McapSink::create(path, &cfg, &run_info(run), topics).unwrap();
    for m in msgs {
        sink.write(m, m.stamp_ns).unwrap();
    }
    sink.finish().unwrap();
}

/// A 4-frame folder of 4x3 images (frame 3 with a non-finite pose).
fn synthetic_folder(root: &Path) -> IngestConfig {
    let dir = root.join("plain");
    for n in 1..=4u16 {
        write_rgb(&dir.join(format!("color/{n}.png")), 4, 3, |x, y| {
            [(x * 60) as u8 + n as u8, (y * 80) as u8, 3 * n as u8]
        });
        let mut b = b"P5\n4 3\n65535\n".to_vec();
        b.extend((0..12u16).flat_map(|k| (if k == 5 { 0 } else { 1000 * n + k }).to_be_bytes()));
        std::fs::create_dir_all(dir.join("depth")).unwrap();
        std::fs::write(dir.join(format!("depth/{n}.pgm")), b).unwrap();
    }
    std::fs::write(dir.join("pose.txt"), "0 0 0 0 0 0 1\n1 0 0 0 0.7071 0 0.7071\nnan 0 0 0 0 0 1\n3 2 1 0 0 0 1\n")
        .unwrap();
    let mut cfg = IngestConfig::new(IngestKind::Folder, &dir);
    cfg.intrinsics = Some([4.0, 4.5, 1.5, 1.0]);
    cfg
}

#[test]
fn mcap_reads_the_frames_of_a_newton_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = synthetic_folder(tmp.path());
    let mut stage = IngestStage::new(&folder).unwrap();
    let outputs = stage.outputs();
    let published = run_stage(&mut stage);
    let path = tmp.path().join("runs/other-run/run.mcap");
    // Small chunks: one frame per chunk, so a cut keeps the first ones.
    record(&path, "other-run", 64, &outputs, &published);

    let cfg = IngestConfig::new(IngestKind::Mcap, &path);
    let reference: Vec<Frame> = read_all(&folder);
    let frames = read_all(&cfg);
    assert_eq!(frames.len(), 3, "the frame with the non-finite pose was never published");
    assert_eq!(frames, reference, "frames, stamps, cameras, poses and sources survive the recording");
    assert_eq!(frames.iter().map(|f| f.index).collect::<Vec<_>>(), vec![0, 1, 3]);
    assert_eq!(frames[2].stamp_ns, 150_000_000, "stamps come from the messages");
    assert_eq!(Reader::open(&cfg).unwrap().intrinsics(), [4.0, 4.5, 1.5, 1.0]);

    // Ingesting the recording publishes the same ingest/frames bytes.
    let again = run_stage(&mut IngestStage::new(&cfg).unwrap());
    let frames_of = |v: &[Envelope]| v.iter().filter(|e| e.topic == topics::INGEST_FRAMES).cloned().collect::<Vec<_>>();
    assert_eq!(frames_of(&again), frames_of(&published));

    // Config intrinsics replace the recorded ones; crop and resize apply.
    let mut cfg2 = cfg.clone();
    cfg2.intrinsics = Some([8.0, 9.0, 2.0, 1.5]);
    cfg2.resize = Some([2, 3]);
    let f = &read_all(&cfg2)[0];
    assert_eq!(f.camera, Camera { width: 4, height: 3, fx: 8.0, fy: 9.0, cx: 2.0, cy: 1.5 }.scaled(2, 3));
    // depth_topic makes no sense for NEWTON frames.
    cfg2.mcap_mut().unwrap().depth_topic = Some("ingest/depth".into());
    cfg2.mcap_mut().unwrap().color_topic = Some("ingest/frames".into());
    assert!(open_err(&cfg2).starts_with("stages.ingest.depth_topic"), "{}", open_err(&cfg2));

    // A recording cut short inside the chunk of its last frame: the frames
    // before it are read, the damage only warned about.
    let mut frame_offsets = Vec::new();
    newton_dataflow::mcap_read::read(&path, |c, m| {
        if c.topic_of(m.channel_id).is_some_and(|t| t.ends_with("/ingest/frames")) {
            frame_offsets.push(m.offset);
        }
    })
    .unwrap();
    assert_eq!(frame_offsets.len(), 3);
    assert!(frame_offsets.windows(2).all(|w| w[0] < w[1]), "one chunk per frame: {frame_offsets:?}");
    let bytes = std::fs::read(&path).unwrap();
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..frame_offsets[2] as usize + 40]).unwrap();
    let cut_cfg = IngestConfig::new(IngestKind::Mcap, &cut);
    let got = read_all(&cut_cfg);
    assert_eq!(got.len(), 2, "{} frames from the cut file", got.len());
    assert_eq!(got[..], reference[..got.len()]);

    // Decoding is strict: a frame with trailing bytes names file, topic and seq.
    let strict = tmp.path().join("strict.mcap");
    let mut bad: Vec<Envelope> = published.iter().filter(|e| e.topic == topics::INGEST_FRAMES).cloned().collect();
    let mut payload = bad[1].payload.to_vec();
    payload.extend_from_slice(&[0x98, 0x06, 0x01]);
    bad[1].payload = payload.into();
    record(&strict, "default", 64, &[topics::INGEST_FRAMES.topic()], &bad);
    let e = open_err(&IngestConfig::new(IngestKind::Mcap, &strict));
    assert!(e.contains("strict.mcap") && e.contains("ingest/frames seq 1") && e.contains("unknown fields"), "{e}");

    // Not an MCAP, no file: clear errors naming the file.
    let junk = tmp.path().join("junk.mcap");
    std::fs::write(&junk, b"hello").unwrap();
    let e = open_err(&IngestConfig::new(IngestKind::Mcap, &junk));
    assert!(e.contains("junk.mcap") && e.contains("not an MCAP file"), "{e}");
    let e = open_err(&IngestConfig::new(IngestKind::Mcap, tmp.path().join("none.mcap")));
    assert!(e.contains("none.mcap") && e.contains("not found"), "{e}");
}

#[test]
fn ros2_mcap_of_another_writer_without_images_is_a_clear_error() {
    // A real ROS 2 bag (Go writer, CDR): its 5423 /tf and /tf_static
    // messages decode, and the error says what the bag holds instead.
    let path = data_dir().join("foreign-mcap/nav2_turtlebot.mcap");
    assert!(path.is_file(), "missing {}", path.display());
    let e = open_err(&IngestConfig::new(IngestKind::Mcap, &path));
    assert!(e.contains("nav2_turtlebot.mcap") && e.contains("a ROS 2 recording with no sensor_msgs/msg/Image"), "{e}");
    assert!(e.contains("/odom (nav_msgs/msg/Odometry)"), "{e}");
    assert!(e.contains("between frames") && e.contains("base_footprint") && e.contains("odom"), "{e}");
    assert!(!e.contains("not a tf2_msgs"), "{e}");
}

fn envelope(topic: Topic, seq: u64, stamp_ns: u64, payload: Vec<u8>) -> Envelope {
    Envelope { topic, seq, stamp_ns, payload: payload.into() }
}

fn raw_image(stamp_ns: u64, w: u32, h: u32, encoding: &str, step: u32, data: Vec<u8>) -> Vec<u8> {
    let img = RawImage {
        timestamp: Some(foxglove_msgs::timestamp(stamp_ns)),
        frame_id: "cam".into(),
        width: w,
        height: h,
        encoding: encoding.into(),
        step,
        data,
    };
    newton_msgs::encode(&img)
}

const MS: u64 = 1_000_000;

/// Colour at 1.000, 1.050, 1.100, 1.150 s (rgb8, rows padded to 20 bytes);
/// depth (16UC1 mm) at 1.004, 1.049, 1.130 (too far from 1.100 and 1.150),
/// 1.151; one calibration.
fn foxglove_recording(path: &Path, color_stamps: &[u64]) -> Vec<Vec<u8>> {
    let (w, h) = (6u32, 4u32);
    let mut msgs = Vec::new();
    let mut colours = Vec::new();
    for (k, &t) in color_stamps.iter().enumerate() {
        let mut data = Vec::new();
        let mut rgb = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let px = [(10 * x) as u8, (20 * y) as u8, k as u8];
                data.extend_from_slice(&px);
                rgb.extend_from_slice(&px);
            }
            data.extend_from_slice(&[0xEE, 0xEE]);
        }
        colours.push(rgb);
        msgs.push(envelope(topics::INGEST_IMAGE.topic(), k as u64, t, raw_image(t, w, h, "rgb8", w * 3 + 2, data)));
    }
    for (k, t) in [1004 * MS, 1049 * MS, 1130 * MS, 1151 * MS].into_iter().enumerate() {
        let values: Vec<u16> = (0..w * h).map(|p| if p == 2 { 0 } else { 500 * (k as u16 + 1) + p as u16 }).collect();
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        msgs.push(envelope(topics::INGEST_DEPTH.topic(), k as u64, t, raw_image(t, w, h, "16UC1", w * 2, data)));
    }
    let cam = pb::Camera { width: w, height: h, fx: 5.0, fy: 5.5, cx: 2.5, cy: 1.5 };
    let cal: CameraCalibration = foxglove_msgs::calibration(1000 * MS, &cam);
    msgs.push(envelope(topics::INGEST_CALIBRATION.topic(), 0, 1000 * MS, newton_msgs::encode(&cal)));
    // Written topic by topic, each in its own order (not sorted by stamp).
    record(
        path,
        "fox",
        1 << 20,
        &[topics::INGEST_IMAGE.topic(), topics::INGEST_DEPTH.topic(), topics::INGEST_CALIBRATION.topic()],
        &msgs,
    );
    colours
}

#[test]
fn mcap_reads_foxglove_raw_images_paired_by_timestamp() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("fox.mcap");
    let colours = foxglove_recording(&path, &[1000 * MS, 1050 * MS, 1100 * MS, 1150 * MS]);
    let cfg = IngestConfig::new(IngestKind::Mcap, &path);
    let frames = read_all(&cfg);
    // 1.100 has no depth within 0.02 s; 1.150 pairs with 1.151.
    assert_eq!(frames.iter().map(|f| f.stamp_ns).collect::<Vec<_>>(), vec![1000 * MS, 1050 * MS, 1150 * MS]);
    assert_eq!(frames.iter().map(|f| f.index).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(frames[0].source, "newton/fox/ingest/image message 0");
    for (f, (ci, di)) in frames.iter().zip([(0usize, 0u16), (1, 1), (3, 3)]) {
        assert_eq!(
            f.camera,
            Camera { width: 6, height: 4, fx: 5.0, fy: 5.5, cx: 2.5, cy: 1.5 },
            "from the calibration topic"
        );
        assert_eq!(f.rgb, colours[ci], "row padding dropped");
        assert_eq!(f.depth[2], 0.0);
        for (p, &d) in f.depth.iter().enumerate().filter(|(p, _)| *p != 2) {
            let want = (f64::from(500 * (di + 1) + p as u16) * 0.001) as f32;
            assert_eq!(d, want, "pixel {p}");
        }
        assert_eq!(f.gt_pose, None);
    }
    // depth_scale applies to 16UC1; config intrinsics win over the calibration.
    let mut cfg2 = cfg.clone();
    cfg2.depth_scale = 0.0001;
    cfg2.intrinsics = Some([1.0, 1.0, 1.0, 1.0]);
    let f = &read_all(&cfg2)[0];
    assert!((f.depth[0] - 0.05).abs() < 1e-7 && f.camera.fx == 1.0, "{} {}", f.depth[0], f.camera.fx);

    // Topics named explicitly (in full or by their end) give the same frames.
    let mut cfg3 = cfg.clone();
    cfg3.mcap_mut().unwrap().color_topic = Some("newton/fox/ingest/image".into());
    cfg3.mcap_mut().unwrap().depth_topic = Some("ingest/depth".into());
    assert_eq!(read_all(&cfg3), frames);
    cfg3.mcap_mut().unwrap().depth_topic = Some("ingest/nothing".into());
    let e = open_err(&cfg3);
    assert!(e.starts_with("stages.ingest.depth_topic") && e.contains("newton/fox/ingest/depth"), "{e}");

    // The stage emits them with the message stamps.
    let out = run_stage(&mut IngestStage::new(&cfg).unwrap());
    let m: Vec<pb::RgbdFrame> = decode_all(&out, topics::INGEST_FRAMES.topic());
    assert_eq!(
        m.iter().map(|m| m.header.as_ref().unwrap().stamp_ns).collect::<Vec<_>>(),
        vec![1000 * MS, 1050 * MS, 1150 * MS]
    );

    // Colour stamps going back in time: an error naming file and topic.
    let back = tmp.path().join("back.mcap");
    foxglove_recording(&back, &[1000 * MS, 1050 * MS, 1040 * MS]);
    let e = open_err(&IngestConfig::new(IngestKind::Mcap, &back));
    assert!(e.contains("back.mcap") && e.contains("ingest/image") && e.contains("out of order"), "{e}");
}

/// Foxglove's CompressedImage, encoded by hand here (field numbers of its schema).
#[derive(Clone, PartialEq, prost::Message)]
struct TestCompressedImage {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<prost_types::Timestamp>,
    #[prost(bytes = "vec", tag = "2")]
    data: Vec<u8>,
    #[prost(string, tag = "3")]
    format: String,
    #[prost(string, tag = "4")]
    frame_id: String,
}

const COMPRESSED: Topic = Topic {
    order: 40,
    instance: 0,
    stage: "cam",
    output: "compressed",
    schema: "foxglove.CompressedImage",
    has_header: false,
};
const MONO16: Topic =
    Topic { order: 41, instance: 0, stage: "cam", output: "mono16", schema: "foxglove.RawImage", has_header: false };
const SMALL_DEPTH: Topic = Topic {
    order: 42,
    instance: 0,
    stage: "cam",
    output: "small_depth",
    schema: "foxglove.RawImage",
    has_header: false,
};

#[test]
fn mcap_reads_compressed_images_and_asks_when_topics_are_ambiguous() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("mixed.mcap");
    let (w, h) = (5u32, 3u32);
    let mut msgs = Vec::new();
    let mut pngs = Vec::new();
    for k in 0..3u64 {
        let t = 2000 * MS + k * 100 * MS;
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i as u8).wrapping_mul(11).wrapping_add(k as u8)).collect();
        let mut png = Vec::new();
        image::RgbImage::from_raw(w, h, rgb.clone())
            .unwrap()
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let c = TestCompressedImage {
            timestamp: Some(foxglove_msgs::timestamp(t)),
            data: png,
            format: "png".into(),
            frame_id: "cam".into(),
        };
        msgs.push(envelope(COMPRESSED, k, t, prost::Message::encode_to_vec(&c)));
        pngs.push(rgb);
        // Also an rgb8 RawImage: two colour topics now.
        msgs.push(envelope(
            topics::INGEST_IMAGE.topic(),
            k,
            t,
            raw_image(t, w, h, "bgr8", 0, vec![9; (w * h * 3) as usize]),
        ));
        // 32FC1 depth in metres; NaN and negatives mean no depth.
        let depth: Vec<f32> = (0..w * h)
            .map(|p| match p {
                0 => f32::NAN,
                1 => -1.0,
                _ => 1.5 + k as f32,
            })
            .collect();
        let data: Vec<u8> = depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        msgs.push(envelope(
            topics::INGEST_DEPTH.topic(),
            k,
            t + 3 * MS,
            raw_image(t + 3 * MS, w, h, "32FC1", w * 4, data),
        ));
        msgs.push(envelope(MONO16, k, t, raw_image(t, w, h, "mono16", w * 2, vec![1; (w * h * 2) as usize])));
        msgs.push(envelope(SMALL_DEPTH, k, t, raw_image(t, 4, 3, "16UC1", 8, vec![1; 24])));
    }
    msgs.sort_by_key(|m| (m.stamp_ns, m.topic.order));
    record(
        &path,
        "mixed",
        1 << 20,
        &[COMPRESSED, topics::INGEST_IMAGE.topic(), topics::INGEST_DEPTH.topic(), MONO16, SMALL_DEPTH],
        &msgs,
    );

    let mut cfg = IngestConfig::new(IngestKind::Mcap, &path);
    let e = open_err(&cfg);
    assert!(
        e.starts_with("stages.ingest.color_topic")
            && e.contains("newton/mixed/cam/compressed")
            && e.contains("newton/mixed/ingest/image"),
        "{e}"
    );
    cfg.mcap_mut().unwrap().color_topic = Some("cam/compressed".into());
    let e = open_err(&cfg);
    assert!(
        e.starts_with("stages.ingest.depth_topic") && e.contains("newton/mixed/cam/small_depth"),
        "two depth topics: {e}"
    );
    cfg.mcap_mut().unwrap().depth_topic = Some("ingest/depth".into());
    // No calibration topic: the intrinsics must come from the config.
    let e = open_err(&cfg);
    assert!(e.starts_with("stages.ingest.intrinsics") && e.contains("CameraCalibration"), "{e}");
    cfg.intrinsics = Some([4.0, 4.0, 2.0, 1.0]);
    let frames = read_all(&cfg);
    assert_eq!(frames.len(), 3);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!((f.camera.width, f.camera.height), (5, 3));
        assert_eq!(f.rgb, pngs[k], "png decodes exactly");
        assert_eq!(&f.depth[..2], &[0.0, 0.0]);
        assert!(f.depth[2..].iter().all(|&d| d == 1.5 + k as f32));
        assert_eq!(f.stamp_ns, 2000 * MS + k as u64 * 100 * MS);
    }
    // bgr8 is swapped to rgb.
    cfg.mcap_mut().unwrap().color_topic = Some("ingest/image".into());
    assert!(read_all(&cfg)[0].rgb.iter().all(|&b| b == 9));
    // Colour and depth of different sizes: an error when the frame is read.
    cfg.mcap_mut().unwrap().depth_topic = Some("cam/small_depth".into());
    let e = Reader::open(&cfg).unwrap().next().unwrap().unwrap_err().to_string();
    assert!(e.contains("mixed.mcap") && e.contains("small_depth") && e.contains("4x3") && e.contains("5x3"), "{e}");
    // A depth encoding whose scale is unknown is refused, naming it.
    cfg.mcap_mut().unwrap().depth_topic = Some("cam/mono16".into());
    let e = open_err(&cfg);
    assert!(e.contains("mono16") && e.contains("no known depth scale") && e.contains("mixed.mcap"), "{e}");
}
