//! Triangle meshes: PLY files, surface sampling and the accuracy and
//! completion of one mesh against another.
//!
//! PLY is written as `binary_little_endian 1.0` with `float x y z`,
//! `uchar red green blue` per vertex and `uchar`-counted `int` faces;
//! it is read in that layout and in ASCII (with any extra vertex properties
//! after the six written here, and faces of three or more vertices,
//! fan-triangulated).
//!
//! The evaluation follows NICE-SLAM's (and Atlas's) definitions: the same
//! number of points sampled uniformly by area on both meshes (seeded,
//! counter-based, so the same files give the same figures); accuracy is
//! the mean distance from an estimated sample to the nearest true sample,
//! completion the mean distance from a true sample to the nearest
//! estimated one, completion ratio (recall) the share of true samples
//! within the threshold, precision the share of estimated samples within
//! it, and the F-score their harmonic mean.

use std::io::{BufRead, Read, Write};
use std::path::Path;

/// A coloured triangle mesh (a point cloud when `faces` is empty).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub faces: Vec<[u32; 3]>,
}

/// A mesh file that cannot be read or written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct MeshError {
    pub path: String,
    pub reason: String,
}

fn err(path: &Path, reason: impl std::fmt::Display) -> MeshError {
    MeshError { path: path.display().to_string(), reason: reason.to_string() }
}

impl Mesh {
    /// Writes binary little-endian PLY.
    pub fn write_ply(&self, path: &Path) -> Result<(), MeshError> {
        let file = std::fs::File::create(path).map_err(|e| err(path, format!("cannot create: {e}")))?;
        let mut w = std::io::BufWriter::new(file);
        let io = |e: std::io::Error| err(path, format!("cannot write: {e}"));
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment written by newton {}\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            env!("CARGO_PKG_VERSION"),
            self.vertices.len(),
            self.faces.len()
        )
        .map_err(io)?;
        for (k, v) in self.vertices.iter().enumerate() {
            for c in v {
                w.write_all(&c.to_le_bytes()).map_err(io)?;
            }
            w.write_all(&self.colors.get(k).copied().unwrap_or([200, 200, 200])).map_err(io)?;
        }
        for f in &self.faces {
            w.write_all(&[3]).map_err(io)?;
            for i in f {
                w.write_all(&(*i as i32).to_le_bytes()).map_err(io)?;
            }
        }
        w.flush().map_err(io)
    }

    /// Reads a PLY file (binary little-endian or ASCII, see the module docs).
    pub fn read_ply(path: &Path) -> Result<Mesh, MeshError> {
        let file = std::fs::File::open(path).map_err(|e| err(path, format!("cannot open: {e}")))?;
        let mut r = std::io::BufReader::new(file);
        let mut line = String::new();
        let mut header = Vec::new();
        loop {
            line.clear();
            let n = r.read_line(&mut line).map_err(|e| err(path, format!("cannot read the header: {e}")))?;
            if n == 0 {
                return Err(err(path, "no end_header: not a PLY file"));
            }
            let l = line.trim().to_string();
            if l == "end_header" {
                break;
            }
            header.push(l);
            if header.len() > 10_000 {
                return Err(err(path, "a header of over 10000 lines: not a PLY file"));
            }
        }
        if header.first().map(String::as_str) != Some("ply") {
            return Err(err(path, "does not start with `ply`"));
        }
        let format = header.iter().find(|l| l.starts_with("format ")).cloned().unwrap_or_default();
        let (mut nv, mut nf, mut vprops, mut in_vertex) = (0usize, 0usize, Vec::new(), false);
        for l in &header {
            let w: Vec<&str> = l.split_whitespace().collect();
            match w.as_slice() {
                ["element", "vertex", n] => {
                    nv = n.parse().map_err(|_| err(path, format!("bad vertex count {n:?}")))?;
                    in_vertex = true;
                }
                ["element", "face", n] => {
                    nf = n.parse().map_err(|_| err(path, format!("bad face count {n:?}")))?;
                    in_vertex = false;
                }
                ["element", ..] => in_vertex = false,
                ["property", ty, name] if in_vertex => vprops.push((ty.to_string(), name.to_string())),
                _ => {}
            }
        }
        let names: Vec<&str> = vprops.iter().map(|(_, n)| n.as_str()).collect();
        if names.get(..3) != Some(&["x", "y", "z"][..]) {
            return Err(err(path, format!("vertex properties {names:?}: expected x, y, z first")));
        }
        let colored = names.get(3..6) == Some(&["red", "green", "blue"][..]);
        let mut mesh = Mesh::default();
        if format.contains("ascii") {
            let mut text = String::new();
            r.read_to_string(&mut text).map_err(|e| err(path, format!("cannot read: {e}")))?;
            let mut lines = text.lines();
            for k in 0..nv {
                let l = lines.next().ok_or_else(|| err(path, format!("{nv} vertices announced, {k} found")))?;
                let v: Vec<f64> = l.split_whitespace().filter_map(|x| x.parse().ok()).collect();
                if v.len() < vprops.len() {
                    return Err(err(path, format!("vertex {k}: {} values, expected {}", v.len(), vprops.len())));
                }
                mesh.vertices.push([v[0] as f32, v[1] as f32, v[2] as f32]);
                if colored {
                    mesh.colors.push([v[3] as u8, v[4] as u8, v[5] as u8]);
                }
            }
            for k in 0..nf {
                let l = lines.next().ok_or_else(|| err(path, format!("{nf} faces announced, {k} found")))?;
                let v: Vec<u32> = l.split_whitespace().filter_map(|x| x.parse().ok()).collect();
                push_polygon(&mut mesh, v.get(1..).unwrap_or_default(), nv)
                    .map_err(|e| err(path, format!("face {k}: {e}")))?;
            }
            return Ok(mesh);
        }
        if !format.contains("binary_little_endian") {
            return Err(err(path, format!("{format:?}: only binary_little_endian and ascii PLY are read")));
        }
        let sizes: Vec<usize> = vprops
            .iter()
            .map(|(t, _)| match t.as_str() {
                "char" | "uchar" | "int8" | "uint8" => Ok(1),
                "short" | "ushort" | "int16" | "uint16" => Ok(2),
                "int" | "uint" | "float" | "int32" | "uint32" | "float32" => Ok(4),
                "double" | "float64" => Ok(8),
                other => Err(err(path, format!("vertex property type {other:?}"))),
            })
            .collect::<Result<_, _>>()?;
        if vprops[..3].iter().any(|(t, _)| t != "float" && t != "float32") {
            return Err(err(path, "x, y, z must be float"));
        }
        let stride: usize = sizes.iter().sum();
        let mut buf = vec![0u8; stride];
        for k in 0..nv {
            r.read_exact(&mut buf).map_err(|_| err(path, format!("truncated at vertex {k} of {nv}")))?;
            let f = |i: usize| f32::from_le_bytes([buf[4 * i], buf[4 * i + 1], buf[4 * i + 2], buf[4 * i + 3]]);
            mesh.vertices.push([f(0), f(1), f(2)]);
            if colored && sizes[3..6] == [1, 1, 1] {
                mesh.colors.push([buf[12], buf[13], buf[14]]);
            }
        }
        for k in 0..nf {
            let mut n = [0u8; 1];
            r.read_exact(&mut n).map_err(|_| err(path, format!("truncated at face {k} of {nf}")))?;
            let mut idx = vec![0u8; 4 * n[0] as usize];
            r.read_exact(&mut idx).map_err(|_| err(path, format!("truncated at face {k} of {nf}")))?;
            let v: Vec<u32> =
                idx.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as u32).collect();
            push_polygon(&mut mesh, &v, nv).map_err(|e| err(path, format!("face {k}: {e}")))?;
        }
        Ok(mesh)
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        self.faces.iter().map(|f| self.triangle(f).2).sum()
    }

    fn triangle(&self, f: &[u32; 3]) -> ([f64; 3], [[f64; 3]; 2], f64) {
        let p = |i: u32| self.vertices[i as usize].map(f64::from);
        let (a, b, c) = (p(f[0]), p(f[1]), p(f[2]));
        let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let cr = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
        let area = 0.5 * (cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]).sqrt();
        (a, [e1, e2], area)
    }

    /// `n` points uniformly distributed by area (the vertices themselves
    /// for a point cloud), from a counter-based generator keyed by `seed`.
    pub fn sample(&self, n: usize, seed: u64) -> Vec<[f64; 3]> {
        if self.faces.is_empty() {
            return self.vertices.iter().map(|v| v.map(f64::from)).collect();
        }
        let tris: Vec<_> = self.faces.iter().map(|f| self.triangle(f)).collect();
        let mut cumulative = Vec::with_capacity(tris.len());
        let mut total = 0.0;
        for t in &tris {
            total += t.2;
            cumulative.push(total);
        }
        if total <= 0.0 {
            return Vec::new();
        }
        (0..n as u64)
            .map(|i| {
                let u = unit(seed, i, 0) * total;
                let k = cumulative.partition_point(|&c| c < u).min(tris.len() - 1);
                let (a, [e1, e2], _) = tris[k];
                let (mut s, mut t) = (unit(seed, i, 1), unit(seed, i, 2));
                if s + t > 1.0 {
                    (s, t) = (1.0 - s, 1.0 - t);
                }
                [0, 1, 2].map(|d| a[d] + s * e1[d] + t * e2[d])
            })
            .collect()
    }
}

fn push_polygon(mesh: &mut Mesh, v: &[u32], nv: usize) -> Result<(), String> {
    if v.len() < 3 {
        return Err(format!("{} vertices", v.len()));
    }
    if let Some(&bad) = v.iter().find(|&&i| i as usize >= nv) {
        return Err(format!("vertex index {bad} of {nv} vertices"));
    }
    for k in 1..v.len() - 1 {
        mesh.faces.push([v[0], v[k], v[k + 1]]);
    }
    Ok(())
}

/// A uniform number in [0, 1) from `(seed, i, j)` (SplitMix64 of a mix).
fn unit(seed: u64, i: u64, j: u64) -> f64 {
    let mut z = seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ j.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// The samples of one surface, for nearest-point distances.
struct Nearest {
    tree: rstar::RTree<[f64; 3]>,
}

impl Nearest {
    fn new(points: &[[f64; 3]]) -> Nearest {
        Nearest { tree: rstar::RTree::bulk_load(points.to_vec()) }
    }

    /// Distance to the nearest point, at most `max`.
    fn distance(&self, p: &[f64; 3], max: f64) -> f64 {
        self.tree
            .nearest_neighbor(*p)
            .map_or(max, |q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt().min(max))
    }
}

/// Accuracy and completion of an estimated surface against the truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeshMetrics {
    /// Mean distance, estimated samples to the truth (cm).
    pub accuracy_cm: f64,
    /// Mean distance, true samples to the estimate (cm).
    pub completion_cm: f64,
    /// Share of true samples within the threshold (recall), %.
    pub completion_ratio: f64,
    /// Share of estimated samples within the threshold, %.
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
    pub threshold_cm: f64,
    pub samples: usize,
}

/// Distances further than this count as this (m): an empty region of one
/// mesh must not make a search scan the whole other one.
const MAX_DISTANCE: f64 = 1.0;

/// [`MeshMetrics`] of `est` against `truth`, `samples` points on each.
pub fn evaluate(truth: &Mesh, est: &Mesh, samples: usize, threshold: f64, seed: u64) -> MeshMetrics {
    let gt = truth.sample(samples, seed);
    let es = est.sample(samples, seed.wrapping_add(1));
    let (gt_tree, es_tree) = (Nearest::new(&gt), Nearest::new(&es));
    let to_truth: Vec<f64> = es.iter().map(|p| gt_tree.distance(p, MAX_DISTANCE)).collect();
    let to_est: Vec<f64> = gt.iter().map(|p| es_tree.distance(p, MAX_DISTANCE)).collect();
    let mean = |v: &[f64]| if v.is_empty() { MAX_DISTANCE } else { v.iter().sum::<f64>() / v.len() as f64 };
    let within = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            100.0 * v.iter().filter(|&&d| d < threshold).count() as f64 / v.len() as f64
        }
    };
    let (precision, recall) = (within(&to_truth), within(&to_est));
    let fscore = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
    MeshMetrics {
        accuracy_cm: 100.0 * mean(&to_truth),
        completion_cm: 100.0 * mean(&to_est),
        completion_ratio: recall,
        precision,
        recall,
        fscore,
        threshold_cm: 100.0 * threshold,
        samples,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(z: f32, n: u32) -> Mesh {
        // An n x n grid of unit cells on the plane z, 1 m a side.
        let mut m = Mesh::default();
        for j in 0..=n {
            for i in 0..=n {
                m.vertices.push([i as f32 / n as f32, j as f32 / n as f32, z]);
                m.colors.push([i as u8, j as u8, 7]);
            }
        }
        for j in 0..n {
            for i in 0..n {
                let a = j * (n + 1) + i;
                m.faces.push([a, a + 1, a + n + 2]);
                m.faces.push([a, a + n + 2, a + n + 1]);
            }
        }
        m
    }

    #[test]
    fn ply_round_trips_and_reads_ascii() {
        let dir = tempfile::tempdir().unwrap();
        let m = square(0.5, 3);
        let p = dir.path().join("m.ply");
        m.write_ply(&p).unwrap();
        assert_eq!(Mesh::read_ply(&p).unwrap(), m);
        let ascii = dir.path().join("a.ply");
        std::fs::write(
            &ascii,
            "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0 1\n1 0 0 1\n1 1 0 1\n0 1 0 1\n4 0 1 2 3\n",
        )
        .unwrap();
        let a = Mesh::read_ply(&ascii).unwrap();
        assert_eq!((a.vertices.len(), a.faces.clone()), (4, vec![[0, 1, 2], [0, 2, 3]]));
        assert!((a.area() - 1.0).abs() < 1e-9);
        std::fs::write(&ascii, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n").unwrap();
        assert!(Mesh::read_ply(&ascii).unwrap_err().to_string().contains("end_header"));
        let cut = std::fs::read(&p).unwrap();
        std::fs::write(&p, &cut[..cut.len() - 5]).unwrap();
        assert!(Mesh::read_ply(&p).unwrap_err().to_string().contains("truncated at face"));
    }

    #[test]
    fn metrics_of_equal_shifted_and_partial_surfaces() {
        let truth = square(0.0, 10);
        let same = evaluate(&truth, &square(0.0, 4), 20_000, 0.05, 1);
        assert!(same.accuracy_cm < 1.0 && same.completion_cm < 1.0 && same.fscore > 99.0, "{same:?}");
        let near = evaluate(&truth, &square(0.03, 4), 20_000, 0.05, 1);
        assert!((near.accuracy_cm - 3.0).abs() < 0.3 && near.fscore > 99.0, "{near:?}");
        let far = evaluate(&truth, &square(0.1, 4), 20_000, 0.05, 1);
        assert!(far.fscore < 1.0 && (far.accuracy_cm - 10.0).abs() < 0.5, "{far:?}");
        // Half the truth: precise, half complete.
        let mut half = square(0.0, 10);
        half.faces.truncate(100);
        let h = evaluate(&truth, &half, 20_000, 0.05, 1);
        assert!(h.precision > 99.0 && (h.recall - 55.0).abs() < 6.0, "{h:?}");
    }
}
