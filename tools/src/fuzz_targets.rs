//! The decoders NEWTON runs on outside input, as fuzz [`Target`]s with
//! corpora of real inputs from the repository and `../shared/data`.

use crate::fuzz::Target;
use newton_dataflow::mcap_read;
use newton_dataflow::{McapWriter, WriterOptions};
use newton_ingest::{IngestConfig, IngestKind, Reader};
use newton_msgs::{encode, foxglove, pb};
use std::path::{Path, PathBuf};

#[path = "../../src/pipeline.rs"]
#[allow(dead_code)]
mod pipeline;

fn read(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path)
        .map_err(|e| format!("{}: {e} (the fuzz corpus reads the repository and ../shared/data)", path.display()))
}

/// Scratch files made so far by this process.
static SCRATCH: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// A new scratch file for a decoder that reads paths (one per target made,
/// so targets made twice in one process never share one).
fn scratch(name: &str) -> PathBuf {
    let mut made = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
    let path = std::env::temp_dir().join(format!("newton-fuzz-{}-{}-{name}", std::process::id(), made.len()));
    made.push(path.clone());
    path
}

/// Removes this process's scratch files and folders.
pub fn remove_scratch_files() {
    for path in SCRATCH.lock().unwrap_or_else(|e| e.into_inner()).drain(..) {
        let _ = if path.is_dir() { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) };
    }
}

/// The first messages of the embedded recording: every topic it has, a few
/// frames.
fn recording_messages(repo: &Path) -> Result<Vec<mcap_read::Message>, String> {
    let path = repo.join("recordings/room.mcap");
    let mut frames = 0;
    let mut out = Vec::new();
    let contents = mcap_read::read(&path, |c, m| {
        let is_frame = c.topic_of(m.channel_id).is_some_and(|t| t.ends_with("ingest/frames"));
        if out.len() < 40 && (!is_frame || frames < 3) {
            frames += usize::from(is_frame);
            out.push(m);
        }
    })
    .map_err(|e| format!("{}: {e}", path.display()))?;
    if out.is_empty() || !contents.damage.is_empty() {
        return Err(format!("{}: no intact messages to start from", path.display()));
    }
    Ok(out)
}

/// A NEWTON recording of `messages` in chunks of `chunk_size` bytes.
/// `descriptors`: the schema's data (the real FileDescriptorSet, or a
/// stand-in that keeps the file small).
fn small_recording(messages: &[mcap_read::Message], chunk_size: u64, descriptors: &[u8]) -> Result<Vec<u8>, String> {
    let options = WriterOptions { chunk_size, zstd_level: 3, threads: 1, library: "fuzz".into() };
    let mut w = McapWriter::new(Vec::new(), options).map_err(|e| e.to_string())?;
    let schema = w.add_schema("newton.RgbdFrame", "protobuf", descriptors);
    let mut channels = std::collections::BTreeMap::new();
    for m in messages {
        let id = *channels
            .entry(m.channel_id)
            .or_insert_with(|| w.add_channel(schema, &format!("t{}", m.channel_id), "protobuf"));
        w.write_message(id, m.sequence, m.log_time, m.publish_time, &m.data).map_err(|e| e.to_string())?;
    }
    w.write_metadata("newton.status", &Default::default()).map_err(|e| e.to_string())?;
    w.finish().map_err(|e| e.to_string())
}

/// Calls `$m!` with every NEWTON message type (one list for the decoder
/// and the corpus).
macro_rules! with_newton_types {
    ($m:ident) => {
        $m!(
            RgbdFrame,
            IngestStatus,
            Watermark,
            Keyframe,
            PoseSnapshot,
            TrackerStatus,
            ModelCreated,
            Assignment,
            TrainerSnapshot,
            TrainerProgress,
            RenderedView,
            ViewMetrics,
            MetricsSummary
        )
    };
}

/// Strict decoding as every message type NEWTON reads.
fn decode_every_type(b: &[u8]) {
    use prost::Message as _;
    macro_rules! decode { ($($t:ident),*) => { $( let _ = newton_msgs::decode::<pb::$t>("fuzz", b); )* } }
    with_newton_types!(decode);
    let _ = newton_msgs::codec::decode_header("fuzz", b);
    let _ = foxglove::RawImage::decode(b);
    let _ = foxglove::CameraCalibration::decode(b);
    let _ = foxglove::FrameTransform::decode(b);
    let _ = foxglove::PoseInFrame::decode(b);
}

/// The recording's messages, and each type with only a header.
fn protobuf_corpus(messages: &[mcap_read::Message]) -> Vec<Vec<u8>> {
    let h = Some(pb::Header {
        seq: 3,
        stamp_ns: 1_000_000,
        schema_version: newton_msgs::SCHEMA_VERSION,
        ..Default::default()
    });
    let mut corpus: Vec<Vec<u8>> = messages.iter().map(|m| m.data.clone()).collect();
    macro_rules! header_only { ($($t:ident),*) => { $( corpus.push(encode(&pb::$t { header: h.clone(), ..Default::default() })); )* } }
    with_newton_types!(header_only);
    corpus
}

/// A little-endian CDR message being written (encapsulation header first).
struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Cdr {
        Cdr(vec![0, 1, 0, 0])
    }
    fn align(&mut self, n: usize) -> &mut Cdr {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
        self
    }
    fn u32(&mut self, v: u32) -> &mut Cdr {
        self.align(4).0.extend(v.to_le_bytes());
        self
    }
    fn f64(&mut self, v: f64) -> &mut Cdr {
        self.align(8).0.extend(v.to_le_bytes());
        self
    }
    fn string(&mut self, s: &str) -> &mut Cdr {
        self.u32(s.len() as u32 + 1).0.extend(s.as_bytes());
        self.0.push(0);
        self
    }
    fn bytes(&mut self, b: &[u8]) -> &mut Cdr {
        self.u32(b.len() as u32).0.extend(b);
        self
    }
    fn header(&mut self) -> &mut Cdr {
        self.u32(12).u32(5).string("camera")
    }
}

fn png(img: image::DynamicImage) -> Result<Vec<u8>, String> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| e.to_string())?;
    Ok(out.into_inner())
}

/// ROS 2 messages as ingest reads them: raw colour and 16-bit depth
/// images, a PNG CompressedImage, a compressedDepth image, a CameraInfo
/// and a /tf message.
fn ros2_corpus() -> Result<Vec<Vec<u8>>, String> {
    let (w, h) = (4u32, 3u32);
    let raw = |encoding: &str, step: u32, data: &[u8]| {
        let mut m = Cdr::new();
        m.header().u32(h).u32(w).string(encoding);
        m.0.push(0); // is_bigendian
        m.u32(step).bytes(data);
        m.0
    };
    let compressed = |format: &str, data: &[u8]| {
        let mut m = Cdr::new();
        m.header().string(format).bytes(data);
        m.0
    };
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7) as u8).collect();
    let units: Vec<u16> = (0..w * h).map(|i| 1000 + 10 * i as u16).collect();
    let depth: Vec<u8> = units.iter().flat_map(|u| u.to_le_bytes()).collect();
    let color_png = png(image::RgbImage::from_raw(w, h, rgb.clone()).ok_or("rgb size")?.into())?;
    let depth_png = png(image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, units).ok_or("depth size")?.into())?;
    let mut info = Cdr::new();
    info.header().u32(480).u32(640).string("plumb_bob").u32(5);
    for v in [0.0; 5].into_iter().chain([525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]) {
        info.f64(v);
    }
    let mut tf = Cdr::new();
    tf.u32(1).header().string("base_link");
    for v in [1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 1.0] {
        tf.f64(v);
    }
    Ok(vec![
        raw("rgb8", w * 3, &rgb),
        raw("16UC1", w * 2, &depth),
        compressed("png", &color_png),
        compressed("16UC1; compressedDepth png", &[[0u8; 12].as_slice(), &depth_png].concat()),
        info.0,
        tf.0,
    ])
}

/// A data set folder whose text files are mutated, one per case, and read
/// as ingest reads it (its first `frames` frames): `files` are the text
/// files of `template`, which is copied once into a scratch folder. An
/// input is one byte naming the file, then its new contents.
fn folder_target(
    name: &'static str,
    kind: IngestKind,
    template: &Path,
    files: &'static [&'static str],
    frames: usize,
) -> Result<Target, String> {
    let dir = scratch(name);
    copy_dir(template, &dir).map_err(|e| format!("copying {} to {}: {e}", template.display(), dir.display()))?;
    let originals: Vec<Vec<u8>> = files.iter().map(|f| read(&template.join(f))).collect::<Result<_, _>>()?;
    let corpus = originals.iter().enumerate().map(|(i, b)| [&[i as u8][..], b].concat()).collect();
    let mut cfg = IngestConfig::new(kind, &dir);
    cfg.max_frames = frames;
    Ok(Target {
        name,
        corpus,
        decode: Box::new(move |b| {
            let Some((&which, contents)) = b.split_first() else { return };
            let which = usize::from(which) % files.len();
            for (i, f) in files.iter().enumerate() {
                let bytes = if i == which { contents } else { &originals[i][..] };
                if std::fs::write(dir.join(f), bytes).is_err() {
                    return;
                }
            }
            if let Ok(reader) = Reader::open(&cfg) {
                for frame in reader.take(frames) {
                    let _ = frame;
                }
            }
        }),
    })
}

fn copy_dir(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let target = to.join(entry.file_name());
        if entry.file_type()?.is_dir() {
            copy_dir(&entry.path(), &target)?;
        } else {
            std::fs::copy(entry.path(), &target)?;
            // Shared data is read-only; the copy must be writable.
            let mut perms = std::fs::metadata(&target)?.permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perms.set_readonly(false);
            std::fs::set_permissions(&target, perms)?;
        }
    }
    Ok(())
}

/// Every target, with its corpus read from `repo` (the repository root,
/// beside `../shared/data`).
pub fn targets(repo: &Path) -> Result<Vec<Target>, String> {
    let data = repo.join("../shared/data");
    let messages = recording_messages(repo)?;
    // One with frames, and a tiny one (small messages, 300-byte chunks)
    // whose headers, lengths and indexes most mutations hit.
    let recording = small_recording(&messages, 16 << 10, newton_msgs::file_descriptor_set())?;
    let small: Vec<_> = messages.iter().filter(|m| m.data.len() < 400).take(8).cloned().collect();
    let tiny = small_recording(&small, 300, b"descriptors")?;
    let mut out = vec![
        Target {
            name: "mcap-reader",
            corpus: vec![tiny, recording, read(&data.join("foreign-mcap/nav2_turtlebot.mcap"))?],
            decode: Box::new(|b| {
                let _ = mcap_read::read_bytes(b, |_, _| {});
            }),
        },
        Target { name: "protobuf", corpus: protobuf_corpus(&messages), decode: Box::new(decode_every_type) },
        Target {
            name: "attachment",
            corpus: vec![[7u64.to_le_bytes(), 9u64.to_le_bytes()].concat()],
            decode: Box::new(|b| {
                let _ = newton_dataflow::Envelope::parse_attachment(b);
            }),
        },
        Target {
            name: "pipeline-toml",
            corpus: vec![read(&repo.join("pipeline.toml"))?],
            decode: Box::new(|b| {
                let _ = pipeline::Pipeline::from_text(&String::from_utf8_lossy(b), "fuzz.toml", &[]);
            }),
        },
    ];
    // TUM trajectories: the first 300 lines of real files (one with a repeated stamp).
    let tum = |name: &str| -> Result<Vec<u8>, String> {
        let text = String::from_utf8_lossy(&read(&data.join("tum-trajectories").join(name))?).into_owned();
        Ok(text.lines().take(300).collect::<Vec<_>>().join("\n").into_bytes())
    };
    let tum_file = scratch("trajectory.txt");
    out.push(Target {
        name: "tum-trajectory",
        corpus: vec![tum("freiburg1_xyz-groundtruth.txt")?, tum("fr2_desk_ORB.txt")?],
        decode: Box::new(move |b| {
            if std::fs::write(&tum_file, b).is_ok() {
                let _ = newton_geom::trajectory::read_tum_with_repeats(&tum_file);
            }
        }),
    });
    // Depth images (16-bit PNG, binary PGM) and colour images (PNG, JPEG, PPM), as ingest reads them.
    let frames = data.join("rgbd-frames/single-frames");
    let small_pgm = [b"P5\n# a comment\n4 3\n65535\n".as_slice(), &[0x12u8; 24]].concat();
    let depth_file = scratch("depth");
    out.push(Target {
        name: "depth-image",
        corpus: vec![small_pgm, read(&frames.join("TUM_depth.png"))?, read(&frames.join("SUN_depth.png"))?],
        decode: Box::new(move |b| {
            if std::fs::write(&depth_file, b).is_ok() {
                let _ = newton_ingest::fuzzed::load_depth(&depth_file, 0.001);
            }
        }),
    });
    let color_file = scratch("color");
    out.push(Target {
        name: "color-image",
        corpus: vec![read(&frames.join("SUN_color.jpg"))?, read(&frames.join("TUM_color.png"))?],
        decode: Box::new(move |b| {
            if std::fs::write(&color_file, b).is_ok() {
                let _ = newton_ingest::fuzzed::load_color(&color_file);
            }
        }),
    });
    out.push(folder_target(
        "icl-nuim-folder",
        IngestKind::IclNuim,
        &data.join("rgbd-frames/icl-nuim-5"),
        &["rgbd.match", "trajectory.log", "camera_primesense.json"],
        1,
    )?);
    out.push(folder_target("slambook-folder", IngestKind::Folder, &data.join("slambook-joinmap"), &["pose.txt"], 1)?);
    out.push(Target {
        name: "ros2-cdr",
        corpus: ros2_corpus()?,
        decode: Box::new(|b| {
            newton_ingest::fuzzed::decode_every_way(b);
        }),
    });
    Ok(out)
}
