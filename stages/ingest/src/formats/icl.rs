//! ICL-NUIM as Open3D packages it: `rgbd.match` (one `depth_file
//! color_file` pair per line, depth first, paths relative to the folder),
//! `color/NNNNN.jpg`, `depth/NNNNN.png` (16-bit, millimetres by default),
//! `trajectory.log` (Open3D's log format: per frame a metadata line of three
//! integers `id id next`, then 4 lines of a 4x4 world_from_camera matrix;
//! block `id` is the pose of the `id`-th line of `rgbd.match`) and
//! `camera_primesense.json` (Open3D's `PinholeCameraIntrinsic`: `width`,
//! `height` and a column-major `intrinsic_matrix`). Intrinsics come from the
//! config, else that file, else the ICL-NUIM camera (525, 525, 319.5, 239.5
//! at 640x480). `odometry.log`, when present, is another system's
//! estimate, not ground truth, and is not read. Stamps come from the
//! virtual clock.

use super::parse::{check_intrinsics, lines, parse_all_numbers, pose_from_matrix, virtual_stamp};
use super::FolderFormat;
use crate::reader::{Entry, ExpectedSize, IngestError, Reader};
use newton_geom::Pose;
use std::collections::BTreeMap;
use std::path::Path;

/// The ICL-NUIM camera: `[fx, fy, cx, cy]` at 640x480.
pub const ICL_INTRINSICS: [f64; 4] = [525.0, 525.0, 319.5, 239.5];

/// ICL-NUIM in Open3D's layout.
pub(crate) const FORMAT: FolderFormat = FolderFormat { depth_scale: 0.001, open };

/// Opens an ICL-NUIM sequence folder in Open3D's layout.
pub fn open(dir: &Path, intrinsics: Option<[f64; 4]>, depth_scale: f64, rate_hz: f64) -> Result<Reader, IngestError> {
    if !dir.is_dir() {
        return Err(IngestError::file(dir, "data set folder not found (stages.ingest.path)"));
    }
    let match_file = dir.join("rgbd.match");
    let pairs = read_match(&match_file)?;
    let traj_file = dir.join("trajectory.log");
    let poses = if traj_file.exists() {
        read_log(&traj_file)?
    } else {
        log::warn!("{}: no trajectory.log, so no ground truth", dir.display());
        BTreeMap::new()
    };
    if !poses.is_empty() {
        let without = (0..pairs.len() as u64).filter(|i| !poses.contains_key(i)).count();
        if without > 0 {
            log::warn!(
                "{}: {without} of {} frames have no pose block and carry no ground truth",
                traj_file.display(),
                pairs.len()
            );
        }
        if let Some(id) = poses.keys().find(|&&id| id >= pairs.len() as u64) {
            log::warn!(
                "{}: pose block for frame {id}, but rgbd.match lists {} frames",
                traj_file.display(),
                pairs.len()
            );
        }
    }
    let mut entries = Vec::with_capacity(pairs.len());
    for (i, (line, depth_name, color_name)) in pairs.into_iter().enumerate() {
        let color = dir.join(&color_name);
        let depth = dir.join(&depth_name);
        for path in [&color, &depth] {
            if !path.is_file() {
                return Err(IngestError::file(
                    path,
                    format!("missing (listed in {} line {line})", match_file.display()),
                ));
            }
        }
        let index = i as u64;
        let gt_pose = poses.get(&index).cloned().unwrap_or(Ok(None));
        entries.push(Entry::files(index, virtual_stamp(index, rate_hz), color, depth, gt_pose, color_name));
    }
    let (k, expected) = match intrinsics {
        Some(k) => (k, None),
        None => read_camera(dir)?,
    };
    Ok(Reader::new(entries, k, depth_scale).with_expected_size(expected))
}

/// `(line, depth file, colour file)` for every non-comment line.
fn read_match(path: &Path) -> Result<Vec<(usize, String, String)>, IngestError> {
    let mut out = Vec::new();
    for (line_no, line) in lines(path)? {
        let line = line.as_str();
        let tokens: Vec<&str> = line.split_whitespace().collect();
        let [depth, color] = tokens[..] else {
            return Err(IngestError::line(
                path,
                line_no,
                format!("expected `depth_file color_file`, found {} fields", tokens.len()),
            ));
        };
        let is_jpeg = |f: &str| {
            let f = f.to_ascii_lowercase();
            f.ends_with(".jpg") || f.ends_with(".jpeg")
        };
        if is_jpeg(depth) {
            return Err(IngestError::line(
                path,
                line_no,
                format!("{depth:?} is a JPEG: the depth file comes first (`depth_file color_file`)"),
            ));
        }
        out.push((line_no, depth.to_string(), color.to_string()));
    }
    if out.is_empty() {
        return Err(IngestError::file(path, "lists no frame"));
    }
    Ok(out)
}

/// Open3D's trajectory log: frame id -> pose (or why it is skipped).
fn read_log(path: &Path) -> Result<BTreeMap<u64, Result<Option<Pose>, String>>, IngestError> {
    let text = std::fs::read_to_string(path).map_err(|e| IngestError::file(path, format!("cannot read: {e}")))?;
    let lines: Vec<(usize, &str)> =
        text.lines().enumerate().map(|(k, l)| (k + 1, l.trim())).filter(|(_, l)| !l.is_empty()).collect();
    if !lines.len().is_multiple_of(5) {
        return Err(IngestError::file(
            path,
            format!(
                "{} non-empty lines: expected blocks of 5 (a line `id id next`, then 4 rows of the 4x4 matrix)",
                lines.len()
            ),
        ));
    }
    let mut poses = BTreeMap::new();
    for block in lines.chunks_exact(5) {
        let (meta_line, meta) = block[0];
        let ids: Vec<u64> =
            meta.split_whitespace().map(|t| t.parse::<u64>()).collect::<Result<_, _>>().map_err(|_| {
                IngestError::line(path, meta_line, format!("expected three integers `id id next`, found {meta:?}"))
            })?;
        let [id, _, _] = ids[..] else {
            return Err(IngestError::line(
                path,
                meta_line,
                format!("expected three integers `id id next`, found {meta:?}"),
            ));
        };
        let mut m = [0.0; 16];
        for (r, &(line, row)) in block[1..].iter().enumerate() {
            let v = parse_all_numbers(row).map_err(|why| IngestError::line(path, line, why))?;
            if v.len() != 4 {
                return Err(IngestError::line(
                    path,
                    line,
                    format!("expected 4 numbers (a matrix row), found {}", v.len()),
                ));
            }
            m[4 * r..4 * r + 4].copy_from_slice(&v);
        }
        let pose = pose_from_matrix(&m).map(Some).map_err(|why| format!("trajectory.log line {meta_line}: {why}"));
        if poses.insert(id, pose).is_some() {
            return Err(IngestError::line(path, meta_line, format!("a second pose block for frame {id}")));
        }
    }
    Ok(poses)
}

#[derive(serde::Deserialize)]
struct PinholeJson {
    width: u32,
    height: u32,
    intrinsic_matrix: Vec<f64>,
}

/// Intrinsics from `camera_primesense.json`, else the ICL-NUIM defaults;
/// both hold for one image size only.
fn read_camera(dir: &Path) -> Result<([f64; 4], Option<ExpectedSize>), IngestError> {
    let path = dir.join("camera_primesense.json");
    if !path.exists() {
        log::info!(
            "{}: no camera_primesense.json; using the ICL-NUIM intrinsics 525, 525, 319.5, 239.5",
            dir.display()
        );
        let origin = "the ICL-NUIM default intrinsics (525, 525, 319.5, 239.5)".to_string();
        return Ok((ICL_INTRINSICS, Some(ExpectedSize { width: 640, height: 480, origin })));
    }
    let text = std::fs::read_to_string(&path).map_err(|e| IngestError::file(&path, format!("cannot read: {e}")))?;
    let c: PinholeJson = serde_json::from_str(&text).map_err(|e| {
        IngestError::file(
            &path,
            format!(
                "expected Open3D's {{\"width\", \"height\", \"intrinsic_matrix\": [9 numbers, column-major]}}: {e}"
            ),
        )
    })?;
    let m: [f64; 9] = c.intrinsic_matrix.try_into().map_err(|v: Vec<f64>| {
        IngestError::file(&path, format!("intrinsic_matrix has {} numbers, expected 9 (3x3, column-major)", v.len()))
    })?;
    // Column-major: [fx, 0, 0, 0, fy, 0, cx, cy, 1].
    let k = check_intrinsics(&path, [m[0], m[4], m[6], m[7]])?;
    let expected = (c.width > 0 && c.height > 0).then(|| ExpectedSize {
        width: c.width,
        height: c.height,
        origin: format!("the intrinsics of {}", path.display()),
    });
    Ok((k, expected))
}
