//! The plain folder layout (slambook's joinMap data): `color/N.png`,
//! `depth/N.pgm` (16-bit, millimetres by default, 0 = none) and `pose.txt`
//! with one `tx ty tz qx qy qz qw` line (world_from_camera) per frame,
//! frames numbered `1..=N` in `pose.txt` order. Without `pose.txt` the
//! frames are `color/1.*`, `color/2.*`, ... up to the first gap, with no
//! ground truth. Colour may also be `.jpg`, depth `.png`. Intrinsics come
//! from the config, else from `camera.json` (`{"fx":..,"fy":..,"cx":..,"cy":..}`).
//! Stamps come from the virtual clock: `index * 1e9 / rate_hz`.

use super::parse::{lines, parse_numbers, relative, virtual_stamp};
use super::FolderFormat;
use crate::reader::{Entry, IngestError, Reader};
use newton_geom::Pose;
use std::path::{Path, PathBuf};

const COLOR_EXTS: &[&str] = &["png", "jpg", "jpeg"];
const DEPTH_EXTS: &[&str] = &["pgm", "png"];

/// A plain colour/depth/pose folder.
pub(crate) const FORMAT: FolderFormat = FolderFormat { depth_scale: 0.001, open };

/// Opens a folder data set. `depth_scale` is metres per depth unit.
pub fn open(dir: &Path, intrinsics: Option<[f64; 4]>, depth_scale: f64, rate_hz: f64) -> Result<Reader, IngestError> {
    if !dir.is_dir() {
        return Err(IngestError::file(dir, "data set folder not found (stages.ingest.path)"));
    }
    let intrinsics = match intrinsics {
        Some(k) => k,
        None => read_camera_json(dir)?,
    };
    let pose_file = dir.join("pose.txt");
    let poses: Vec<Result<Option<Pose>, String>> = if pose_file.exists() {
        read_poses(&pose_file)?
    } else {
        let mut n = 0;
        while find(dir, "color", n + 1, COLOR_EXTS).is_some() {
            n += 1;
        }
        if n == 0 {
            return Err(IngestError::file(
                &dir.join("color/1.png"),
                "missing: the folder has neither pose.txt nor color/1.png",
            ));
        }
        vec![Ok(None); n]
    };
    if poses.is_empty() {
        return Err(IngestError::file(&pose_file, "lists no frame"));
    }
    let n = poses.len();
    let mut entries = Vec::with_capacity(n);
    for (i, gt_pose) in poses.into_iter().enumerate() {
        let number = i + 1;
        let color = find(dir, "color", number, COLOR_EXTS).ok_or_else(|| {
            IngestError::file(&dir.join(format!("color/{number}.png")), format!("missing (frame {number} of {n})"))
        })?;
        let depth = find(dir, "depth", number, DEPTH_EXTS).ok_or_else(|| {
            IngestError::file(&dir.join(format!("depth/{number}.pgm")), format!("missing (frame {number} of {n})"))
        })?;
        let index = i as u64;
        let source = relative(dir, &color);
        entries.push(Entry::files(index, virtual_stamp(index, rate_hz), color, depth, gt_pose, source));
    }
    Ok(Reader::new(entries, intrinsics, depth_scale))
}

fn find(dir: &Path, sub: &str, number: usize, exts: &[&str]) -> Option<PathBuf> {
    exts.iter().map(|e| dir.join(sub).join(format!("{number}.{e}"))).find(|p| p.is_file())
}

/// One entry per non-comment line: the pose, or why the frame is skipped.
fn read_poses(path: &Path) -> Result<Vec<Result<Option<Pose>, String>>, IngestError> {
    let mut poses = Vec::new();
    for (line_no, line) in lines(path)? {
        let line = line.as_str();
        let v = parse_numbers::<7>(line).map_err(|why| IngestError::line(path, line_no, why))?;
        poses.push(match Pose::from_tum(v) {
            Some(p) => Ok(Some(p)),
            None => Err(format!("pose.txt line {}: non-finite or degenerate pose", line_no)),
        });
    }
    Ok(poses)
}

#[derive(serde::Deserialize)]
struct CameraJson {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
}

fn read_camera_json(dir: &Path) -> Result<[f64; 4], IngestError> {
    let path = dir.join("camera.json");
    if !path.exists() {
        return Err(IngestError::Config(format!(
            "stages.ingest.intrinsics: {} has no camera.json; set stages.ingest.intrinsics = [fx, fy, cx, cy]",
            dir.display()
        )));
    }
    let text = std::fs::read_to_string(&path).map_err(|e| IngestError::file(&path, format!("cannot read: {e}")))?;
    let c: CameraJson = serde_json::from_str(&text)
        .map_err(|e| IngestError::file(&path, format!("expected {{\"fx\":..,\"fy\":..,\"cx\":..,\"cy\":..}}: {e}")))?;
    if !(c.fx.is_finite() && c.fx > 0.0 && c.fy.is_finite() && c.fy > 0.0 && c.cx.is_finite() && c.cy.is_finite()) {
        return Err(IngestError::file(&path, "fx and fy must be positive, cx and cy finite"));
    }
    Ok([c.fx, c.fy, c.cx, c.cy])
}
