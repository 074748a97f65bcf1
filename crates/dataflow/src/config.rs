//! The parts of `pipeline.toml` the runtime itself reads (`[run]`, `[bus]`,
//! `[record]`), and the text-level tools every config user shares: `--set`
//! overrides and finding the line of a key for error messages.
//!
//! The stage sections are typed by the stage crates and assembled by the
//! `newton` binary; this module never knows what a tracker is.

use serde::Deserialize;
use std::path::PathBuf;

use crate::security::{AccessRule, AuthConfig, TlsConfig};
use crate::DataflowError;

/// `lockstep` is deterministic (virtual clock, byte-identical recordings);
/// `live` paces the input at its stream rate and runs stages as fast as they go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunMode {
    Lockstep,
    Live,
}

impl RunMode {
    pub fn as_str(&self) -> &'static str {
        match self {
            RunMode::Lockstep => "lockstep",
            RunMode::Live => "live",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run name: part of every topic key and the default output folder
    /// (`runs/<name>`). Letters, digits, `-` and `_` only.
    #[serde(default = "default_run_name")]
    pub name: String,
    pub mode: RunMode,
    /// Seed of every counter-based random generator in the run.
    #[serde(default)]
    pub seed: u64,
    /// Lockstep only: how many source steps may be in flight before the
    /// source waits for every stage to catch up (bounds memory).
    #[serde(default = "default_window")]
    pub window: usize,
    /// Live only: replay speed factor of the source against its stamps
    /// (1.0 = stream rate, 0 = as fast as possible).
    #[serde(default = "default_speed")]
    pub live_speed: f64,
}

fn default_run_name() -> String {
    "default".into()
}
fn default_window() -> usize {
    8
}
fn default_speed() -> f64 {
    1.0
}

/// zenoh session settings. With no `connect` and no `listen` endpoints the
/// session is fully in-process: multicast scouting off, no listener.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusConfig {
    #[serde(default)]
    pub mode: BusMode,
    /// Endpoints to connect to, such as `tcp/127.0.0.1:7447` (a zenohd router).
    #[serde(default)]
    pub connect: Vec<String>,
    /// Endpoints to listen on (peer mode only).
    #[serde(default)]
    pub listen: Vec<String>,
    /// Capacity of each consumer's receive queue, in messages.
    #[serde(default = "default_queue")]
    pub queue: usize,
    /// ... and in megabytes of payload (a 640x480 frame is about 1.5 MB);
    /// a larger message still passes alone.
    #[serde(default = "default_queue_mb")]
    pub queue_mb: f64,
    /// Seconds a participant waits for the others to appear on the bus.
    #[serde(default = "default_join_timeout")]
    pub join_timeout_s: f64,
    /// Seconds a participant may be gone from the bus before it finished
    /// (its process died, or its link to the router broke) before every
    /// other participant stops with an error naming it.
    #[serde(default = "default_presence_timeout")]
    pub presence_timeout_s: f64,
    /// Seconds in which no stage finishes a step and none is busy before
    /// the run stops with an error (a lost message, a deadlock); 0 = never.
    #[serde(default = "default_stall_timeout")]
    pub stall_timeout_s: f64,
    /// Messages each publisher keeps per topic to send again to a
    /// subscriber that missed them (a restarted router, a broken link);
    /// 0 = none. Only a session with endpoints uses it: in-process messages
    /// are not lost.
    #[serde(default = "default_resend_depth")]
    pub resend_depth: usize,
    /// Seconds a zenoh link may stay silent before the other end closes it
    /// (zenoh's lease, 10 s by default). TCP backs off exponentially while
    /// a link is down, so a link back after an outage of a few seconds may
    /// carry nothing for twice as long again; a closed link loses what it
    /// queued. `tools/zenohd.json5` gives the router the same lease.
    #[serde(default = "default_lease")]
    pub lease_s: f64,
    /// A zenoh JSON5 configuration file read first, for everything `[bus]`
    /// has no key for (its own keys win).
    #[serde(default)]
    pub zenoh_config: Option<PathBuf>,
    /// TLS for `tls/HOST:PORT` endpoints.
    #[serde(default)]
    pub tls: Option<TlsConfig>,
    /// User/password authentication.
    #[serde(default)]
    pub auth: Option<AuthConfig>,
    /// Access rules (default deny) that a listening session enforces and
    /// `newton router-config` writes for a router; a client ignores them.
    #[serde(default)]
    pub access: Vec<AccessRule>,
}

impl BusConfig {
    /// A consumer's receive queue, `scale` times the configured bounds
    /// (the recorder, which takes every topic, has 4).
    pub fn receive_queue(&self, scale: usize) -> (crate::queue::Sender, crate::queue::Receiver) {
        let bytes = (self.queue_mb * 1e6) as usize;
        crate::queue::bounded(self.queue.max(1) * scale, bytes.saturating_mul(scale))
    }
}

impl Default for BusConfig {
    fn default() -> Self {
        BusConfig {
            mode: BusMode::default(),
            connect: Vec::new(),
            listen: Vec::new(),
            queue: default_queue(),
            queue_mb: default_queue_mb(),
            join_timeout_s: default_join_timeout(),
            presence_timeout_s: default_presence_timeout(),
            stall_timeout_s: default_stall_timeout(),
            resend_depth: default_resend_depth(),
            lease_s: default_lease(),
            zenoh_config: None,
            tls: None,
            auth: None,
            access: Vec::new(),
        }
    }
}

fn default_lease() -> f64 {
    30.0
}
fn default_queue() -> usize {
    256
}
fn default_queue_mb() -> f64 {
    256.0
}
fn default_join_timeout() -> f64 {
    30.0
}
fn default_presence_timeout() -> f64 {
    5.0
}
fn default_stall_timeout() -> f64 {
    60.0
}
fn default_resend_depth() -> usize {
    32
}

/// The most messages per topic `bus.resend_depth` may keep.
const MAX_RESEND_DEPTH: usize = 100_000;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BusMode {
    #[default]
    Peer,
    Client,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordConfig {
    /// Record every message of the run to `<out>/run.mcap`.
    #[serde(default = "yes")]
    pub enabled: bool,
    /// Target uncompressed chunk size in bytes.
    #[serde(default = "default_chunk")]
    pub chunk_size: u64,
    /// zstd level (1 fast .. 19 small).
    #[serde(default = "default_zstd")]
    pub zstd_level: u32,
    /// Threads compressing chunks; 0 = one per core, at most 4. The file
    /// is the same for any count.
    #[serde(default)]
    pub threads: usize,
    /// Lockstep runs: every this many seconds of stream, each stage saves
    /// its state beside the recording (`checkpoints/`), so a killed run
    /// goes on with `newton run --resume`; 0 = never.
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every_s: f64,
}

fn default_checkpoint_every() -> f64 {
    60.0
}

impl RecordConfig {
    pub fn validate(&self) -> Result<(), InvalidKey> {
        if !(1..=22).contains(&self.zstd_level) {
            return Err(InvalidKey::new(
                "record.zstd_level",
                format!("zstd levels are 1 to 22, got {}", self.zstd_level),
            ));
        }
        if self.chunk_size < 1024 {
            return Err(InvalidKey::new("record.chunk_size", format!("at least 1024 bytes, got {}", self.chunk_size)));
        }
        if !self.checkpoint_every_s.is_finite() || self.checkpoint_every_s < 0.0 {
            return Err(InvalidKey::new(
                "record.checkpoint_every_s",
                format!("seconds of stream, 0 (never) or positive, got {}", self.checkpoint_every_s),
            ));
        }
        if self.threads > MAX_COMPRESSION_THREADS {
            return Err(InvalidKey::new(
                "record.threads",
                format!("0 (one per core, at most 4) to {MAX_COMPRESSION_THREADS}, got {}", self.threads),
            ));
        }
        Ok(())
    }

    /// The compression threads `threads` asks for.
    pub fn compression_threads(&self) -> usize {
        match self.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()).min(4),
            n => n,
        }
    }
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            enabled: true,
            chunk_size: default_chunk(),
            zstd_level: default_zstd(),
            threads: 0,
            checkpoint_every_s: default_checkpoint_every(),
        }
    }
}

/// More compression threads than this is a typo, not a machine.
const MAX_COMPRESSION_THREADS: usize = 64;

fn yes() -> bool {
    true
}
fn default_chunk() -> u64 {
    1 << 20
}
// Level 1: on real 640x480 frames (Up-filtered, as ingest sends them)
// within 2% of level 3's size at about twice its speed, and snapshots'
// float planes compress the same at any level (bench-runtime, README).
fn default_zstd() -> u32 {
    1
}

impl BusConfig {
    pub fn validate(&self) -> Result<(), InvalidKey> {
        for (key, v, zero_ok) in [
            ("bus.join_timeout_s", self.join_timeout_s, false),
            ("bus.presence_timeout_s", self.presence_timeout_s, false),
            ("bus.stall_timeout_s", self.stall_timeout_s, true),
            ("bus.lease_s", self.lease_s, false),
        ] {
            if !v.is_finite() || v < 0.0 || (v == 0.0 && !zero_ok) {
                let why = if zero_ok { "seconds, 0 (never) or positive" } else { "seconds, positive" };
                return Err(InvalidKey::new(key, format!("must be {why}, got {v}")));
            }
        }
        if self.queue == 0 {
            return Err(InvalidKey::new("bus.queue", "must be at least 1"));
        }
        if !(self.queue_mb.is_finite() && self.queue_mb > 0.0) {
            return Err(InvalidKey::new(
                "bus.queue_mb",
                format!("must be a positive size in megabytes, got {}", self.queue_mb),
            ));
        }
        if self.resend_depth > MAX_RESEND_DEPTH {
            let why = format!("messages per topic, 0 (none) to {MAX_RESEND_DEPTH}, got {}", self.resend_depth);
            return Err(InvalidKey::new("bus.resend_depth", why));
        }
        crate::security::validate(self.tls.as_ref(), self.auth.as_ref(), &self.access)
    }

    /// Whether this session serves endpoints (a listening peer).
    pub fn listens(&self) -> bool {
        self.mode == BusMode::Peer && !self.listen.is_empty()
    }
}

impl RunConfig {
    pub fn validate(&self) -> Result<(), InvalidKey> {
        let ok = !self.name.is_empty() && self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !ok {
            return Err(InvalidKey::new("run.name", "use letters, digits, '-' and '_' only"));
        }
        if self.window == 0 {
            return Err(InvalidKey::new("run.window", "must be at least 1"));
        }
        if self.live_speed.is_nan() || self.live_speed < 0.0 {
            return Err(InvalidKey::new("run.live_speed", "must be 0 (as fast as possible) or positive"));
        }
        Ok(())
    }

    /// Default output folder of the run.
    pub fn default_out(&self) -> PathBuf {
        PathBuf::from("runs").join(&self.name)
    }
}

/// A refused configuration value: its dotted key, as pipeline.toml spells
/// it (`stages.tracker.loop_radius`), and why. Every section's `validate`
/// returns one; [`InvalidKey::locate`] adds the key's line in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidKey {
    pub key: String,
    pub reason: String,
}

impl InvalidKey {
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> InvalidKey {
        InvalidKey { key: key.into(), reason: reason.into() }
    }

    /// `key` of a section whose `kind` (as that section spells kinds in
    /// its messages) does not read it, naming the kinds that do, so a
    /// setting meant for another kind is refused rather than ignored.
    pub fn not_read_by(key: impl Into<String>, kind: &str, readers: &[&str]) -> InvalidKey {
        let who = match readers.split_last() {
            Some((only, [])) => format!("kind {only} does"),
            Some((last, rest)) => format!("kinds {} and {last} do", rest.join(", ")),
            None => "no kind does".to_string(),
        };
        InvalidKey::new(key, format!("kind {kind} does not read this key ({who}): remove it, or change kind"))
    }

    /// The error naming the key and its line in `text` (the pipeline's
    /// effective text, overrides applied).
    pub fn locate(&self, text: &str) -> DataflowError {
        invalid(text, &self.key, &self.reason)
    }
}

impl std::fmt::Display for InvalidKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "`{}`: {}", self.key, self.reason)
    }
}

impl std::error::Error for InvalidKey {}

/// An invalid value error that names the key and its line in `text`.
pub fn invalid(text: &str, key: &str, why: &str) -> DataflowError {
    DataflowError::Config(match line_of_key(text, key) {
        Some(line) => format!("line {line}: `{key}`: {why}"),
        None => format!("`{key}`: {why}"),
    })
}

/// Applies `--set key=value` overrides to the TOML text, keeping its layout,
/// and returns the effective text. A value is read as TOML (`3`, `true`,
/// `"s"`, `[1, 2]`); anything that is not valid TOML is taken as a string.
pub fn apply_overrides(text: &str, overrides: &[String]) -> Result<String, DataflowError> {
    let mut doc: toml_edit::DocumentMut =
        text.parse().map_err(|e: toml_edit::TomlError| DataflowError::Config(format!("{e}")))?;
    for o in overrides {
        let (key, value) =
            o.split_once('=').ok_or_else(|| DataflowError::Config(format!("--set {o}: expected key=value")))?;
        let key = key.trim();
        let value: toml_edit::Value = value.trim().parse().unwrap_or_else(|_| toml_edit::Value::from(value.trim()));
        let parts: Vec<&str> = key.split('.').collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(DataflowError::Config(format!("--set {o}: bad key `{key}`")));
        }
        let (last, tables) =
            parts.split_last().ok_or_else(|| DataflowError::Config(format!("--set {o}: empty key")))?;
        let mut table = doc.as_table_mut();
        for (i, p) in tables.iter().enumerate() {
            let entry = table.entry(p).or_insert(toml_edit::table());
            table = entry.as_table_mut().ok_or_else(|| {
                DataflowError::Config(format!("--set {o}: `{}` is not a table", parts[..=i].join(".")))
            })?;
        }
        table[*last] = toml_edit::Item::Value(value);
    }
    Ok(doc.to_string())
}

/// 1-based line of the dotted `key` in `text`, if it is written there.
pub fn line_of_key(text: &str, key: &str) -> Option<usize> {
    let doc = toml_edit::Document::parse(text).ok()?;
    let mut item: &toml_edit::Item = doc.as_item();
    let mut span = None;
    for part in key.split('.') {
        let table = item.as_table_like()?;
        let (k, v) = table.get_key_value(part)?;
        span = k.span().or_else(|| v.span());
        item = v;
    }
    span.map(|s| line_at(text, s.start))
}

/// Dotted key whose value contains byte offset `at` in `text`.
pub fn key_at(text: &str, at: usize) -> Option<String> {
    let doc = toml_edit::Document::parse(text).ok()?;
    fn walk(item: &toml_edit::Item, at: usize, path: &mut Vec<String>) -> bool {
        let Some(table) = item.as_table_like() else { return false };
        for (k, v) in table.iter() {
            let key_span = table.key(k).and_then(|key| key.span());
            let hit_value = v.span().is_some_and(|s| s.contains(&at));
            let hit_key = key_span.is_some_and(|s| s.contains(&at));
            if hit_value || hit_key {
                path.push(k.to_string());
                walk(v, at, path);
                return true;
            }
            if v.is_table_like() {
                path.push(k.to_string());
                if walk(v, at, path) {
                    return true;
                }
                path.pop();
            }
        }
        false
    }
    let mut path = Vec::new();
    walk(doc.as_item(), at, &mut path).then(|| path.join("."))
}

/// 1-based line number of byte offset `at`.
pub fn line_at(text: &str, at: usize) -> usize {
    text.as_bytes()[..at.min(text.len())].iter().filter(|&&b| b == b'\n').count() + 1
}

/// Deserialises `text` into `T`, turning a serde error into one that names
/// the file, the line and the key.
pub fn parse_toml<T: serde::de::DeserializeOwned>(text: &str, origin: &str) -> Result<T, DataflowError> {
    toml::from_str(text).map_err(|e| {
        // A section parsed into its kind (`serde(try_from)`) fails as an
        // [`InvalidKey`] that names its own key: point at that key's line,
        // not at the section's.
        let named = e.message().strip_prefix('`').and_then(|m| m.split_once("`: ")).map(|(key, _)| key);
        let mut msg = format!("{origin}: ");
        match (named.and_then(|key| line_of_key(text, key)), e.span()) {
            (Some(line), _) => msg.push_str(&format!("line {line}: ")),
            (None, Some(span)) => {
                msg.push_str(&format!("line {}", line_at(text, span.start)));
                match key_at(text, span.start) {
                    Some(key) if named.is_none() => msg.push_str(&format!(", key `{key}`: ")),
                    _ => msg.push_str(": "),
                }
            }
            (None, None) => {}
        }
        msg.push_str(e.message());
        DataflowError::Config(msg)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str =
        "[run]\nmode = \"lockstep\"\n\n[stages.tracker]\nkind = \"groundtruth\"\nkeyframe_translation = 0.1\n";

    #[test]
    fn overrides_keep_layout_and_create_keys() {
        let t = apply_overrides(
            TEXT,
            &["run.mode=live".into(), "stages.tracker.keyframe_translation=0.5".into(), "run.name=abc".into()],
        )
        .unwrap();
        assert!(t.contains("mode = \"live\""), "{t}");
        assert!(t.contains("keyframe_translation = 0.5"), "{t}");
        assert!(t.contains("name = \"abc\""), "{t}");
        let line = t.lines().position(|l| l.starts_with("keyframe_translation")).unwrap() + 1;
        assert_eq!(line_of_key(&t, "stages.tracker.keyframe_translation"), Some(line));
        assert!(apply_overrides(TEXT, &["run.mode.x=1".into()]).is_err());
        assert!(apply_overrides(TEXT, &["nokey".into()]).is_err());
    }

    #[test]
    fn lines_and_keys_are_found() {
        assert_eq!(line_of_key(TEXT, "run.mode"), Some(2));
        assert_eq!(line_of_key(TEXT, "stages.tracker.kind"), Some(5));
        assert_eq!(line_of_key(TEXT, "stages.nope"), None);
        let at = TEXT.find("0.1").unwrap();
        assert_eq!(key_at(TEXT, at).as_deref(), Some("stages.tracker.keyframe_translation"));
    }

    #[test]
    fn parse_errors_name_line_and_key() {
        #[derive(Deserialize, Debug)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct R {
            run: RunConfig,
        }
        let e = parse_toml::<R>("[run]\nmode = \"lockstep\"\nwindow = \"x\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("run.window"), "{e}");
        let e = parse_toml::<R>("[run]\nmode = \"lockstep\"\nbogus = 1\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("bogus"), "{e}");
        let e = parse_toml::<R>("[run]\nmode = \"sideways\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("sideways"), "{e}");
        // A section whose conversion refuses a key points at that key.
        #[derive(Deserialize, Debug)]
        #[serde(try_from = "Raw")]
        #[allow(dead_code)]
        struct Checked(u32);
        #[derive(Deserialize)]
        struct Raw {
            #[allow(dead_code)]
            other: Option<u32>,
            wheels: u32,
        }
        impl TryFrom<Raw> for Checked {
            type Error = InvalidKey;
            fn try_from(r: Raw) -> Result<Checked, InvalidKey> {
                match r.wheels {
                    0 => Err(InvalidKey::new("car.wheels", "must be at least 1")),
                    _ => Ok(Checked(r.wheels)),
                }
            }
        }
        #[derive(Deserialize, Debug)]
        #[allow(dead_code)]
        struct C {
            car: Checked,
        }
        let e = parse_toml::<C>("[car]\nother = 1\nwheels = 0\n", "p.toml").unwrap_err().to_string();
        assert!(e.ends_with("p.toml: line 3: `car.wheels`: must be at least 1"), "{e}");
    }

    #[test]
    fn record_values_out_of_range_name_key_and_line() {
        let text = "[record]\nzstd_level = 3\nthreads = 400\n";
        let r = RecordConfig { threads: 400, ..RecordConfig::default() };
        let e = r.validate().unwrap_err().locate(text).to_string();
        assert!(e.contains("line 3") && e.contains("record.threads"), "{e}");
        let r = RecordConfig { zstd_level: 0, ..RecordConfig::default() };
        assert_eq!(r.validate().unwrap_err().key, "record.zstd_level");
        assert!(RecordConfig::default().validate().is_ok());
    }
}
