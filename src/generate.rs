//! `newton generate`: renders a procedural RGB-D sequence (crates/scene)
//! into a NEWTON recording of `ingest/frames` with ground-truth poses, and
//! optionally into a TUM RGB-D folder. Deterministic from the seed: the same
//! command writes the same bytes.

use crate::launch::{ports_of, recorder_setup, run_embedded_with_progress, Outputs};
use anyhow::{Context, Result};
use newton_dataflow::runtime::{RunContext, RECORDER};
use newton_dataflow::RunInfo;
use newton_dataflow::{
    BusConfig, DataflowError, Outbox, Produced, RecordConfig, RunConfig, RunMode, Source, Stage, StageRole,
};
use newton_msgs::{pb, topics, Topic};
use newton_scene::{Generator, NoiseConfig, SceneConfig, SceneKind};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

#[derive(clap::Args)]
pub struct GenerateArgs {
    /// Scene: `room` (a room-scale loop, the default recording) or
    /// `building` (a corridor loop around a block, about 70 m).
    #[arg(long, default_value = "room")]
    scene: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output recording (MCAP).
    #[arg(long)]
    out: PathBuf,
    /// Also write the sequence as a TUM RGB-D folder here.
    #[arg(long)]
    tum: Option<PathBuf>,
    #[arg(long, default_value_t = 160)]
    width: u32,
    #[arg(long, default_value_t = 120)]
    height: u32,
    /// Number of frames (default: one full loop).
    #[arg(long)]
    frames: Option<usize>,
    /// Frame rate along the trajectory (Hz).
    #[arg(long, default_value_t = 20.0)]
    rate: f64,
    /// Colour noise standard deviation in 8-bit units (default: the sensor model's).
    #[arg(long)]
    color_noise: Option<f64>,
    /// Exact depth and colour: no sensor noise, dropouts or exposure changes.
    #[arg(long)]
    no_noise: bool,
    /// Also write a contact sheet (8 frames over their depth) to this PNG.
    #[arg(long)]
    contact_sheet: Option<PathBuf>,
    /// Also write the true surface the frames observed (the scene's faces
    /// in cells of at most 2 cm that some frame saw) as a PLY mesh, for
    /// `newton eval-mesh`.
    #[arg(long)]
    mesh: Option<PathBuf>,
}

/// Eight evenly spaced frames above their depth maps (near = bright).
struct ContactSheet {
    path: PathBuf,
    every: usize,
    tiles: Vec<(image::RgbImage, image::RgbImage)>,
}

impl ContactSheet {
    const TILES: usize = 8;

    fn add(&mut self, index: usize, w: u32, h: u32, rgb: &[u8], depth: &[f32]) {
        if !index.is_multiple_of(self.every) || self.tiles.len() >= Self::TILES {
            return;
        }
        let Some(color) = image::RgbImage::from_raw(w, h, rgb.to_vec()) else { return };
        let grey: Vec<u8> = depth
            .iter()
            .flat_map(|&z| {
                let v = if z > 0.0 { (255.0 * (1.0 - (z / 8.0).min(1.0))) as u8 } else { 0 };
                [v, v, v]
            })
            .collect();
        let Some(depth) = image::RgbImage::from_raw(w, h, grey) else { return };
        self.tiles.push((color, depth));
    }

    fn save(&self) -> Result<(), String> {
        let Some((first, _)) = self.tiles.first() else { return Ok(()) };
        let (w, h) = first.dimensions();
        let mut sheet = image::RgbImage::new(w * self.tiles.len() as u32, h * 2);
        for (i, (c, d)) in self.tiles.iter().enumerate() {
            image::imageops::replace(&mut sheet, c, (i as u32 * w) as i64, 0);
            image::imageops::replace(&mut sheet, d, (i as u32 * w) as i64, h as i64);
        }
        sheet.save(&self.path).map_err(|e| format!("{}: {e}", self.path.display()))
    }
}

/// Depth is stored quantised to millimetres, as a 16-bit depth sensor
/// delivers it (and so the recording compresses).
fn quantise_mm(z: f32) -> f32 {
    (z * 1000.0).round() / 1000.0
}

/// The generator as the pipeline's ingest source.
struct GeneratedSource {
    generator: Generator,
    camera: pb::Camera,
    next: usize,
    tum: Option<TumWriter>,
    sheet: Option<ContactSheet>,
    source: String,
}

impl Stage for GeneratedSource {
    fn name(&self) -> &str {
        "ingest"
    }

    fn inputs(&self) -> Vec<Topic> {
        vec![]
    }

    fn outputs(&self) -> Vec<Topic> {
        vec![topics::INGEST_FRAMES.topic(), topics::INGEST_STATUS.topic()]
    }

    fn role(&mut self) -> StageRole<'_> {
        StageRole::Source(self)
    }
}

impl Source for GeneratedSource {
    fn produce(&mut self, out: &mut Outbox) -> newton_dataflow::Result<Produced> {
        if self.next >= self.generator.frame_count() {
            return Ok(Produced::Exhausted);
        }
        let f = self.generator.render(self.next).map_err(|e| DataflowError::stage("ingest", e))?;
        self.next += 1;
        let depth: Vec<f32> = f.depth.iter().map(|&z| quantise_mm(z)).collect();
        if let Some(sheet) = &mut self.sheet {
            sheet.add(f.index, f.width, f.height, &f.rgb, &depth);
        }
        if let Some(t) = &mut self.tum {
            t.write(f.stamp_ns, f.width, f.height, &f.rgb, &depth, &f.pose.to_tum())
                .map_err(|e| DataflowError::stage("ingest", e))?;
        }
        out.set_clock(f.stamp_ns);
        let camera = self.camera;
        let source = format!("{} frame {}", self.source, f.index);
        // Millimetres as 16 bits, as a depth sensor gives them (f32 metres
        // only where a value does not read back exactly).
        let (depth_f32, depth_u16, depth_scale) = match newton_msgs::codec::pack_depth(&depth, 0.001) {
            Some(units) => (Vec::new(), units, 0.001),
            None => (newton_msgs::codec::depth_to_bytes(&depth), Vec::new(), 0.0),
        };
        out.emit(topics::INGEST_FRAMES, |header| pb::RgbdFrame {
            header: Some(header),
            frame_index: f.index as u64,
            camera: Some(camera),
            rgb: f.rgb,
            depth: depth_f32,
            gt_pose: Some(pb::Pose::from_array(f.pose.to_tum())),
            source,
            depth_u16,
            depth_scale,
            // Plain pixels: a generated recording is a source other tools
            // may read (ingest filters them when it sends them on).
            pixel_filter: pb::PixelFilter::None as i32,
        })?;
        let emitted = self.next as u64;
        out.emit(topics::INGEST_STATUS, |header| pb::IngestStatus {
            header: Some(header),
            frames_emitted: emitted,
            frames_skipped: 0,
            source: self.source.clone(),
            warnings: vec![],
        })?;
        Ok(Produced::Step)
    }

    fn finish(&mut self, _out: &mut Outbox) -> newton_dataflow::Result<()> {
        if let Some(t) = self.tum.take() {
            t.close().map_err(|e| DataflowError::stage("ingest", e))?;
        }
        if let Some(sheet) = self.sheet.take() {
            sheet.save().map_err(|e| DataflowError::stage("ingest", e))?;
        }
        Ok(())
    }

    fn expected_steps(&self) -> Option<u64> {
        Some(self.generator.frame_count() as u64)
    }
}

/// A TUM RGB-D folder: rgb/ and depth/ PNGs (depth 16-bit, metres x 5000),
/// rgb.txt, depth.txt and groundtruth.txt.
struct TumWriter {
    dir: PathBuf,
    rgb: std::fs::File,
    depth: std::fs::File,
    gt: std::fs::File,
}

impl TumWriter {
    fn create(dir: &Path) -> Result<TumWriter> {
        std::fs::create_dir_all(dir.join("rgb")).with_context(|| format!("cannot create {}", dir.display()))?;
        std::fs::create_dir_all(dir.join("depth"))?;
        let open = |name: &str, header: &str| -> Result<std::fs::File> {
            let mut f = std::fs::File::create(dir.join(name))
                .with_context(|| format!("cannot create {}", dir.join(name).display()))?;
            writeln!(f, "# {header}\n# generated by newton generate")?;
            Ok(f)
        };
        Ok(TumWriter {
            rgb: open("rgb.txt", "color images\n# timestamp filename")?,
            depth: open("depth.txt", "depth maps\n# timestamp filename")?,
            gt: open("groundtruth.txt", "ground truth trajectory\n# timestamp tx ty tz qx qy qz qw")?,
            dir: dir.to_path_buf(),
        })
    }

    fn write(
        &mut self,
        stamp_ns: u64,
        w: u32,
        h: u32,
        rgb: &[u8],
        depth: &[f32],
        pose: &[f64; 7],
    ) -> Result<(), String> {
        let t = format!("{}.{:06}", stamp_ns / 1_000_000_000, (stamp_ns % 1_000_000_000) / 1000);
        let rgb_name = format!("rgb/{t}.png");
        let depth_name = format!("depth/{t}.png");
        let img = image::RgbImage::from_raw(w, h, rgb.to_vec()).ok_or("colour buffer size")?;
        img.save(self.dir.join(&rgb_name)).map_err(|e| format!("{rgb_name}: {e}"))?;
        let d: Vec<u16> = depth.iter().map(|&z| (z as f64 * 5000.0).round().clamp(0.0, 65535.0) as u16).collect();
        let dimg = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, d).ok_or("depth buffer size")?;
        dimg.save(self.dir.join(&depth_name)).map_err(|e| format!("{depth_name}: {e}"))?;
        let io = |e: std::io::Error| e.to_string();
        writeln!(self.rgb, "{t} {rgb_name}").map_err(io)?;
        writeln!(self.depth, "{t} {depth_name}").map_err(io)?;
        let p = pose;
        writeln!(self.gt, "{t} {} {} {} {} {} {} {}", p[0], p[1], p[2], p[3], p[4], p[5], p[6]).map_err(io)?;
        Ok(())
    }

    fn close(mut self) -> std::io::Result<()> {
        self.rgb.flush()?;
        self.depth.flush()?;
        self.gt.flush()
    }
}

pub fn generate(a: GenerateArgs) -> Result<i32> {
    let scene = match a.scene.as_str() {
        "room" => SceneKind::Room,
        "building" => SceneKind::Building,
        other => anyhow::bail!("--scene {other}: choose `room` or `building`"),
    };
    let cfg = SceneConfig {
        scene,
        seed: a.seed,
        width: a.width,
        height: a.height,
        frames: a.frames,
        rate_hz: a.rate,
        noise: match (a.no_noise, a.color_noise) {
            (true, _) => NoiseConfig::off(),
            (false, Some(color_std)) => NoiseConfig { color_std, ..NoiseConfig::default() },
            (false, None) => NoiseConfig::default(),
        },
        ..SceneConfig::default()
    };
    let generator = Generator::new(cfg.clone())?;
    if let Some(path) = &a.mesh {
        let mesh = newton_scene::observed_surface(&generator, 0.02)?;
        mesh.write_ply(path)?;
        eprintln!("true observed surface: {} ({} triangles, {:.1} m2)", path.display(), mesh.faces.len(), mesh.area());
    }
    let c = generator.camera();
    let camera = pb::Camera::from_camera(&c);
    let tum = a.tum.as_deref().map(TumWriter::create).transpose()?;
    // The recording's metadata holds the command that made it.
    let mut command =
        format!("newton generate --scene {} --seed {} --width {} --height {}", a.scene, a.seed, a.width, a.height);
    if let Some(n) = a.frames {
        command += &format!(" --frames {n}");
    }
    if a.rate != 20.0 {
        command += &format!(" --rate {}", a.rate);
    }
    if let Some(c) = a.color_noise {
        command += &format!(" --color-noise {c}");
    }
    if a.no_noise {
        command += " --no-noise";
    }
    let every = (generator.frame_count() / ContactSheet::TILES).max(1);
    let sheet = a.contact_sheet.map(|path| ContactSheet { path, every, tiles: Vec::new() });
    let source = GeneratedSource { generator, camera, next: 0, tum, sheet, source: command.clone() };
    let info = RunInfo {
        run: "generated".into(),
        mode: RunMode::Lockstep,
        seed: a.seed,
        pipeline_toml: format!("# {command}\n"),
        stages: vec!["ingest".into()],
    };
    let ctx = RunContext::new(
        RunConfig { name: "generated".into(), mode: RunMode::Lockstep, seed: a.seed, window: 8, live_speed: 0.0 },
        BusConfig::default(),
        vec!["ingest".into(), RECORDER.into()],
        Arc::new(AtomicBool::new(false)),
    );
    let summary = a.out.with_extension("summary.json");
    let record = RecordConfig { zstd_level: 9, ..RecordConfig::default() };
    eprintln!(
        "rendering {} frames of the {} scene at {}x{} (seed {})",
        source.generator.frame_count(),
        a.scene,
        a.width,
        a.height,
        a.seed
    );
    let stages: Vec<Box<dyn newton_dataflow::Stage>> = vec![Box::new(source)];
    // A data set, not a mapping run: no report in the data's folder.
    let outputs = Outputs { recording: a.out, summary, report: false };
    let setup = recorder_setup(info.clone(), &record, &ports_of(&stages), &outputs)?;
    run_embedded_with_progress(info, ctx, Some(setup), stages, &outputs, None)
}
