//! Runtime throughput: 640x480 RGB-D frames through ingest, bus and
//! recorder, beside raw zenoh put/subscribe alone and the raw MCAP writers
//! alone (the `mcap` crate's, and ours with 1 and 2 compression threads),
//! all measured in the same run, in one process and across processes
//! through a zenohd router.
//!
//! `cargo run --release -p newton-tools --bin bench-runtime -- --frames 200`
//!
//! Frames are the 5 real slambook frames (640x480 RGB8 + 16-bit depth, 1.54 MB
//! encoded) cycled; the Foxglove mirrors are off so every configuration
//! moves the same bytes. Each figure is the median of `--repeats` runs.

use anyhow::{bail, Context, Result};
use clap::Parser;
use newton_dataflow::runtime::{self, RecorderSetup, RunContext, RECORDER};
use newton_dataflow::Bus;
use newton_dataflow::{
    BusConfig, BusMode, Outbox, Produced, RecordConfig, RunConfig, RunMode, Source, Stage, StageRole,
};
use newton_dataflow::{McapWriter, WriterOptions};
use newton_dataflow::{Recorder, RunInfo};
use newton_ingest::{IngestConfig, IngestKind, Reader};
use newton_msgs::{pb, topics, Topic};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[derive(Parser)]
#[command(about = "Frames/s of the runtime (ingest, bus, recorder) beside raw zenoh and raw mcap")]
struct Args {
    /// Frames per measurement.
    #[arg(long, default_value_t = 200)]
    frames: u64,
    /// Measurements per configuration (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Folder of real frames (slambook layout).
    #[arg(long, default_value = "../shared/data/slambook-joinmap")]
    data: PathBuf,
    /// zstd level of every writer measured (default: the recorder's).
    #[arg(long, default_value_t = RecordConfig::default().zstd_level)]
    zstd_level: u32,
    /// Send the pixels as they are, without ingest's default Up filter
    /// (`stages.ingest.pixel_filter = "none"`).
    #[arg(long)]
    no_pixel_filter: bool,
    /// Skip the cross-process measurements (they need zenohd on PATH).
    #[arg(long)]
    no_processes: bool,
    /// Internal: run one role of a cross-process measurement.
    #[arg(long, hide = true)]
    role: Option<String>,
    #[arg(long, hide = true)]
    connect: Option<String>,
    #[arg(long, hide = true)]
    out: Option<PathBuf>,
}

/// A frame as (camera, rgb, depth bytes, depth scale): 16-bit units of
/// the scale as ingest sends a 16-bit source, or f32 metres (scale 0).
type RawFrame = (pb::Camera, Vec<u8>, Vec<u8>, f64);

/// The real frames.
fn load_frames(dir: &Path) -> Result<Vec<RawFrame>> {
    let mut cfg = IngestConfig::new(IngestKind::Folder, dir);
    cfg.intrinsics = Some([518.0, 519.0, 325.5, 253.5]);
    let reader = Reader::open(&cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut v = Vec::new();
    let scale = reader.depth_scale();
    for f in reader {
        let f = f.map_err(|e| anyhow::anyhow!("{e}"))?;
        let c = f.camera;
        let cam = pb::Camera { width: c.width, height: c.height, fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy };
        match newton_msgs::codec::pack_depth(&f.depth, scale) {
            Some(units) => v.push((cam, f.rgb, units, scale)),
            None => v.push((cam, f.rgb, newton_msgs::codec::depth_to_bytes(&f.depth), 0.0)),
        }
    }
    if v.is_empty() {
        bail!("no frames in {}", dir.display());
    }
    Ok(v)
}

fn encoded(frames: &[RawFrame], i: u64, filter: bool) -> Vec<u8> {
    newton_msgs::encode(&frame_msg(&frames[(i as usize) % frames.len()], i, pb::Header::default(), filter))
}

/// The message ingest sends for a frame, filtered as ingest does by default.
fn frame_msg((cam, rgb, depth, scale): &RawFrame, i: u64, header: pb::Header, filter: bool) -> pb::RgbdFrame {
    let (depth, depth_u16) = if *scale > 0.0 { (Vec::new(), depth.to_vec()) } else { (depth.to_vec(), Vec::new()) };
    let mut frame = pb::RgbdFrame {
        header: Some(header),
        frame_index: i,
        camera: Some(*cam),
        rgb: rgb.to_vec(),
        depth,
        gt_pose: None,
        source: String::new(),
        depth_u16,
        depth_scale: *scale,
        pixel_filter: pb::PixelFilter::None as i32,
    };
    if filter {
        newton_msgs::codec::filter_frame_up(&mut frame);
    }
    frame
}

/// An in-memory ingest source: what the runtime adds on top of reading data.
struct MemorySource {
    filter: bool,
    frames: Arc<Vec<RawFrame>>,
    n: u64,
    i: u64,
    started: Arc<Mutex<Option<Instant>>>,
}

impl Stage for MemorySource {
    fn name(&self) -> &str {
        "ingest"
    }

    fn inputs(&self) -> Vec<Topic> {
        vec![]
    }

    fn outputs(&self) -> Vec<Topic> {
        vec![topics::INGEST_FRAMES.topic()]
    }

    fn role(&mut self) -> StageRole<'_> {
        StageRole::Source(self)
    }
}

impl Source for MemorySource {
    fn produce(&mut self, out: &mut Outbox) -> newton_dataflow::Result<Produced> {
        if self.i == 0 {
            if let Ok(mut s) = self.started.lock() {
                *s = Some(Instant::now());
            }
        }
        if self.i >= self.n {
            return Ok(Produced::Exhausted);
        }
        out.set_clock(self.i * 50_000_000);
        let frame = &self.frames[(self.i as usize) % self.frames.len()];
        let i = self.i;
        out.emit(topics::INGEST_FRAMES, |h| frame_msg(frame, i, h, self.filter))?;
        self.i += 1;
        Ok(Produced::Step)
    }
}

fn context(bus: BusConfig) -> RunContext {
    RunContext::new(
        RunConfig { name: "bench".into(), mode: RunMode::Lockstep, seed: 0, window: 8, live_speed: 0.0 },
        bus,
        vec!["ingest".into(), RECORDER.into()],
        Arc::new(AtomicBool::new(false)),
    )
}

fn recorder(path: &Path, cfg: &RecordConfig) -> Result<RecorderSetup> {
    let info = RunInfo {
        run: "bench".into(),
        mode: RunMode::Lockstep,
        seed: 0,
        pipeline_toml: String::new(),
        stages: vec!["ingest".into()],
    };
    let rec = Recorder::new(path, cfg, info, &[topics::INGEST_FRAMES.topic(), topics::INGEST_WATERMARK.topic()])?;
    Ok(RecorderSetup { recorder: rec, summary_path: path.with_extension("json") })
}

fn client(endpoint: &str) -> BusConfig {
    BusConfig { mode: BusMode::Client, connect: vec![endpoint.to_string()], ..Default::default() }
}

/// Runtime, one process: source -> zenoh -> recorder -> MCAP.
fn runtime_embedded(frames: &Arc<Vec<RawFrame>>, n: u64, path: &Path, cfg: &RecordConfig, filter: bool) -> Result<f64> {
    let started = Arc::new(Mutex::new(None));
    let src = MemorySource { frames: frames.clone(), n, i: 0, started: started.clone(), filter };
    runtime::run_embedded(vec![Box::new(src)], Some(recorder(path, cfg)?), &context(BusConfig::default()))?;
    let t0 = started.lock().ok().and_then(|s| *s).context("source never started")?;
    Ok(t0.elapsed().as_secs_f64())
}

/// Raw zenoh: put pre-encoded frames to a subscriber in the same session.
fn raw_zenoh(payloads: &[Vec<u8>], n: u64, endpoint: Option<&str>) -> Result<f64> {
    let mut cfg = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| c.insert_json5(k, v).map_err(|e| anyhow::anyhow!("{e}"));
    set(&mut cfg, "scouting/multicast/enabled", "false")?;
    set(&mut cfg, "listen/endpoints", "[]")?;
    if let Some(ep) = endpoint {
        set(&mut cfg, "mode", "\"client\"")?;
        set(&mut cfg, "connect/endpoints", &format!("[\"{ep}\"]"))?;
    }
    let s = zenoh::open(cfg).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let key = "bench/raw";
    if endpoint.is_some() {
        // The subscriber lives in another process; wait for its token.
        wait_token(&s, "bench/ready")?;
    }
    let (tx, rx) = mpsc::sync_channel::<usize>(256);
    let _sub = if endpoint.is_none() {
        Some(
            s.declare_subscriber(key)
                .callback(move |sample| {
                    let _ = tx.send(sample.payload().to_bytes().len());
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("{e}"))?,
        )
    } else {
        None
    };
    let publ = s
        .declare_publisher(key)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let consumer = std::thread::spawn(move || rx.iter().take(n as usize).count());
    let t0 = Instant::now();
    for i in 0..n {
        publ.put(payloads[(i as usize) % payloads.len()].clone())
            .attachment(vec![0u8; 16])
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    if endpoint.is_none() {
        let got = consumer.join().map_err(|_| anyhow::anyhow!("consumer panicked"))?;
        if got as u64 != n {
            bail!("received {got} of {n}");
        }
    } else {
        // Done when the remote subscriber withdraws its token.
        wait_token_gone(&s, "bench/ready")?;
    }
    let dt = t0.elapsed().as_secs_f64();
    let _ = s.close().wait();
    Ok(dt)
}

fn wait_token(s: &zenoh::Session, key: &str) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let replies = s.liveliness().get(key).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
        if replies.into_iter().next().is_some() {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!("timed out waiting for {key}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn wait_token_gone(s: &zenoh::Session, key: &str) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let replies = s.liveliness().get(key).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
        if replies.into_iter().next().is_none() {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!("timed out waiting for {key} to go");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The `mcap` crate's writer: pre-encoded frames with the recorder's chunk
/// size and level (one compression thread).
fn raw_mcap(payloads: &[Vec<u8>], n: u64, path: &Path, cfg: &RecordConfig) -> Result<f64> {
    let file = std::fs::File::create(path)?;
    let opts = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(cfg.zstd_level)
        .compression_threads(0)
        .chunk_size(Some(cfg.chunk_size));
    let mut w = mcap::Writer::with_options(file, opts)?;
    let schema = w.add_schema("newton.RgbdFrame", "protobuf", newton_msgs::file_descriptor_set())?;
    let ch = w.add_channel(schema, "bench/raw", "protobuf", &Default::default())?;
    let t0 = Instant::now();
    for i in 0..n {
        let h = mcap::records::MessageHeader { channel_id: ch, sequence: i as u32, log_time: i, publish_time: i };
        w.write_to_known_channel(&h, &payloads[(i as usize) % payloads.len()])?;
    }
    w.finish()?;
    Ok(t0.elapsed().as_secs_f64())
}

/// The recorder's writer alone, with `cfg.threads` compression threads.
fn raw_newton_writer(payloads: &[Vec<u8>], n: u64, path: &Path, cfg: &RecordConfig) -> Result<f64> {
    let options = WriterOptions {
        chunk_size: cfg.chunk_size,
        zstd_level: cfg.zstd_level as i32,
        threads: cfg.compression_threads(),
        library: "bench".into(),
    };
    let mut w = McapWriter::new(std::fs::File::create(path)?, options)?;
    let schema = w.add_schema("newton.RgbdFrame", "protobuf", newton_msgs::file_descriptor_set());
    let ch = w.add_channel(schema, "bench/raw", "protobuf");
    let t0 = Instant::now();
    for i in 0..n {
        w.write_message(ch, i as u32, i, i, &payloads[(i as usize) % payloads.len()])?;
    }
    w.finish()?;
    Ok(t0.elapsed().as_secs_f64())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn measure(repeats: usize, mut f: impl FnMut() -> Result<f64>) -> Result<f64> {
    let v = (0..repeats).map(|_| f()).collect::<Result<Vec<_>>>()?;
    Ok(median(v))
}

fn spawn_role(role: &str, args: &Args, endpoint: &str, out: Option<&Path>) -> Result<std::process::Child> {
    let mut c = Command::new(std::env::current_exe()?);
    c.args(["--role", role, "--connect", endpoint, "--frames", &args.frames.to_string()]);
    c.args(["--zstd-level", &args.zstd_level.to_string(), "--data"]).arg(&args.data);
    if args.no_pixel_filter {
        c.arg("--no-pixel-filter");
    }
    if let Some(o) = out {
        c.arg("--out").arg(o);
    }
    Ok(c.stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn()?)
}

fn run_role(args: &Args, role: &str) -> Result<()> {
    let ep = args.connect.as_deref().context("--connect")?;
    match role {
        "zenoh-sub" => {
            let mut cfg = zenoh::Config::default();
            cfg.insert_json5("mode", "\"client\"").map_err(|e| anyhow::anyhow!("{e}"))?;
            cfg.insert_json5("connect/endpoints", &format!("[\"{ep}\"]")).map_err(|e| anyhow::anyhow!("{e}"))?;
            let s = zenoh::open(cfg).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
            let (tx, rx) = mpsc::sync_channel::<usize>(256);
            let _sub = s
                .declare_subscriber("bench/raw")
                .callback(move |sample| {
                    let _ = tx.send(sample.payload().to_bytes().len());
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let token = s.liveliness().declare_token("bench/ready").wait().map_err(|e| anyhow::anyhow!("{e}"))?;
            let got = rx.iter().take(args.frames as usize).count();
            drop(token);
            std::thread::sleep(Duration::from_millis(200));
            let _ = s.close().wait();
            println!("{got}");
        }
        "zenoh-pub" => {
            let frames = load_frames(&args.data)?;
            let payloads: Vec<Vec<u8>> =
                (0..frames.len() as u64).map(|i| encoded(&frames, i, !args.no_pixel_filter)).collect();
            println!("{}", raw_zenoh(&payloads, args.frames, Some(ep))?);
        }
        "recorder" => {
            let out = args.out.as_deref().context("--out")?;
            let bus = Bus::open(&client(ep), "bench")?;
            let cfg = RecordConfig { threads: 2, zstd_level: args.zstd_level, ..RecordConfig::default() };
            runtime::run_recorder(&bus, recorder(out, &cfg)?, &context(client(ep)))?;
            bus.close();
        }
        "source" => {
            let frames = Arc::new(load_frames(&args.data)?);
            let started = Arc::new(Mutex::new(None));
            let src =
                MemorySource { frames, n: args.frames, i: 0, started: started.clone(), filter: !args.no_pixel_filter };
            let bus = Bus::open(&client(ep), "bench")?;
            runtime::run_stage(&bus, Box::new(src), &context(client(ep)))?;
            let t0 = started.lock().ok().and_then(|s| *s).context("source never started")?;
            println!("{}", t0.elapsed().as_secs_f64());
            bus.close();
        }
        other => bail!("unknown role {other}"),
    }
    Ok(())
}

fn read_seconds(child: std::process::Child) -> Result<f64> {
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!("a bench process failed");
    }
    String::from_utf8_lossy(&out.stdout).trim().lines().last().unwrap_or("").parse().context("bench process output")
}

fn main() -> Result<()> {
    let args = Args::parse();
    if let Some(role) = args.role.clone() {
        return run_role(&args, &role);
    }
    let frames = Arc::new(load_frames(&args.data)?);
    let payloads: Vec<Vec<u8>> = (0..frames.len() as u64).map(|i| encoded(&frames, i, !args.no_pixel_filter)).collect();
    let n = args.frames;
    let mb = payloads[0].len() as f64 / 1e6;
    let tmp = tempfile::tempdir()?;
    let filter = if args.no_pixel_filter { "pixels as they are" } else { "Up-filtered as ingest sends them" };
    println!(
        "{n} frames of 640x480 RGB-D ({mb:.2} MB each, {filter}, 5 real frames cycled), median of {} runs",
        args.repeats
    );
    let decode = measure(args.repeats, || {
        let t0 = Instant::now();
        let mut k = 0;
        while k < 20 {
            k += load_frames(&args.data)?.len();
        }
        Ok(t0.elapsed().as_secs_f64() / k as f64)
    })?;
    let z = measure(args.repeats, || raw_zenoh(&payloads, n, None))?;
    let threads = |t: usize| RecordConfig { threads: t, zstd_level: args.zstd_level, ..RecordConfig::default() };
    let (one, two) = (threads(1), threads(2));
    let m = measure(args.repeats, || raw_mcap(&payloads, n, &tmp.path().join("raw.mcap"), &one))?;
    let w1 = measure(args.repeats, || raw_newton_writer(&payloads, n, &tmp.path().join("w1.mcap"), &one))?;
    let w2 = measure(args.repeats, || raw_newton_writer(&payloads, n, &tmp.path().join("w2.mcap"), &two))?;
    let (rt1, rt2) = (tmp.path().join("rt1.mcap"), tmp.path().join("rt2.mcap"));
    let r1 = measure(args.repeats, || runtime_embedded(&frames, n, &rt1, &one, !args.no_pixel_filter))?;
    let r2 = measure(args.repeats, || runtime_embedded(&frames, n, &rt2, &two, !args.no_pixel_filter))?;
    let same = std::fs::read(&rt1)? == std::fs::read(&rt2)?;
    let fps = |t: f64| n as f64 / t;
    let level = args.zstd_level;
    println!("reading the folder (PNG + 16-bit PGM decode, ingest's own cost): {:.1} frames/s", 1.0 / decode);
    println!("in one process (zstd level {level}):");
    println!("  raw zenoh put/subscribe        {:>8.1} frames/s  ({:.0} MB/s)", fps(z), fps(z) * mb);
    println!("  mcap crate's writer, 1 thread  {:>8.1} frames/s  ({:.0} MB/s)", fps(m), fps(m) * mb);
    println!("  recorder's writer, 1 thread    {:>8.1} frames/s  ({:.0} MB/s)", fps(w1), fps(w1) * mb);
    println!("  recorder's writer, 2 threads   {:>8.1} frames/s  ({:.0} MB/s)", fps(w2), fps(w2) * mb);
    println!("  raw zenoh + writer (2 threads) {:>8.1} frames/s  (sum of both times)", fps(z + w2));
    println!("  runtime, record.threads=1      {:>8.1} frames/s", fps(r1));
    println!(
        "  runtime, record.threads=2      {:>8.1} frames/s  = {:.2}x the time of zenoh + writer",
        fps(r2),
        r2 / (z + w2)
    );
    println!("  the two runtime recordings are {}", if same { "byte-identical" } else { "DIFFERENT" });
    let size = std::fs::metadata(&rt2)?.len() as f64;
    println!(
        "  recorded: {:.3} MB a frame, {:.1}% of the message bytes",
        size / n as f64 / 1e6,
        100.0 * size / (n as f64 * mb * 1e6)
    );
    let m = w2; // the writer of the cross-process recorder
    if args.no_processes {
        return Ok(());
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut router = Command::new("zenohd")
        .args(["-c", concat!(env!("CARGO_MANIFEST_DIR"), "/zenohd.json5"), "--listen", &ep])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("zenohd is needed on PATH for the cross-process figures (or pass --no-processes)")?;
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let result = (|| -> Result<(f64, f64)> {
        let zp = measure(args.repeats, || {
            let sub = spawn_role("zenoh-sub", &args, &ep, None)?;
            let publ = spawn_role("zenoh-pub", &args, &ep, None)?;
            let t = read_seconds(publ)?;
            sub.wait_with_output()?;
            Ok(t)
        })?;
        let rp = measure(args.repeats, || {
            let rec = spawn_role("recorder", &args, &ep, Some(&tmp.path().join("proc.mcap")))?;
            let src = spawn_role("source", &args, &ep, None)?;
            let t = read_seconds(src)?;
            rec.wait_with_output()?;
            Ok(t)
        })?;
        Ok((zp, rp))
    })();
    let _ = router.kill();
    let _ = router.wait();
    let (zp, rp) = result?;
    println!("across processes through zenohd on loopback:");
    println!("  raw zenoh put/subscribe        {:>8.1} frames/s  ({:.0} MB/s)", fps(zp), fps(zp) * mb);
    println!("  raw zenoh + writer (2 threads) {:>8.1} frames/s", fps(zp + m));
    println!(
        "  runtime, record.threads=2      {:>8.1} frames/s  = {:.2}x the time of zenoh + writer",
        fps(rp),
        rp / (zp + m)
    );
    println!("stream rate to beat: 20 frames/s (paper), aim 60 frames/s");
    Ok(())
}
