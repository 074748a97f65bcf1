//! `newton compare A B`: two runs' summaries side by side.

use anyhow::Result;
use newton_dataflow::{RunSummary, SUMMARY_FILE};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The summary a path names: a run folder's, a recording's neighbour
/// (`runs/x/run.mcap` means `runs/x/summary.json`), or the file itself.
fn summary_path(p: &Path) -> Result<PathBuf> {
    if p.is_dir() {
        return Ok(p.join(SUMMARY_FILE));
    }
    if p.extension().is_some_and(|e| e.eq_ignore_ascii_case("mcap")) {
        let beside = p.with_file_name(SUMMARY_FILE);
        if beside.is_file() {
            return Ok(beside);
        }
        anyhow::bail!(
            "{} is a recording; compare reads run folders or their summary.json, and none is beside it \
             (`newton inspect` reads a recording)",
            p.display()
        );
    }
    Ok(p.to_path_buf())
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map_or("absent".into(), |x| format!("{x:.digits$}"))
}

pub fn compare(a: &Path, b: &Path) -> Result<i32> {
    let (pa, pb) = (summary_path(a)?, summary_path(b)?);
    let (sa, sb) = (RunSummary::read(&pa)?, RunSummary::read(&pb)?);
    println!("{:<28} {:>20} {:>20}", "", pa.display(), pb.display());
    let row = |k: &str, x: String, y: String| println!("{k:<28} {x:>20} {y:>20}");
    row("run", sa.run.clone(), sb.run.clone());
    row("mode", sa.mode.clone(), sb.mode.clone());
    row("seed", sa.seed.to_string(), sb.seed.to_string());
    row("complete", sa.complete.to_string(), sb.complete.to_string());
    let (ma, mb) = (sa.metrics.as_ref(), sb.metrics.as_ref());
    row(
        "views evaluated",
        ma.map_or("-".into(), |m| m.views_evaluated.to_string()),
        mb.map_or("-".into(), |m| m.views_evaluated.to_string()),
    );
    row("PSNR (dB)", fmt(ma.and_then(|m| m.psnr), 2), fmt(mb.and_then(|m| m.psnr), 2));
    row("SSIM", fmt(ma.and_then(|m| m.ssim), 4), fmt(mb.and_then(|m| m.ssim), 4));
    row("L1 depth (m)", fmt(ma.and_then(|m| m.l1_depth), 4), fmt(mb.and_then(|m| m.l1_depth), 4));
    row("LPIPS", fmt(ma.and_then(|m| m.lpips), 4), fmt(mb.and_then(|m| m.lpips), 4));
    let topics: BTreeSet<&String> = sa.topics.keys().chain(sb.topics.keys()).collect();
    for t in topics {
        let c = |s: &RunSummary| s.topics.get(t).map_or("-".into(), |x| x.messages.to_string());
        row(t, c(&sa), c(&sb));
    }
    row("sequence gaps", sa.seq_gaps.len().to_string(), sb.seq_gaps.len().to_string());
    Ok(0)
}
