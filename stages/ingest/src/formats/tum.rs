//! The TUM RGB-D layout: `rgb.txt` and `depth.txt` (`timestamp filename`
//! lines, `#` comments), optional `groundtruth.txt` (`timestamp tx ty tz qx
//! qy qz qw`, world_from_camera). Each colour image is paired with a depth
//! image as TUM's `associate.py` does (closest pairs first, each image used
//! once, |dt| < 0.02 s); colour images left without depth are dropped. Each
//! frame takes the nearest ground-truth pose with |dt| < 0.02 s, if any.
//! Stamps are the colour timestamps in nanoseconds, parsed exactly from
//! their decimal text. Depth PNGs are 16-bit, 1/5000 m per unit by default.

use super::parse::{associate_within, fmt_stamp, lines, parse_numbers, parse_stamp};
use super::{files, Format, KeyGroups};
use crate::config::{IngestConfig, FILE_KEYS, FRAME_KEYS};
use crate::reader::{Entry, IngestError, Reader};
use newton_geom::Pose;
use std::path::Path;

/// Association tolerance of TUM's tools: 0.02 s.
pub const MAX_DT_NS: u64 = 20_000_000;

/// Intrinsics of the TUM sensors, by the folder name they appear in.
pub const TUM_INTRINSICS: &[(&[&str], [f64; 4])] = &[
    (&["freiburg1", "fr1"], [517.3, 516.5, 318.6, 255.3]),
    (&["freiburg2", "fr2"], [520.9, 521.0, 325.1, 249.7]),
    (&["freiburg3", "fr3"], [535.4, 539.2, 320.1, 247.6]),
];

/// TUM RGB-D: its frames carry stamps, so it reads no clock.
pub(crate) struct Tum;

impl Format for Tum {
    fn default_depth_scale(&self) -> f64 {
        1.0 / 5000.0
    }

    fn keys(&self) -> KeyGroups {
        &[FRAME_KEYS, FILE_KEYS]
    }

    fn open(&self, cfg: &IngestConfig) -> Result<Reader, IngestError> {
        open(&files(cfg)?.path, cfg.intrinsics, cfg.depth_scale)
    }
}

/// Opens a TUM RGB-D sequence folder. `depth_scale` is metres per depth unit.
pub fn open(dir: &Path, intrinsics: Option<[f64; 4]>, depth_scale: f64) -> Result<Reader, IngestError> {
    if !dir.is_dir() {
        return Err(IngestError::file(dir, "data set folder not found (stages.ingest.path)"));
    }
    let intrinsics = match intrinsics {
        Some(k) => k,
        None => guess_intrinsics(dir).ok_or_else(|| {
            IngestError::Config(format!(
                "stages.ingest.intrinsics: cannot tell the TUM camera from the folder name {:?} (no freiburg1/2/3 or fr1/2/3 in it); set stages.ingest.intrinsics = [fx, fy, cx, cy]",
                dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
            ))
        })?,
    };
    let rgb_file = dir.join("rgb.txt");
    let depth_file = dir.join("depth.txt");
    let rgb = read_list(&rgb_file, true)?;
    let depth = read_list(&depth_file, false)?;
    let gt_file = dir.join("groundtruth.txt");
    let gt = if gt_file.exists() { read_groundtruth(&gt_file)? } else { Vec::new() };

    let pairs =
        associate(&rgb.iter().map(|r| r.stamp).collect::<Vec<_>>(), &depth.iter().map(|d| d.stamp).collect::<Vec<_>>());
    if pairs.len() < rgb.len() {
        log::warn!(
            "{}: {} of {} colour images have no depth image within 0.02 s and are left out",
            rgb_file.display(),
            rgb.len() - pairs.len(),
            rgb.len()
        );
    }
    let mut entries = Vec::with_capacity(pairs.len());
    for (index, &(i, j)) in pairs.iter().enumerate() {
        let (r, d) = (&rgb[i], &depth[j]);
        let color = dir.join(&r.file);
        let depth_path = dir.join(&d.file);
        for (path, list, line) in [(&color, &rgb_file, r.line), (&depth_path, &depth_file, d.line)] {
            if !path.is_file() {
                return Err(IngestError::file(path, format!("missing (listed in {} line {line})", list.display())));
            }
        }
        let gt_pose = match nearest(&gt, r.stamp) {
            None => Ok(None),
            Some(g) => match g.pose {
                Some(p) => Ok(Some(p)),
                None => Err(format!("groundtruth.txt line {}: non-finite or degenerate pose", g.line)),
            },
        };
        entries.push(Entry::files(index as u64, r.stamp, color, depth_path, gt_pose, r.file.clone()));
    }
    if entries.is_empty() {
        return Err(IngestError::file(&rgb_file, "no colour image has a depth image within 0.02 s in depth.txt"));
    }
    Ok(Reader::new(entries, intrinsics, depth_scale))
}

/// TUM intrinsics guessed from the folder's name.
pub fn guess_intrinsics(dir: &Path) -> Option<[f64; 4]> {
    let name = dir.file_name()?.to_string_lossy().to_lowercase();
    TUM_INTRINSICS.iter().find(|(keys, _)| keys.iter().any(|k| name.contains(k))).map(|(_, k)| *k)
}

#[derive(Debug)]
struct Listed {
    stamp: u64,
    file: String,
    line: usize,
}

#[derive(Debug)]
struct GroundTruth {
    stamp: u64,
    pose: Option<Pose>,
    line: usize,
}

/// Stamps must increase (`strict`) or at least not decrease.
fn check_order(path: &Path, line: usize, prev: Option<u64>, stamp: u64, strict: bool) -> Result<(), IngestError> {
    match prev {
        Some(p) if stamp < p || (strict && stamp == p) => Err(IngestError::line(
            path,
            line,
            format!("timestamp out of order ({} after {})", fmt_stamp(stamp), fmt_stamp(p)),
        )),
        _ => Ok(()),
    }
}

fn read_list(path: &Path, strict: bool) -> Result<Vec<Listed>, IngestError> {
    let mut out: Vec<Listed> = Vec::new();
    for (line, text) in lines(path)? {
        let mut tokens = text.split_whitespace();
        let (Some(t), Some(file)) = (tokens.next(), tokens.next()) else {
            return Err(IngestError::line(path, line, "expected `timestamp filename`"));
        };
        let stamp = parse_stamp(t)
            .ok_or_else(|| IngestError::line(path, line, format!("{t:?} is not a timestamp in seconds")))?;
        check_order(path, line, out.last().map(|l| l.stamp), stamp, strict)?;
        out.push(Listed { stamp, file: file.to_string(), line });
    }
    if out.is_empty() {
        return Err(IngestError::file(path, "lists no image"));
    }
    Ok(out)
}

fn read_groundtruth(path: &Path) -> Result<Vec<GroundTruth>, IngestError> {
    let mut out: Vec<GroundTruth> = Vec::new();
    for (line, text) in lines(path)? {
        let v = parse_numbers::<8>(&text).map_err(|why| IngestError::line(path, line, why))?;
        let t = text.split_whitespace().next().unwrap_or("");
        let stamp = parse_stamp(t)
            .ok_or_else(|| IngestError::line(path, line, format!("{t:?} is not a timestamp in seconds")))?;
        // Real TUM ground truth repeats a timestamp now and then (fr2/desk).
        check_order(path, line, out.last().map(|g| g.stamp), stamp, false)?;
        let pose = Pose::from_tum([v[1], v[2], v[3], v[4], v[5], v[6], v[7]]);
        out.push(GroundTruth { stamp, pose, line });
    }
    Ok(out)
}

/// [`associate_within`] TUM's tolerance, [`MAX_DT_NS`].
pub(crate) fn associate(rgb: &[u64], depth: &[u64]) -> Vec<(usize, usize)> {
    associate_within(rgb, depth, MAX_DT_NS)
}

/// The ground-truth line nearest to `t`, if closer than [`MAX_DT_NS`]
/// (the earlier one on a tie).
fn nearest(gt: &[GroundTruth], t: u64) -> Option<&GroundTruth> {
    let k = gt.partition_point(|g| g.stamp < t);
    let after = gt.get(k);
    let before = k.checked_sub(1).and_then(|b| gt.get(b));
    let best = match (before, after) {
        (Some(b), Some(a)) => Some(if t - b.stamp <= a.stamp - t { b } else { a }),
        (b, a) => b.or(a),
    }?;
    (best.stamp.abs_diff(t) < MAX_DT_NS).then_some(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_are_guessed_from_fr1_and_fr3_folder_names() {
        assert_eq!(guess_intrinsics(Path::new("/d/rgbd_dataset_freiburg1_xyz")), Some([517.3, 516.5, 318.6, 255.3]));
        assert_eq!(guess_intrinsics(Path::new("fr3_office")), Some([535.4, 539.2, 320.1, 247.6]));
    }

    #[test]
    fn association_is_greedy_one_to_one() {
        let ms = 1_000_000;
        // rgb 0 and 1 both want depth 1; rgb 1 is closer, rgb 0 takes depth 0.
        let rgb = [100 * ms, 120 * ms, 500 * ms];
        let depth = [85 * ms, 119 * ms, 300 * ms];
        assert_eq!(associate(&rgb, &depth), vec![(0, 0), (1, 1)]);
        // Exactly 20 ms apart is outside the tolerance (TUM uses <).
        assert_eq!(associate(&[100 * ms], &[120 * ms]), vec![]);
    }
}
