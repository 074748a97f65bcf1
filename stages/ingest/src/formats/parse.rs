//! The text parsing the formats share: numbers, 4x4 matrices and poses,
//! intrinsics read from files, decimal timestamps, the association of
//! colour and depth by stamp, and the virtual clock of formats without
//! stamps. The file readers' errors name the file and line; the string
//! parsers' say what is wrong, and their callers add where.

use crate::reader::IngestError;
use newton_geom::Pose;
use std::path::Path;

/// `dir/name` relative to `dir` as a `/`-separated string.
pub(crate) fn relative(dir: &Path, path: &Path) -> String {
    let rel = path.strip_prefix(dir).unwrap_or(path);
    rel.components().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/")
}

/// Exactly `N` whitespace-separated numbers (`nan` and `inf` parse).
pub(crate) fn parse_numbers<const N: usize>(line: &str) -> Result<[f64; N], String> {
    let tokens: Vec<&str> = line.split_whitespace().collect();
    if tokens.len() != N {
        return Err(format!("expected {N} numbers, found {} in {line:?}", tokens.len()));
    }
    let mut v = [0.0; N];
    for (x, t) in v.iter_mut().zip(&tokens) {
        *x = t.parse().map_err(|_| format!("{t:?} is not a number"))?;
    }
    Ok(v)
}

/// Every whitespace-separated number of `text` (`nan` and `inf` parse).
pub(crate) fn parse_all_numbers(text: &str) -> Result<Vec<f64>, String> {
    text.split_whitespace().map(|t| t.parse::<f64>().map_err(|_| format!("{t:?} is not a number"))).collect()
}

/// Reads a text file holding exactly 16 numbers (a 4x4 matrix, row-major).
pub(crate) fn read_matrix_file(path: &Path) -> Result<[f64; 16], IngestError> {
    let text = std::fs::read_to_string(path).map_err(|e| IngestError::file(path, format!("cannot read: {e}")))?;
    let v = parse_all_numbers(&text).map_err(|why| IngestError::file(path, why))?;
    v.try_into().map_err(|v: Vec<f64>| {
        IngestError::file(path, format!("expected a 4x4 matrix (16 numbers), found {} numbers", v.len()))
    })
}

/// A row-major 4x4 camera_to_world (= world_from_camera) matrix as a pose,
/// or why it is not one (non-finite entries, such as ScanNet's `-inf`
/// frames; a bottom row other than `0 0 0 1`; no rotation).
pub(crate) fn pose_from_matrix(m: &[f64; 16]) -> Result<Pose, String> {
    if m.iter().any(|x| !x.is_finite()) {
        return Err("non-finite pose matrix".into());
    }
    let bottom = [m[12], m[13], m[14], m[15]];
    if bottom.iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > 1e-6) {
        return Err(format!("pose matrix bottom row is {bottom:?}, not [0, 0, 0, 1]"));
    }
    let rows = [[m[0], m[1], m[2], m[3]], [m[4], m[5], m[6], m[7]], [m[8], m[9], m[10], m[11]]];
    Pose::from_rows(&rows).ok_or_else(|| "pose matrix has no rotation (not orthonormal, or a reflection)".to_string())
}

/// Checks `[fx, fy, cx, cy]` read from a file.
pub(crate) fn check_intrinsics(path: &Path, k: [f64; 4]) -> Result<[f64; 4], IngestError> {
    let [fx, fy, cx, cy] = k;
    if fx.is_finite() && fx > 0.0 && fy.is_finite() && fy > 0.0 && cx.is_finite() && cy.is_finite() {
        Ok(k)
    } else {
        Err(IngestError::file(
            path,
            format!("fx and fy must be positive, cx and cy finite (got fx = {fx}, fy = {fy}, cx = {cx}, cy = {cy})"),
        ))
    }
}

/// A timestamp in seconds (`1305031102.175304`) as nanoseconds, exactly
/// (digits past the ninth decimal are dropped).
pub(crate) fn parse_stamp(s: &str) -> Option<u64> {
    let (int, frac) = s.split_once('.').unwrap_or((s, ""));
    if int.is_empty() && frac.is_empty() {
        return None;
    }
    if !int.bytes().chain(frac.bytes()).all(|b| b.is_ascii_digit()) {
        return None;
    }
    let secs: u64 = if int.is_empty() { 0 } else { int.parse().ok()? };
    let mut ns = 0u64;
    for k in 0..9 {
        ns = ns * 10 + frac.as_bytes().get(k).map_or(0, |b| u64::from(b - b'0'));
    }
    secs.checked_mul(1_000_000_000)?.checked_add(ns)
}

/// Nanoseconds as `seconds.nanoseconds`, as the error messages show stamps.
pub(crate) fn fmt_stamp(ns: u64) -> String {
    format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000)
}

/// The non-empty lines of a text file that are not `#` comments, trimmed,
/// with their 1-based line numbers.
pub(crate) fn lines(path: &Path) -> Result<Vec<(usize, String)>, IngestError> {
    let text = std::fs::read_to_string(path).map_err(|e| IngestError::file(path, format!("cannot read: {e}")))?;
    Ok(text
        .lines()
        .enumerate()
        .map(|(k, l)| (k + 1, l.trim().to_string()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .collect())
}

/// `index * 1e9 / rate_hz` nanoseconds, rounded.
pub(crate) fn virtual_stamp(index: u64, rate_hz: f64) -> u64 {
    (index as f64 * 1e9 / rate_hz).round() as u64
}

/// Pairs colour and depth stamps as TUM's `associate.py` does: every pair
/// closer than `max_dt_ns`, closest first (ties by colour then depth
/// position), each image used at most once; returned in colour order.
pub(crate) fn associate_within(rgb: &[u64], depth: &[u64], max_dt_ns: u64) -> Vec<(usize, usize)> {
    let mut candidates = Vec::new();
    for (i, &t) in rgb.iter().enumerate() {
        let lo = depth.partition_point(|&d| d + max_dt_ns <= t);
        for (j, &d) in depth.iter().enumerate().skip(lo) {
            if d >= t + max_dt_ns {
                break;
            }
            candidates.push((t.abs_diff(d), i, j));
        }
    }
    candidates.sort_unstable();
    let (mut rgb_used, mut depth_used) = (vec![false; rgb.len()], vec![false; depth.len()]);
    let mut pairs = Vec::new();
    for (_, i, j) in candidates {
        if !rgb_used[i] && !depth_used[j] {
            rgb_used[i] = true;
            depth_used[j] = true;
            pairs.push((i, j));
        }
    }
    pairs.sort_unstable();
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_parse_exactly() {
        assert_eq!(parse_stamp("1305031102.175304"), Some(1_305_031_102_175_304_000));
        assert_eq!(parse_stamp("12"), Some(12_000_000_000));
        assert_eq!(parse_stamp(".5"), Some(500_000_000));
        assert_eq!(parse_stamp("1.1234567891"), Some(1_123_456_789));
        assert_eq!(parse_stamp("1e9"), None);
        assert_eq!(parse_stamp("-1.0"), None);
        assert_eq!(parse_stamp(""), None);
    }

    #[test]
    fn matrices_are_poses_only_with_a_rotation_and_an_affine_bottom_row() {
        let identity = [1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        assert!(pose_from_matrix(&identity).is_ok());
        let mut m = identity;
        m[15] = 2.0;
        assert!(pose_from_matrix(&m).unwrap_err().contains("bottom row"));
        let mut m = identity;
        m[0] = -1.0;
        assert!(pose_from_matrix(&m).unwrap_err().contains("reflection"));
        let mut m = identity;
        m[3] = f64::NEG_INFINITY;
        assert!(pose_from_matrix(&m).unwrap_err().contains("non-finite"));
    }

    #[test]
    fn numbers_are_counted() {
        assert_eq!(parse_numbers::<2>("1 -2.5"), Ok([1.0, -2.5]));
        assert!(parse_numbers::<1>("nan").is_ok_and(|[x]| x.is_nan()));
        assert!(parse_numbers::<3>("1 2").unwrap_err().contains("expected 3 numbers, found 2"));
        assert!(parse_all_numbers("1 x").unwrap_err().contains("\"x\" is not a number"));
    }
}
