//! The tracker over poses given from outside: the ground truth (kind
//! `groundtruth`, optionally drifted and with simulated loop closure) or
//! another system's estimate (kind `trajectory`). It decides keyframes,
//! weighs their covisibility, simulates drift and closes simulated loops
//! (see the crate doc).

use crate::covisibility::{pose_from_bits, pose_to_bits, DepthKeyframe, SavedKeyframe};
use crate::drift::{DriftModel, DRAWS_PER_STEP};
use crate::posegraph::{close_loop, EdgeVariance};
use crate::{GroundtruthConfig, Keyframing, LoopClosure, LoopSearch, NewKeyframe, SavedKept, SavedTracker, Tracked};
use newton_geom::{Camera, Pose};

/// A keyframe the tracker keeps: depth and estimated pose, ground truth
/// (for loop detection), and the path length travelled when it was made.
#[derive(Debug, Clone, PartialEq)]
struct KeptKeyframe {
    depth: DepthKeyframe,
    gt: Option<Pose>,
    travelled: f64,
}

/// The previous tracked frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LastFrame {
    gt: Option<Pose>,
    est: Pose,
}

/// Keyframing, covisibility, simulated drift and loop closure over a
/// stream of poses (see the crate doc).
pub struct PoseKeyframer {
    keyframing: Keyframing,
    /// Kind `groundtruth`: the simulated drift and its seed...
    drift: DriftModel,
    seed: u64,
    /// ...and the simulated loop closure, when on.
    loop_search: Option<LoopSearch>,
    keyframes: Vec<KeptKeyframe>,
    last: Option<LastFrame>,
    /// Path length so far (m).
    travelled: f64,
    /// Random draws used so far (the counter of the counter-based RNG).
    draws: u64,
    /// Index of the keyframe that closed the latest loop.
    last_loop: Option<u64>,
    loops: u64,
}

impl PoseKeyframer {
    /// Kind `groundtruth`: ground-truth poses, drifted and with simulated
    /// loop closure as `cfg` says.
    pub fn groundtruth(cfg: &GroundtruthConfig) -> Self {
        PoseKeyframer {
            drift: cfg.drift(),
            seed: cfg.seed,
            loop_search: cfg.loops,
            ..PoseKeyframer::following(cfg.keyframing.clone())
        }
    }

    /// Poses another system estimated (kind `trajectory`), used as they are.
    pub fn following(keyframing: Keyframing) -> Self {
        PoseKeyframer {
            keyframing,
            drift: DriftModel { translation: 0.0, rotation: 0.0 },
            seed: 0,
            loop_search: None,
            keyframes: Vec::new(),
            last: None,
            travelled: 0.0,
            draws: 0,
            last_loop: None,
            loops: 0,
        }
    }

    pub fn keyframes(&self) -> usize {
        self.keyframes.len()
    }

    /// Loops closed so far.
    pub fn loops(&self) -> u64 {
        self.loops
    }

    /// Every keyframe's current pose, by id.
    pub fn keyframe_poses(&self) -> Vec<(u64, Pose)> {
        self.keyframes.iter().map(|k| (k.depth.id, k.depth.pose())).collect()
    }

    /// `groundtruth`: tracks a frame from its ground-truth pose (drifted
    /// when drift is on, see the crate doc).
    pub fn track_groundtruth(&mut self, gt: Pose, camera: &Camera, depth: &[f32]) -> Tracked {
        let est = match self.last {
            None => gt,
            Some(last) => {
                let prev_gt = last.gt.unwrap_or(last.est);
                let step = prev_gt.inverse().compose(&gt);
                let distance = step.translation.length();
                self.travelled += distance;
                if self.drift.is_on() {
                    let noise = self.drift.perturbation(self.seed, self.draws, distance);
                    self.draws += DRAWS_PER_STEP;
                    last.est.compose(&step).compose(&noise)
                } else {
                    gt
                }
            }
        };
        let closes = self.loop_search.is_some();
        self.observe(est, Some(gt), camera, depth, closes)
    }

    /// `trajectory`: tracks a frame whose pose another system estimated
    /// (`gt`, if the data set has it, is only kept for reference).
    pub fn track_pose(&mut self, pose: Pose, gt: Option<Pose>, camera: &Camera, depth: &[f32]) -> Tracked {
        if let Some(last) = self.last {
            self.travelled += (pose.translation - last.est.translation).length();
        }
        self.observe(pose, gt, camera, depth, false)
    }

    fn observe(&mut self, est: Pose, gt: Option<Pose>, camera: &Camera, depth: &[f32], closes: bool) -> Tracked {
        self.last = Some(LastFrame { gt, est });
        if let Some(last_kf) = self.keyframes.last() {
            let (dt, dr) = last_kf.depth.pose().distance_to(&est);
            if dt < self.keyframing.translation && dr.to_degrees() < self.keyframing.rotation_deg {
                return Tracked { pose: est, keyframe: None, loop_closure: None };
            }
        }
        let id = self.keyframes.len() as u64;
        let kf = DepthKeyframe::new(id, est, *camera, depth, self.keyframing.covisibility_stride);
        let mut covisible: Vec<(u64, f64)> = self
            .keyframes
            .iter()
            .map(|old| (old.depth.id, kf.overlap_with(&old.depth, self.keyframing.depth_tolerance)))
            .filter(|&(_, w)| w >= self.keyframing.covisibility_min && w > 0.0)
            .collect();
        covisible.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        self.keyframes.push(KeptKeyframe { depth: kf, gt, travelled: self.travelled });
        let loop_closure = if closes { self.close_loop_at(id as usize) } else { None };
        Tracked { pose: est, keyframe: Some(NewKeyframe { id, pose: est, covisible }), loop_closure }
    }

    /// The old keyframe the camera returned to at keyframe `k`, if any:
    /// (index, ground-truth distance).
    fn loop_candidate(&self, k: usize) -> Option<(usize, f64)> {
        let search = self.loop_search?;
        let gap = usize::try_from(search.min_gap).unwrap_or(usize::MAX);
        if let Some(l) = self.last_loop {
            if (k as u64) < l.saturating_add(search.min_gap) {
                return None;
            }
        }
        let here = self.keyframes.get(k)?.gt?.translation;
        let newest_old = k.checked_sub(gap)?;
        let mut best: Option<(usize, f64)> = None;
        for (j, old) in self.keyframes.iter().enumerate().take(newest_old + 1) {
            let Some(g) = old.gt else { continue };
            let d = (g.translation - here).length();
            if d <= search.radius && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((j, d));
            }
        }
        best
    }

    fn close_loop_at(&mut self, k: usize) -> Option<LoopClosure> {
        let (j, distance) = self.loop_candidate(k)?;
        let (gj, gk) = (self.keyframes[j].gt?, self.keyframes[k].gt?);
        let chain: Vec<Pose> = self.keyframes[j..=k].iter().map(|kf| kf.depth.pose()).collect();
        let (st2, sr2) = (self.drift.translation.powi(2).max(1e-8), self.drift.rotation.powi(2).max(1e-10));
        let odo_var: Vec<EdgeVariance> = self.keyframes[j..=k]
            .windows(2)
            .map(|w| {
                let ds = (w[1].travelled - w[0].travelled).max(1e-3);
                EdgeVariance { translation: st2 * ds, rotation: sr2 * ds }
            })
            .collect();
        let smallest = |f: fn(&EdgeVariance) -> f64| odo_var.iter().map(f).fold(f64::INFINITY, f64::min);
        let loop_var =
            EdgeVariance { translation: 1e-4 * smallest(|v| v.translation), rotation: 1e-4 * smallest(|v| v.rotation) };
        let measured = gj.inverse().compose(&gk);
        let c = match close_loop(&chain, &odo_var, measured, loop_var) {
            Ok(c) => c,
            Err(e) => {
                log::warn!("tracker: loop between keyframes {k} and {j} not closed: {e}");
                return None;
            }
        };
        let before = self.keyframes[k].depth.pose();
        for (kf, pose) in self.keyframes[j..=k].iter_mut().zip(&c.poses).skip(1) {
            kf.depth.set_pose(*pose);
        }
        let after = self.keyframes[k].depth.pose();
        if let Some(last) = &mut self.last {
            last.est = after;
        }
        self.last_loop = Some(k as u64);
        self.loops += 1;
        let correction = before.distance_to(&after);
        log::info!(
            "tracker: loop closed between keyframes {k} and {j} ({distance:.3} m apart); {} keyframes corrected, keyframe {k} moved {:.3} m and {:.2} deg ({} Gauss-Newton iterations)",
            k - j,
            correction.0,
            correction.1.to_degrees(),
            c.iterations
        );
        Some(LoopClosure { keyframe: k as u64, matched: j as u64, distance, correction, poses: self.keyframe_poses() })
    }
}

impl PoseKeyframer {
    /// Writes its part of the stage's saved state.
    pub(crate) fn save_state(&self, saved: &mut SavedTracker) {
        saved.keyframes = self
            .keyframes
            .iter()
            .map(|k| SavedKept {
                keyframe: SavedKeyframe::from(&k.depth),
                gt: k.gt.as_ref().map(pose_to_bits),
                travelled: k.travelled.to_bits(),
            })
            .collect();
        saved.last_gt = self.last.and_then(|l| l.gt).as_ref().map(pose_to_bits);
        saved.last_est = self.last.map(|l| pose_to_bits(&l.est));
        saved.travelled = self.travelled.to_bits();
        saved.draws = self.draws;
        saved.last_loop = self.last_loop;
        saved.loops = self.loops;
    }

    /// Takes its part of a saved state, whole or not at all.
    pub(crate) fn restore_state(&mut self, saved: SavedTracker) -> Result<(), String> {
        let pose = |b: Option<[u64; 7]>| b.map(|b| pose_from_bits(b).ok_or("a pose is malformed")).transpose();
        let mut keyframes = Vec::with_capacity(saved.keyframes.len());
        for k in saved.keyframes {
            let depth = k.keyframe.restore().ok_or("a keyframe is malformed")?;
            keyframes.push(KeptKeyframe { depth, gt: pose(k.gt)?, travelled: f64::from_bits(k.travelled) });
        }
        let last_gt = pose(saved.last_gt)?;
        let last = pose(saved.last_est)?.map(|est| LastFrame { gt: last_gt, est });
        self.keyframes = keyframes;
        self.last = last;
        self.travelled = f64::from_bits(saved.travelled);
        self.draws = saved.draws;
        self.last_loop = saved.last_loop;
        self.loops = saved.loops;
        Ok(())
    }
}
