//! Long fuzz runs of every decoder that reads outside input (the MCAP
//! reader, strict protobuf decoding of every message type, the attachment,
//! pipeline.toml, TUM trajectories, depth and colour images, ROS 2 CDR
//! messages, the text files of ICL-NUIM and slambook folders), with seeded
//! mutations: a failure prints its target, seed and case, and
//! `--seed S --case N --write FILE` writes that input for a debugger.
//!
//! `cargo run --release -p newton-tools --bin fuzz -- --minutes 10`

use anyhow::{bail, Result};
use clap::Parser;
use newton_tools::fuzz::{self, CountingAllocator};
use std::sync::Arc;
use std::time::Duration;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[derive(Parser)]
#[command(about = "Seeded mutation fuzzing of NEWTON's decoders of outside input")]
struct Args {
    /// Total time, shared equally by the targets.
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// Only this target (see --list).
    #[arg(long)]
    target: Option<String>,
    /// Seed of the mutations (cases are numbered from 0 under it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Run only this case (with --target), to reproduce a failure.
    #[arg(long)]
    case: Option<u64>,
    /// With --case: write the mutated input to this file.
    #[arg(long)]
    write: Option<std::path::PathBuf>,
    /// List the targets and their corpus sizes.
    #[arg(long)]
    list: bool,
    /// The repository root (the corpus is read from it and ../shared/data).
    #[arg(long, default_value = ".")]
    repo: std::path::PathBuf,
}

fn main() -> Result<()> {
    let result = fuzz_command(Args::parse());
    newton_tools::fuzz_targets::remove_scratch_files();
    result
}

fn fuzz_command(args: Args) -> Result<()> {
    let all = newton_tools::fuzz_targets::targets(&args.repo).map_err(anyhow::Error::msg)?;
    if args.list {
        for t in &all {
            println!(
                "{:<16} {} corpus inputs, {} bytes",
                t.name,
                t.corpus.len(),
                t.corpus.iter().map(Vec::len).sum::<usize>()
            );
        }
        return Ok(());
    }
    let chosen: Vec<_> = all.into_iter().filter(|t| args.target.as_deref().is_none_or(|n| n == t.name)).collect();
    if chosen.is_empty() {
        bail!("no target named {:?} (--list shows them)", args.target.unwrap_or_default());
    }
    if let (Some(case), [t]) = (args.case, chosen.as_slice()) {
        let input = fuzz::mutate(&t.corpus, args.seed, case);
        if let Some(path) = &args.write {
            std::fs::write(path, &input)?;
            println!("wrote case {case} of seed {} ({} bytes) to {}", args.seed, input.len(), path.display());
        }
        let t = chosen.into_iter().next().map(Arc::new).ok_or_else(|| anyhow::anyhow!("no target"))?;
        return report(&[fuzz::run(t, args.seed, case, 1, Duration::MAX)], args.seed);
    }
    if args.case.is_some() {
        bail!("--case needs --target (one target)");
    }
    let per_target = Duration::from_secs_f64(args.minutes * 60.0 / chosen.len() as f64);
    println!("{} targets, {:.1} s each, seed {}", chosen.len(), per_target.as_secs_f64(), args.seed);
    let mut outcomes = Vec::new();
    for t in chosen {
        let o = fuzz::run(Arc::new(t), args.seed, 0, u64::MAX, per_target);
        println!(
            "  {:<16} {:>9} cases in {:>6.1} s ({:>8.0}/s)  {}",
            o.target,
            o.cases,
            o.elapsed.as_secs_f64(),
            o.cases as f64 / o.elapsed.as_secs_f64().max(1e-9),
            o.failure.as_ref().map_or("ok".to_string(), |(c, why)| format!("FAILED at case {c}: {why}"))
        );
        let failed = o.failure.is_some();
        outcomes.push(o);
        if failed {
            break; // a hung worker may still hold its thread
        }
    }
    report(&outcomes, args.seed)
}

fn report(outcomes: &[fuzz::Outcome], seed: u64) -> Result<()> {
    for o in outcomes {
        if let Some((case, why)) = &o.failure {
            bail!(
                "{}: case {case} of seed {seed}: {why}\nreproduce: cargo run --release -p newton-tools --bin fuzz -- --target {} --seed {seed} --case {case} --write case.bin",
                o.target,
                o.target
            );
        }
    }
    println!("no failure in {} cases", outcomes.iter().map(|o| o.cases).sum::<u64>());
    Ok(())
}
