//! The run's report: `report.html` beside the recording, with a top view of
//! the keyframe trajectory (estimate, ground truth, model anchors, test
//! views), a strip of input frames, the evaluation rounds over time with
//! the loop closures marked, each loop closure's effect on the trajectory
//! error and the PSNR, the last round's renders beside the truth,
//! the metrics and the topic counts, as PNGs and tables. What a run did
//! not produce is said to be absent.

use anyhow::{Context, Result};
use glam::DVec3;
use image::{Rgb, RgbImage};
use newton_dataflow::replay::LoadedRecording;
use newton_dataflow::Envelope;
use newton_dataflow::RunSummary;
use newton_geom::mesh::Mesh;
use newton_geom::trajectory::{ate, read_tum};
use newton_metrics::Series;
use newton_msgs::pb;
use newton_msgs::topics::{self, Topic};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub const REPORT_FILE: &str = "report.html";
/// What `newton export --mesh M --truth GT` measured, kept beside the run.
pub const MAP_FILE: &str = "map.json";
/// Its plan view of the mesh.
pub const MAP_FIGURE: &str = "map.png";

/// What the run cost on this machine, beside it: not part of the
/// deterministic record (summary.json), which is the same for every run.
pub const RESOURCES_FILE: &str = "resources.json";

/// The contents of [`RESOURCES_FILE`].
#[derive(serde::Serialize, serde::Deserialize)]
pub struct Resources {
    pub peak_resident_mb: f64,
}

/// Writes [`RESOURCES_FILE`] into `dir` with this process's peak resident
/// memory (`VmHWM`, Linux); writes nothing where the system does not say.
pub fn record_resources(dir: &Path) -> Result<()> {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb =
        status.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok());
    if let Some(kb) = kb {
        let path = dir.join(RESOURCES_FILE);
        let text = serde_json::to_string_pretty(&Resources { peak_resident_mb: kb / 1024.0 })?;
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The contents of [`MAP_FILE`].
#[derive(serde::Serialize, serde::Deserialize)]
pub struct MapEvaluation {
    /// The true surface and the exported mesh (paths as given).
    pub truth: String,
    pub mesh: String,
    pub resolution_m: f64,
    /// Training views fused into the mesh.
    pub views: usize,
    pub metrics: newton_geom::mesh::MeshMetrics,
}

/// A plan view of `estimate` over `truth` (grey, so what the map misses
/// shows), seen from `up` with the top quarter of the height range cut
/// away so that a ceiling does not hide the room; each pixel takes the
/// colour of the highest triangle left. Returns metres per 100 px.
pub fn map_figure(estimate: &Mesh, truth: &Mesh, up: DVec3, path: &Path) -> Result<f64> {
    let up = up.try_normalize().unwrap_or(DVec3::Z);
    let points: Vec<DVec3> = truth
        .vertices
        .iter()
        .chain(&estimate.vertices)
        .map(|v| DVec3::new(v[0].into(), v[1].into(), v[2].into()))
        .collect();
    let flat: Vec<DVec3> = points.iter().map(|p| *p - up * p.dot(up)).collect();
    let (mean, ax, ay) = plane_axes(&flat);
    let mut heights: Vec<f64> = points.iter().map(|p| p.dot(up)).collect();
    heights.sort_by(f64::total_cmp);
    let pick = |q: f64| heights.get(((heights.len().max(1) - 1) as f64 * q) as usize).copied().unwrap_or(0.0);
    let (lo, hi) = (pick(0.02), pick(0.98));
    let cut = lo + 0.75 * (hi - lo);
    let uv: Vec<(f64, f64)> = flat.iter().map(|p| ((*p - mean).dot(ax), (*p - mean).dot(ay))).collect();
    let (mut min, mut max) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
    for &(u, v) in &uv {
        min = (min.0.min(u), min.1.min(v));
        max = (max.0.max(u), max.1.max(v));
    }
    let (w, h) = (720u32, 480u32);
    let scale = ((w as f64 - 20.0) / (max.0 - min.0).max(1e-6)).min((h as f64 - 20.0) / (max.1 - min.1).max(1e-6));
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let mut depth = vec![f64::MIN; (w * h) as usize];
    let mut paint = |mesh: &Mesh, offset: usize, colour: &dyn Fn(usize) -> Rgb<u8>, depth: &mut Vec<f64>| {
        for f in &mesh.faces {
            let idx = f.map(|i| offset + i as usize);
            let z = idx.map(|i| points[i].dot(up));
            if z.iter().any(|&z| z > cut) {
                continue;
            }
            let px = idx.map(|i| (10.0 + (uv[i].0 - min.0) * scale, h as f64 - 10.0 - (uv[i].1 - min.1) * scale));
            let (x0, x1) =
                (px.iter().map(|p| p.0).fold(f64::MAX, f64::min), px.iter().map(|p| p.0).fold(f64::MIN, f64::max));
            let (y0, y1) =
                (px.iter().map(|p| p.1).fold(f64::MAX, f64::min), px.iter().map(|p| p.1).fold(f64::MIN, f64::max));
            let area = (px[1].0 - px[0].0) * (px[2].1 - px[0].1) - (px[2].0 - px[0].0) * (px[1].1 - px[0].1);
            let c = colour(f[0] as usize);
            for y in (y0.floor().max(0.0) as u32)..=(y1.ceil().min(h as f64 - 1.0) as u32) {
                for x in (x0.floor().max(0.0) as u32)..=(x1.ceil().min(w as f64 - 1.0) as u32) {
                    let (fx, fy) = (x as f64 + 0.5, y as f64 + 0.5);
                    let edge =
                        |a: (f64, f64), b: (f64, f64)| ((b.0 - a.0) * (fy - a.1) - (fx - a.0) * (b.1 - a.1)) / area;
                    let (l0, l1) = (edge(px[1], px[2]), edge(px[2], px[0]));
                    let l2 = 1.0 - l0 - l1;
                    // A triangle seen edge-on still marks the pixels it covers.
                    let inside = area.abs() < 1e-9 || (l0 >= -1e-6 && l1 >= -1e-6 && l2 >= -1e-6);
                    let zi = if area.abs() < 1e-9 { z[0] } else { l0 * z[0] + l1 * z[1] + l2 * z[2] };
                    let k = (y * w + x) as usize;
                    if inside && zi > depth[k] {
                        depth[k] = zi;
                        img.put_pixel(x, y, c);
                    }
                }
            }
        }
    };
    paint(truth, 0, &|_| Rgb([200, 200, 200]), &mut depth);
    // The map over the truth: a fresh depth buffer, so the truth never hides it.
    let mut depth = vec![f64::MIN; (w * h) as usize];
    let colours = &estimate.colors;
    paint(estimate, truth.vertices.len(), &|i| colours.get(i).map_or(Rgb([30, 90, 220]), |c| Rgb(*c)), &mut depth);
    img.save(path).with_context(|| format!("writing {}", path.display()))?;
    Ok(100.0 / scale)
}

/// Projects points onto the plane of their two main directions.
fn plane_axes(points: &[DVec3]) -> (DVec3, DVec3, DVec3) {
    let n = points.len().max(1) as f64;
    let mean = points.iter().copied().sum::<DVec3>() / n;
    let mut c = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = *p - mean;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        c += v * v.transpose();
    }
    let eig = nalgebra::SymmetricEigen::new(c);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let col = |i: usize| DVec3::new(eig.eigenvectors[(0, i)], eig.eigenvectors[(1, i)], eig.eigenvectors[(2, i)]);
    (mean, col(idx[0]), col(idx[1]))
}

fn draw_line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) as usize).max(1);
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

fn draw_dot(img: &mut RgbImage, p: (f64, f64), r: i64, c: Rgb<u8>) {
    for dy in -r..=r {
        for dx in -r..=r {
            let (x, y) = (p.0 as i64 + dx, p.1 as i64 + dy);
            if dx * dx + dy * dy <= r * r && x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
                img.put_pixel(x as u32, y as u32, c);
            }
        }
    }
}

/// The topics the report and the keyframe trajectory read, besides the
/// input frames (watermarks, status, progress and mirrors grow with the
/// stream and are not needed).
const REPORTED: [Topic; 9] = [
    topics::TRACKER_KEYFRAME.topic(),
    topics::TRACKER_POSES.topic(),
    topics::ALLOCATOR_MODELS.topic(),
    topics::ALLOCATOR_ASSIGNMENT.topic(),
    topics::TRAINER_SNAPSHOT.topic(),
    topics::TRAINER_HANDOFF.topic(),
    topics::RENDERER_VIEW.topic(),
    topics::METRICS_VIEW.topic(),
    topics::METRICS_SUMMARY.topic(),
];

/// Whether recorded key `newton/<run>/<stage>[.<worker>]/<output>` is `topic`'s.
fn is_key_of(key: &str, topic: &Topic) -> bool {
    let mut parts = key.rsplit('/');
    let (Some(output), Some(stage)) = (parts.next(), parts.next()) else { return false };
    output == topic.output && stage.split('.').next() == Some(topic.stage)
}

/// A run's recording as the report and the keyframe trajectory read it,
/// in memory that does not grow with the stream: only the topics they read
/// ([`REPORTED`]); a trainer snapshot keeps only its header, model,
/// iteration and training views (its parameters and occupancy are 84% of
/// the default job's recording); a rendered view keeps its pixels only in
/// the last round (the strip of renders shows those); and of the input
/// frames only those the report and the trajectory use: the strip's
/// ([`strip_picks`]) and those of the last round's renders whole, and each
/// keyframe's without its pixels (for its ground-truth pose: read such a
/// frame with [`frame_of`], not the strict decoder, which checks pixels). The file is read twice: once to learn which
/// frames and renders those are, once for them.
pub fn load_recording(path: &Path) -> Result<LoadedRecording> {
    use prost::Message as _;
    let frames_key = topics::INGEST_FRAMES.name();
    let is_frames = |key: &str| is_key_of(key, &topics::INGEST_FRAMES);
    // Each frame's seq and index; a frame that does not decode is kept
    // whole (by seq, or every such one when even its header does not), so
    // the report says what is wrong with it.
    let (mut seqs, mut index_seqs, mut broken, mut headless) = (Vec::new(), Vec::new(), Vec::new(), false);
    let mut rec = LoadedRecording::load_with(path, |topic, data| {
        if is_frames(topic) {
            match newton_msgs::codec::decode_header(&frames_key, &data) {
                Ok(h) => {
                    seqs.push(h.seq);
                    match pb::RgbdFrame::decode(data.as_slice()) {
                        Ok(f) => index_seqs.push((f.frame_index, h.seq)),
                        Err(_) => broken.push(h.seq),
                    }
                }
                Err(_) => headless = true,
            }
            return None;
        }
        if !REPORTED.iter().any(|t| is_key_of(topic, t)) {
            return None;
        }
        if is_key_of(topic, &topics::RENDERER_VIEW) {
            // One that does not decode is kept whole: the report says so.
            return match pb::RenderedView::decode(data.as_slice()) {
                Ok(mut v) => {
                    v.rgb = Vec::new();
                    v.depth = Vec::new();
                    Some(v.encode_to_vec())
                }
                Err(_) => Some(data),
            };
        }
        if !is_key_of(topic, &topics::TRAINER_SNAPSHOT) && !is_key_of(topic, &topics::TRAINER_HANDOFF) {
            return Some(data);
        }
        // One that does not decode is kept whole: the report says so.
        match pb::TrainerSnapshot::decode(data.as_slice()) {
            Ok(mut s) => {
                s.parameters = Vec::new();
                s.occupancy = Vec::new();
                Some(s.encode_to_vec())
            }
            Err(_) => Some(data),
        }
    })?;
    seqs.sort_unstable();
    // Frames kept whole (the strip's, broken ones, the last round's
    // ground truth), and frames kept for their ground-truth pose only
    // (every keyframe's: thousands in a long run, so without pixels).
    let mut wanted: std::collections::BTreeSet<u64> = strip_picks(&seqs).into_iter().chain(broken).collect();
    let mut pose_only = std::collections::BTreeSet::new();
    for m in rec.topics.get(&topics::TRACKER_KEYFRAME).map(Vec::as_slice).unwrap_or(&[]) {
        if let Ok(k) = topics::TRACKER_KEYFRAME.decode(m.topic, &m.payload) {
            pose_only.insert(k.frame_seq);
        }
    }
    let views = rec.topics.get(&topics::RENDERER_VIEW).map(Vec::as_slice).unwrap_or(&[]);
    let last_views = last_round(views);
    let rendered: std::collections::BTreeSet<u64> = last_views
        .iter()
        .filter_map(|m| topics::RENDERER_VIEW.decode(m.topic, &m.payload).ok())
        .map(|v| v.frame_index)
        .collect();
    let last_seqs: std::collections::BTreeSet<u64> = last_views.iter().map(|v| v.seq).collect();
    wanted.extend(index_seqs.iter().filter(|(i, _)| rendered.contains(i)).map(|&(_, seq)| seq));
    let views_key = topics::RENDERER_VIEW.name();
    let kept = LoadedRecording::load_with(path, |topic, data| {
        if !is_frames(topic) {
            let keep = is_key_of(topic, &topics::RENDERER_VIEW)
                && newton_msgs::codec::decode_header(&views_key, &data).is_ok_and(|h| last_seqs.contains(&h.seq));
            return keep.then_some(data);
        }
        match newton_msgs::codec::decode_header(&frames_key, &data) {
            Ok(h) if wanted.contains(&h.seq) => Some(data),
            Ok(h) if pose_only.contains(&h.seq) => pb::RgbdFrame::decode(data.as_slice()).ok().map(|f| {
                pb::RgbdFrame { rgb: Vec::new(), depth: Vec::new(), depth_u16: Vec::new(), ..f }.encode_to_vec()
            }),
            Ok(_) => None,
            Err(_) => headless.then_some(data),
        }
    })?;
    for (topic, messages) in kept.topics {
        if topic == topics::INGEST_FRAMES {
            rec.topics.insert(topic, messages);
        } else if let Some(views) = rec.topics.get_mut(&topic) {
            // The last round's views, whole, in place of their stripped copies.
            let mut whole: std::collections::BTreeMap<u64, Envelope> =
                messages.into_iter().map(|m| (m.seq, m)).collect();
            for v in views.iter_mut() {
                if let Some(w) = whole.remove(&v.seq) {
                    *v = w;
                }
            }
        }
    }
    Ok(rec)
}

/// A frame of [`load_recording`]'s, whole or kept for its pose only,
/// without the strict decoder's checks of its pixels (None when it does
/// not decode at all).
pub fn frame_of(m: &Envelope) -> Option<pb::RgbdFrame> {
    use prost::Message as _;
    pb::RgbdFrame::decode(&m.payload[..]).ok()
}

/// The seqs of the input frames the report's strip shows: of `seqs`
/// (sorted), the first nearest each of six evenly spaced from the first to
/// the last. The same whether the frames between are in memory or not.
pub fn strip_picks(seqs: &[u64]) -> Vec<u64> {
    let (Some(&first), Some(&last)) = (seqs.first(), seqs.last()) else { return Vec::new() };
    (0..6u64)
        .filter_map(|i| {
            let target = first + i * (last - first) / 5;
            let at = seqs.partition_point(|&s| s < target);
            [at.checked_sub(1), Some(at)]
                .into_iter()
                .flatten()
                .filter_map(|k| seqs.get(k).copied())
                .min_by_key(|&s| (s.abs_diff(target), s))
        })
        .collect()
}

fn poses_of(rec: &LoadedRecording) -> Result<Vec<(u64, DVec3)>> {
    let mut v = Vec::new();
    for m in rec.topics.get(&topics::TRACKER_KEYFRAME).map(Vec::as_slice).unwrap_or(&[]) {
        let k: pb::Keyframe = topics::TRACKER_KEYFRAME.decode(m.topic, &m.payload)?;
        let p = k.pose.unwrap_or_default();
        v.push((k.keyframe_id, DVec3::new(p.tx, p.ty, p.tz)));
    }
    Ok(v)
}

/// Writes report.html (and its PNGs) into `dir`; returns its path.
pub fn write(rec: &LoadedRecording, summary: &RunSummary, dir: &Path) -> Result<PathBuf> {
    let mut html = String::new();
    let _ = write!(html, "<!doctype html><meta charset=utf-8><title>NEWTON run {0}</title><style>body{{font-family:sans-serif;max-width:1000px;margin:2em auto}}td,th{{padding:2px 10px;text-align:left}}img{{max-width:100%;image-rendering:pixelated}}</style><h1>Run <code>{0}</code></h1>", summary.run);
    let _ = write!(
        html,
        "<p>mode {} · seed {} · stages {} · {}</p>",
        summary.mode,
        summary.seed,
        summary.stages.join(" → "),
        if summary.complete {
            "complete".to_string()
        } else {
            format!("<b>incomplete</b>: {}", html_escape(&summary.reason))
        }
    );

    // Trajectory top view.
    let est = poses_of(rec)?;
    let est_file = read_tum(&dir.join(crate::keyframe_trajectory::ESTIMATE_FILE)).ok();
    let gt_file = read_tum(&dir.join(crate::keyframe_trajectory::GROUND_TRUTH_FILE)).ok();
    let final_est: Vec<DVec3> =
        est_file.as_ref().map(|t| t.poses().iter().map(|(_, p)| p.translation).collect()).unwrap_or_default();
    let gt: Vec<DVec3> =
        gt_file.as_ref().map(|t| t.poses().iter().map(|(_, p)| p.translation).collect()).unwrap_or_default();
    if !est.is_empty() {
        let published: Vec<DVec3> = est.iter().map(|(_, p)| *p).collect();
        let all: Vec<DVec3> = published.iter().chain(&final_est).chain(&gt).copied().collect();
        let (mean, ax, ay) = plane_axes(&all);
        let uv: Vec<(f64, f64)> = all.iter().map(|p| ((*p - mean).dot(ax), (*p - mean).dot(ay))).collect();
        let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
        for &(u, v) in &uv {
            lo = (lo.0.min(u), lo.1.min(v));
            hi = (hi.0.max(u), hi.1.max(v));
        }
        let (w, h) = (720u32, 480u32);
        let scale = ((w as f64 - 40.0) / (hi.0 - lo.0).max(1e-6)).min((h as f64 - 40.0) / (hi.1 - lo.1).max(1e-6));
        let to_px = |p: &DVec3| {
            (20.0 + ((*p - mean).dot(ax) - lo.0) * scale, h as f64 - 20.0 - ((*p - mean).dot(ay) - lo.1) * scale)
        };
        let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
        let by_id = |id: u64| est.iter().find(|(k, _)| *k == id).map(|(_, p)| *p);
        // Model extents: each model's last snapshot joins its anchor to the
        // training views it covers.
        let mut last_views = std::collections::BTreeMap::new();
        for m in rec.messages_of(topics::TRAINER_SNAPSHOT.topic()) {
            let s: pb::TrainerSnapshot = topics::TRAINER_SNAPSHOT.decode(m.topic, &m.payload)?;
            last_views.insert(s.model_id, s.training_views);
        }
        for m in rec.topics.get(&topics::ALLOCATOR_MODELS).map(Vec::as_slice).unwrap_or(&[]) {
            let mc: pb::ModelCreated = topics::ALLOCATOR_MODELS.decode(m.topic, &m.payload)?;
            if let (Some(a), Some(views)) = (by_id(mc.anchor_keyframe_id), last_views.get(&mc.model_id)) {
                for v in views {
                    draw_line(&mut img, to_px(&a), to_px(&DVec3::new(v.x, v.y, v.z)), Rgb([245, 200, 200]));
                }
            }
        }
        let mut polyline = |pts: &[DVec3], c: Rgb<u8>| {
            for pair in pts.windows(2) {
                draw_line(&mut img, to_px(&pair[0]), to_px(&pair[1]), c);
            }
        };
        polyline(&gt, Rgb([160, 160, 160]));
        polyline(&published, Rgb([250, 170, 60]));
        polyline(&final_est, Rgb([30, 90, 220]));
        let mut anchors = 0;
        for m in rec.topics.get(&topics::ALLOCATOR_MODELS).map(Vec::as_slice).unwrap_or(&[]) {
            let mc: pb::ModelCreated = topics::ALLOCATOR_MODELS.decode(m.topic, &m.payload)?;
            if let Some(p) = by_id(mc.anchor_keyframe_id) {
                draw_dot(&mut img, to_px(&p), 4, Rgb([210, 30, 30]));
                anchors += 1;
            }
        }
        for m in rec.topics.get(&topics::ALLOCATOR_ASSIGNMENT).map(Vec::as_slice).unwrap_or(&[]) {
            let a: pb::Assignment = topics::ALLOCATOR_ASSIGNMENT.decode(m.topic, &m.payload)?;
            if a.role == pb::ViewRole::Test as i32 {
                if let Some(p) = by_id(a.keyframe_id) {
                    draw_dot(&mut img, to_px(&p), 3, Rgb([20, 160, 60]));
                }
            }
        }
        img.save(dir.join("trajectory.png")).context("writing trajectory.png")?;
        let _ = write!(html, "<h2>Trajectory</h2><img src=trajectory.png><p>Top view on the plane of the trajectory's two main directions, {:.2} m per 100 px. <span style=color:#1e5adc>blue</span>: keyframes as finally corrected; <span style=color:#faaa3c>orange</span>: as first published (differs after loop closures); <span style=color:#a0a0a0>grey</span>: ground truth; <span style=color:#d21e1e>red</span>: the {anchors} model anchors, pale red lines to the training views each model covers (its extent); <span style=color:#14a03c>green</span>: test views.</p>", 100.0 / scale);
        match (&gt_file, &est_file) {
            (Some(g), Some(e)) => {
                if let Ok(a) = ate(g, e, 0.02) {
                    let _ = write!(html, "<p>ATE RMSE of the keyframes after Horn alignment: {:.4} m over {} keyframes (<code>newton eval-trajectory</code> on keyframes_groundtruth.tum and keyframes.tum).</p>", a.rmse, a.pairs);
                }
            }
            _ => html.push_str("<p>No ground truth in the input: trajectory error absent.</p>"),
        }
    } else {
        html.push_str("<h2>Trajectory</h2><p>No keyframes (no tracker in this pipeline).</p>");
    }

    // Input frames.
    if let Some(frames) = rec.topics.get(&topics::INGEST_FRAMES).filter(|f| !f.is_empty()) {
        let seqs: Vec<u64> = frames.iter().map(|f| f.seq).collect();
        let mut tiles = Vec::new();
        for seq in strip_picks(&seqs) {
            let Some(m) = frames.iter().find(|f| f.seq == seq) else { continue };
            let f: pb::RgbdFrame = topics::INGEST_FRAMES.decode(m.topic, &m.payload)?;
            let c = f.camera.unwrap_or_default();
            if let Some(img) = RgbImage::from_raw(c.width, c.height, f.rgb) {
                tiles.push((f.frame_index, thumbnail(&img)));
            }
        }
        hstack(&tiles.iter().map(|t| t.1.clone()).collect::<Vec<_>>())
            .save(dir.join("frames.png"))
            .context("writing frames.png")?;
        let idx: Vec<String> = tiles.iter().map(|(i, _)| i.to_string()).collect();
        let _ = write!(html, "<h2>Frames</h2><img src=frames.png><p>Input frames {}.</p>", idx.join(", "));
    }

    // Evaluation over time, and the last round's renders beside the truth.
    let series = Series::from_recording(rec)?;
    if series.rounds.is_empty() {
        html.push_str(
            "<h2>Evaluation over time</h2><p>No rendered test view was evaluated (no renderer, or no test view).</p>",
        );
    } else {
        let (lo, hi) = plot_series(&series, &dir.join("psnr.png"))?;
        let _ = write!(
            html,
            "<h2>Evaluation over time</h2><img src=psnr.png><p>Mean PSNR over the test views of each evaluation round (blue dots),              {:.1} to {:.1} dB bottom to top, against time {:.1} to {:.1} s; red lines: loop closures ({}).</p>",
            lo,
            hi,
            secs(series.rounds.first().map_or(0, |r| r.stamp_ns)),
            secs(series.rounds.last().map_or(0, |r| r.stamp_ns)),
            series.loop_closures.len()
        );
        html.push_str(
            "<table><tr><th>time (s)</th><th>views</th><th>PSNR (dB)</th><th>SSIM</th><th>L1 depth (m)</th></tr>",
        );
        for r in &series.rounds {
            let _ = write!(
                html,
                "<tr><td>{:.1}</td><td>{}</td><td>{:.2}</td><td>{:.4}</td><td>{}</td></tr>",
                secs(r.stamp_ns),
                r.views,
                r.psnr,
                r.ssim,
                r.l1_depth.map_or("absent".into(), |d| format!("{d:.4}"))
            );
        }
        html.push_str("</table>");
        if let Some(n) = render_strip(rec, &dir.join("renders.png"))? {
            let _ = write!(html, "<h2>Rendered test views</h2><img src=renders.png><p>The last round's {n} test views: ground truth (top), render (middle), rendered depth (bottom, 0 to 6 m, black to white).</p>");
        }
    }

    loop_closure_section(rec, &series, &mut html)?;

    // The exported map against the true surface.
    match std::fs::read_to_string(dir.join(MAP_FILE)).ok().and_then(|t| serde_json::from_str::<MapEvaluation>(&t).ok()) {
        Some(e) => {
            let m = &e.metrics;
            let _ = write!(html, "<h2>Map</h2><img src={MAP_FIGURE}><p>Plan view of the exported mesh <code>{}</code> ({} training views fused, {} m voxels) in its colours over the true surface <code>{}</code> (grey: what the map misses), the top quarter of the height cut away.</p>", html_escape(&e.mesh), e.views, e.resolution_m, html_escape(&e.truth));
            let _ = write!(html, "<table><tr><th>accuracy (cm)</th><th>completion (cm)</th><th>completion ratio (&lt; {0} cm)</th><th>precision</th><th>recall</th><th>F-score</th></tr><tr><td>{1:.2}</td><td>{2:.2}</td><td>{3:.1}%</td><td>{4:.1}%</td><td>{5:.1}%</td><td>{6:.1}%</td></tr></table><p>As NICE-SLAM defines them, {7} points sampled by area on each surface (<code>newton eval-mesh</code>).</p>", m.threshold_cm, m.accuracy_cm, m.completion_cm, m.completion_ratio, m.precision, m.recall, m.fscore, m.samples);
        }
        None => html.push_str("<h2>Map</h2><p>No map evaluated yet: <code>newton export run.mcap --mesh map.ply --truth GT.ply</code> (the true surface from <code>newton generate --mesh</code>) adds its accuracy, completion and F-score here.</p>"),
    }

    // Metrics.
    html.push_str("<h2>Metrics</h2>");
    match &summary.metrics {
        Some(m) => {
            let f = |v: Option<f64>, d: usize| v.map_or("absent".to_string(), |x| format!("{x:.d$}"));
            let _ = write!(html, "<table><tr><th>frames</th><th>keyframes</th><th>test views</th><th>models</th><th>views evaluated</th><th>PSNR (dB)</th><th>SSIM</th><th>L1 depth (m)</th><th>LPIPS</th></tr><tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr></table>", m.frames, m.keyframes, m.test_views, m.models, m.views_evaluated, f(m.psnr, 2), f(m.ssim, 4), f(m.l1_depth, 4), f(m.lpips, 4));
            if !m.note.is_empty() {
                let _ = write!(html, "<p>{}</p>", m.note);
            }
        }
        None => html.push_str("<p>No metrics stage in this pipeline.</p>"),
    }

    // Models: how much training each got (its last snapshot's iteration).
    let mut models: std::collections::BTreeMap<u64, (u64, usize)> = std::collections::BTreeMap::new();
    for m in rec.messages_of(topics::TRAINER_SNAPSHOT.topic()) {
        let s: pb::TrainerSnapshot = topics::TRAINER_SNAPSHOT.decode(m.topic, &m.payload)?;
        let e = models.entry(s.model_id).or_default();
        if s.iteration >= e.0 {
            *e = (s.iteration, s.training_views.len());
        }
    }
    if !models.is_empty() {
        let total: u64 = models.values().map(|v| v.0).sum();
        let _ = write!(html, "<h2>Models</h2><p>Training iterations each model had by its last snapshot ({total} in all), and its training views.</p><table><tr><th>model</th><th>iterations</th><th>training views</th></tr>");
        for (id, (it, views)) in &models {
            let _ = write!(html, "<tr><td>{id}</td><td>{it}</td><td>{views}</td></tr>");
        }
        html.push_str("</table>");
    }

    // Topics.
    html.push_str("<h2>Recording</h2>");
    let resources = std::fs::read_to_string(dir.join(RESOURCES_FILE)).ok();
    if let Some(r) = resources.and_then(|t| serde_json::from_str::<Resources>(&t).ok()) {
        let _ = write!(html, "<p>Peak resident memory of the process that recorded the run (a run in one process: every stage; <code>newton stage recorder</code>: the recorder alone; reading the recording back for this report included): {:.0} MB.</p>", r.peak_resident_mb);
    }
    html.push_str("<table><tr><th>topic</th><th>messages</th><th>bytes</th></tr>");
    for (t, s) in &summary.topics {
        let _ = write!(html, "<tr><td><code>{t}</code></td><td>{}</td><td>{}</td></tr>", s.messages, s.bytes);
    }
    html.push_str("</table>");
    if !summary.seq_gaps.is_empty() {
        let _ = write!(html, "<p><b>{} sequence gaps</b>: {}</p>", summary.seq_gaps.len(), summary.seq_gaps.join("; "));
    }
    let path = dir.join(REPORT_FILE);
    std::fs::write(&path, html).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// One loop closure of the tracker, as the report and the run's log tell it.
pub struct ClosureEffect {
    pub stamp_ns: u64,
    pub keyframes: usize,
    /// The largest change of a keyframe's position (m) and orientation (deg).
    pub moved_m: f64,
    pub turned_deg: f64,
    /// Keyframe ATE RMSE (m) just before and after, where the input has
    /// ground truth.
    pub ate_m: Option<(f64, f64)>,
    /// Mean PSNR (dB) and time (s) of the last evaluation round before it
    /// and of the first at or after it, over the test views both rendered.
    pub psnr_before: Option<(f64, f64)>,
    pub psnr_after: Option<(f64, f64)>,
    /// How many views that is.
    pub psnr_views: usize,
}

impl ClosureEffect {
    /// What the log prints after a run.
    pub fn line(&self) -> String {
        let ate = self
            .ate_m
            .map_or("no ground truth".into(), |(b, a)| format!("keyframe ATE {:.1} -> {:.1} mm", b * 1e3, a * 1e3));
        let db = |v: Option<(f64, f64)>| v.map_or("none".into(), |(db, t)| format!("{db:.2} dB ({t:.1} s)"));
        format!(
            "loop closure at {:.1} s: {} keyframes moved up to {:.3} m and {:.2} deg; {ate}; PSNR {} -> {} over the {} test views of both rounds",
            secs(self.stamp_ns),
            self.keyframes,
            self.moved_m,
            self.turned_deg,
            db(self.psnr_before),
            db(self.psnr_after),
            self.psnr_views
        )
    }
}

/// Every loop closure in the recording with its effect.
pub fn closure_effects(rec: &LoadedRecording, series: &Series) -> Result<Vec<ClosureEffect>> {
    Ok(crate::keyframe_trajectory::loop_closures(rec)?
        .iter()
        .map(|c| {
            let (moved_m, turned_deg) = c.largest_change();
            let around = series.around(c.stamp_ns);
            let db = |(stamp, psnr): (u64, f64)| (psnr, secs(stamp));
            ClosureEffect {
                stamp_ns: c.stamp_ns,
                keyframes: c.keyframes.len(),
                moved_m,
                turned_deg,
                ate_m: c.ate().map(|(b, a)| (b.rmse, a.rmse)),
                psnr_before: around.map(|a| db(a.before)),
                psnr_after: around.map(|a| db(a.after)),
                psnr_views: around.map_or(0, |a| a.views),
            }
        })
        .collect())
}

fn loop_closure_section(rec: &LoadedRecording, series: &Series, html: &mut String) -> Result<()> {
    if !rec.topics.contains_key(&topics::TRACKER_KEYFRAME) {
        return Ok(());
    }
    html.push_str("<h2>Loop closures</h2>");
    let effects = closure_effects(rec, series)?;
    if effects.is_empty() {
        html.push_str("<p>No loop closure in this run (<code>stages.tracker.loop_closure</code> turns them on).</p>");
        return Ok(());
    }
    html.push_str("<p>Each verified loop the tracker closed (<code>tracker/poses</code>, cause loop closure): how far its pose graph moved the keyframes published by then, their ATE just before and just after it (Horn alignment, over those keyframes), and the mean PSNR of the evaluation rounds on either side, with their times, over the test views both rendered (views first seen after the earlier round are left out). The renderer evaluates the map at each closure: the same fields it held, at the moved anchors, so the difference is what the closure alone did to the map.</p><table><tr><th>time (s)</th><th>keyframes</th><th>largest move (m)</th><th>largest turn (deg)</th><th>ATE before (mm)</th><th>ATE after (mm)</th><th>PSNR before (dB)</th><th>PSNR after (dB)</th></tr>");
    let mm = |v: Option<f64>| v.map_or("absent".to_string(), |x| format!("{:.1}", x * 1e3));
    let db = |v: Option<(f64, f64)>| v.map_or("absent".to_string(), |(db, t)| format!("{db:.2} ({t:.1} s)"));
    for e in &effects {
        let _ = write!(
            html,
            "<tr><td>{:.1}</td><td>{}</td><td>{:.3}</td><td>{:.2}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            secs(e.stamp_ns),
            e.keyframes,
            e.moved_m,
            e.turned_deg,
            mm(e.ate_m.map(|a| a.0)),
            mm(e.ate_m.map(|a| a.1)),
            db(e.psnr_before),
            db(e.psnr_after)
        );
    }
    html.push_str("</table>");
    Ok(())
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

fn secs(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// A 120 px high copy of `img`.
fn thumbnail(img: &RgbImage) -> RgbImage {
    let th = 120u32;
    let tw = (img.width() * th / img.height().max(1)).max(1);
    image::imageops::resize(img, tw, th, image::imageops::FilterType::Triangle)
}

fn hstack(tiles: &[RgbImage]) -> RgbImage {
    let width: u32 = tiles.iter().map(|t| t.width()).sum();
    let height = tiles.iter().map(|t| t.height()).max().unwrap_or(1);
    let mut strip = RgbImage::new(width.max(1), height);
    let mut x = 0i64;
    for t in tiles {
        image::imageops::replace(&mut strip, t, x, 0);
        x += t.width() as i64;
    }
    strip
}

/// Plots mean PSNR per round against time; returns the PSNR range drawn.
fn plot_series(series: &Series, path: &Path) -> Result<(f64, f64)> {
    let (w, h) = (720u32, 260u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let t0 =
        series.rounds.first().map_or(0, |r| r.stamp_ns).min(series.loop_closures.first().copied().unwrap_or(u64::MAX));
    let t1 = series.rounds.last().map_or(1, |r| r.stamp_ns).max(series.loop_closures.last().copied().unwrap_or(0));
    let psnr: Vec<f64> = series.rounds.iter().map(|r| r.psnr).filter(|p| p.is_finite()).collect();
    let lo = psnr.iter().copied().fold(f64::INFINITY, f64::min).floor() - 1.0;
    let hi = psnr.iter().copied().fold(f64::NEG_INFINITY, f64::max).ceil() + 1.0;
    let x = |t: u64| 20.0 + (t.saturating_sub(t0)) as f64 / (t1.saturating_sub(t0)).max(1) as f64 * (w as f64 - 40.0);
    let y = |p: f64| h as f64 - 20.0 - (p - lo) / (hi - lo).max(1e-9) * (h as f64 - 40.0);
    // A grey line every dB.
    let mut db = lo;
    while db <= hi {
        draw_line(&mut img, (20.0, y(db)), (w as f64 - 20.0, y(db)), Rgb([235, 235, 235]));
        db += 1.0;
    }
    for &t in &series.loop_closures {
        draw_line(&mut img, (x(t), 10.0), (x(t), h as f64 - 10.0), Rgb([210, 30, 30]));
    }
    let pts: Vec<(f64, f64)> =
        series.rounds.iter().filter(|r| r.psnr.is_finite()).map(|r| (x(r.stamp_ns), y(r.psnr))).collect();
    for pair in pts.windows(2) {
        draw_line(&mut img, pair[0], pair[1], Rgb([120, 150, 220]));
    }
    for p in &pts {
        draw_dot(&mut img, *p, 3, Rgb([30, 90, 220]));
    }
    img.save(path).with_context(|| format!("writing {}", path.display()))?;
    Ok((lo, hi))
}

/// The views of the renderer's last round: those of its highest round
/// number, or, in a recording made before rounds were numbered, of the
/// last views' stamp.
fn last_round(views: &[Envelope]) -> Vec<&Envelope> {
    let round_of = |m: &Envelope| {
        let round = topics::RENDERER_VIEW.decode(m.topic, &m.payload).map_or(0, |v| v.round);
        if round > 0 {
            (round, 0)
        } else {
            (0, m.stamp_ns)
        }
    };
    let Some(last) = views.last().map(round_of) else { return Vec::new() };
    views.iter().filter(|m| round_of(m) == last).collect()
}

/// Ground truth over render over rendered depth for the last round's
/// views; returns how many (None when nothing was rendered).
fn render_strip(rec: &LoadedRecording, path: &Path) -> Result<Option<usize>> {
    let views = rec.topics.get(&topics::RENDERER_VIEW).map(Vec::as_slice).unwrap_or(&[]);
    let last = last_round(views);
    if last.is_empty() {
        return Ok(None);
    }
    let mut frames = std::collections::BTreeMap::new();
    for m in rec.topics.get(&topics::INGEST_FRAMES).map(Vec::as_slice).unwrap_or(&[]) {
        // A keyframe's frame kept for its pose only has no pixels to show.
        if frame_of(m).is_some_and(|f| !f.rgb.is_empty()) {
            let f: pb::RgbdFrame = topics::INGEST_FRAMES.decode(m.topic, &m.payload)?;
            frames.insert(f.frame_index, f.rgb);
        }
    }
    let mut columns = Vec::new();
    for m in last.into_iter().take(8) {
        let v: pb::RenderedView = topics::RENDERER_VIEW.decode(m.topic, &m.payload)?;
        let c = v.camera.unwrap_or_default();
        let depth = newton_msgs::codec::depth_from_bytes(&v.depth);
        let depth_rgb: Vec<u8> = depth.iter().flat_map(|&d| [((d / 6.0).clamp(0.0, 1.0) * 255.0) as u8; 3]).collect();
        let gt = frames.get(&v.frame_index).cloned().unwrap_or_else(|| vec![0; v.rgb.len()]);
        let tiles: Vec<RgbImage> = [gt, v.rgb, depth_rgb]
            .into_iter()
            .filter_map(|b| RgbImage::from_raw(c.width, c.height, b))
            .map(|i| thumbnail(&i))
            .collect();
        if tiles.len() != 3 {
            continue;
        }
        let mut col = RgbImage::new(tiles[0].width(), 3 * tiles[0].height());
        for (k, t) in tiles.iter().enumerate() {
            image::imageops::replace(&mut col, t, 0, (k as u32 * t.height()) as i64);
        }
        columns.push(col);
    }
    if columns.is_empty() {
        return Ok(None);
    }
    hstack(&columns).save(path).with_context(|| format!("writing {}", path.display()))?;
    Ok(Some(columns.len()))
}

#[cfg(test)]
mod tests {
    use super::strip_picks;

    #[test]
    fn the_strip_picks_the_same_frames_from_all_of_them_or_from_those_kept() {
        let all: Vec<u64> = (0..=200).collect();
        assert_eq!(strip_picks(&all), [0, 40, 80, 120, 160, 200]);
        // Only the picks and some others kept: the same picks.
        assert_eq!(strip_picks(&[0, 7, 40, 80, 99, 120, 160, 200]), [0, 40, 80, 120, 160, 200]);
        // A hole where a pick would be: the nearest, the lower on a tie.
        assert_eq!(strip_picks(&[0, 1, 2, 3, 6, 7, 8, 10]), [0, 2, 3, 6, 8, 10]);
        assert_eq!(strip_picks(&[5]), [5; 6]);
        // Seqs that start late (earlier chunks lost): spread from the first.
        assert_eq!(strip_picks(&[100, 101, 120, 140, 160, 180, 200]), [100, 120, 140, 160, 180, 200]);
        assert!(strip_picks(&[]).is_empty());
    }
}
