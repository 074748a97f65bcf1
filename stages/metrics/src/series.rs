//! The evaluation time series of a recorded run: one round per stamp at
//! which `metrics/view` messages were published (the renderer renders
//! every test view seen so far each time the trainer sends snapshots), and
//! the stamps of the tracker's loop closures. The report plots it; the
//! on-the-fly experiment (`tools/src/bin/experiment.rs`) tabulates it.

use newton_dataflow::replay::LoadedRecording;
use newton_dataflow::Result;
use newton_msgs::{pb, topics};
use std::collections::BTreeMap;

/// The means over the test views evaluated in one round.
#[derive(Debug, Clone, PartialEq)]
pub struct Round {
    pub stamp_ns: u64,
    pub views: usize,
    pub psnr: f64,
    pub ssim: f64,
    /// None when no view of the round had valid depth.
    pub l1_depth: Option<f64>,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    pub rounds: Vec<Round>,
    /// Stamps of `tracker/poses` snapshots caused by a loop closure.
    pub loop_closures: Vec<u64>,
}

/// Mean and population standard deviation.
pub fn mean_std(values: &[f64]) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    Some((mean, var.sqrt()))
}

impl Series {
    pub fn from_recording(rec: &LoadedRecording) -> Result<Series> {
        let mut by_stamp: BTreeMap<u64, Vec<pb::ViewMetrics>> = BTreeMap::new();
        for m in rec.topics.get(&topics::METRICS_VIEW).map(Vec::as_slice).unwrap_or(&[]) {
            let v: pb::ViewMetrics = newton_msgs::decode(&m.topic.name(), &m.payload)?;
            by_stamp.entry(m.stamp_ns).or_default().push(v);
        }
        let rounds = by_stamp
            .into_iter()
            .map(|(stamp_ns, views)| {
                let psnr: Vec<f64> = views.iter().map(|v| v.psnr).collect();
                let ssim: Vec<f64> = views.iter().map(|v| v.ssim).filter(|s| s.is_finite()).collect();
                let depth: Vec<f64> = views.iter().filter(|v| v.has_l1_depth).map(|v| v.l1_depth).collect();
                Round {
                    stamp_ns,
                    views: views.len(),
                    psnr: mean_std(&psnr).map_or(f64::NAN, |m| m.0),
                    ssim: mean_std(&ssim).map_or(f64::NAN, |m| m.0),
                    l1_depth: mean_std(&depth).map(|m| m.0),
                }
            })
            .collect();
        let mut loop_closures = Vec::new();
        for m in rec.topics.get(&topics::TRACKER_POSES).map(Vec::as_slice).unwrap_or(&[]) {
            let s: pb::PoseSnapshot = newton_msgs::decode(&m.topic.name(), &m.payload)?;
            if s.cause == pb::PoseUpdateCause::LoopClosure as i32 {
                loop_closures.push(m.stamp_ns);
            }
        }
        Ok(Series { rounds, loop_closures })
    }

    /// The last round before `stamp_ns` and the first at or after it.
    pub fn around(&self, stamp_ns: u64) -> (Option<&Round>, Option<&Round>) {
        let before = self.rounds.iter().rev().find(|r| r.stamp_ns < stamp_ns);
        let after = self.rounds.iter().find(|r| r.stamp_ns >= stamp_ns);
        (before, after)
    }

    /// Mean and std over the rounds of `f` (rounds where it is defined).
    pub fn stat(&self, f: impl Fn(&Round) -> Option<f64>) -> Option<(f64, f64)> {
        let v: Vec<f64> = self.rounds.iter().filter_map(f).filter(|x| x.is_finite()).collect();
        mean_std(&v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round(stamp_ns: u64, psnr: f64) -> Round {
        Round { stamp_ns, views: 1, psnr, ssim: 0.5, l1_depth: None }
    }

    #[test]
    fn statistics_and_rounds_around_a_closure() {
        assert_eq!(mean_std(&[1.0, 3.0]), Some((2.0, 1.0)));
        assert_eq!(mean_std(&[]), None);
        let s = Series { rounds: vec![round(10, 20.0), round(20, 22.0), round(30, 21.0)], loop_closures: vec![20] };
        let (b, a) = s.around(20);
        assert_eq!((b.map(|r| r.stamp_ns), a.map(|r| r.stamp_ns)), (Some(10), Some(20)));
        assert_eq!(s.around(5).0, None);
        let (m, sd) = s.stat(|r| Some(r.psnr)).unwrap();
        assert!((m - 21.0).abs() < 1e-12 && (sd - (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(s.stat(|r| r.l1_depth), None);
    }
}
