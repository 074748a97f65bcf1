//! A consumer's receive queue, bounded in messages (`bus.queue`) and in
//! payload bytes (`bus.queue_mb`): zenoh's callback waits while it is
//! full, so a slow consumer holds its producers back instead of queueing
//! without bound. At 640x480 a frame is about 1.5 MB, so 256 queued frames
//! would be 384 MB; the byte bound keeps that to the budget. A message
//! larger than the whole budget still passes when the queue is empty.

use crate::Envelope;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

/// The bytes queued, shared by the senders and the receiver.
struct Held {
    state: Mutex<State>,
    freed: Condvar,
    limit: usize,
}

#[derive(Default)]
struct State {
    bytes: usize,
    /// The receiver is gone: nobody will free anything.
    closed: bool,
}

impl Held {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panicking holder leaves a count that is still right.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn release(&self, bytes: usize) {
        let mut s = self.lock();
        s.bytes = s.bytes.saturating_sub(bytes);
        drop(s);
        self.freed.notify_all();
    }
}

/// A queue of at most `messages` messages and `bytes` payload bytes.
pub fn bounded(messages: usize, bytes: usize) -> (Sender, Receiver) {
    let (tx, rx) = mpsc::sync_channel(messages.max(1));
    let held = Arc::new(Held { state: Mutex::new(State::default()), freed: Condvar::new(), limit: bytes.max(1) });
    (Sender { tx, held: Arc::clone(&held) }, Receiver { rx, held })
}

/// The producing end (a subscription's callback); clone it for each.
#[derive(Clone)]
pub struct Sender {
    tx: mpsc::SyncSender<Envelope>,
    held: Arc<Held>,
}

/// The receiver is gone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Closed;

impl Sender {
    /// Queues `msg`, waiting while the queue is full in messages or bytes.
    pub fn send(&self, msg: Envelope) -> Result<(), Closed> {
        let n = msg.payload.len();
        let mut s = self.held.lock();
        while s.bytes > 0 && s.bytes + n > self.held.limit && !s.closed {
            s = self.held.freed.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        if s.closed {
            return Err(Closed);
        }
        s.bytes += n;
        drop(s);
        self.tx.send(msg).map_err(|_| {
            self.held.release(n);
            Closed
        })
    }
}

/// The consuming end.
pub struct Receiver {
    rx: mpsc::Receiver<Envelope>,
    held: Arc<Held>,
}

impl Receiver {
    fn took(&self, msg: Envelope) -> Envelope {
        self.held.release(msg.payload.len());
        msg
    }

    /// The next message; Err once every sender is gone.
    pub fn recv(&self) -> Result<Envelope, mpsc::RecvError> {
        self.rx.recv().map(|m| self.took(m))
    }

    /// The next message, waiting at most `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Envelope, RecvTimeoutError> {
        self.rx.recv_timeout(timeout).map(|m| self.took(m))
    }

    /// Every message queued now, without waiting.
    pub fn try_iter(&self) -> impl Iterator<Item = Envelope> + '_ {
        self.rx.try_iter().map(|m| self.took(m))
    }

    /// Payload bytes queued now.
    pub fn bytes(&self) -> usize {
        self.held.lock().bytes
    }
}

impl Drop for Receiver {
    fn drop(&mut self) {
        self.held.lock().closed = true;
        self.held.freed.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use newton_msgs::topics::INGEST_FRAMES;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn msg(seq: u64, bytes: usize) -> Envelope {
        Envelope { topic: INGEST_FRAMES.topic(), seq, stamp_ns: seq, payload: vec![0u8; bytes].into() }
    }

    #[test]
    fn a_sender_waits_while_the_bytes_are_over_the_budget() {
        let (tx, rx) = bounded(100, 1000);
        tx.send(msg(0, 600)).unwrap();
        let sent = Arc::new(AtomicUsize::new(0));
        let (tx2, sent2) = (tx.clone(), Arc::clone(&sent));
        let producer = std::thread::spawn(move || {
            tx2.send(msg(1, 600)).unwrap();
            sent2.store(1, Ordering::SeqCst);
        });
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(sent.load(Ordering::SeqCst), 0, "1200 bytes would be over the 1000 of the budget");
        assert_eq!(rx.bytes(), 600);
        assert_eq!(rx.recv_timeout(Duration::from_secs(1)).unwrap().seq, 0);
        producer.join().unwrap();
        assert_eq!(sent.load(Ordering::SeqCst), 1, "taking one made room");
        assert_eq!(rx.try_iter().map(|m| m.seq).collect::<Vec<_>>(), [1]);
        assert_eq!(rx.bytes(), 0);
        // Larger than the whole budget: passes alone.
        tx.send(msg(2, 5000)).unwrap();
        assert_eq!(rx.recv_timeout(Duration::from_secs(1)).unwrap().payload.len(), 5000);
    }

    #[test]
    fn a_waiting_sender_is_let_go_when_the_receiver_goes() {
        let (tx, rx) = bounded(100, 10);
        tx.send(msg(0, 10)).unwrap();
        let producer = std::thread::spawn(move || tx.send(msg(1, 10)));
        std::thread::sleep(Duration::from_millis(50));
        drop(rx);
        assert_eq!(producer.join().unwrap(), Err(Closed));
    }
}
