//! A message in transit: its topic, its per-topic sequence number and stamp
//! (also inside the payload's Header), and the encoded payload.

use newton_msgs::Topic;
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Envelope {
    pub topic: Topic,
    pub seq: u64,
    pub stamp_ns: u64,
    pub payload: Arc<[u8]>,
}

impl Envelope {
    /// The determinism contract's total order: stamp, then topic order
    /// (then the worker, for a split stage), then seq.
    pub fn order_key(&self) -> (u64, u16, u16, u64) {
        (self.stamp_ns, self.topic.order, self.topic.instance, self.seq)
    }

    /// Bus attachment carrying (seq, stamp), so routing needs no decoding.
    pub fn attachment(&self) -> [u8; 16] {
        let mut a = [0u8; 16];
        a[..8].copy_from_slice(&self.seq.to_le_bytes());
        a[8..].copy_from_slice(&self.stamp_ns.to_le_bytes());
        a
    }

    /// Reads (seq, stamp) back from an attachment.
    pub fn parse_attachment(bytes: &[u8]) -> Option<(u64, u64)> {
        let seq = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?);
        let stamp = u64::from_le_bytes(bytes.get(8..16)?.try_into().ok()?);
        (bytes.len() == 16).then_some((seq, stamp))
    }
}
