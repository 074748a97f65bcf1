//! The model allocator: decides which local field each keyframe belongs
//! to, and when a new field is created (DESIGN.md section 5).
//!
//! [`Allocator`] is the paper's policy as a plain struct: a
//! keyframe joins the newest model among its covisible keyframes' primary
//! models and also trains the older ones; a new model is anchored at it when
//! it is farther than `d_th` from every covisible model's anchor (or sees no
//! model), up to `max_models`. Every `test_every`-th keyframe is a held-out
//! test view. [`AllocatorStage`] adapts `tracker/*` messages to it. It knows
//! nothing about how fields are trained. [`AllocatorKind::WorldCentric`] is
//! the baseline the paper compares against: one model for everything.

use glam::DVec3;
use newton_dataflow::{Consumer, Envelope, InvalidKey, Outbox, Ports, Result, Stage, StageRole, Stateful};
use newton_msgs::{pb, topics, Topic};
use serde::Deserialize;
use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AllocatorKind {
    /// The paper's policy: many local models.
    ViewCentric,
    /// The baseline: one model anchored at the first keyframe, trained on
    /// every keyframe with its current pose.
    WorldCentric,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AllocatorConfig {
    pub kind: AllocatorKind,
    /// Distance (m) from every covisible anchor beyond which a new model starts.
    #[serde(default = "default_d_th")]
    pub d_th: f64,
    /// Cap on the number of models (the paper uses 12).
    #[serde(default = "default_max_models")]
    pub max_models: usize,
    /// Every this-many-th keyframe is a test view (never trained on).
    #[serde(default = "default_test_every")]
    pub test_every: u64,
    /// Feature propagation: a new model starts from its covisible
    /// predecessor's coarse levels and MLPs (off: from its own random
    /// initialisation; the paper's Table 4 ablation).
    #[serde(default = "default_propagation")]
    pub propagation: bool,
}

fn default_propagation() -> bool {
    true
}

fn default_d_th() -> f64 {
    0.5
}
fn default_max_models() -> usize {
    12
}
fn default_test_every() -> u64 {
    10
}

impl AllocatorConfig {
    pub fn validate(&self) -> std::result::Result<(), InvalidKey> {
        let bad = |k: &str, why: &str| Err(InvalidKey::new(format!("stages.allocator.{k}"), why));
        if self.d_th.is_nan() || self.d_th <= 0.0 {
            return bad("d_th", "must be a positive distance in metres");
        }
        if self.max_models == 0 {
            return bad("max_models", "must be at least 1");
        }
        if self.test_every < 2 {
            return bad("test_every", "must be at least 2 (or every keyframe would be held out)");
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Train,
    Test,
}

/// The decision for one keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub keyframe: u64,
    /// A model created for this keyframe: (model id, propagation source).
    pub created: Option<(u64, Option<u64>)>,
    pub primary: Option<u64>,
    pub extra: Vec<u64>,
    pub role: Role,
}

/// Everything the allocator remembers, as saved by [`Stateful::snapshot`].
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, Deserialize)]
struct State {
    /// Anchor keyframe of each model, by model id.
    anchors: Vec<u64>,
    primary: BTreeMap<u64, u64>,
    positions: BTreeMap<u64, [f64; 3]>,
}

pub struct Allocator {
    cfg: AllocatorConfig,
    state: State,
}

impl Allocator {
    pub fn new(cfg: AllocatorConfig) -> Self {
        Allocator { cfg, state: State::default() }
    }

    pub fn models(&self) -> usize {
        self.state.anchors.len()
    }

    fn anchor_distance(&self, model: u64, p: DVec3) -> f64 {
        let a = self.state.anchors[model as usize];
        self.state.positions.get(&a).map_or(f64::INFINITY, |q| DVec3::from_array(*q).distance(p))
    }

    /// Places a new keyframe at `position` seeing `covisible` keyframes.
    pub fn on_keyframe(&mut self, keyframe: u64, position: DVec3, covisible: &[u64]) -> Decision {
        self.state.positions.insert(keyframe, position.to_array());
        let role = if (keyframe + 1).is_multiple_of(self.cfg.test_every) { Role::Test } else { Role::Train };
        let seen: BTreeSet<u64> = covisible.iter().filter_map(|k| self.state.primary.get(k).copied()).collect();
        let newest = seen.iter().next_back().copied();
        if role == Role::Test {
            let primary = newest.or_else(|| self.nearest(position));
            return Decision { keyframe, created: None, primary, extra: vec![], role };
        }
        if self.cfg.kind == AllocatorKind::WorldCentric {
            let created = (self.models() == 0).then(|| {
                self.state.anchors.push(keyframe);
                (0, None)
            });
            self.state.primary.insert(keyframe, 0);
            return Decision { keyframe, created, primary: Some(0), extra: vec![], role };
        }
        let far = seen.iter().all(|&m| self.anchor_distance(m, position) > self.cfg.d_th);
        let (created, primary, extra) = if far && self.models() < self.cfg.max_models {
            let id = self.models() as u64;
            self.state.anchors.push(keyframe);
            let source = newest.filter(|_| self.cfg.propagation);
            (Some((id, source)), Some(id), seen.iter().copied().collect())
        } else if far && newest.is_none() {
            // At the cap and nothing covisible: the nearest anchor takes it.
            (None, self.nearest(position), vec![])
        } else {
            let p = newest;
            (None, p, seen.iter().copied().filter(|&m| Some(m) != p).collect())
        };
        if let Some(p) = primary {
            self.state.primary.insert(keyframe, p);
        }
        Decision { keyframe, created, primary, extra, role }
    }

    fn nearest(&self, p: DVec3) -> Option<u64> {
        (0..self.models() as u64).min_by(|&a, &b| self.anchor_distance(a, p).total_cmp(&self.anchor_distance(b, p)))
    }

    /// Takes new keyframe positions after a global pose change.
    pub fn on_poses(&mut self, poses: impl IntoIterator<Item = (u64, DVec3)>) {
        self.state.positions.extend(poses.into_iter().map(|(k, p)| (k, p.to_array())));
    }
}

pub struct AllocatorStage {
    alloc: Allocator,
}

impl AllocatorStage {
    pub fn new(cfg: &AllocatorConfig) -> Self {
        AllocatorStage { alloc: Allocator::new(cfg.clone()) }
    }

    /// Places a keyframe: a new model when no model covers it, and its
    /// assignment to one.
    fn on_keyframe(&mut self, kf: &pb::Keyframe, out: &mut Outbox) -> Result<()> {
        let pose = kf.pose.unwrap_or_default();
        let covisible: Vec<u64> = kf.covisible.iter().map(|c| c.keyframe_id).collect();
        let d = self.alloc.on_keyframe(kf.keyframe_id, DVec3::new(pose.tx, pose.ty, pose.tz), &covisible);
        if let Some((model_id, source)) = d.created {
            out.emit(topics::ALLOCATOR_MODELS, |header| pb::ModelCreated {
                header: Some(header),
                model_id,
                anchor_keyframe_id: kf.keyframe_id,
                anchor_pose: Some(pose),
                has_propagation_source: source.is_some(),
                propagation_source: source.unwrap_or(0),
            })?;
        }
        let Some(primary) = d.primary else {
            log::warn!(
                "allocator: keyframe {} has no model to join (a test view before any model exists)",
                kf.keyframe_id
            );
            return Ok(());
        };
        out.emit(topics::ALLOCATOR_ASSIGNMENT, |header| pb::Assignment {
            header: Some(header),
            keyframe_id: kf.keyframe_id,
            primary_model: primary,
            extra_models: d.extra.clone(),
            role: match d.role {
                Role::Train => pb::ViewRole::Train as i32,
                Role::Test => pb::ViewRole::Test as i32,
            },
        })
    }
}

/// What the allocator consumes and publishes.
pub fn ports() -> Ports {
    Ports {
        inputs: vec![topics::TRACKER_KEYFRAME.topic(), topics::TRACKER_POSES.topic()],
        outputs: vec![topics::ALLOCATOR_MODELS.topic(), topics::ALLOCATOR_ASSIGNMENT.topic()],
    }
}

impl Stage for AllocatorStage {
    fn name(&self) -> &str {
        "allocator"
    }

    fn inputs(&self) -> Vec<Topic> {
        ports().inputs
    }

    fn outputs(&self) -> Vec<Topic> {
        ports().outputs
    }

    fn role(&mut self) -> StageRole<'_> {
        StageRole::Consumer(self)
    }

    fn state(&mut self) -> Option<&mut dyn Stateful> {
        Some(self)
    }
}

impl Consumer for AllocatorStage {
    fn on_message(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()> {
        if let Some(snap) = msg.read(topics::TRACKER_POSES)? {
            self.alloc.on_poses(
                snap.poses.iter().filter_map(|p| p.pose.map(|q| (p.keyframe_id, DVec3::new(q.tx, q.ty, q.tz)))),
            );
            return Ok(());
        }
        if let Some(kf) = msg.read(topics::TRACKER_KEYFRAME)? {
            return self.on_keyframe(&kf, out);
        }
        Err(msg.not_an_input("allocator"))
    }
}

impl Stateful for AllocatorStage {
    fn snapshot(&self, into: &mut dyn std::io::Write) -> Result<()> {
        bincode::serialize_into(into, &self.alloc.state)
            .map_err(|e| newton_dataflow::DataflowError::stage("allocator", format!("cannot save its state: {e}")))?;
        Ok(())
    }

    fn restore_from(&mut self, from: &mut dyn std::io::Read) -> Result<()> {
        self.alloc.state = bincode::deserialize_from(from)
            .map_err(|e| newton_dataflow::DataflowError::stage("allocator", format!("cannot restore: {e}")))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn alloc(d_th: f64, max_models: usize) -> Allocator {
        Allocator::new(AllocatorConfig {
            kind: AllocatorKind::ViewCentric,
            d_th,
            max_models,
            test_every: 10,
            propagation: true,
        })
    }

    #[test]
    fn paper_policy_creates_assigns_and_holds_out() {
        let mut a = alloc(0.3, 12);
        let x = |v: f64| DVec3::new(v, 0.0, 0.0);
        let d0 = a.on_keyframe(0, x(0.0), &[]);
        assert_eq!((d0.created, d0.primary), (Some((0, None)), Some(0)));
        // Close to model 0's anchor and covisible: joins it.
        let d1 = a.on_keyframe(1, x(0.2), &[0]);
        assert_eq!((d1.created, d1.primary, d1.extra.clone()), (None, Some(0), vec![]));
        // Covisible with model 0 but 0.4 m from its anchor: model 1, seeded by 0,
        // and model 0 trains on it too.
        let d2 = a.on_keyframe(2, x(0.4), &[1, 0]);
        assert_eq!((d2.created, d2.primary, d2.extra.clone()), (Some((1, Some(0))), Some(1), vec![0]));
        // Sees keyframes of both models: the newest is primary, the older extra.
        let d3 = a.on_keyframe(3, x(0.45), &[2, 1]);
        assert_eq!((d3.created, d3.primary, d3.extra.clone()), (None, Some(1), vec![0]));
        for k in 4..9 {
            a.on_keyframe(k, x(0.45), &[3]);
        }
        let d9 = a.on_keyframe(9, x(5.0), &[]);
        assert_eq!((d9.role, d9.created), (Role::Test, None), "the tenth keyframe is a test view and creates nothing");
        assert_eq!(a.models(), 2);
        // Without propagation the same model starts from scratch.
        let mut b = Allocator::new(AllocatorConfig { propagation: false, ..a.cfg.clone() });
        b.on_keyframe(0, x(0.0), &[]);
        b.on_keyframe(1, x(0.2), &[0]);
        assert_eq!(b.on_keyframe(2, x(0.4), &[1, 0]).created, Some((1, None)));
    }

    #[test]
    fn snapshot_and_restore_continue_identically() {
        let cfg = AllocatorConfig {
            kind: AllocatorKind::ViewCentric,
            d_th: 0.3,
            max_models: 12,
            test_every: 10,
            propagation: true,
        };
        let kf = |id: u64, x: f64, cov: &[u64]| {
            let msg = pb::Keyframe {
                header: Some(pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, seq: id, ..Default::default() }),
                keyframe_id: id,
                pose: Some(pb::Pose { tx: x, qw: 1.0, ..Default::default() }),
                covisible: cov.iter().map(|&k| pb::Covisibility { keyframe_id: k, weight: 0.5 }).collect(),
                ..Default::default()
            };
            Envelope {
                topic: topics::TRACKER_KEYFRAME.topic(),
                seq: id,
                stamp_ns: id,
                payload: newton_msgs::encode(&msg).into(),
            }
        };
        let inputs: Vec<Envelope> =
            (0..12u64).map(|i| kf(i, i as f64 * 0.2, &(0..i).rev().take(1).collect::<Vec<_>>())).collect();
        let run = |stage: &mut AllocatorStage, msgs: &[Envelope], out: &mut Outbox| {
            for m in msgs {
                out.consume(m);
                stage.on_message(m, out).unwrap();
            }
        };
        let mut whole = AllocatorStage::new(&cfg);
        let mut out = Outbox::new("allocator", whole.outputs());
        run(&mut whole, &inputs, &mut out);
        let expected: Vec<_> = out.take().into_iter().map(|e| e.payload).collect();

        let mut first = AllocatorStage::new(&cfg);
        let mut out = Outbox::new("allocator", first.outputs());
        run(&mut first, &inputs[..5], &mut out);
        let saved = first.snapshot_bytes().unwrap();
        let mut second = AllocatorStage::new(&cfg);
        second.restore(&saved).unwrap();
        run(&mut second, &inputs[5..], &mut out);
        let got: Vec<_> = out.take().into_iter().map(|e| e.payload).collect();
        assert_eq!(got, expected);
        assert!(second.restore(b"not a state").is_err());
    }

    #[test]
    fn world_centric_keeps_one_model_for_every_keyframe() {
        let cfg = AllocatorConfig {
            kind: AllocatorKind::WorldCentric,
            d_th: 0.1,
            max_models: 12,
            test_every: 10,
            propagation: true,
        };
        let mut a = Allocator::new(cfg);
        let decisions: Vec<Decision> = (0..25).map(|k| a.on_keyframe(k, DVec3::new(k as f64, 0.0, 0.0), &[])).collect();
        assert_eq!(decisions[0].created, Some((0, None)));
        assert!(decisions[1..].iter().all(|d| d.created.is_none() && d.primary == Some(0) && d.extra.is_empty()));
        assert_eq!(decisions.iter().filter(|d| d.role == Role::Test).count(), 2);
        assert_eq!(a.models(), 1);
    }

    #[test]
    fn the_cap_bounds_models() {
        let mut a = alloc(0.1, 2);
        for k in 0..5 {
            a.on_keyframe(k, DVec3::new(k as f64, 0.0, 0.0), &[]);
        }
        assert_eq!(a.models(), 2);
    }
}
