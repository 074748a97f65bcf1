//! Helpers shared by the end-to-end tests: run the `newton` binary, find the
//! repository and the shared data.
#![allow(dead_code)]
#![allow(clippy::unwrap_used, clippy::expect_used)]
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `../shared/data`, which tests must find (they fail naming the path otherwise).
pub fn shared_data() -> PathBuf {
    let p = repo().join("../shared/data");
    assert!(p.is_dir(), "the shared test data is missing: expected {}", p.display());
    p
}

pub fn newton() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_newton"));
    c.current_dir(repo()).env("RUST_LOG", "warn");
    c
}

pub fn run_ok(args: &[&str]) -> Output {
    let out = newton().args(args).output().expect("newton runs");
    assert!(
        out.status.success(),
        "newton {:?} failed:\nstdout: {}\nstderr: {}",
        args,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Small fields and few iterations: the whole dataflow, mapping included,
/// in seconds (the default pipeline's mapping takes minutes on 2 cores).
pub const FAST_MAPPING: &[&str] = &[
    "stages.trainer.profile=small",
    "stages.trainer.iterations_per_step=1",
    "stages.trainer.rays_per_batch=256",
    "stages.trainer.samples=24",
];

/// [`FAST_MAPPING`] as command-line arguments (`--set`, value, ...).
pub fn fast_mapping_args() -> Vec<String> {
    FAST_MAPPING.iter().flat_map(|s| ["--set".to_string(), s.to_string()]).collect()
}

/// Runs the default pipeline into `out` with [`FAST_MAPPING`] and extra
/// `--set`s (which win); returns the summary path.
pub fn run_default(out: &Path, sets: &[&str]) -> PathBuf {
    let mut args = vec!["run".to_string(), "--out".into(), out.display().to_string()];
    for s in FAST_MAPPING.iter().chain(sets) {
        args.push("--set".into());
        args.push(s.to_string());
    }
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = run_ok(&refs);
    let last = stdout(&o).lines().last().unwrap_or_default().to_string();
    PathBuf::from(last)
}

pub fn python() -> Command {
    Command::new(std::env::var("PYTHON").unwrap_or_else(|_| "python3".into()))
}

/// A small generated room: 12 frames at 64x48, 10 Hz, no sensor noise
/// (what `newton fit` tests train on), written to `dir/room.mcap`.
pub fn small_room(dir: &Path) -> PathBuf {
    generated_room(dir, 12, &[])
}

/// [`small_room`] with `frames` frames and extra `generate` arguments.
pub fn generated_room(dir: &Path, frames: usize, extra: &[&str]) -> PathBuf {
    let rec = dir.join("room.mcap");
    let frames = frames.to_string();
    let mut args = vec!["generate", "--scene", "room", "--seed", "3", "--width", "64", "--height", "48"];
    args.extend(["--rate", "10", "--frames", &frames, "--no-noise", "--out", rec.to_str().unwrap()]);
    args.extend(extra);
    run_ok(&args);
    rec
}

/// `newton fit` on `source` (small profile, 300 iterations, frame 5 held
/// out) into `out`; its JSON summary.
pub fn fit_json(source: &Path, out: &Path) -> serde_json::Value {
    let source = format!("mcap:{}", source.display());
    let o = run_ok(&[
        "fit",
        "--source",
        &source,
        "--holdout",
        "5",
        "--profile",
        "small",
        "--iters",
        "300",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    serde_json::from_str(stdout(&o).lines().last().unwrap()).unwrap()
}

/// A child process killed (and waited for) on drop.
pub struct Killed(pub Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A zenohd router on a free loopback port, killed on drop; returns it and its endpoint.
pub fn start_router() -> (Killed, String) {
    start_router_on(free_port())
}

/// A zenohd router on `port` (again, after the first was killed).
pub fn start_router_on(port: u16) -> (Killed, String) {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let router = Command::new("zenohd")
        .arg("-c")
        .arg(repo().join("tools/zenohd.json5"))
        .args(["--listen", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("zenohd is needed on PATH (cargo install zenohd --locked --version 1.10.2): {e}"));
    let router = Killed(router);
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "zenohd did not listen on {endpoint}");
        std::thread::sleep(Duration::from_millis(100));
    }
    (router, endpoint)
}

/// Every stage of the default pipeline as its own `newton stage` process
/// with `sets`, the trainer as two workers (pass
/// `stages.trainer.workers=2` in `sets`), the recorder writing into `out`.
pub fn spawn_two_worker_stages(sets: &[String], out: &Path) -> Vec<(&'static str, Child)> {
    spawn_two_worker_stages_with(|_| sets.to_vec(), out)
}

/// [`spawn_two_worker_stages`] with each participant's own flags
/// (`sets_of("trainer.2")`, `sets_of("recorder")`, ...).
pub fn spawn_two_worker_stages_with(sets_of: impl Fn(&str) -> Vec<String>, out: &Path) -> Vec<(&'static str, Child)> {
    let mut procs = Vec::new();
    for (name, worker) in [
        ("recorder", None),
        ("metrics", None),
        ("renderer", None),
        ("trainer", Some("1/2")),
        ("trainer", Some("2/2")),
        ("allocator", None),
        ("tracker", None),
        ("ingest", None),
    ] {
        let participant = match worker {
            Some(w) => format!("{name}.{}", &w[..1]),
            None => name.to_string(),
        };
        let mut c = newton();
        c.args(["stage", name]).args(sets_of(&participant)).stdout(Stdio::piped()).stderr(Stdio::piped());
        if let Some(w) = worker {
            c.args(["--worker", w]);
        }
        if name == "recorder" {
            c.arg("--out").arg(out);
        }
        procs.push((name, c.spawn().unwrap()));
    }
    procs
}

/// Waits for every process, failing with the output of one that failed.
pub fn wait_all_ok(procs: Vec<(&'static str, Child)>) {
    for (name, p) in procs {
        let o = p.wait_with_output().unwrap();
        assert!(
            o.status.success(),
            "{name} failed: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

/// Waits until `stage` has written `n` checkpoints into the run folder `dir`.
pub fn wait_for_checkpoints(dir: &std::path::Path, stage: &str, n: usize) {
    let count = || {
        std::fs::read_dir(dir.join("checkpoints"))
            .map(|d| d.flatten().filter(|e| e.path().join(format!("{stage}.state")).exists()).count())
            .unwrap_or(0)
    };
    let waited = std::time::Instant::now();
    while count() < n {
        assert!(waited.elapsed().as_secs() < 120, "{stage} wrote no {n} checkpoints in 120 s");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
}
