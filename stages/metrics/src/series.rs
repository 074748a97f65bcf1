//! The evaluation time series of a recorded run: one round per renderer
//! round whose views `metrics/view` evaluated (the renderer renders every
//! test view seen so far each time the trainer sends snapshots and at each
//! loop closure), stamped with its first view's stamp, and the stamps of
//! the tracker's loop closures. The report plots it; the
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
    /// Each test view's PSNR, by keyframe id.
    pub psnr_of_view: BTreeMap<u64, f64>,
}

/// The PSNR of the test views rendered both in the last round before a
/// loop closure and in the first at or after it: the closure's effect on
/// the map without the views first rendered after it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AroundClosure {
    /// Stamp and mean PSNR of those views in the round before.
    pub before: (u64, f64),
    /// The same in the round after.
    pub after: (u64, f64),
    /// How many views both rounds rendered.
    pub views: usize,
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
        // A round's views: those of one renderer round (numbered), or, in
        // recordings made before rounds were numbered, of one stamp.
        let mut by_round: BTreeMap<(u64, u64), (u64, Vec<pb::ViewMetrics>)> = BTreeMap::new();
        for m in rec.topics.get(&topics::METRICS_VIEW).map(Vec::as_slice).unwrap_or(&[]) {
            let v = topics::METRICS_VIEW.decode(m.topic, &m.payload)?;
            let key = if v.round > 0 { (v.round, 0) } else { (0, m.stamp_ns) };
            let round = by_round.entry(key).or_insert((m.stamp_ns, Vec::new()));
            round.0 = round.0.min(m.stamp_ns);
            round.1.push(v);
        }
        let mut rounds: Vec<Round> = by_round
            .into_values()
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
                    psnr_of_view: views.iter().map(|v| (v.keyframe_id, v.psnr)).collect(),
                }
            })
            .collect();
        rounds.sort_by_key(|r| r.stamp_ns);
        let mut loop_closures = Vec::new();
        for m in rec.topics.get(&topics::TRACKER_POSES).map(Vec::as_slice).unwrap_or(&[]) {
            let s = topics::TRACKER_POSES.decode(m.topic, &m.payload)?;
            if s.cause == pb::PoseUpdateCause::LoopClosure as i32 {
                loop_closures.push(m.stamp_ns);
            }
        }
        Ok(Series { rounds, loop_closures })
    }

    /// The views of the last round before `stamp_ns` and of the first at
    /// or after it that both rendered; None without such rounds or views.
    pub fn around(&self, stamp_ns: u64) -> Option<AroundClosure> {
        let before = self.rounds.iter().rev().find(|r| r.stamp_ns < stamp_ns)?;
        let after = self.rounds.iter().find(|r| r.stamp_ns >= stamp_ns)?;
        let (b, a): (Vec<f64>, Vec<f64>) =
            before.psnr_of_view.iter().filter_map(|(view, &psnr)| Some((psnr, *after.psnr_of_view.get(view)?))).unzip();
        Some(AroundClosure {
            before: (before.stamp_ns, mean_std(&b)?.0),
            after: (after.stamp_ns, mean_std(&a)?.0),
            views: b.len(),
        })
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

    /// A round of views with these PSNRs, by keyframe id.
    fn round(stamp_ns: u64, views: &[(u64, f64)]) -> Round {
        let psnr: Vec<f64> = views.iter().map(|v| v.1).collect();
        Round {
            stamp_ns,
            views: views.len(),
            psnr: mean_std(&psnr).unwrap().0,
            ssim: 0.5,
            l1_depth: None,
            psnr_of_view: views.iter().copied().collect(),
        }
    }

    #[test]
    fn statistics_and_rounds_around_a_closure() {
        assert_eq!(mean_std(&[1.0, 3.0]), Some((2.0, 1.0)));
        assert_eq!(mean_std(&[]), None);
        let rounds = vec![round(10, &[(9, 20.0)]), round(20, &[(9, 22.0), (19, 10.0)]), round(30, &[(9, 21.0)])];
        let s = Series { rounds, loop_closures: vec![20] };
        // View 19, first rendered after the closure, is left out of its effect.
        assert_eq!(s.around(20), Some(AroundClosure { before: (10, 20.0), after: (20, 22.0), views: 1 }));
        assert_eq!(s.around(5), None, "no round before");
        assert_eq!(s.around(31), None, "no round after");
        let (m, sd) = s.stat(|r| Some(r.psnr)).unwrap();
        assert!((m - 19.0).abs() < 1e-12 && (sd - (14.0f64 / 3.0).sqrt()).abs() < 1e-12, "{m} {sd}");
        assert_eq!(s.stat(|r| r.l1_depth), None);
    }

    /// `metrics/view` messages of (stamp, round, keyframe, PSNR).
    fn recording(views: &[(u64, u64, u64, f64)]) -> LoadedRecording {
        let msgs = views
            .iter()
            .enumerate()
            .map(|(seq, &(stamp_ns, round, keyframe_id, psnr))| {
                let header =
                    Some(pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, stamp_ns, ..Default::default() });
                let v = pb::ViewMetrics { header, keyframe_id, psnr, round, ..Default::default() };
                newton_dataflow::Envelope {
                    topic: topics::METRICS_VIEW.topic(),
                    seq: seq as u64,
                    stamp_ns,
                    payload: newton_msgs::encode(&v).into(),
                }
            })
            .collect();
        LoadedRecording {
            run: "test".into(),
            mode: newton_dataflow::RunMode::Lockstep,
            seed: 0,
            pipeline_toml: String::new(),
            stages: vec!["metrics".into()],
            topics: [(topics::METRICS_VIEW.topic(), msgs)].into(),
            damage: Vec::new(),
        }
    }

    #[test]
    fn a_round_is_its_numbered_views_or_in_older_recordings_one_stamp() {
        // Published view by view, 1 ns apart: one round each, at its first view's stamp.
        let s =
            Series::from_recording(&recording(&[(100, 1, 9, 20.0), (101, 1, 19, 22.0), (200, 2, 9, 24.0)])).unwrap();
        assert_eq!(s.rounds.iter().map(|r| (r.stamp_ns, r.views)).collect::<Vec<_>>(), [(100, 2), (200, 1)]);
        assert_eq!(s.rounds[0].psnr, 21.0);
        // Unnumbered (round 0): a round per stamp.
        let s =
            Series::from_recording(&recording(&[(100, 0, 9, 20.0), (100, 0, 19, 22.0), (200, 0, 9, 24.0)])).unwrap();
        assert_eq!(s.rounds.iter().map(|r| (r.stamp_ns, r.views)).collect::<Vec<_>>(), [(100, 2), (200, 1)]);
    }
}
