//! Replica as distributed with NICE-SLAM: `results/frameNNNNNN.jpg` (RGB),
//! `results/depthNNNNNN.png` (16-bit, metres = value / 6553.5 by default)
//! and `traj.txt`, one row-major 4x4 camera_to_world (world_from_camera)
//! matrix per line, line k for frame k (numbered from 0). Without `traj.txt`
//! the frames are `frame000000`, `frame000001`, ... up to the first gap,
//! with no ground truth. Intrinsics come from the config, else the Replica
//! renders' 1200x680, fx = fy = 600, cx = 599.5, cy = 339.5 (an image of
//! another size is then an error). Stamps come from the virtual clock.

use super::parse::{lines, parse_numbers, pose_from_matrix, relative, virtual_stamp};
use super::FolderFormat;
use crate::reader::{Entry, ExpectedSize, IngestError, Reader};
use newton_geom::Pose;
use std::path::{Path, PathBuf};

/// Intrinsics of the NICE-SLAM Replica renders.
pub const REPLICA_INTRINSICS: [f64; 4] = [600.0, 600.0, 599.5, 339.5];
/// Image size of the NICE-SLAM Replica renders.
pub const REPLICA_SIZE: [u32; 2] = [1200, 680];

const COLOR_EXTS: &[&str] = &["jpg", "jpeg", "png"];

fn color_file(results: &Path, i: usize) -> Option<PathBuf> {
    COLOR_EXTS.iter().map(|e| results.join(format!("frame{i:06}.{e}"))).find(|p| p.is_file())
}

/// Replica in NICE-SLAM's layout.
pub(crate) const FORMAT: FolderFormat = FolderFormat { depth_scale: 1.0 / 6553.5, open };

/// Opens a NICE-SLAM Replica scene folder (`.../Replica/room0`).
pub fn open(dir: &Path, intrinsics: Option<[f64; 4]>, depth_scale: f64, rate_hz: f64) -> Result<Reader, IngestError> {
    if !dir.is_dir() {
        return Err(IngestError::file(dir, "data set folder not found (stages.ingest.path)"));
    }
    let results = dir.join("results");
    if !results.is_dir() {
        return Err(IngestError::file(
            &results,
            "missing: a Replica scene (NICE-SLAM layout) holds results/frameNNNNNN.jpg, results/depthNNNNNN.png and traj.txt",
        ));
    }
    let traj = dir.join("traj.txt");
    let poses: Vec<Result<Option<Pose>, String>> = if traj.exists() {
        read_traj(&traj)?
    } else {
        let mut n = 0;
        while color_file(&results, n).is_some() {
            n += 1;
        }
        if n == 0 {
            return Err(IngestError::file(
                &results.join("frame000000.jpg"),
                "missing: the scene has neither traj.txt nor results/frame000000.jpg",
            ));
        }
        log::warn!("{}: no traj.txt, so no ground truth; {n} frames found in results/", dir.display());
        vec![Ok(None); n]
    };
    if poses.is_empty() {
        return Err(IngestError::file(&traj, "lists no pose"));
    }
    let n = poses.len();
    if color_file(&results, n).is_some() {
        log::warn!(
            "{}: results/ holds more frames than the {n} lines of traj.txt; only the first {n} are read",
            dir.display()
        );
    }
    let mut entries = Vec::with_capacity(n);
    for (i, gt_pose) in poses.into_iter().enumerate() {
        let color = color_file(&results, i).ok_or_else(|| {
            IngestError::file(
                &results.join(format!("frame{i:06}.jpg")),
                format!("missing (frame {i} of {n}, traj.txt line {})", i + 1),
            )
        })?;
        let depth = results.join(format!("depth{i:06}.png"));
        if !depth.is_file() {
            return Err(IngestError::file(&depth, format!("missing (frame {i} of {n}, traj.txt line {})", i + 1)));
        }
        let index = i as u64;
        let source = relative(dir, &color);
        entries.push(Entry::files(index, virtual_stamp(index, rate_hz), color, depth, gt_pose, source));
    }
    let (k, expected) = match intrinsics {
        Some(k) => (k, None),
        None => (
            REPLICA_INTRINSICS,
            Some(ExpectedSize {
                width: REPLICA_SIZE[0],
                height: REPLICA_SIZE[1],
                origin: "the Replica default intrinsics (fx = fy = 600, cx = 599.5, cy = 339.5)".into(),
            }),
        ),
    };
    Ok(Reader::new(entries, k, depth_scale).with_expected_size(expected))
}

/// One pose per non-empty line: 16 numbers, or why the frame is skipped.
fn read_traj(path: &Path) -> Result<Vec<Result<Option<Pose>, String>>, IngestError> {
    let mut poses = Vec::new();
    for (line_no, line) in lines(path)? {
        let line = line.as_str();
        let m = parse_numbers::<16>(line)
            .map_err(|why| IngestError::line(path, line_no, format!("{why} (a row-major 4x4 matrix per line)")))?;
        poses.push(pose_from_matrix(&m).map(Some).map_err(|why| format!("traj.txt line {}: {why}", line_no)));
    }
    Ok(poses)
}
