//! The zenoh bus: one session per process, publishers with congestion
//! control `Block` (nothing recorded is ever dropped; a slow consumer slows
//! its producer), subscribers that deliver [`Envelope`]s into bounded
//! queues, and presence tokens so participants can wait for each other.

use crate::{BusConfig, BusMode, DataflowError, Envelope, Result};
use newton_msgs::{topics, Topic};
use std::collections::BTreeSet;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// zenoh's limit, in microseconds, on how long a `Block` message may wait
/// for queue space before the link is closed. `tools/zenohd.json5` sets
/// it for the router too.
pub(crate) const BLOCK_WAIT_KEY: &str = "transport/link/tx/queue/congestion_control/block/wait_before_close";

/// How long a `Block` message may wait for queue space: as long as the
/// stall watch would wait, at least zenoh's default 5 s.
pub(crate) fn block_wait_us(cfg: &BusConfig) -> u64 {
    let wait_s = if cfg.stall_timeout_s > 0.0 { cfg.stall_timeout_s.max(5.0) } else { 86_400.0 };
    (wait_s * 1e6) as u64
}

/// zenoh's lease in milliseconds: a link silent this long is closed.
pub(crate) const LEASE_KEY: &str = "transport/link/tx/lease";

pub(crate) fn lease_ms(cfg: &BusConfig) -> u64 {
    (cfg.lease_s * 1000.0).max(1.0) as u64
}

fn bus_err(what: &str, e: impl std::fmt::Display) -> DataflowError {
    DataflowError::Bus(format!("{what}: {e}"))
}

/// An open zenoh session bound to one run.
#[derive(Clone)]
pub struct Bus {
    session: zenoh::Session,
    run: String,
    endpoints: String,
    /// `bus.resend_depth`, or 0 in-process (see [`Bus::publisher`]).
    resend_depth: usize,
}

/// How often a resending publisher says its last sequence number, so a
/// subscriber that missed the last messages of a burst asks for them too.
/// Always, not only when it changed: in lockstep a publisher whose last
/// messages were lost waits without publishing, and a heartbeat sent while
/// the router was down would be the only one.
const RESEND_HEARTBEAT: Duration = Duration::from_millis(500);

impl Bus {
    /// Opens a session as `[bus]` says. Without endpoints the session is
    /// in-process only: multicast scouting off and no listener.
    pub fn open(cfg: &BusConfig, run: &str) -> Result<Bus> {
        let mut z = match &cfg.zenoh_config {
            Some(f) => zenoh::Config::from_file(f)
                .map_err(|e| bus_err(&format!("`bus.zenoh_config`: reading {}", f.display()), e))?,
            None => zenoh::Config::default(),
        };
        let set = |z: &mut zenoh::Config, k: &str, v: String| {
            // The value is left out of the error: it can be a password.
            z.insert_json5(k, &v).map_err(|e| bus_err(&format!("setting zenoh's {k}"), e))
        };
        let json_list = |v: &[String]| serde_json_list(v);
        set(
            &mut z,
            "mode",
            format!(
                "\"{}\"",
                match cfg.mode {
                    BusMode::Peer => "peer",
                    BusMode::Client => "client",
                }
            ),
        )?;
        // With a zenoh file, its scouting and endpoints stand unless `[bus]`
        // names endpoints of its own.
        let own = cfg.zenoh_config.is_none();
        if own {
            set(&mut z, "scouting/multicast/enabled", "false".into())?;
        }
        if own || !cfg.connect.is_empty() {
            set(&mut z, "connect/endpoints", json_list(&cfg.connect))?;
        }
        if cfg.mode == BusMode::Client && !cfg.connect.is_empty() {
            // A client tries its router once by default: one started a moment
            // before the router, or whose handshake is slow on a loaded
            // machine, would fail at once. Keep trying for the join timeout.
            let ms = (cfg.join_timeout_s.max(0.1) * 1000.0) as u64;
            set(&mut z, "connect/timeout_ms", ms.to_string())?;
        }
        if cfg.mode == BusMode::Peer && (own || !cfg.listen.is_empty()) {
            set(&mut z, "listen/endpoints", json_list(&cfg.listen))?;
        }
        // zenoh closes a link on which a `Block` message waited 5 s for
        // queue space, losing what was queued (then reconnects). Here a
        // consumer busy that long (a long step, a loaded machine, a slow
        // viewer) is backpressure, not a fault: wait as long as the stall
        // watch would before giving up.
        set(&mut z, BLOCK_WAIT_KEY, block_wait_us(cfg).to_string())?;
        set(&mut z, LEASE_KEY, lease_ms(cfg).to_string())?;
        for (k, v) in crate::security::zenoh_entries(cfg.tls.as_ref(), cfg.auth.as_ref(), cfg.listens())? {
            set(&mut z, &k, v.to_string())?;
        }
        if cfg.listens() && !cfg.access.is_empty() {
            set(&mut z, "access_control", crate::security::access_control(run, &cfg.access).to_string())?;
        }
        let endpoints = if cfg.connect.is_empty() && cfg.listen.is_empty() {
            "in-process".to_string()
        } else {
            format!("connect {:?} listen {:?}", cfg.connect, cfg.listen)
        };
        let session = zenoh::open(z)
            .wait()
            .map_err(|e| bus_err(&format!("cannot open a zenoh session ({endpoints}); is the router running?"), e))?;
        let resend_depth = if cfg.connect.is_empty() && cfg.listen.is_empty() { 0 } else { cfg.resend_depth };
        Ok(Bus { session, run: run.to_string(), endpoints, resend_depth })
    }

    pub fn run(&self) -> &str {
        &self.run
    }

    pub fn endpoints(&self) -> &str {
        &self.endpoints
    }

    /// A publisher for `topic` with congestion control `Block`. Over the
    /// network it keeps its last `bus.resend_depth` messages and sends
    /// them again to a subscriber that missed them: a router restarted
    /// mid-run, or a link that broke and came back, loses what was in
    /// flight, and the subscriber (which sees the gap in zenoh's own
    /// per-publisher numbering, or in the heartbeat after a burst) asks
    /// this publisher's cache for it and delivers everything in order.
    pub fn publisher(&self, topic: Topic) -> Result<Publisher> {
        use zenoh_ext::AdvancedPublisherBuilderExt;
        let key = topic.key(&self.run);
        let declare = self.session.declare_publisher(key.clone()).congestion_control(CongestionControl::Block);
        let err = |e| bus_err(&format!("declaring publisher {key}"), e);
        let inner = if self.resend_depth > 0 {
            let cache = zenoh_ext::CacheConfig::default().max_samples(self.resend_depth);
            let detection = zenoh_ext::MissDetectionConfig::default().heartbeat(RESEND_HEARTBEAT);
            PublisherKind::Resending(declare.cache(cache).sample_miss_detection(detection).wait().map_err(err)?)
        } else {
            PublisherKind::Plain(declare.wait().map_err(err)?)
        };
        Ok(Publisher { inner, key })
    }

    /// Subscribes to `topic`; each message goes to `queue` (blocking when it
    /// is full, which is the backpressure).
    pub fn subscribe(&self, topic: Topic, queue: crate::queue::Sender) -> Result<Subscription> {
        self.subscribe_key(&topic.key(&self.run), queue)
    }

    /// Subscribes to every topic of the run (the recorder).
    pub fn subscribe_all(&self, queue: crate::queue::Sender) -> Result<Subscription> {
        self.subscribe_key(&topics::run_wildcard(&self.run), queue)
    }

    fn subscribe_key(&self, key: &str, queue: crate::queue::Sender) -> Result<Subscription> {
        // A closed queue means the consumer is gone; nothing to do.
        self.subscribe_with(key, move |msg| {
            let _ = queue.send(msg);
        })
    }

    /// Subscribes to `topic`, handing each message to `deliver` on zenoh's
    /// thread (which must not block for long).
    pub fn subscribe_callback(
        &self,
        topic: Topic,
        deliver: impl Fn(Envelope) + Send + Sync + 'static,
    ) -> Result<Subscription> {
        self.subscribe_with(&topic.key(&self.run), deliver)
    }

    /// Subscribes to every topic of the run, handing each message to
    /// `deliver` on zenoh's thread (a viewer, which must not block).
    pub fn subscribe_all_callback(&self, deliver: impl Fn(Envelope) + Send + Sync + 'static) -> Result<Subscription> {
        self.subscribe_with(&topics::run_wildcard(&self.run), deliver)
    }

    fn subscribe_with(&self, key: &str, deliver: impl Fn(Envelope) + Send + Sync + 'static) -> Result<Subscription> {
        use zenoh_ext::AdvancedSubscriberBuilderExt;
        let run = self.run.clone();
        let callback = move |sample: zenoh::sample::Sample| {
            let key = sample.key_expr().as_str();
            let Some(topic) = topics::by_key(&run, key) else {
                log::warn!("ignoring message on unknown topic {key}");
                return;
            };
            let Some((seq, stamp_ns)) = sample.attachment().and_then(|a| Envelope::parse_attachment(&a.to_bytes()))
            else {
                log::warn!("ignoring message on {key} without a (seq, stamp) attachment");
                return;
            };
            let payload = crate::envelope::Payload::from_zenoh(sample.payload());
            deliver(Envelope { topic, seq, stamp_ns, payload });
        };
        let declare = self.session.declare_subscriber(key.to_string());
        let err = |e| bus_err(&format!("subscribing to {key}"), e);
        let inner = if self.resend_depth > 0 {
            let recovery = zenoh_ext::RecoveryConfig::default().heartbeat();
            SubscriberKind::Resent { _held: declare.recovery(recovery).callback(callback).wait().map_err(err)? }
        } else {
            SubscriberKind::Plain { _held: declare.callback(callback).wait().map_err(err)? }
        };
        Ok(Subscription { _inner: inner })
    }

    /// A publisher of `participant`'s heartbeats (see `watch.rs`):
    /// outside the run's topics, so never recorded.
    pub fn heartbeat(&self, participant: &str) -> Result<Heartbeat> {
        let key = topics::heartbeat_key(&self.run, participant);
        let inner = self
            .session
            .declare_publisher(key.clone())
            .wait()
            .map_err(|e| bus_err(&format!("declaring heartbeat {key}"), e))?;
        Ok(Heartbeat { inner })
    }

    /// Calls `beat()` for every participant's heartbeat of the run.
    pub fn on_heartbeats(&self, beat: impl Fn() + Send + Sync + 'static) -> Result<Subscription> {
        let wildcard = topics::heartbeat_wildcard(&self.run);
        let inner = self
            .session
            .declare_subscriber(wildcard.clone())
            .callback(move |_| beat())
            .wait()
            .map_err(|e| bus_err(&format!("subscribing to {wildcard}"), e))?;
        Ok(Subscription { _inner: SubscriberKind::Plain { _held: inner } })
    }

    /// Waits this long for the replies to a query.
    const ASK_TIMEOUT: Duration = Duration::from_secs(10);

    /// Takes queries for `participant` (see `topics::query_key`).
    pub fn queryable(&self, participant: &str) -> Result<Queries> {
        let key = topics::query_key(&self.run, participant);
        let inner = self
            .session
            .declare_queryable(key.clone())
            .wait()
            .map_err(|e| bus_err(&format!("declaring queryable {key}"), e))?;
        Ok(Queries { inner })
    }

    /// Declares this participant present (after its subscribers are up).
    pub fn announce(&self, participant: &str) -> Result<Presence> {
        let key = topics::presence_key(&self.run, participant);
        let token = self
            .session
            .liveliness()
            .declare_token(key.clone())
            .wait()
            .map_err(|e| bus_err(&format!("declaring presence {key}"), e))?;
        Ok(Presence { _token: token })
    }

    /// Watches which participants of the run are present.
    pub fn roster(&self) -> Result<Roster> {
        let state = Arc::new((Mutex::new(BTreeSet::<String>::new()), Condvar::new()));
        let st = state.clone();
        let prefix = format!("{}/", topics::presence_wildcard(&self.run).trim_end_matches("/*"));
        let sub = self
            .session
            .liveliness()
            .declare_subscriber(topics::presence_wildcard(&self.run))
            .history(true)
            .callback(move |sample| {
                let Some(name) = sample.key_expr().as_str().strip_prefix(&prefix).map(str::to_string) else { return };
                let (lock, cv) = &*st;
                if let Ok(mut set) = lock.lock() {
                    match sample.kind() {
                        SampleKind::Put => set.insert(name),
                        SampleKind::Delete => set.remove(&name),
                    };
                    cv.notify_all();
                }
            })
            .wait()
            .map_err(|e| bus_err("watching presence", e))?;
        Ok(Roster { state, _sub: sub })
    }

    pub fn close(self) {
        if let Err(e) = self.session.close().wait() {
            log::warn!("closing the zenoh session: {e}");
        }
    }
}

fn serde_json_list(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|s| format!("\"{}\"", s.replace('"', ""))).collect();
    format!("[{}]", items.join(","))
}

pub struct Publisher {
    inner: PublisherKind,
    key: String,
}

enum PublisherKind {
    Plain(zenoh::pubsub::Publisher<'static>),
    /// Keeps its last messages for subscribers that missed them.
    Resending(zenoh_ext::AdvancedPublisher<'static>),
}

impl Publisher {
    /// Publishes one envelope (blocks while consumers are full).
    pub fn put(&self, msg: &Envelope) -> Result<()> {
        // The payload is shared with zenoh, not copied: a trainer's
        // snapshots are megabytes each.
        let payload = bytes::Bytes::from_owner(msg.payload.clone());
        let attachment = msg.attachment().to_vec();
        match &self.inner {
            PublisherKind::Plain(p) => p.put(payload).attachment(attachment).wait(),
            PublisherKind::Resending(p) => p.put(payload).attachment(attachment).wait(),
        }
        .map_err(|e| bus_err(&format!("publishing on {}", self.key), e))
    }
}

impl crate::Ask for Bus {
    fn ask(&self, participant: &str, request: &[u8]) -> Result<Vec<Vec<u8>>> {
        self.ask_within(participant, request, Bus::ASK_TIMEOUT)
    }
}

impl Bus {
    /// [`crate::Ask::ask`], waiting at most `timeout` for the replies.
    pub fn ask_within(&self, participant: &str, request: &[u8], timeout: Duration) -> Result<Vec<Vec<u8>>> {
        let key = topics::query_key(&self.run, participant);
        let replies = self
            .session
            .get(key.clone())
            .payload(request.to_vec())
            // Every reply of an answer comes on the query's key: zenoh's
            // default consolidation would keep only the last.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(timeout)
            .wait()
            .map_err(|e| bus_err(&format!("asking {key}"), e))?;
        let mut out = Vec::new();
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => out.push(sample.payload().to_bytes().to_vec()),
                Err(e) => {
                    return Err(DataflowError::Bus(format!(
                        "{key} answered with an error: {}",
                        String::from_utf8_lossy(&e.payload().to_bytes())
                    )))
                }
            }
        }
        Ok(out)
    }
}

/// Queries waiting for a participant's answer.
pub struct Queries {
    inner: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
}

impl Queries {
    /// Answers every query that has arrived with `answer(payload)`: a
    /// reply per message it gives, or its error as an error reply.
    pub fn answer_waiting(&self, mut answer: impl FnMut(&[u8]) -> std::result::Result<Vec<Vec<u8>>, String>) {
        while let Ok(Some(query)) = self.inner.try_recv() {
            let payload = query.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
            let sent = match answer(&payload) {
                Ok(replies) => {
                    replies.into_iter().try_for_each(|bytes| query.reply(query.key_expr().clone(), bytes).wait())
                }
                Err(why) => query.reply_err(why).wait(),
            };
            if let Err(e) = sent {
                log::warn!("could not answer a query on {}: {e}", query.key_expr());
            }
        }
    }
}

/// Says "still working" for one participant (an empty message).
pub struct Heartbeat {
    inner: zenoh::pubsub::Publisher<'static>,
}

impl Heartbeat {
    pub fn beat(&self) {
        if let Err(e) = self.inner.put(Vec::<u8>::new()).wait() {
            log::debug!("heartbeat not sent: {e}");
        }
    }
}

/// Keeps a subscription alive; dropping it unsubscribes.
pub struct Subscription {
    _inner: SubscriberKind,
}

/// Held, never read: dropping it unsubscribes.
enum SubscriberKind {
    Plain {
        _held: zenoh::pubsub::Subscriber<()>,
    },
    /// Asks the publishers' caches for what it missed.
    Resent {
        _held: zenoh_ext::AdvancedSubscriber<()>,
    },
}

/// Keeps a presence token alive; dropping it says goodbye.
pub struct Presence {
    _token: zenoh::liveliness::LivelinessToken,
}

/// The set of participants currently present.
pub struct Roster {
    state: Arc<(Mutex<BTreeSet<String>>, Condvar)>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Roster {
    pub fn present(&self) -> BTreeSet<String> {
        self.state.0.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Waits until `cond(present set)` holds, up to `timeout`. Returns
    /// whether it held.
    pub fn wait_for(&self, timeout: Duration, cond: impl Fn(&BTreeSet<String>) -> bool) -> bool {
        let deadline = Instant::now() + timeout;
        let (lock, cv) = &*self.state;
        let Ok(mut set) = lock.lock() else { return false };
        loop {
            if cond(&set) {
                return true;
            }
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            match cv.wait_timeout(set, deadline - now) {
                Ok((s, _)) => set = s,
                Err(_) => return false,
            }
        }
    }
}
