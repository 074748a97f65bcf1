//! ScanNet exported frames (the `SensReader` export): `color/N.jpg` (RGB,
//! usually 1296x968), `depth/N.png` (16-bit, 640x480, metres = value / 1000
//! by default), `pose/N.txt` (a 4x4 camera_to_world = world_from_camera
//! matrix, four rows of four numbers) and `intrinsic/intrinsic_depth.txt`
//! (4x4: fx = m[0][0], fy = m[1][1], cx = m[0][2], cy = m[1][2]). Frames are
//! the numbers N found in `color/`, in numeric order (so `10` follows `9`).
//!
//! Colour and depth differ in size in ScanNet. The frame takes the depth
//! image's size and intrinsics (`intrinsic_depth.txt`, or the config's
//! `intrinsics`, which then describe the depth camera): the colour image is
//! resized to it with the bilinear filter of [`crate::reader::resize_rgb`].
//! Frames whose pose holds `-inf` or `nan` (ScanNet marks frames where its
//! tracking failed that way) are skipped with a warning and counted. Without
//! a `pose/` folder there is no ground truth. Stamps come from the virtual
//! clock (`rate_hz`; ScanNet's sensor runs at 30 Hz).

use super::parse::{check_intrinsics, pose_from_matrix, read_matrix_file, relative, virtual_stamp};
use super::FolderFormat;
use crate::reader::{Entry, IngestError, Reader};
use std::path::Path;

const COLOR_EXTS: &[&str] = &["jpg", "jpeg", "png"];

/// ScanNet's exported frames.
pub(crate) const FORMAT: FolderFormat = FolderFormat { depth_scale: 0.001, open };

/// Opens a ScanNet scene export (`.../scene0000_00`).
pub fn open(dir: &Path, intrinsics: Option<[f64; 4]>, depth_scale: f64, rate_hz: f64) -> Result<Reader, IngestError> {
    if !dir.is_dir() {
        return Err(IngestError::file(dir, "data set folder not found (stages.ingest.path)"));
    }
    let color_dir = dir.join("color");
    let listing = std::fs::read_dir(&color_dir).map_err(|e| {
        IngestError::file(
            &color_dir,
            format!("cannot list ({e}); a ScanNet export holds color/N.jpg, depth/N.png, pose/N.txt, intrinsic/"),
        )
    })?;
    let mut numbered: Vec<(u64, String)> = Vec::new();
    for item in listing {
        let item = item.map_err(|e| IngestError::file(&color_dir, format!("cannot list: {e}")))?;
        let name = item.file_name().to_string_lossy().into_owned();
        let Some((stem, ext)) = name.rsplit_once('.') else { continue };
        if !COLOR_EXTS.contains(&ext.to_ascii_lowercase().as_str()) {
            continue;
        }
        if let Ok(n) = stem.parse::<u64>() {
            numbered.push((n, name));
        }
    }
    numbered.sort();
    if let Some(w) = numbered.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(IngestError::file(
            &color_dir,
            format!("frame {} appears twice ({} and {})", w[0].0, w[0].1, w[1].1),
        ));
    }
    if numbered.is_empty() {
        return Err(IngestError::file(&color_dir, "holds no N.jpg colour image"));
    }
    let intrinsics = match intrinsics {
        Some(k) => k,
        None => read_intrinsics(dir)?,
    };
    let pose_dir = dir.join("pose");
    let has_poses = pose_dir.is_dir();
    if !has_poses {
        log::warn!("{}: no pose/ folder, so no ground truth", dir.display());
    }
    let total = numbered.len();
    let mut entries = Vec::with_capacity(total);
    for (i, (n, name)) in numbered.into_iter().enumerate() {
        let color = color_dir.join(&name);
        let depth = dir.join(format!("depth/{n}.png"));
        if !depth.is_file() {
            return Err(IngestError::file(&depth, format!("missing (the depth of color/{name})")));
        }
        let gt_pose = if has_poses {
            let pose_file = pose_dir.join(format!("{n}.txt"));
            if !pose_file.is_file() {
                return Err(IngestError::file(&pose_file, format!("missing (the pose of color/{name})")));
            }
            let m = read_matrix_file(&pose_file)?;
            pose_from_matrix(&m).map(Some).map_err(|why| format!("pose/{n}.txt: {why}"))
        } else {
            Ok(None)
        };
        let index = i as u64;
        let source = relative(dir, &color);
        entries.push(Entry::files(index, virtual_stamp(index, rate_hz), color, depth, gt_pose, source));
    }
    let skipped = entries.iter().filter(|e| e.gt_pose.is_err()).count();
    if skipped > 0 {
        log::info!("{}: {skipped} of {total} frames have an invalid pose and will be skipped", dir.display());
    }
    Ok(Reader::new(entries, intrinsics, depth_scale).with_color_to_depth())
}

/// `intrinsic/intrinsic_depth.txt`: fx = m[0][0], fy = m[1][1], cx = m[0][2], cy = m[1][2].
fn read_intrinsics(dir: &Path) -> Result<[f64; 4], IngestError> {
    let path = dir.join("intrinsic/intrinsic_depth.txt");
    if !path.is_file() {
        return Err(IngestError::Config(format!(
            "stages.ingest.intrinsics: {} is missing; set stages.ingest.intrinsics = [fx, fy, cx, cy] of the depth camera",
            path.display()
        )));
    }
    let m = read_matrix_file(&path)?;
    check_intrinsics(&path, [m[0], m[5], m[2], m[6]])
}
