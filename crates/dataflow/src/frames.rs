//! Ingested frames a stage holds until the tracker says which became
//! keyframes. A keyframe names its frame by `ingest/frames` seq, and the
//! tracker decides frames in order, so the keyframe of seq s settles every
//! frame before s: those are dropped then. A stage that falls behind (the
//! trainer in live mode takes many frames per step) so keeps what it still
//! needs, up to a bound on memory. In live mode a keyframe may even arrive
//! before its frame (zenoh orders messages per key only): the claim waits
//! and the frame is handed over when it comes.

use crate::Envelope;
use newton_msgs::topics::INGEST_FRAMES;
use std::collections::{BTreeMap, VecDeque};

/// A [`PendingFrames`] as data (a stage's checkpoint): each frame's seq,
/// stamp and payload (all `ingest/frames`), the claims and the drop count.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SavedFrames {
    frames: Vec<(u64, u64, Vec<u8>)>,
    claims: BTreeMap<u64, u64>,
    dropped: u64,
}

/// Frames waiting for the tracker's verdict, oldest first.
#[derive(Debug)]
pub struct PendingFrames {
    frames: VecDeque<Envelope>,
    /// Keyframes whose frame has not arrived: frame seq -> keyframe id.
    claims: BTreeMap<u64, u64>,
    limit: usize,
    dropped: u64,
}

impl PendingFrames {
    /// Holds at most `limit` undecided frames (the oldest go first beyond).
    pub fn new(limit: usize) -> PendingFrames {
        PendingFrames { frames: VecDeque::new(), claims: BTreeMap::new(), limit: limit.max(1), dropped: 0 }
    }

    /// Adds a frame; returns it with its keyframe's id when a keyframe
    /// already claimed it.
    pub fn push(&mut self, frame: &Envelope) -> Option<(u64, Envelope)> {
        if let Some(keyframe) = self.claims.remove(&frame.seq) {
            return Some((keyframe, frame.clone()));
        }
        self.frames.push_back(frame.clone());
        while self.frames.len() > self.limit {
            self.frames.pop_front();
            self.dropped += 1;
            if self.dropped == 1 {
                log::warn!("more than {} ingested frames wait for the tracker; dropping the oldest (a keyframe among them will have no image)", self.limit);
            }
        }
        None
    }

    /// What it holds, to [`PendingFrames::restore`] later.
    pub fn save(&self) -> SavedFrames {
        SavedFrames {
            frames: self.frames.iter().map(|f| (f.seq, f.stamp_ns, f.payload.to_vec())).collect(),
            claims: self.claims.clone(),
            dropped: self.dropped,
        }
    }

    /// The frames [`PendingFrames::save`] saved, held up to `limit`.
    pub fn restore(limit: usize, saved: SavedFrames) -> PendingFrames {
        let frames = saved
            .frames
            .into_iter()
            .map(|(seq, stamp_ns, payload)| Envelope {
                topic: INGEST_FRAMES.topic(),
                seq,
                stamp_ns,
                payload: payload.into(),
            })
            .collect();
        PendingFrames { frames, claims: saved.claims, limit: limit.max(1), dropped: saved.dropped }
    }

    /// The frame of keyframe `keyframe` (ingest seq `seq`), if it is here:
    /// every older frame is dropped with it. If it has not come yet, a later
    /// [`PendingFrames::push`] hands it over.
    pub fn claim(&mut self, seq: u64, keyframe: u64) -> Option<Envelope> {
        while self.frames.front().is_some_and(|f| f.seq < seq) {
            self.frames.pop_front();
        }
        match self.frames.front() {
            Some(f) if f.seq == seq => self.frames.pop_front(),
            Some(_) => None, // dropped: frames of one key arrive in order
            None => {
                if self.claims.len() < self.limit {
                    self.claims.insert(seq, keyframe);
                }
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u64) -> Envelope {
        Envelope { topic: INGEST_FRAMES.topic(), seq, stamp_ns: seq, payload: vec![seq as u8].into() }
    }

    #[test]
    fn a_keyframe_settles_the_frames_before_it_and_may_come_first() {
        let mut p = PendingFrames::new(4);
        for s in 0..4 {
            assert!(p.push(&frame(s)).is_none());
        }
        assert_eq!(p.claim(2, 20).map(|f| f.seq), Some(2));
        assert_eq!(p.claim(3, 30).map(|f| f.seq), Some(3));
        // A keyframe before its frame: the frame is handed over on arrival.
        assert_eq!(p.claim(5, 50), None);
        assert!(p.push(&frame(4)).is_none());
        assert_eq!(p.push(&frame(5)).map(|(k, f)| (k, f.seq)), Some((50, 5)));
        for s in 6..12 {
            p.push(&frame(s));
        }
        assert!(p.claim(7, 70).is_none(), "beyond the bound, the oldest went");
        assert!(p.claims.is_empty(), "and is not waited for");
        assert_eq!(p.claim(9, 90).map(|f| f.seq), Some(9));
    }
}
