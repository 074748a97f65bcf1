//! `newton inspect`: what an MCAP file holds, ours or anyone's.

use anyhow::{Context, Result};
use newton_dataflow::mcap_read;
use newton_msgs::topics;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Serialize, Default)]
struct ChannelReport {
    topic: String,
    schema: String,
    schema_encoding: String,
    message_encoding: String,
    messages: u64,
    bytes: u64,
    first_log_time: Option<u64>,
    last_log_time: Option<u64>,
    seq_gaps: Vec<String>,
    #[serde(skip)]
    last_seq: Option<u64>,
}

#[derive(Serialize)]
struct Report {
    file: String,
    bytes: u64,
    library: String,
    profile: String,
    complete: bool,
    chunks: usize,
    attachments: usize,
    messages: u64,
    start_time: Option<u64>,
    end_time: Option<u64>,
    metadata: Vec<String>,
    /// For a NEWTON recording: how the run ended, from its status record.
    run_status: Option<RunStatus>,
    channels: Vec<ChannelReport>,
    /// Message bytes (before compression) by what they are for.
    families: Vec<FamilyReport>,
    damage: Vec<mcap_read::Damage>,
}

#[derive(Serialize)]
struct FamilyReport {
    family: &'static str,
    messages: u64,
    bytes: u64,
    /// Per minute of stream (the span of log times); none for an empty file.
    bytes_per_minute: Option<f64>,
}

/// What a channel's messages are for, by topic and schema.
fn family_of(c: &ChannelReport) -> &'static str {
    let output = c.topic.rsplit('/').next().unwrap_or_default();
    if c.schema.starts_with("foxglove.") {
        "viewer mirrors (foxglove.*)"
    } else if c.topic.ends_with("/ingest/frames") {
        "frames"
    } else if output == "snapshot" || output == "handoff" {
        "trainer snapshots"
    } else if output == "watermark" {
        "watermarks"
    } else if output == "status" || output == "progress" {
        "status, progress"
    } else if c.topic.contains("/renderer/") {
        "renders"
    } else if ["/tracker/", "/external/", "/allocator/"].iter().any(|t| c.topic.contains(t)) {
        "keyframes, poses, models"
    } else if c.topic.contains("/metrics/") {
        "metrics"
    } else {
        "other"
    }
}

fn families(channels: &[ChannelReport], span_ns: Option<u64>) -> Vec<FamilyReport> {
    let mut by: BTreeMap<&'static str, (u64, u64)> = BTreeMap::new();
    for c in channels {
        let e = by.entry(family_of(c)).or_default();
        e.0 += c.messages;
        e.1 += c.bytes;
    }
    let minutes = span_ns.filter(|&s| s > 0).map(|s| s as f64 * 1e-9 / 60.0);
    let mut v: Vec<FamilyReport> = by
        .into_iter()
        .map(|(family, (messages, bytes))| FamilyReport {
            family,
            messages,
            bytes,
            bytes_per_minute: minutes.map(|m| bytes as f64 / m),
        })
        .collect();
    v.sort_by(|a, b| b.bytes.cmp(&a.bytes).then(a.family.cmp(b.family)));
    v
}

/// How a NEWTON run ended, as its recorder wrote it when closing the file.
#[derive(Serialize)]
struct RunStatus {
    /// The recorder closed the file (a status record exists).
    closed: bool,
    complete: bool,
    reason: String,
    finished: Vec<String>,
    unfinished: Vec<String>,
}

fn run_status(contents: &mcap_read::Contents) -> Option<RunStatus> {
    use newton_dataflow::{RUN_METADATA, STATUS_METADATA};
    contents.metadata.iter().find(|(n, _)| n == RUN_METADATA)?;
    let list = |v: Option<&String>| {
        v.map_or(Vec::new(), |s| s.split(',').filter(|x| !x.is_empty()).map(String::from).collect())
    };
    Some(match contents.metadata.iter().find(|(n, _)| n == STATUS_METADATA) {
        Some((_, m)) => RunStatus {
            closed: true,
            complete: m.get("complete").map(String::as_str) == Some("true"),
            reason: m.get("reason").cloned().unwrap_or_default(),
            finished: list(m.get("finished")),
            unfinished: list(m.get("unfinished")),
        },
        None => RunStatus {
            closed: false,
            complete: false,
            reason: "no status record: the recorder did not close this file (the run was killed, or the disk filled)"
                .into(),
            finished: Vec::new(),
            unfinished: Vec::new(),
        },
    })
}

pub fn inspect(file: &Path, json: bool) -> Result<i32> {
    let mut per: BTreeMap<u16, ChannelReport> = BTreeMap::new();
    let contents = mcap_read::read(file, |c, m| {
        let ch = per.entry(m.channel_id).or_insert_with(|| {
            let info = c.channels.get(&m.channel_id);
            let schema = info.and_then(|i| c.schemas.get(&i.schema_id));
            ChannelReport {
                topic: info.map(|i| i.topic.clone()).unwrap_or_default(),
                schema: schema.map(|s| s.name.clone()).unwrap_or_default(),
                schema_encoding: schema.map(|s| s.encoding.clone()).unwrap_or_default(),
                message_encoding: info.map(|i| i.message_encoding.clone()).unwrap_or_default(),
                ..Default::default()
            }
        });
        // Our messages carry their seq in the header; others may use MCAP's.
        let ours = topics::ALL.iter().any(|t| t.has_header && ch.topic.ends_with(&format!("/{}", t.name())));
        let seq = if ours {
            newton_msgs::codec::decode_header(&ch.topic, &m.data).ok().map(|h| h.seq)
        } else {
            (m.sequence != 0).then_some(m.sequence as u64)
        };
        if let Some(seq) = seq {
            if let Some(last) = ch.last_seq {
                if seq != last + 1 && ch.seq_gaps.len() < 20 {
                    ch.seq_gaps.push(format!("after {last} came {seq}"));
                }
            }
            ch.last_seq = Some(seq);
        }
        ch.messages += 1;
        ch.bytes += m.data.len() as u64;
        ch.first_log_time = Some(ch.first_log_time.map_or(m.log_time, |t| t.min(m.log_time)));
        ch.last_log_time = Some(ch.last_log_time.map_or(m.log_time, |t| t.max(m.log_time)));
    })
    .with_context(|| format!("cannot open {}", file.display()))?;
    // Channels known from the summary but without any intact message.
    for (id, info) in &contents.channels {
        per.entry(*id).or_insert_with(|| ChannelReport {
            topic: info.topic.clone(),
            schema: contents.schemas.get(&info.schema_id).map(|s| s.name.clone()).unwrap_or_default(),
            message_encoding: info.message_encoding.clone(),
            ..Default::default()
        });
    }
    let channels: Vec<ChannelReport> = per.into_values().collect();
    let start_time = channels.iter().filter_map(|c| c.first_log_time).min();
    let end_time = channels.iter().filter_map(|c| c.last_log_time).max();
    let report = Report {
        file: file.display().to_string(),
        bytes: contents.file_len,
        library: contents.library.clone(),
        profile: contents.profile.clone(),
        complete: contents.summary_ok && contents.damage.is_empty(),
        chunks: contents.chunks,
        attachments: contents.attachments,
        messages: channels.iter().map(|c| c.messages).sum(),
        start_time,
        end_time,
        metadata: contents.metadata.iter().map(|(n, m)| format!("{n} ({} keys)", m.len())).collect(),
        run_status: run_status(&contents),
        families: families(&channels, start_time.zip(end_time).map(|(a, b)| b - a)),
        channels,
        damage: contents.damage.clone(),
    };
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    // 2: not an MCAP file; 1: a NEWTON run that did not complete.
    Ok(if contents.damage.iter().any(|d| d.reason.starts_with("not an MCAP")) {
        2
    } else if report.run_status.as_ref().is_some_and(|s| !s.complete) {
        1
    } else {
        0
    })
}

fn print_table(r: &Report) {
    println!(
        "{}: {} bytes, written by `{}`{}",
        r.file,
        r.bytes,
        r.library,
        if r.profile.is_empty() { String::new() } else { format!(", profile {}", r.profile) }
    );
    let span = match (r.start_time, r.end_time) {
        (Some(a), Some(b)) => format!("{:.3} s ({a} .. {b} ns)", (b - a) as f64 * 1e-9),
        _ => "empty".into(),
    };
    println!("{} messages in {} chunks, {} attachments; time range {span}", r.messages, r.chunks, r.attachments);
    for m in &r.metadata {
        println!("metadata: {m}");
    }
    println!("{:<44} {:>8} {:>12}  {:<28} encoding", "channel", "messages", "bytes", "schema");
    for c in &r.channels {
        println!("{:<44} {:>8} {:>12}  {:<28} {}", c.topic, c.messages, c.bytes, c.schema, c.message_encoding);
        for g in &c.seq_gaps {
            println!("    seq gap: {g}");
        }
    }
    let total: u64 = r.families.iter().map(|f| f.bytes).sum();
    println!(
        "{:<30} {:>8} {:>12} {:>7} {:>14}  (message bytes before compression; the file is {:.0}% of them)",
        "family",
        "messages",
        "bytes",
        "share",
        "per minute",
        100.0 * r.bytes as f64 / total.max(1) as f64
    );
    for f in &r.families {
        println!(
            "{:<30} {:>8} {:>12} {:>6.1}% {:>14}",
            f.family,
            f.messages,
            f.bytes,
            100.0 * f.bytes as f64 / total.max(1) as f64,
            f.bytes_per_minute.map_or("-".into(), |b| format!("{:.1} MB", b / 1e6))
        );
    }
    if r.damage.is_empty() {
        println!("intact: {}", if r.complete { "yes, with summary" } else { "no summary" });
    }
    for d in &r.damage {
        let topics = if d.topics.is_empty() { String::new() } else { format!(" (topics: {})", d.topics.join(", ")) };
        println!("DAMAGED at byte {}: {}{topics}", d.offset, d.reason);
    }
    match &r.run_status {
        Some(s) if s.complete => println!("run: complete (every stage finished)"),
        Some(s) if s.closed => println!(
            "run: INCOMPLETE: {}; finished: {}; unfinished: {}",
            s.reason,
            if s.finished.is_empty() { "none".into() } else { s.finished.join(", ") },
            if s.unfinished.is_empty() { "none".into() } else { s.unfinished.join(", ") }
        ),
        Some(s) => println!("run: INCOMPLETE: {}", s.reason),
        None => {}
    }
}
