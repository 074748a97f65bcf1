//! Fuzz tests: every decoder of outside input on a fixed number of seeded
//! mutations of real inputs (bounded in time too), with no panic, no hang
//! and no allocation sized by an untrusted length. Longer runs:
//! `cargo run --release -p newton-tools --bin fuzz -- --minutes 10`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use newton_tools::fuzz::{self, CountingAllocator};
use std::sync::Arc;
use std::time::Duration;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// Cases per target, and the most time one target may take here.
fn budget(target: &str) -> (u64, Duration) {
    let cases = match target {
        "protobuf" | "attachment" | "ros2-cdr" => 50_000,
        "pipeline-toml" => 20_000,
        "tum-trajectory" | "mcap-reader" => 5_000,
        "depth-image" => 3_000,
        "icl-nuim-folder" | "slambook-folder" => 3_000, // a parsed folder decodes a frame
        _ => 1_000,                                     // colour images: whole JPEG and PNG files
    };
    (cases, Duration::from_secs(8))
}

#[test]
fn no_decoder_of_outside_input_panics_hangs_or_over_allocates() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let targets = newton_tools::fuzz_targets::targets(&repo).unwrap();
    assert!(targets.len() >= 10, "{} targets", targets.len());
    // The allocator is installed: a real allocation is seen.
    fuzz::largest_allocation_since_reset();
    let probe = vec![0u8; 1 << 20];
    assert!(fuzz::largest_allocation_since_reset() >= 1 << 20 && probe.len() == 1 << 20);
    let mut failures = Vec::new();
    for t in targets {
        let (cases, time) = budget(t.name);
        let o = fuzz::run(Arc::new(t), 1, 0, cases, time);
        eprintln!("{:<16} {:>5} cases in {:.2} s", o.target, o.cases, o.elapsed.as_secs_f64());
        assert!(o.cases > 0, "{}: no case ran", o.target);
        if let Some((case, why)) = o.failure {
            failures.push(format!("{}: case {case} of seed 1: {why}", o.target));
            break;
        }
    }
    newton_tools::fuzz_targets::remove_scratch_files();
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn cases_are_reproducible_from_seed_and_number() {
    let corpus = vec![b"0123456789abcdef".to_vec(), vec![7u8; 40]];
    for case in 0..200 {
        assert_eq!(fuzz::mutate(&corpus, 5, case), fuzz::mutate(&corpus, 5, case));
    }
    let distinct: std::collections::BTreeSet<_> = (0..200).map(|c| fuzz::mutate(&corpus, 5, c)).collect();
    assert!(distinct.len() > 150, "{} distinct inputs of 200", distinct.len());
}

/// The ROS 2 corpus is made of messages ingest accepts, so mutations start
/// from inputs that reach deep into the decoders.
#[test]
fn every_ros2_corpus_message_decodes() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let targets = newton_tools::fuzz_targets::targets(&repo).unwrap();
    let ros2 = targets.iter().find(|t| t.name == "ros2-cdr").unwrap();
    for (i, m) in ros2.corpus.iter().enumerate() {
        assert!(newton_ingest::fuzzed::decode_every_way(m) > 0, "corpus message {i} decodes no way");
    }
}

/// Cases that longer runs found, kept as regressions: (target, seed, case).
const FOUND: &[(&str, u64, u64)] = &[
    ("mcap-reader", 1, 1088),  // a 117-byte file whose chunk claims 256 MiB, reserved up front
    ("depth-image", 4, 41662), // a 29-byte PNG whose header claims 118 MB of pixels
];

#[test]
fn cases_found_by_longer_runs_stay_fixed() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let targets: Vec<_> = newton_tools::fuzz_targets::targets(&repo).unwrap().into_iter().map(Arc::new).collect();
    for &(name, seed, case) in FOUND {
        let i = targets.iter().position(|t| t.name == name).unwrap();
        let o = fuzz::run(Arc::clone(&targets[i]), seed, case, 1, Duration::from_secs(60));
        assert_eq!(o.cases, 1);
        assert!(o.failure.is_none(), "{name} seed {seed} case {case}: {:?}", o.failure);
    }
    drop(targets);
    newton_tools::fuzz_targets::remove_scratch_files();
}
