//! A message in transit: its topic, its per-topic sequence number and stamp
//! (also inside the payload's Header), and the encoded payload.

use newton_msgs::topics::Typed;
use newton_msgs::{Message, Topic};
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Envelope {
    pub topic: Topic,
    pub seq: u64,
    pub stamp_ns: u64,
    pub payload: Payload,
}

/// A message's encoded bytes, shared and never copied between a publisher,
/// zenoh and the subscribers in its process: a round of trainer snapshots
/// is tens of megabytes, once instead of once per consumer.
#[derive(Clone)]
pub struct Payload(Shared);

#[derive(Clone)]
enum Shared {
    /// A Vec behind the Arc (not an `Arc<[u8]>`): taking an encoded
    /// message moves it instead of copying it.
    Bytes(Arc<Vec<u8>>),
    /// A received sample's buffer, kept only when it is one contiguous slice.
    Zenoh(zenoh::bytes::ZBytes),
}

impl Payload {
    /// A received sample's bytes: its own buffer when contiguous, else one copy.
    pub fn from_zenoh(bytes: &zenoh::bytes::ZBytes) -> Payload {
        if bytes.slices().count() == 1 {
            Payload(Shared::Zenoh(bytes.clone()))
        } else {
            Payload(Shared::Bytes(Arc::new(bytes.to_bytes().into_owned())))
        }
    }
}

impl std::ops::Deref for Payload {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match &self.0 {
            Shared::Bytes(b) => b,
            Shared::Zenoh(z) => z.slices().next().unwrap_or(&[]),
        }
    }
}

impl AsRef<[u8]> for Payload {
    fn as_ref(&self) -> &[u8] {
        self
    }
}

impl From<Vec<u8>> for Payload {
    fn from(v: Vec<u8>) -> Payload {
        Payload(Shared::Bytes(Arc::new(v)))
    }
}

impl PartialEq for Payload {
    fn eq(&self, other: &Payload) -> bool {
        **self == **other
    }
}

impl Eq for Payload {}

impl std::fmt::Debug for Payload {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        (**self).fmt(f)
    }
}

impl Envelope {
    /// The message, when this envelope is on `topic` (from any worker of
    /// its stage), decoded strictly; `None` when it is on another topic.
    /// A stage reads its inputs with one `read` per input and ends with
    /// [`Envelope::not_an_input`].
    pub fn read<M: Message>(&self, topic: Typed<M>) -> crate::Result<Option<M>> {
        if !self.topic.is(topic) {
            return Ok(None);
        }
        Ok(Some(topic.decode(self.topic, &self.payload)?))
    }

    /// The error for a message `stage` received but does not read.
    pub fn not_an_input(&self, stage: &str) -> crate::DataflowError {
        crate::DataflowError::stage(
            stage,
            format!("received {} seq {}, which is not one of its inputs", self.topic.name(), self.seq),
        )
    }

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
