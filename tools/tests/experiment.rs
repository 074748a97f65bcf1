//! The `experiment` command end to end on the embedded room with small
//! fields: the runs it makes, the equal-compute baseline's rays, the
//! tables, the docs page, and a second invocation that re-derives the same
//! tables from the recordings without training again.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

fn experiment(out: &Path) -> Output {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_experiment"));
    cmd.current_dir(repo).arg("--out").arg(out).arg("--docs").arg(out.join("docs/room.md"));
    cmd.args(["--sequences", "room", "--seeds", "1", "--tables", "onthefly,propagation", "--trackers", "drift"]);
    for s in [
        "stages.trainer.profile=small",
        "stages.trainer.iterations_per_step=1",
        "stages.trainer.rays_per_batch=128",
        "stages.trainer.samples=8",
        "stages.trainer.proposal_samples=16",
    ] {
        cmd.args(["--set", s]);
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn row<'a>(tables: &'a str, label: &str) -> Vec<&'a str> {
    let line = tables.lines().find(|l| l.starts_with(&format!("| {label} |"))).unwrap_or_else(|| panic!("{tables}"));
    line.split('|').map(str::trim).filter(|c| !c.is_empty()).collect()
}

#[test]
fn the_experiment_tabulates_its_runs_and_re_derives_them_from_the_recordings() {
    let dir = tempfile::tempdir().unwrap();
    let first = experiment(dir.path());
    let tables = String::from_utf8(first.stdout).unwrap();
    let stderr = String::from_utf8_lossy(&first.stderr);
    assert!(!stderr.contains("reusing"), "{stderr}");
    assert!(stderr.contains("[4/4] room seed 1 drift no-propagation: running"), "{stderr}");

    // Each method is a row with measured values (one seed: no spread) and
    // at least one evaluation round; the view-centric map has its models.
    for label in ["view-centric", "world-centric", "world-centric, equal compute", "without propagation"] {
        let cells = row(&tables, label);
        let psnr: f64 = cells[1].parse().unwrap_or_else(|_| panic!("{label}: {cells:?}"));
        assert!(psnr > 10.0 && psnr < 60.0, "{label}: {cells:?}");
        assert!(cells[6].parse::<usize>().unwrap() > 0, "{label} rounds: {cells:?}");
    }
    assert!(row(&tables, "view-centric")[8].parse::<u64>().unwrap() > 1, "{tables}");
    assert_eq!(row(&tables, "world-centric")[8], "1", "{tables}");
    assert!(tables.contains("one seed, so no spread"), "{tables}");
    assert!(tables.contains("(seeds 1; keyframe ATE after Horn alignment "), "{tables}");
    assert!(!tables.contains("beyond spread"), "one seed is never significant: {tables}");

    // The equal-compute baseline trains its one model on more rays: the
    // view-centric map trains more than one model an iteration.
    let made = std::fs::read_to_string(dir.path().join("room/seed1/drift/world-centric-equal-compute/experiment.json"))
        .unwrap();
    let record: serde_json::Value = serde_json::from_str(&made).unwrap();
    let rays: usize = record["args"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|a| a.as_str()?.strip_prefix("stages.trainer.rays_per_batch="))
        .next_back()
        .unwrap()
        .parse()
        .unwrap();
    assert!(rays > 128 && rays <= 3 * 128, "{rays}");

    let docs = std::fs::read_to_string(dir.path().join("docs/room.md")).unwrap();
    let view_row = tables.lines().find(|l| l.starts_with("| view-centric |")).unwrap();
    assert!(docs.contains(view_row), "{docs}");
    assert!(dir.path().join("docs/room_view_centric_psnr.png").exists());

    // Again: every run is reused and the tables are the same.
    let second = experiment(dir.path());
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert_eq!(stderr.matches("reusing").count(), 4, "{stderr}");
    assert!(!stderr.contains("$ "), "nothing runs again: {stderr}");
    assert_eq!(String::from_utf8(second.stdout).unwrap(), tables);
}
