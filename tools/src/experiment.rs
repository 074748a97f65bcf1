//! The arithmetic of the `experiment` command: what one run measured
//! ([`RunResult`], read from its recording), a method's spread across
//! generator seeds ([`Spread`]), the paired difference of two methods run
//! on the same seeds ([`Difference`]), and the paper-style tables they
//! fill ([`Table`], written as Markdown so the terminal and
//! docs/experiment/README.md show the same thing).
//!
//! A run is summarised by the means over its evaluation rounds; a table
//! cell is the mean ± sample standard deviation of those per-run means
//! across seeds. A difference is taken seed by seed (both methods saw the
//! same scene and the same tracker output), and called significant only
//! when its mean exceeds the standard deviation of the per-seed
//! differences: with one seed there is no spread and nothing is called
//! significant.

use anyhow::Result;
use newton_dataflow::replay::LoadedRecording;
use newton_metrics::Series;
use newton_msgs::{pb, topics};
use std::collections::BTreeMap;
use std::fmt::Write;

/// What one run measured.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    /// Means over the evaluation rounds.
    pub psnr: Option<f64>,
    pub ssim: Option<f64>,
    pub l1_depth: Option<f64>,
    /// PSNR of the first round at or after a loop closure minus the last
    /// round before it (over the test views both rendered), averaged over
    /// the closures that have both.
    pub closure_change: Option<f64>,
    pub rounds: usize,
    pub closures: usize,
    pub models: u64,
    /// Training iterations summed over the models (each trains
    /// `rays_per_batch` rays): the run's training compute.
    pub model_iterations: u64,
    /// ATE RMSE (m) of the final keyframe poses after Horn alignment, when
    /// the input had ground truth (the same for every method of a table:
    /// they share the tracker's output).
    pub ate: Option<f64>,
    /// The same for the keyframe poses as first published, before any loop
    /// closure moved them.
    pub ate_published: Option<f64>,
}

impl RunResult {
    pub fn from_recording(rec: &LoadedRecording) -> Result<RunResult> {
        let series = Series::from_recording(rec)?;
        let changes: Vec<f64> =
            series.loop_closures.iter().filter_map(|&t| series.around(t).map(|a| a.after.1 - a.before.1)).collect();
        let mut last_iteration: BTreeMap<u64, u64> = BTreeMap::new();
        for (topic, messages) in &rec.topics {
            if !topic.is(topics::TRAINER_PROGRESS) {
                continue;
            }
            for m in messages {
                let p: pb::TrainerProgress = newton_msgs::decode(&topic.name(), &m.payload)?;
                let it = last_iteration.entry(p.model_id).or_default();
                *it = (*it).max(p.iteration);
            }
        }
        Ok(RunResult {
            psnr: series.stat(|r| Some(r.psnr)).map(|s| s.0),
            ssim: series.stat(|r| Some(r.ssim)).map(|s| s.0),
            l1_depth: series.stat(|r| r.l1_depth).map(|s| s.0),
            closure_change: newton_metrics::mean_std(&changes).map(|s| s.0),
            rounds: series.rounds.len(),
            closures: series.loop_closures.len(),
            models: rec.topics.get(&topics::ALLOCATOR_MODELS).map_or(0, |m| m.len() as u64),
            model_iterations: last_iteration.values().sum(),
            ate: None,
            ate_published: None,
        })
    }
}

/// Mean and sample standard deviation (None below two values) of values
/// taken one per seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub sd: Option<f64>,
    pub n: usize,
}

pub fn spread(values: &[f64]) -> Option<Spread> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let sd = (n > 1).then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
    Some(Spread { mean, sd, n })
}

/// `a - b` seed by seed, over the seeds where both are defined.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Difference {
    pub spread: Spread,
    /// The mean difference exceeds the spread of the differences.
    pub significant: bool,
}

pub fn paired(a: &[Option<f64>], b: &[Option<f64>]) -> Option<Difference> {
    let d: Vec<f64> = a.iter().zip(b).filter_map(|(a, b)| Some((*a)? - (*b)?)).collect();
    let spread = spread(&d)?;
    Some(Difference { spread, significant: spread.sd.is_some_and(|sd| spread.mean.abs() > sd) })
}

/// The columns of every table: name, digits, value of a run.
type Metric = (&'static str, usize, fn(&RunResult) -> Option<f64>);

pub const METRICS: [Metric; 4] = [
    ("PSNR (dB)", 2, |r| r.psnr),
    ("SSIM", 4, |r| r.ssim),
    ("L1 depth (m)", 4, |r| r.l1_depth),
    ("PSNR change at loop closure (dB)", 2, |r| r.closure_change),
];

/// One method of a table: its runs, one per seed, in the table's seed order.
pub struct Row {
    pub label: String,
    pub runs: Vec<RunResult>,
}

/// One sequence's block of a table: methods, and the differences to show
/// (row indices `a - b`).
pub struct Table {
    pub title: String,
    pub seeds: Vec<u64>,
    pub rows: Vec<Row>,
    pub differences: Vec<(usize, usize)>,
}

fn cell(s: Option<Spread>, digits: usize, signed: bool) -> String {
    match s {
        None => "absent".into(),
        Some(Spread { mean, sd: None, .. }) if signed => format!("{mean:+.digits$}"),
        Some(Spread { mean, sd: None, .. }) => format!("{mean:.digits$}"),
        Some(Spread { mean, sd: Some(sd), .. }) if signed => format!("{mean:+.digits$} ± {sd:.digits$}"),
        Some(Spread { mean, sd: Some(sd), .. }) => format!("{mean:.digits$} ± {sd:.digits$}"),
    }
}

impl Table {
    /// The paired difference of rows `a - b` in metric `m`.
    pub fn difference(&self, a: usize, b: usize, m: &Metric) -> Option<Difference> {
        let values = |row: usize| self.rows[row].runs.iter().map(m.2).collect::<Vec<_>>();
        paired(&values(a), &values(b))
    }

    /// Markdown: a row per method (mean ± std across seeds, the PSNR of
    /// each seed, the runs' rounds, loop closures and models), then a row
    /// per difference.
    pub fn markdown(&self) -> String {
        let mm = |f: fn(&RunResult) -> Option<f64>| {
            let v: Vec<f64> =
                self.rows.first().map_or(vec![], |r| r.runs.iter().filter_map(f).map(|x| x * 1e3).collect());
            spread(&v).map(|a| cell(Some(a), 1, false))
        };
        let ate = match (mm(|r| r.ate), mm(|r| r.ate_published)) {
            (Some(a), Some(p)) => format!("; keyframe ATE after Horn alignment {a} mm, as first published {p} mm"),
            (Some(a), None) => format!("; keyframe ATE after Horn alignment {a} mm"),
            _ => String::new(),
        };
        let mut s = format!("**{}** (seeds {}{ate})\n\n", self.title, join(&self.seeds, ", "));
        let names: Vec<&str> = METRICS.iter().map(|m| m.0).collect();
        let _ = writeln!(s, "| method | {} | PSNR per seed | rounds | closures | models |", names.join(" | "));
        let _ = writeln!(s, "|---|{}---|---|---|---|", "---|".repeat(METRICS.len()));
        for row in &self.rows {
            let cells: Vec<String> = METRICS
                .iter()
                .map(|m| {
                    cell(spread(&row.runs.iter().filter_map(m.2).collect::<Vec<_>>()), m.1, m.0.contains("change"))
                })
                .collect();
            let per_seed: Vec<String> =
                row.runs.iter().map(|r| r.psnr.map_or("absent".into(), |p| format!("{p:.2}"))).collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} |",
                row.label,
                cells.join(" | "),
                per_seed.join(" / "),
                join(&row.runs.iter().map(|r| r.rounds).collect::<Vec<_>>(), "/"),
                join(&row.runs.iter().map(|r| r.closures).collect::<Vec<_>>(), "/"),
                join(&row.runs.iter().map(|r| r.models).collect::<Vec<_>>(), "/"),
            );
        }
        for &(a, b) in &self.differences {
            let cells: Vec<String> = METRICS
                .iter()
                .map(|m| match self.difference(a, b, m) {
                    None => "absent".into(),
                    Some(d) => {
                        let mark = if d.significant { " **beyond spread**" } else { "" };
                        format!("{}{mark}", cell(Some(d.spread), m.1, true))
                    }
                })
                .collect();
            let _ =
                writeln!(s, "| *{} − {}* | {} | | | | |", self.rows[a].label, self.rows[b].label, cells.join(" | "));
        }
        s
    }
}

fn join<T: std::fmt::Display>(v: &[T], sep: &str) -> String {
    v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(sep)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(psnr: f64) -> RunResult {
        RunResult {
            psnr: Some(psnr),
            ssim: Some(0.5),
            l1_depth: None,
            closure_change: Some(psnr / 100.0),
            rounds: 3,
            closures: 1,
            models: 2,
            model_iterations: 10,
            ate: Some(psnr / 1000.0),
            ate_published: Some(0.05),
        }
    }

    #[test]
    fn spread_is_the_sample_standard_deviation() {
        assert_eq!(spread(&[]), None);
        assert_eq!(spread(&[2.0]), Some(Spread { mean: 2.0, sd: None, n: 1 }));
        let s = spread(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!((s.mean, s.sd, s.n), (2.0, Some(1.0), 3));
    }

    #[test]
    fn a_difference_is_significant_only_beyond_the_spread_of_the_pairs() {
        // The seeds differ by 10 dB, the methods by 1 +- 0.1: significant,
        // though each method's own spread is far larger than the difference.
        let a = [Some(21.0), Some(31.1), Some(25.9)];
        let b = [Some(20.0), Some(30.0), Some(25.0)];
        let d = paired(&a, &b).unwrap();
        assert!((d.spread.mean - 1.0).abs() < 1e-9 && d.significant, "{d:?}");
        // Differences of both signs: within the spread.
        let d = paired(&[Some(21.0), Some(29.0), Some(25.5)], &b).unwrap();
        assert!(!d.significant, "{d:?}");
        // One seed: no spread, never significant; undefined pairs skipped.
        let d = paired(&[Some(30.0), None], &[Some(20.0), Some(1.0)]).unwrap();
        assert_eq!((d.spread.n, d.significant), (1, false));
        assert_eq!(paired(&[None], &[Some(1.0)]), None);
    }

    #[test]
    fn the_table_shows_each_method_and_the_marked_difference() {
        let t = Table {
            title: "room".into(),
            seeds: vec![1, 2, 3],
            rows: vec![
                Row { label: "A".into(), runs: vec![run(21.0), run(31.1), run(25.9)] },
                Row { label: "B".into(), runs: vec![run(20.0), run(30.0), run(25.0)] },
            ],
            differences: vec![(0, 1)],
        };
        let md = t.markdown();
        assert!(md.starts_with("**room** (seeds 1, 2, 3; keyframe ATE after Horn alignment 26.0 ± 5.1 mm, as first published 50.0 ± 0.0 mm)"), "{md}");
        assert!(md.contains("| A | 26.00 ± 5.05 | 0.5000 ± 0.0000 | absent | +0.26 ± 0.05 | 21.00 / 31.10 / 25.90 | 3/3/3 | 1/1/1 | 2/2/2 |"), "{md}");
        assert!(md.contains("| *A − B* | +1.00 ± 0.10 **beyond spread** |"), "{md}");
    }
}
