//! `newton export`: the map of a run as a triangle mesh and a coloured
//! point cloud (PLY), in world coordinates after the last loop closure.
//!
//! The run's own renderer (built from the recorded pipeline.toml) is given
//! every message it consumed, so it holds the final snapshots; it then
//! renders every training keyframe at its final pose, blending the models
//! as it does for evaluation, and the rendered depth and colour are fused
//! into a TSDF ([`newton_geom::tsdf`]) whose zero level set is the mesh.
//! The point cloud is the mesh's vertices (one per surface voxel).
//!
//! `--foxglove VIEW.mcap` writes a viewer's copy of the recording instead
//! or as well: every message, plus what [`crate::viewer`] derives for
//! viewers (a run stores each frame once, in `ingest/frames`, unless
//! `stages.ingest.foxglove_images`; the copy adds the images).
//!
//! Why fused rendered depth and not the density field directly: each model
//! is a density in its own anchor frame, and the renderer's blend is
//! defined along rays (weights by distance to the view); fusing its depth
//! extracts exactly the surface the renderer shows, and averages the
//! views' disagreements.

use crate::pipeline::Pipeline;
use anyhow::{bail, Context, Result};
use newton_dataflow::replay::LoadedRecording;
use newton_dataflow::{Ask, Envelope, Outbox};
use newton_geom::tsdf::Tsdf;
use newton_geom::Pose;
use newton_msgs::{pb, topics};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct ExportArgs {
    /// A run's recording (runs/NAME/run.mcap).
    recording: PathBuf,
    /// Write the coloured point cloud here (PLY).
    #[arg(long)]
    points: Option<PathBuf>,
    /// Write the triangle mesh here (PLY, vertex colours).
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Voxel size of the fused surface, in metres.
    #[arg(long, default_value_t = 0.02)]
    resolution: f64,
    /// With --mesh: score the mesh against this true surface (PLY, such as
    /// `newton generate --mesh` writes) as `newton eval-mesh` does, and put
    /// the figures and a plan view into the run's report (map.json, map.png).
    /// The mesh and points are then written in the truth's frame: moved by
    /// the Horn alignment of the keyframes' final poses onto their ground
    /// truth (the tracker's world is its own), as ATE aligns them.
    #[arg(long, requires = "mesh")]
    truth: Option<PathBuf>,
    /// Render every Nth training keyframe (1: all of them).
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// Write a copy of the recording for Foxglove or Rerun here: every
    /// message plus, in Foxglove schemas, the frames (ingest/image, ingest/depth),
    /// the renders beside their held-out frames (renderer/image, renderer/depth,
    /// renderer/truth), the camera and the keyframe poses (tracker/camera_frame,
    /// tracker/keyframes) and the models (allocator/scene).
    #[arg(long)]
    foxglove: Option<PathBuf>,
}

/// The renderer's queries never ask a trainer here (`fresh` is off).
struct NoTrainer;

impl Ask for NoTrainer {
    fn ask(&self, participant: &str, _: &[u8]) -> newton_dataflow::Result<Vec<Vec<u8>>> {
        Err(newton_dataflow::DataflowError::stage("export", format!("{participant} is not running")))
    }
}

/// A training keyframe to render: its final pose and its camera.
struct View {
    keyframe: u64,
    pose: Pose,
    camera: pb::Camera,
}

fn training_views(rec: &LoadedRecording) -> Result<Vec<View>> {
    let decode_all = |t| rec.topics.get(&t).map(Vec::as_slice).unwrap_or_default();
    let mut test = std::collections::BTreeSet::new();
    for m in decode_all(topics::ALLOCATOR_ASSIGNMENT.topic()) {
        let a: pb::Assignment = topics::ALLOCATOR_ASSIGNMENT.decode(m.topic, &m.payload)?;
        if a.role == pb::ViewRole::Test as i32 {
            test.insert(a.keyframe_id);
        }
    }
    let frames: BTreeMap<u64, &Envelope> =
        decode_all(topics::INGEST_FRAMES.topic()).iter().map(|e| (e.seq, e)).collect();
    let mut views: BTreeMap<u64, View> = BTreeMap::new();
    for m in decode_all(topics::TRACKER_KEYFRAME.topic()) {
        let kf: pb::Keyframe = topics::TRACKER_KEYFRAME.decode(m.topic, &m.payload)?;
        if test.contains(&kf.keyframe_id) {
            continue;
        }
        let (Some(pose), Some(frame)) = (kf.pose.as_ref().and_then(pb::Pose::to_pose), frames.get(&kf.frame_seq))
        else {
            continue;
        };
        let f: pb::RgbdFrame = topics::INGEST_FRAMES.decode(frame.topic, &frame.payload)?;
        let Some(camera) = f.camera else { continue };
        views.insert(kf.keyframe_id, View { keyframe: kf.keyframe_id, pose, camera });
    }
    crate::keyframe_trajectory::apply_last_correction(rec, &mut views, |v| &mut v.pose)?;
    Ok(views.into_values().collect())
}

pub fn export(a: ExportArgs) -> Result<i32> {
    if a.points.is_none() && a.mesh.is_none() && a.foxglove.is_none() {
        bail!("nothing to write: give --mesh OUT.ply, --points OUT.ply and/or --foxglove VIEW.mcap");
    }
    if !(a.resolution.is_finite() && a.resolution >= 0.002 && a.resolution <= 1.0) {
        bail!("--resolution {}: give a voxel size between 0.002 and 1 m", a.resolution);
    }
    if a.every == 0 {
        bail!("--every 0: give 1 to render every training keyframe, or N for every Nth");
    }
    let started = Instant::now();
    let rec = LoadedRecording::load(&a.recording).with_context(|| format!("reading {}", a.recording.display()))?;
    let origin = format!("pipeline.toml recorded in {}", a.recording.display());
    let pipeline = Pipeline::from_text(&rec.pipeline_toml, &origin, &[])?;
    if let Some(path) = &a.foxglove {
        let model_radius = crate::launch::view_config(&pipeline).model_radius_m;
        let (messages, images) = write_viewer_copy(&rec, path, model_radius)?;
        eprintln!("export: {} ({messages} messages, {images} frame images added)", path.display());
        if a.points.is_none() && a.mesh.is_none() {
            return Ok(0);
        }
    }
    if !pipeline.has_stage("renderer") {
        bail!("{}: the run had no renderer stage, so nothing here can render its map", a.recording.display());
    }
    let mut renderer = pipeline.build("renderer")?;
    let mut out = Outbox::new(renderer.name(), renderer.outputs());
    let mut inputs: Vec<&Envelope> = renderer.inputs().into_iter().flat_map(|t| rec.messages_of(t)).collect();
    inputs.sort_by_key(|m| m.order_key());
    inputs.dedup_by_key(|m| (m.topic, m.seq));
    let consumer = renderer.consumer()?;
    for m in inputs {
        out.consume(m);
        consumer.on_message(m, &mut out)?;
    }
    let views = training_views(&rec)?;
    if views.is_empty() {
        bail!("{}: no training keyframe with a pose and a frame", a.recording.display());
    }
    let answers = renderer.queries().context("the renderer answers no queries")?;
    let mut tsdf = Tsdf::new(a.resolution, 3.0 * a.resolution);
    let chosen: Vec<&View> = views.iter().step_by(a.every).collect();
    eprintln!("export: rendering {} of {} training keyframes", chosen.len(), views.len());
    for (k, v) in chosen.iter().enumerate() {
        let request = pb::RenderRequest {
            header: Some(pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, ..Default::default() }),
            camera: Some(v.camera),
            pose: Some(pb::Pose::from_pose(&v.pose)),
            fresh: false,
        };
        let replies = answers.answer(&newton_msgs::encode(&request), &NoTrainer)?;
        let reply = replies.first().context("the renderer gave no reply")?;
        let view: pb::RenderedView = newton_msgs::decode("renderer reply", reply)?;
        let depth = newton_msgs::codec::depth_from_bytes(&view.depth);
        tsdf.integrate(&v.camera.to_camera(), &v.pose, &depth, &view.rgb, 1);
        if (k + 1) % 10 == 0 || k + 1 == chosen.len() {
            eprintln!(
                "export: {} / {} views fused (keyframe {}), {} voxels",
                k + 1,
                chosen.len(),
                v.keyframe,
                tsdf.len()
            );
        }
    }
    let mut mesh = tsdf.mesh();
    let mut up = chosen.iter().map(|v| v.pose.rotation * glam::DVec3::NEG_Y).sum::<glam::DVec3>();
    if a.truth.is_some() {
        // The tracker's world is its own (the rgbd tracker starts at the
        // identity): scored against the truth, the map is moved into the
        // truth's frame as trajectory evaluation aligns it.
        match crate::keyframe_trajectory::against_truth(&rec)? {
            Some(fit) => {
                for v in &mut mesh.vertices {
                    let p = fit.alignment.transform_point(glam::DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64));
                    *v = [p.x as f32, p.y as f32, p.z as f32];
                }
                up = fit.alignment.rotation * up;
                eprintln!(
                    "export: the map moved into the ground truth's frame by the Horn alignment of its {} keyframes (ATE {:.1} mm)",
                    fit.pairs,
                    fit.rmse * 1e3
                );
            }
            None => log::warn!("the recording has no ground-truth poses: the map is scored in its own frame"),
        }
    }
    if let Some(path) = &a.mesh {
        mesh.write_ply(path)?;
        eprintln!("export: {} ({} vertices, {} triangles)", path.display(), mesh.vertices.len(), mesh.faces.len());
        if a.truth.is_some() {
            evaluate_into_report(&a, &rec, &mesh, up, chosen.len())?;
        }
    }
    if let Some(path) = &a.points {
        let cloud = newton_geom::mesh::Mesh { faces: Vec::new(), ..mesh };
        cloud.write_ply(path)?;
        eprintln!("export: {} ({} points)", path.display(), cloud.vertices.len());
    }
    eprintln!("export: {:.1} s", started.elapsed().as_secs_f64());
    Ok(0)
}

/// Writes `rec` to `path` with what viewers need added
/// ([`crate::viewer::ViewerMessages`]: frame mirrors when the run recorded
/// none, renders with their held-out frames, camera and keyframe
/// transforms); returns (messages, frame images added).
fn write_viewer_copy(rec: &LoadedRecording, path: &std::path::Path, model_radius: f64) -> Result<(usize, usize)> {
    use newton_dataflow::{McapSink, RunInfo};
    let info = RunInfo {
        run: rec.run.clone(),
        mode: rec.mode,
        seed: rec.seed,
        pipeline_toml: rec.pipeline_toml.clone(),
        stages: rec.stages.clone(),
    };
    let has_mirrors = rec.topics.get(&topics::INGEST_IMAGE).is_some_and(|m| !m.is_empty());
    let mut all: Vec<&Envelope> = rec.topics.values().flatten().collect();
    all.sort_by_key(|m| m.order_key());
    let mut channels: Vec<_> = rec.topics.keys().copied().collect();
    if !has_mirrors {
        channels.extend([topics::INGEST_IMAGE.topic(), topics::INGEST_DEPTH.topic()]);
    }
    channels.extend(topics::VIEW_TOPICS);
    let config = newton_dataflow::RecordConfig::default();
    let mut sink = McapSink::create_with_schemas(path, &config, &info, &channels, crate::viewer::foreign_schemas())?;
    let mut viewer = crate::viewer::ViewerMessages::new(!has_mirrors, model_radius);
    let (mut images, mut added) = (0, 0);
    for m in &all {
        sink.write(m, m.stamp_ns)?;
        for d in viewer.derive(m)? {
            images += usize::from(d.topic == topics::INGEST_IMAGE);
            added += 1;
            let env = Envelope { topic: d.topic, seq: d.seq, stamp_ns: d.stamp_ns, payload: d.payload.into() };
            sink.write(&env, d.stamp_ns)?;
        }
    }
    sink.finish()?;
    Ok((all.len() + added, images))
}

/// Scores `mesh` (written at `--mesh`) against `--truth`, prints the
/// figures, writes map.json and map.png beside the recording and, when the
/// run's summary.json is there, its report again with them. `up` is the
/// views' mean up direction (their image's -y), for the plan view.
fn evaluate_into_report(
    a: &ExportArgs,
    rec: &LoadedRecording,
    mesh: &newton_geom::mesh::Mesh,
    up: glam::DVec3,
    views: usize,
) -> Result<()> {
    use crate::report::{MapEvaluation, MAP_FIGURE, MAP_FILE};
    let (Some(mesh_path), Some(truth)) = (&a.mesh, &a.truth) else { return Ok(()) };
    let recording = &a.recording;
    let true_surface = newton_geom::mesh::Mesh::read_ply(truth)?;
    if true_surface.faces.is_empty() {
        bail!("{}: the true surface must be a mesh (it has no faces)", truth.display());
    }
    let m = newton_geom::mesh::evaluate(&true_surface, mesh, 200_000, 0.05, 1);
    println!(
        "accuracy {:.2} cm, completion {:.2} cm, completion ratio {:.1}% (< {} cm), precision {:.1}%, recall {:.1}%, F-score {:.1}% ({} samples each)",
        m.accuracy_cm, m.completion_cm, m.completion_ratio, m.threshold_cm, m.precision, m.recall, m.fscore, m.samples
    );
    let dir = recording.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let evaluation = MapEvaluation {
        truth: truth.display().to_string(),
        mesh: mesh_path.display().to_string(),
        resolution_m: a.resolution,
        views,
        metrics: m,
    };
    std::fs::write(dir.join(MAP_FILE), serde_json::to_string_pretty(&evaluation)?)
        .with_context(|| format!("writing {}", dir.join(MAP_FILE).display()))?;
    let per_100px = crate::report::map_figure(mesh, &true_surface, up, &dir.join(MAP_FIGURE))?;
    eprintln!(
        "export: {} and {} ({per_100px:.2} m per 100 px)",
        dir.join(MAP_FILE).display(),
        dir.join(MAP_FIGURE).display()
    );
    let summary_path = dir.join(newton_dataflow::SUMMARY_FILE);
    if summary_path.exists() {
        let summary = newton_dataflow::RunSummary::read(&summary_path)?;
        eprintln!("export: report {}", crate::report::write(rec, &summary, dir)?.display());
    }
    Ok(())
}

/// `newton eval-mesh`: prints the figures (and JSON with `json`).
pub fn eval_mesh(
    gt: &std::path::Path,
    est: &std::path::Path,
    json: bool,
    samples: usize,
    threshold: f64,
) -> Result<i32> {
    if samples == 0 || !(threshold.is_finite() && threshold > 0.0) {
        bail!("--samples must be positive and --threshold a positive distance in metres");
    }
    let truth = newton_geom::mesh::Mesh::read_ply(gt)?;
    let estimate = newton_geom::mesh::Mesh::read_ply(est)?;
    if truth.faces.is_empty() {
        bail!("{}: the true surface must be a mesh (it has no faces)", gt.display());
    }
    if estimate.vertices.is_empty() {
        bail!("{}: no vertices", est.display());
    }
    let m = newton_geom::mesh::evaluate(&truth, &estimate, samples, threshold, 1);
    println!(
        "accuracy {:.2} cm, completion {:.2} cm, completion ratio {:.1}% (< {} cm), precision {:.1}%, recall {:.1}%, F-score {:.1}% ({} samples each)",
        m.accuracy_cm, m.completion_cm, m.completion_ratio, m.threshold_cm, m.precision, m.recall, m.fscore, m.samples
    );
    if json {
        println!("{}", serde_json::to_string(&m)?);
    }
    Ok(0)
}
