//! Restarting one participant of a multi-process lockstep run: a
//! `newton stage NAME` started again after its process died goes on where
//! it was, and the others never notice more than a pause.
//!
//! The recorder is the run's store. A starting stage first asks it
//! ([`Question::Held`]) whether the run is under way: if the recorder holds
//! messages on the stage's inputs or outputs, this start is a restart. The
//! stage then restores its own newest checkpoint (or starts from nothing if
//! it died before its first), asks the recorder for every input message
//! after the ones that checkpoint had consumed ([`Question::Since`]) and
//! replays them, then goes on with what arrives. Lockstep holds the source
//! within `run.window` steps of the missing stage, so the gap is bounded;
//! the others wait for it up to `bus.presence_timeout_s`.
//!
//! What the restarted stage publishes again (every output since its
//! checkpoint) has the seqs, and by determinism the bytes, that its
//! consumers and the recorder already took: they drop such repeats, and
//! refuse a different message under a taken seq ([`crate::merge`]). So the
//! recording holds, topic by topic, the messages of an uninterrupted run.

use crate::bus::{Bus, Roster};
use crate::recorder::Recorder;
use crate::runtime::RECORDER;
use crate::{DataflowError, Envelope, Result};
use newton_msgs::{topics, Topic};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Duration;

/// A question to the recorder, on its query key.
#[derive(Debug, Serialize, Deserialize)]
enum Question {
    /// The last seq it received on each of these topics.
    Held(Vec<String>),
    /// Every message it received on each topic after the seq given
    /// (all of them for None).
    Since(Vec<(String, Option<u64>)>),
}

/// One message of a [`Question::Since`] answer.
#[derive(Serialize, Deserialize)]
struct Carried {
    topic: String,
    seq: u64,
    stamp_ns: u64,
    payload: Vec<u8>,
}

fn encode<T: Serialize>(value: &T) -> std::result::Result<Vec<u8>, String> {
    bincode::serialize(value).map_err(|e| e.to_string())
}

fn topic_named(name: &str) -> std::result::Result<Topic, String> {
    topics::by_name(name).ok_or_else(|| format!("no stage publishes topic {name}"))
}

/// The recorder's answer to a question from a restarting stage.
pub fn answer(recorder: &mut Recorder, request: &[u8]) -> std::result::Result<Vec<Vec<u8>>, String> {
    let question: Question = bincode::deserialize(request).map_err(|e| format!("not a recorder question: {e}"))?;
    match question {
        Question::Held(names) => {
            let mut held = Vec::new();
            for name in names {
                if let Some(seq) = recorder.last_seq(&topic_named(&name)?) {
                    held.push((name, seq));
                }
            }
            Ok(vec![encode(&held)?])
        }
        Question::Since(after) => {
            let after =
                after.iter().map(|(n, a)| Ok((topic_named(n)?, *a))).collect::<std::result::Result<_, String>>()?;
            let found = recorder.since(&after).map_err(|e| e.to_string())?;
            log::info!("recorder: {} recorded messages sent to a restarted stage", found.len());
            found
                .into_iter()
                .map(|m| {
                    encode(&Carried {
                        topic: m.topic.name(),
                        seq: m.seq,
                        stamp_ns: m.stamp_ns,
                        payload: m.payload.to_vec(),
                    })
                })
                .collect()
        }
    }
}

/// What the recorder of the run on `bus` holds of `topics`: the last seq
/// of each it has a message on, or None when it holds none (a fresh start:
/// the run is not under way). Waits up to `patience` for the recorder to be
/// on the bus (processes start in any order).
pub fn under_way(
    bus: &Bus,
    roster: &Roster,
    topics: &[Topic],
    patience: Duration,
) -> Result<Option<BTreeMap<Topic, u64>>> {
    // Only the recorder can tell, and the run cannot start without it: a
    // stage that took its absence for a fresh start would throw away its
    // checkpoints while a resumed recorder is still copying its file.
    if !roster.wait_for(patience, |p| p.contains(RECORDER)) {
        return Err(DataflowError::Bus(format!(
            "waited {:.0} s for the recorder to join run `{}` (bus.join_timeout_s); start it with `newton stage recorder`",
            patience.as_secs_f64(),
            bus.run()
        )));
    }
    let question = Question::Held(topics.iter().map(Topic::name).collect());
    let request = encode(&question).map_err(DataflowError::Bus)?;
    // A new session may not know the recorder's query key yet: the
    // recorder is present, so it must answer.
    for _ in 0..20 {
        if let Some(r) = bus.ask_within(RECORDER, &request, Duration::from_secs(5))?.first() {
            let seqs: Vec<(String, u64)> =
                bincode::deserialize(r).map_err(|e| DataflowError::Bus(format!("the recorder's answer: {e}")))?;
            let held: BTreeMap<Topic, u64> =
                seqs.iter().filter_map(|(name, seq)| Some((topics::by_name(name)?, *seq))).collect();
            return Ok((!held.is_empty()).then_some(held));
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    Err(DataflowError::Bus(format!(
        "the recorder of run `{}` is on the bus but does not answer on {}",
        bus.run(),
        topics::query_key(bus.run(), RECORDER)
    )))
}

/// Every message the recorder holds on the topics of `after` past the seq
/// given (all for None), in seq order per topic.
pub fn since(bus: &Bus, after: &BTreeMap<Topic, Option<u64>>) -> Result<Vec<Envelope>> {
    let question = Question::Since(after.iter().map(|(t, a)| (t.name(), *a)).collect());
    let request = encode(&question).map_err(DataflowError::Bus)?;
    let mut out = Vec::new();
    // Minutes of a large stream's frames can take a while to send.
    for r in bus.ask_within(RECORDER, &request, Duration::from_secs(300))? {
        let c: Carried =
            bincode::deserialize(&r).map_err(|e| DataflowError::Bus(format!("the recorder's answer: {e}")))?;
        let topic = topics::by_name(&c.topic)
            .ok_or_else(|| DataflowError::Bus(format!("the recorder sent a message on unknown topic {}", c.topic)))?;
        out.push(Envelope { topic, seq: c.seq, stamp_ns: c.stamp_ns, payload: c.payload.into() });
    }
    out.sort_by_key(|m| (m.topic, m.seq));
    Ok(out)
}

/// Whether `history` (from the recorder) and `live` (arrived on the bus
/// meanwhile) together hold every message after `after` on each topic up
/// to the newest live one: nothing lies between them. None when they do;
/// else the first topic with a hole and the seq missing.
pub fn hole(after: &BTreeMap<Topic, Option<u64>>, history: &[Envelope], live: &[Envelope]) -> Option<(Topic, u64)> {
    for (t, a) in after {
        let mut next = a.map_or(0, |a| a + 1);
        for m in history.iter().filter(|m| m.topic == *t) {
            if m.seq != next {
                return Some((*t, next));
            }
            next += 1;
        }
        if let Some(first) = live.iter().filter(|m| m.topic == *t).map(|m| m.seq).min() {
            if first > next {
                return Some((*t, next));
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use newton_msgs::topics::{INGEST_FRAMES, TRACKER_KEYFRAME};

    fn msg(topic: Topic, seq: u64) -> Envelope {
        Envelope { topic, seq, stamp_ns: seq, payload: Vec::new().into() }
    }

    #[test]
    fn a_hole_between_the_recorded_and_the_live_messages_is_found() {
        let after = BTreeMap::from([(INGEST_FRAMES.topic(), Some(4)), (TRACKER_KEYFRAME.topic(), None)]);
        let history =
            vec![msg(INGEST_FRAMES.topic(), 5), msg(INGEST_FRAMES.topic(), 6), msg(TRACKER_KEYFRAME.topic(), 0)];
        assert_eq!(hole(&after, &history, &[msg(INGEST_FRAMES.topic(), 7)]), None);
        assert_eq!(
            hole(&after, &history, &[msg(INGEST_FRAMES.topic(), 6), msg(INGEST_FRAMES.topic(), 7)]),
            None,
            "overlap"
        );
        assert_eq!(hole(&after, &history, &[msg(INGEST_FRAMES.topic(), 8)]), Some((INGEST_FRAMES.topic(), 7)));
        assert_eq!(hole(&after, &history[1..], &[]), Some((INGEST_FRAMES.topic(), 5)), "the recorder lacks one");
        assert_eq!(hole(&after, &[], &[msg(TRACKER_KEYFRAME.topic(), 1)]), Some((TRACKER_KEYFRAME.topic(), 0)));
    }
}
