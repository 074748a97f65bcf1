//! Kind `external`: keyframes and pose snapshots another process (a SLAM
//! system's bridge) publishes on `external/keyframe` and `external/poses`,
//! checked and republished as the tracker's own. It tracks no frame.

use newton_dataflow::{DataflowError, Envelope, Outbox, Result};
use newton_msgs::{foxglove_msgs, pb, topics};

/// The forwarder: the next keyframe id it accepts.
#[derive(Debug, Default)]
pub(crate) struct External {
    pub next: u64,
}

impl External {
    /// Checks and republishes one message of the other process.
    pub(crate) fn forward(&mut self, msg: &Envelope, out: &mut Outbox) -> Result<()> {
        forward_external(msg, &mut self.next, out)
    }
}

/// A pose from another process: finite, with a unit quaternion.
fn valid_pose(p: Option<&pb::Pose>) -> std::result::Result<pb::Pose, String> {
    let p = p.ok_or("no pose")?;
    let v = p.to_array();
    let norm = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt();
    if v.iter().any(|x| !x.is_finite()) || (norm - 1.0).abs() > 1e-3 {
        return Err(format!("pose {v:?} is not finite or its quaternion is not unit length"));
    }
    Ok(*p)
}

/// Kind `external`: checks a keyframe or pose snapshot from another process
/// (strict decoding, consecutive keyframe ids from 0, covisible keyframes
/// that exist with weights in [0, 1], valid poses, snapshots of known
/// keyframes only) and republishes it as this stage's own.
fn forward_external(msg: &Envelope, next: &mut u64, out: &mut Outbox) -> Result<()> {
    let name = msg.topic.name();
    let bad = |why: String| DataflowError::stage("tracker", format!("{name} seq {}: {why}", msg.seq));
    if let Some(k) = msg.read(topics::EXTERNAL_KEYFRAME)? {
        if k.keyframe_id != *next {
            return Err(bad(format!(
                "keyframe id {}, expected {} (ids must be consecutive from 0)",
                k.keyframe_id, next
            )));
        }
        let pose = valid_pose(k.pose.as_ref()).map_err(&bad)?;
        if let Some(c) = k.covisible.iter().find(|c| c.keyframe_id >= k.keyframe_id || !(0.0..=1.0).contains(&c.weight))
        {
            return Err(bad(format!(
                "covisible keyframe {} with weight {} (must be an older keyframe, weight in [0, 1])",
                c.keyframe_id, c.weight
            )));
        }
        *next += 1;
        out.emit(topics::TRACKER_KEYFRAME, |header| pb::Keyframe { header: Some(header), ..k.clone() })?;
        out.emit_plain(topics::TRACKER_CAMERA, &foxglove_msgs::pose_in_world(out.clock(), &pose))?;
        let keyframes = *next;
        return out.emit(topics::TRACKER_STATUS, |header| pb::TrackerStatus {
            header: Some(header),
            frames_tracked: keyframes,
            keyframes,
            frame_index: k.frame_index,
            is_keyframe: true,
        });
    }
    let Some(snap) = msg.read(topics::EXTERNAL_POSES)? else { return Err(msg.not_an_input("tracker")) };
    for kp in &snap.poses {
        if kp.keyframe_id >= *next {
            return Err(bad(format!("snapshot names keyframe {}, which was never published", kp.keyframe_id)));
        }
        valid_pose(kp.pose.as_ref()).map_err(&bad)?;
    }
    out.emit(topics::TRACKER_POSES, |header| pb::PoseSnapshot { header: Some(header), ..snap })
}
