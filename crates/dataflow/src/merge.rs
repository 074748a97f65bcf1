//! Input merging: turns messages arriving on several topics, in any
//! interleaving, into the deterministic sequence of steps a stage processes.
//!
//! Each input topic keeps a FIFO (messages of one topic arrive in seq
//! order; gaps are detected and reported). In lockstep mode a step is every
//! buffered message with the smallest stamp `s`, released only once every
//! upstream stage's watermark is *effective* at or past `s` (effective: the
//! messages the watermark says were published before it have all arrived,
//! since zenoh does not order messages across keys). In live mode a step is
//! everything buffered. Either way a step is sorted by (stamp, topic order,
//! seq), which is also how replay rebuilds a step from its recorded cut.
//!
//! Workers of a split stage (`trainer.1`, `trainer.2`) read each other's
//! hand-offs: a cycle, which would deadlock if each waited for the other's
//! watermark at the same stamp. So a peer's messages join the consumer's
//! *next* step: a step at stamp `s` waits for its peers only up to the
//! consumer's previous step, and takes what they published there.

use crate::{DataflowError, Envelope, Result};
use newton_msgs::{pb, topics, Topic};
use std::collections::{BTreeMap, BTreeSet, VecDeque};

/// A missing range of sequence numbers on a topic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Gap {
    pub topic: String,
    pub expected: u64,
    pub got: u64,
}

#[derive(Default)]
struct Upstream {
    /// Watermarks received but not yet effective, in order.
    pending: VecDeque<(u64, bool, Vec<pb::TopicSeq>)>,
    through: Option<u64>,
    finished: bool,
    /// Its finished watermark's count of every topic's messages, once
    /// taken: nothing past them can come from the producer.
    ended: Option<(u64, Vec<pb::TopicSeq>)>,
}

pub struct Merger {
    buffers: BTreeMap<Topic, VecDeque<Envelope>>,
    last_seq: BTreeMap<Topic, u64>,
    /// Keyed by producer (`tracker`, `trainer.2`).
    upstream: BTreeMap<String, Upstream>,
    /// Producers that are other workers of the consuming stage.
    peers: BTreeSet<String>,
    /// Stamp of the latest step taken.
    last_step: Option<u64>,
    /// Finished watermarks: consumed last, outside the stamp order.
    finals: Vec<Envelope>,
    gaps: Vec<Gap>,
    /// (seq, CRC-32 of the payload) of each topic's latest messages, to
    /// tell a repeat from a different message with a taken seq.
    recent: BTreeMap<Topic, VecDeque<(u64, u32)>>,
}

/// How many of a topic's latest messages a repeat is checked against.
pub(crate) const RECENT_PER_TOPIC: usize = 256;

/// A message's header must name the topic's producer and carry the seq and
/// stamp of its attachment.
fn check_header(msg: &Envelope) -> Result<()> {
    if !msg.topic.has_header {
        return Ok(());
    }
    let name = msg.topic.name();
    // Undecodable bytes carry no seq of their own: name the attachment's.
    let h = newton_msgs::codec::decode_header(&name, &msg.payload)
        .map_err(|e| newton_msgs::codec::DecodeError { seq: e.seq.or(Some(msg.seq)), ..e })?;
    let producer = msg.topic.producer();
    let why = if h.stage != producer {
        format!("its header names stage `{}`", h.stage)
    } else if h.seq != msg.seq {
        format!("its header has seq {}, its attachment {}", h.seq, msg.seq)
    } else if h.stamp_ns != msg.stamp_ns {
        format!("its header is stamped {} ns, its attachment {} ns", h.stamp_ns, msg.stamp_ns)
    } else {
        return Ok(());
    };
    Err(DataflowError::Stage {
        stage: producer,
        reason: format!("message seq {} on {name} is refused: {why} (a forged or broken publisher)", msg.seq),
    })
}

impl Merger {
    /// `inputs`: the data topics consumed; their stages' watermarks are
    /// consumed as well.
    pub fn new(inputs: &[Topic]) -> Self {
        let mut buffers = BTreeMap::new();
        let mut upstream = BTreeMap::new();
        for t in inputs {
            buffers.insert(*t, VecDeque::new());
            if let Some(w) = t.producer_watermark() {
                buffers.insert(w, VecDeque::new());
                upstream.insert(w.producer(), Upstream::default());
            }
        }
        Merger {
            buffers,
            last_seq: BTreeMap::new(),
            upstream,
            peers: BTreeSet::new(),
            last_step: None,
            finals: Vec::new(),
            gaps: Vec::new(),
            recent: BTreeMap::new(),
        }
    }

    /// Goes on after a step at `stamp` in which `consumed` (topic, last
    /// seq) had been taken (a resumed run): each topic's next seq follows
    /// its last one, and every upstream is through `stamp`.
    pub fn resume_after(mut self, consumed: &BTreeMap<Topic, u64>, stamp: u64) -> Self {
        for (t, &seq) in consumed {
            if self.buffers.contains_key(t) {
                self.last_seq.insert(*t, seq);
            }
        }
        for up in self.upstream.values_mut() {
            up.through = Some(stamp);
        }
        self.last_step = Some(stamp);
        self
    }

    /// Remembers seq `seq` of `topic`, whose payload has CRC-32 `digest`, as
    /// taken (a resumed recorder's copy of what it had written, in each
    /// topic's seq order), so a repeat of it later is checked against it.
    pub fn remember(&mut self, topic: Topic, seq: u64, digest: u32) {
        let recent = self.recent.entry(topic).or_default();
        if recent.len() == RECENT_PER_TOPIC {
            recent.pop_front();
        }
        recent.push_back((seq, digest));
    }

    /// Marks the inputs that come from other workers of `consumer`'s stage
    /// (`trainer.2` for `trainer.1`) as peers (see the module notes).
    pub fn consumed_by(mut self, consumer: &str) -> Self {
        if let Some((stage, k)) = topics::split_instance(consumer) {
            self.peers =
                self.buffers.keys().filter(|t| t.stage == stage && t.instance != k).map(|t| t.producer()).collect();
        }
        self
    }

    fn is_peer(&self, t: &Topic) -> bool {
        !self.peers.is_empty() && self.peers.contains(&t.producer())
    }

    /// Whether every peer's watermark is effective through `stamp`.
    fn peers_through(&self, stamp: u64) -> bool {
        self.peers
            .iter()
            .all(|p| self.upstream.get(p).is_none_or(|u| u.finished || u.through.is_some_and(|t| t >= stamp)))
    }

    /// The last seq received on `topic` (None: nothing yet).
    pub fn last_seq(&self, topic: &Topic) -> Option<u64> {
        self.last_seq.get(topic).copied()
    }

    /// The messages received but not yet taken, finished watermarks included.
    pub fn held(&self) -> impl Iterator<Item = &Envelope> {
        self.buffers.values().flatten().chain(&self.finals)
    }

    /// Every topic to subscribe to: the inputs and their watermarks.
    pub fn subscriptions(&self) -> Vec<Topic> {
        self.buffers.keys().copied().collect()
    }

    /// Takes the gaps detected since the last call.
    pub fn take_gaps(&mut self) -> Vec<Gap> {
        std::mem::take(&mut self.gaps)
    }

    /// Adds an arrived message. Repeats of a message are dropped; gaps are
    /// recorded. A message whose header disagrees with its topic or its
    /// (seq, stamp) attachment, or a second, different message with a seq
    /// already taken, is an error naming the topic: a forged or broken
    /// publisher, never a silent win.
    pub fn push(&mut self, msg: Envelope) -> Result<()> {
        if !self.buffers.contains_key(&msg.topic) {
            return Ok(()); // not ours (a wildcard subscription)
        }
        check_header(&msg)?;
        let expected = self.last_seq.get(&msg.topic).map_or(0, |s| s + 1);
        let digest = crc32fast::hash(&msg.payload);
        let recent = self.recent.entry(msg.topic).or_default();
        if msg.seq < expected {
            // One publisher's messages on a key arrive in order: an earlier
            // seq is a repeat, or another publisher on the same topic.
            let conflict = match recent.iter().find(|(seq, _)| *seq == msg.seq) {
                Some(&(_, d)) => (d != digest).then_some("two different messages with"),
                None => {
                    recent.front().is_some_and(|&(oldest, _)| msg.seq > oldest).then_some("a message after a later")
                }
            };
            return match conflict {
                Some(what) => Err(DataflowError::Stage {
                    stage: msg.topic.producer(),
                    reason: format!(
                        "{what} seq {} on {}: a second publisher on its topic (forged, or a stage started twice)",
                        msg.seq,
                        msg.topic.name()
                    ),
                }),
                None => Ok(()),
            };
        }
        // Messages published before the finished watermark may still come
        // (zenoh orders one key, not several): none past what it counted.
        let producer = msg.topic.producer();
        if let Some((wm_seq, counted)) = self.upstream.get(&producer).and_then(|u| u.ended.as_ref()) {
            let name = msg.topic.name();
            if !counted.iter().any(|c| c.topic == name && c.seq >= msg.seq) || msg.topic.is_watermark() {
                let wm_topic = topics::watermark_of(&producer).map_or(String::new(), |t| t.name());
                return Err(DataflowError::Stage {
                    stage: producer,
                    reason: format!(
                        "seq {} on {name} is past the finished watermark seq {wm_seq} on {wm_topic}: a second publisher on its topics (one of the two is forged, or a stage started twice)",
                        msg.seq
                    ),
                });
            }
        }
        if recent.len() == RECENT_PER_TOPIC {
            recent.pop_front();
        }
        recent.push_back((msg.seq, digest));
        if msg.seq > expected {
            self.gaps.push(Gap { topic: msg.topic.name(), expected, got: msg.seq });
        }
        self.last_seq.insert(msg.topic, msg.seq);
        let mut finished = false;
        if msg.topic.is_watermark() {
            let w: pb::Watermark = newton_msgs::decode(&msg.topic.name(), &msg.payload)?;
            finished = w.finished;
            if finished {
                self.check_finished(&msg, &w.produced)?;
            }
            if let Some(up) = self.upstream.get_mut(&msg.topic.producer()) {
                if finished {
                    up.ended = Some((msg.seq, w.produced.clone()));
                }
                up.pending.push_back((w.through_stamp_ns, w.finished, w.produced));
            }
        }
        // A finished watermark shares the stamp of its stage's last step, so
        // it cannot join a step: it is consumed at the very end. A peer's may
        // come before or after this stage ends, so it is never consumed.
        if finished && self.is_peer(&msg.topic) {
            self.settle();
            return Ok(());
        }
        if finished {
            self.finals.push(msg);
        } else if let Some(buf) = self.buffers.get_mut(&msg.topic) {
            buf.push_back(msg);
        }
        self.settle();
        Ok(())
    }

    /// A finished watermark is its stage's last message, so it counts every
    /// message of its stage taken here: one that leaves some out (a forger
    /// that knows the topics but not the stream, or a broken stage) would
    /// end this stage's input early, and is refused.
    fn check_finished(&self, wm: &Envelope, produced: &[pb::TopicSeq]) -> Result<()> {
        let producer = wm.topic.producer();
        // A stage's finished watermark is never its first (the runtime
        // closes a step before it when there was none), so it counts the
        // watermark before it.
        let wm_name = wm.topic.name();
        let before = produced.iter().find(|p| p.topic == wm_name).map(|p| p.seq);
        if wm.seq == 0 || before != Some(wm.seq - 1) {
            return Err(DataflowError::Stage {
                stage: producer,
                reason: format!(
                    "finished watermark seq {} on {wm_name} does not count its stage's watermark before it (forged, or a broken publisher)",
                    wm.seq
                ),
            });
        }
        for (topic, &taken) in self.last_seq.iter().filter(|(t, _)| t.producer() == producer && **t != wm.topic) {
            let name = topic.name();
            let counted = produced.iter().find(|p| p.topic == name).map(|p| p.seq);
            if counted.is_none_or(|c| c < taken) {
                let said = counted.map_or("nothing".to_string(), |c| format!("seq {c}"));
                return Err(DataflowError::Stage {
                    stage: producer,
                    reason: format!(
                        "finished watermark seq {} on {} says {name} ended at {said}, but seq {taken} arrived (forged, or a broken publisher)",
                        wm.seq,
                        wm.topic.name()
                    ),
                });
            }
        }
        Ok(())
    }

    /// Promotes pending watermarks whose announced messages have arrived.
    fn settle(&mut self) {
        for up in self.upstream.values_mut() {
            while let Some((through, finished, produced)) = up.pending.front() {
                let arrived = produced.iter().all(|p| match topics::by_name(&p.topic) {
                    Some(t) if self.buffers.contains_key(&t) => self.last_seq.get(&t).is_some_and(|&s| s >= p.seq),
                    _ => true, // a topic we do not read
                });
                if !arrived {
                    break;
                }
                up.through = Some(up.through.map_or(*through, |t| t.max(*through)));
                up.finished |= *finished;
                up.pending.pop_front();
            }
        }
    }

    /// The time every upstream but the peers has promised to be done with
    /// (None: not yet).
    fn horizon(&self) -> Option<u64> {
        self.upstream
            .iter()
            .filter(|(p, _)| !self.peers.contains(*p))
            .map(|(_, u)| if u.finished { Some(u64::MAX) } else { u.through })
            .try_fold(u64::MAX, |acc, t| t.map(|t| acc.min(t)))
    }

    /// Lockstep: the next complete step, if its stamp is safe to process.
    pub fn next_lockstep(&mut self) -> Option<Vec<Envelope>> {
        let stamp = self
            .buffers
            .iter()
            .filter(|(t, _)| !self.is_peer(t))
            .filter_map(|(_, b)| b.front())
            .map(|m| m.stamp_ns)
            .min()?;
        if stamp > self.horizon()? || self.last_step.is_some_and(|last| !self.peers_through(last)) {
            return None;
        }
        let peers = std::mem::take(&mut self.peers);
        let mut step = Vec::new();
        for (t, buf) in self.buffers.iter_mut() {
            // A peer's messages of earlier steps; the others' of this stamp.
            let joins =
                |m: &Envelope| if peers.contains(&t.producer()) { m.stamp_ns < stamp } else { m.stamp_ns == stamp };
            while buf.front().is_some_and(joins) {
                step.extend(buf.pop_front());
            }
        }
        self.peers = peers;
        self.last_step = Some(stamp);
        step.sort_by_key(Envelope::order_key);
        Some(step)
    }

    /// Live: everything buffered, as one step.
    pub fn next_live(&mut self) -> Option<Vec<Envelope>> {
        let mut step: Vec<Envelope> = self.buffers.values_mut().flat_map(|b| b.drain(..)).collect();
        if step.is_empty() {
            return None;
        }
        step.sort_by_key(Envelope::order_key);
        self.last_step = step.iter().map(|m| m.stamp_ns).max().max(self.last_step);
        Some(step)
    }

    /// The last messages a stage consumes, right before it finishes: what
    /// its peers published in its last step, then the finished watermarks
    /// of the upstream stages, in topic order.
    pub fn take_finals(&mut self) -> Vec<Envelope> {
        let mut f: Vec<Envelope> = self.buffers.values_mut().flat_map(|b| b.drain(..)).collect();
        f.sort_by_key(Envelope::order_key);
        let mut finished = std::mem::take(&mut self.finals);
        finished.sort_by_key(|m| (m.topic.order, m.topic.instance, m.seq));
        f.extend(finished);
        f
    }

    /// True once every upstream has finished and nothing is left to process
    /// (but what the peers published in the last step, see `take_finals`).
    pub fn done(&self) -> bool {
        let upstream_done = self.upstream.iter().filter(|(p, _)| !self.peers.contains(*p)).all(|(_, u)| u.finished);
        let peers_done = self.last_step.is_none_or(|last| self.peers_through(last));
        let drained = self.buffers.iter().filter(|(t, _)| !self.is_peer(t)).all(|(_, b)| b.is_empty());
        upstream_done && peers_done && drained
    }

    /// The producers whose final watermark has arrived, and those whose
    /// has not, in name order.
    pub fn finished_producers(&self) -> (Vec<String>, Vec<String>) {
        let (done, open): (Vec<_>, Vec<_>) = self.upstream.iter().partition(|(_, u)| u.finished);
        (done.into_iter().map(|(p, _)| p.clone()).collect(), open.into_iter().map(|(p, _)| p.clone()).collect())
    }

    /// Messages buffered, over all topics.
    #[cfg(test)]
    fn buffered(&self) -> usize {
        self.buffers.values().map(|b| b.len()).sum()
    }
}

/// Replay: the steps a stage took, rebuilt from the causal cuts of its
/// recorded watermarks. `inputs` holds every recorded message of each input
/// topic in seq order. Returns (step messages, finished) per watermark that
/// ends a step (not the partial ones inside a step).
pub fn steps_from_cuts(
    watermarks: &[pb::Watermark],
    inputs: &BTreeMap<Topic, Vec<Envelope>>,
) -> Result<Vec<(Vec<Envelope>, bool)>> {
    let mut done: BTreeMap<Topic, usize> = BTreeMap::new();
    let mut steps = Vec::with_capacity(watermarks.len());
    for w in watermarks.iter().filter(|w| !w.partial) {
        let header = w.header.clone().unwrap_or_default();
        let mut step = Vec::new();
        for cut in &header.consumed {
            let topic = topics::by_name(&cut.topic).ok_or_else(|| {
                DataflowError::Config(format!("watermark seq {} names unknown topic {}", header.seq, cut.topic))
            })?;
            let msgs = inputs.get(&topic).map(Vec::as_slice).unwrap_or(&[]);
            let from = done.get(&topic).copied().unwrap_or(0);
            let upto = msgs.partition_point(|m| m.seq <= cut.seq);
            if upto == 0 || msgs[upto - 1].seq != cut.seq {
                return Err(DataflowError::Config(format!(
                    "the recording lacks {} seq {} (consumed by watermark seq {}): it is damaged or incomplete",
                    cut.topic, cut.seq, header.seq
                )));
            }
            if upto > from {
                step.extend_from_slice(&msgs[from..upto]);
            }
            done.insert(topic, upto.max(from));
        }
        step.sort_by_key(Envelope::order_key);
        steps.push((step, w.finished));
    }
    Ok(steps)
}

/// Messages for tests: watermarks and data messages with headers.
#[cfg(test)]
pub(crate) mod test_messages {
    use super::*;
    use newton_msgs::topics::*;

    pub(crate) fn wm(stage: &str, seq: u64, through: u64, finished: bool, produced: Vec<(Topic, u64)>) -> Envelope {
        let topic = watermark_of(stage).unwrap();
        let w = pb::Watermark {
            header: Some(pb::Header {
                schema_version: newton_msgs::SCHEMA_VERSION,
                stage: stage.into(),
                seq,
                stamp_ns: through,
                consumed: vec![],
            }),
            through_stamp_ns: through,
            finished,
            produced: produced.into_iter().map(|(t, s)| pb::TopicSeq { topic: t.name(), seq: s }).collect(),
            partial: false,
        };
        // A real finished watermark counts the one before it.
        let mut w = w;
        if finished && seq > 0 && !w.produced.iter().any(|p| p.topic == topic.name()) {
            w.produced.push(pb::TopicSeq { topic: topic.name(), seq: seq - 1 });
        }
        Envelope { topic, seq, stamp_ns: through, payload: newton_msgs::encode(&w).into() }
    }

    pub(crate) fn header(topic: Topic, seq: u64, stamp: u64) -> pb::Header {
        pb::Header {
            schema_version: newton_msgs::SCHEMA_VERSION,
            stage: topic.producer(),
            seq,
            stamp_ns: stamp,
            consumed: vec![],
        }
    }

    /// A message with a header (a keyframe's shape serves every topic here:
    /// the merger reads only headers and watermarks).
    pub(crate) fn data(topic: Topic, seq: u64, stamp: u64) -> Envelope {
        let m = pb::Keyframe { header: Some(header(topic, seq, stamp)), keyframe_id: seq, ..Default::default() };
        Envelope { topic, seq, stamp_ns: stamp, payload: newton_msgs::encode(&m).into() }
    }
}

#[cfg(test)]
mod tests {
    use super::test_messages::*;
    use super::*;
    use crate::Outbox;
    use newton_msgs::topics::*;

    #[test]
    fn forged_and_conflicting_messages_are_errors_naming_the_topic() {
        let mut m = Merger::new(&[TRACKER_KEYFRAME.topic()]);
        m.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        // The same message again is a repeat, dropped.
        m.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        // Another message with a taken seq is not.
        let mut other = data(TRACKER_KEYFRAME.topic(), 0, 10);
        let k = pb::Keyframe {
            header: Some(header(TRACKER_KEYFRAME.topic(), 0, 10)),
            keyframe_id: 99,
            ..Default::default()
        };
        other.payload = newton_msgs::encode(&k).into();
        let e = m.push(other).unwrap_err().to_string();
        assert!(e.contains("two different messages with seq 0 on tracker/keyframe"), "{e}");
        // A forger that jumps ahead: the real message of the skipped seq is refused too.
        let mut n = Merger::new(&[TRACKER_KEYFRAME.topic()]);
        n.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        n.push(data(TRACKER_KEYFRAME.topic(), 5, 15)).unwrap();
        let e = n.push(data(TRACKER_KEYFRAME.topic(), 1, 11)).unwrap_err().to_string();
        assert!(e.contains("a message after a later seq 1 on tracker/keyframe"), "{e}");
        // A header that disagrees with its topic or its attachment.
        let mut forged = data(TRACKER_KEYFRAME.topic(), 1, 20);
        forged.seq = 2;
        let e = m.push(forged).unwrap_err().to_string();
        assert!(e.contains("tracker/keyframe") && e.contains("header has seq 1, its attachment 2"), "{e}");
        let mut forged = data(TRACKER_KEYFRAME.topic(), 1, 20);
        forged.stamp_ns = 30;
        assert!(m.push(forged).unwrap_err().to_string().contains("stamped 20 ns, its attachment 30 ns"));
        let mut k = pb::Keyframe { header: Some(header(TRACKER_KEYFRAME.topic(), 1, 20)), ..Default::default() };
        k.header.as_mut().unwrap().stage = "allocator".into();
        let forged =
            Envelope { topic: TRACKER_KEYFRAME.topic(), seq: 1, stamp_ns: 20, payload: newton_msgs::encode(&k).into() };
        assert!(m.push(forged).unwrap_err().to_string().contains("names stage `allocator`"));
        // A watermark of one stage on another's topic.
        let mut wm_forged = wm("ingest", 0, 10, true, vec![]);
        wm_forged.topic = TRACKER_WATERMARK.topic();
        assert!(m.push(wm_forged).unwrap_err().to_string().contains("names stage `ingest`"));
        // Garbage bytes.
        let junk = Envelope { topic: TRACKER_KEYFRAME.topic(), seq: 1, stamp_ns: 20, payload: vec![0xff; 7].into() };
        assert!(m.push(junk).unwrap_err().to_string().contains("tracker/keyframe"));
    }

    #[test]
    fn a_finished_watermark_must_count_what_arrived_and_nothing_comes_after_it() {
        // A forged "finished" that leaves out the keyframes taken would end the input early.
        let mut m = Merger::new(&[TRACKER_KEYFRAME.topic()]);
        m.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        m.push(data(TRACKER_KEYFRAME.topic(), 1, 20)).unwrap();
        let e = m.push(wm("tracker", 0, 20, true, vec![])).unwrap_err().to_string();
        assert!(
            e.contains("finished watermark seq 0 on tracker/watermark does not count its stage's watermark before it"),
            "{e}"
        );
        let mut m = Merger::new(&[TRACKER_KEYFRAME.topic()]);
        m.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        m.push(data(TRACKER_KEYFRAME.topic(), 1, 20)).unwrap();
        let e = m.push(wm("tracker", 1, 20, true, vec![(TRACKER_WATERMARK.topic(), 0)])).unwrap_err().to_string();
        assert!(e.contains("finished watermark seq 1 on tracker/watermark says tracker/keyframe ended at nothing, but seq 1 arrived"), "{e}");
        let mut m = Merger::new(&[TRACKER_KEYFRAME.topic()]);
        m.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        m.push(data(TRACKER_KEYFRAME.topic(), 1, 20)).unwrap();
        let e = m
            .push(wm("tracker", 1, 20, true, vec![(TRACKER_KEYFRAME.topic(), 0), (TRACKER_WATERMARK.topic(), 0)]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("ended at seq 0, but seq 1 arrived"), "{e}");
        // The real one may arrive before the last keyframe (another key), which still counts.
        let mut r = Merger::new(&[TRACKER_KEYFRAME.topic()]);
        r.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        r.push(wm("tracker", 0, 10, false, vec![(TRACKER_KEYFRAME.topic(), 0)])).unwrap();
        r.push(wm("tracker", 1, 20, true, vec![(TRACKER_KEYFRAME.topic(), 1), (TRACKER_WATERMARK.topic(), 0)]))
            .unwrap();
        r.push(data(TRACKER_KEYFRAME.topic(), 1, 20)).unwrap();
        assert!(!r.done(), "keyframe 1 is still to be consumed");
        // Past the count, or another watermark: a second publisher.
        let e = r.push(data(TRACKER_KEYFRAME.topic(), 2, 30)).unwrap_err().to_string();
        assert!(
            e.contains("seq 2 on tracker/keyframe is past the finished watermark seq 1 on tracker/watermark"),
            "{e}"
        );
        let e = r.push(wm("tracker", 2, 30, false, vec![(TRACKER_KEYFRAME.topic(), 1)])).unwrap_err().to_string();
        assert!(e.contains("seq 2 on tracker/watermark is past the finished watermark seq 1"), "{e}");
    }

    #[test]
    fn lockstep_waits_for_every_upstream_and_orders_steps() {
        let mut m = Merger::new(&[INGEST_FRAMES.topic(), TRACKER_KEYFRAME.topic()]);
        m.push(data(INGEST_FRAMES.topic(), 0, 10)).unwrap();
        m.push(wm("ingest", 0, 10, false, vec![(INGEST_FRAMES.topic(), 0)])).unwrap();
        // The tracker has not promised anything yet.
        assert!(m.next_lockstep().is_none());
        // Its watermark arrives before the keyframe it announces.
        m.push(wm("tracker", 0, 10, false, vec![(TRACKER_KEYFRAME.topic(), 0)])).unwrap();
        assert!(m.next_lockstep().is_none());
        m.push(data(TRACKER_KEYFRAME.topic(), 0, 10)).unwrap();
        let step = m.next_lockstep().unwrap();
        let order: Vec<_> = step.iter().map(|e| e.topic).collect();
        assert_eq!(
            order,
            vec![INGEST_FRAMES.topic(), INGEST_WATERMARK.topic(), TRACKER_KEYFRAME.topic(), TRACKER_WATERMARK.topic()]
        );
        assert!(m.next_lockstep().is_none());
        assert!(!m.done());
        m.push(wm("ingest", 1, 10, true, vec![(INGEST_FRAMES.topic(), 0)])).unwrap();
        m.push(wm("tracker", 1, 10, true, vec![(TRACKER_KEYFRAME.topic(), 0)])).unwrap();
        assert!(m.next_lockstep().is_none(), "finished watermarks are not a step");
        assert!(m.done());
        let finals = m.take_finals();
        assert_eq!(finals.iter().map(|e| e.topic).collect::<Vec<_>>(), vec![INGEST_WATERMARK, TRACKER_WATERMARK]);
    }

    #[test]
    fn a_peer_workers_messages_join_the_next_step() {
        let handoff2 = TRAINER_HANDOFF.of_instance(2).topic();
        let mut m = Merger::new(&[INGEST_FRAMES.topic(), handoff2]).consumed_by("trainer.1");
        m.push(data(INGEST_FRAMES.topic(), 0, 10)).unwrap();
        m.push(wm("ingest", 0, 10, false, vec![(INGEST_FRAMES.topic(), 0)])).unwrap();
        // The first step waits for no peer.
        let step = m.next_lockstep().unwrap();
        assert_eq!(
            step.iter().map(|e| e.topic).collect::<Vec<_>>(),
            vec![INGEST_FRAMES.topic(), INGEST_WATERMARK.topic()]
        );
        m.push(data(INGEST_FRAMES.topic(), 1, 20)).unwrap();
        m.push(wm("ingest", 1, 20, false, vec![(INGEST_FRAMES.topic(), 1)])).unwrap();
        // The next waits for the peer's step at 10, not at 20.
        assert!(m.next_lockstep().is_none());
        m.push(wm("trainer.2", 0, 10, false, vec![(handoff2, 0)])).unwrap();
        assert!(m.next_lockstep().is_none(), "the hand-off announced is not there yet");
        m.push(data(handoff2, 0, 10)).unwrap();
        let step = m.next_lockstep().unwrap();
        let got: Vec<_> = step.iter().map(|e| (e.topic, e.stamp_ns)).collect();
        assert_eq!(
            got,
            vec![
                (handoff2, 10),
                (TRAINER_WATERMARK.of_instance(2).topic(), 10),
                (INGEST_FRAMES.topic(), 20),
                (INGEST_WATERMARK.topic(), 20)
            ]
        );
        // The peer's step at 20 belongs to the step after; at the end it is a final.
        m.push(data(handoff2, 1, 20)).unwrap();
        m.push(wm("trainer.2", 1, 20, false, vec![(handoff2, 1)])).unwrap();
        m.push(wm("ingest", 2, 20, true, vec![(INGEST_FRAMES.topic(), 1)])).unwrap();
        m.push(wm("trainer.2", 2, 21, true, vec![(handoff2, 1)])).unwrap();
        assert!(m.next_lockstep().is_none());
        assert!(m.done());
        let finals: Vec<_> = m.take_finals().iter().map(|e| (e.topic, e.seq)).collect();
        assert_eq!(
            finals,
            vec![(handoff2, 1), (TRAINER_WATERMARK.of_instance(2).topic(), 1), (INGEST_WATERMARK.topic(), 2)],
            "the peer's finished watermark is never consumed"
        );
    }

    #[test]
    fn gaps_are_reported_and_duplicates_dropped() {
        let mut m = Merger::new(&[INGEST_FRAMES.topic()]);
        m.push(data(INGEST_FRAMES.topic(), 0, 1)).unwrap();
        m.push(data(INGEST_FRAMES.topic(), 0, 1)).unwrap();
        m.push(data(INGEST_FRAMES.topic(), 3, 2)).unwrap();
        assert_eq!(m.take_gaps(), vec![Gap { topic: "ingest/frames".into(), expected: 1, got: 3 }]);
        assert_eq!(m.buffered(), 2);
    }

    #[test]
    fn cuts_rebuild_the_same_steps() {
        let mut inputs = BTreeMap::new();
        inputs.insert(
            INGEST_FRAMES.topic(),
            vec![
                data(INGEST_FRAMES.topic(), 0, 1),
                data(INGEST_FRAMES.topic(), 1, 2),
                data(INGEST_FRAMES.topic(), 2, 3),
            ],
        );
        let mut out = Outbox::new("tracker", vec![]);
        out.consume(&data(INGEST_FRAMES.topic(), 1, 2));
        let h = pb::Header { consumed: out.cut(), ..Default::default() };
        let w1 = pb::Watermark { header: Some(h), ..Default::default() };
        out.consume(&data(INGEST_FRAMES.topic(), 2, 3));
        let h = pb::Header { consumed: out.cut(), ..Default::default() };
        let w2 = pb::Watermark { header: Some(h.clone()), finished: true, ..Default::default() };
        // A partial watermark inside the second step does not end it.
        let part = pb::Watermark { header: Some(h), partial: true, ..Default::default() };
        let steps = steps_from_cuts(&[w1, part, w2], &inputs).unwrap();
        assert_eq!(steps.len(), 2);
        assert_eq!(steps[0].0.iter().map(|e| e.seq).collect::<Vec<_>>(), vec![0, 1]);
        assert_eq!(steps[1].0.iter().map(|e| e.seq).collect::<Vec<_>>(), vec![2]);
        assert!(steps[1].1);
    }
}
