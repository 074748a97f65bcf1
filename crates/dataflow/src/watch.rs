//! Keeps a run from hanging on a fault. Every participant watches the
//! others' presence and the run's progress while it waits: a participant
//! that is gone from the bus for `bus.presence_timeout_s` before it
//! finished (its process died, or its link to the router broke), or a run
//! in which nothing progresses for `bus.stall_timeout_s` (a lost message, a
//! deadlock), stops it with an error that names the cause.
//!
//! Progress is any stage's watermark (every step ends with one) or the
//! heartbeat a participant sends once a second while it is busy inside a
//! step, so a slow step (a long evaluation round) is not a stall.

use crate::bus::{Bus, Heartbeat, Roster, Subscription};
use crate::{BusConfig, DataflowError, Result};
use newton_msgs::{pb, topics};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How often a waiting participant looks at the others.
const CHECK_EVERY: Duration = Duration::from_millis(100);
/// How often a busy participant says so.
const BEAT_EVERY: Duration = Duration::from_secs(1);

/// What the watch has heard from the run.
struct Heard {
    /// Stages whose finished watermark arrived.
    finished: BTreeSet<String>,
    last_progress: Instant,
}

/// One participant's view of the others.
pub struct Watch {
    me: String,
    run: String,
    endpoints: String,
    others: Vec<String>,
    presence_timeout: Duration,
    stall_timeout: Option<Duration>,
    heard: Arc<Mutex<Heard>>,
    absent_since: BTreeMap<String, Instant>,
    last_check: Instant,
    busy: Arc<AtomicBool>,
    /// Cleared on drop: ends the heartbeat thread.
    alive: Arc<AtomicBool>,
    _subs: Vec<Subscription>,
}

impl Watch {
    /// Watches the `participants` of the run other than `me` (subscribing
    /// to their watermarks and heartbeats), and starts `me`'s heartbeat.
    pub fn new(bus: &Bus, cfg: &BusConfig, me: &str, participants: &[String]) -> Result<Watch> {
        let heard = Arc::new(Mutex::new(Heard { finished: BTreeSet::new(), last_progress: Instant::now() }));
        let mut subs = Vec::new();
        for p in participants {
            let Some(topic) = topics::watermark_of(p) else { continue };
            let (h, name) = (heard.clone(), p.clone());
            subs.push(bus.subscribe_callback(topic, move |msg| {
                let finished = newton_msgs::decode::<pb::Watermark>(&msg.topic.name(), &msg.payload)
                    .map(|w| w.finished)
                    .unwrap_or(false);
                if let Ok(mut h) = h.lock() {
                    h.last_progress = Instant::now();
                    if finished {
                        h.finished.insert(name.clone());
                    }
                }
            })?);
        }
        let h = heard.clone();
        subs.push(bus.on_heartbeats(move || {
            if let Ok(mut h) = h.lock() {
                h.last_progress = Instant::now();
            }
        })?);
        let (busy, alive) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(true)));
        spawn_heartbeat(bus.heartbeat(me)?, busy.clone(), alive.clone());
        let stall = cfg.stall_timeout_s;
        Ok(Watch {
            me: me.to_string(),
            run: bus.run().to_string(),
            endpoints: bus.endpoints().to_string(),
            others: participants.iter().filter(|p| p.as_str() != me).cloned().collect(),
            presence_timeout: Duration::from_secs_f64(cfg.presence_timeout_s.max(0.0)),
            stall_timeout: (stall > 0.0).then(|| Duration::from_secs_f64(stall)),
            heard,
            absent_since: BTreeMap::new(),
            last_check: Instant::now(),
            busy,
            alive,
            _subs: subs,
        })
    }

    /// Starts the stall clock (once everyone has joined).
    pub fn start(&mut self) {
        if let Ok(mut h) = self.heard.lock() {
            h.last_progress = Instant::now();
        }
    }

    /// Marks this participant busy (inside a step: heartbeats go out) or
    /// waiting.
    pub fn set_busy(&self, busy: bool) {
        self.busy.store(busy, Ordering::Relaxed);
    }

    /// Whether `stage` has published its finished watermark.
    pub fn finished(&self, stage: &str) -> bool {
        self.heard.lock().map(|h| h.finished.contains(stage)).unwrap_or(false)
    }

    /// Called while waiting: an error once a participant has been gone
    /// before finishing for the presence timeout, or the run has made no
    /// progress for the stall timeout. Looks at most every 100 ms.
    pub fn check(&mut self, roster: &Roster) -> Result<()> {
        let now = Instant::now();
        if now.duration_since(self.last_check) < CHECK_EVERY {
            return Ok(());
        }
        self.last_check = now;
        let present = roster.present();
        let Ok(heard) = self.heard.lock() else { return Ok(()) };
        let mut gone = Vec::new();
        for p in &self.others {
            if present.contains(p) || heard.finished.contains(p) {
                self.absent_since.remove(p);
                continue;
            }
            let since = *self.absent_since.entry(p.clone()).or_insert(now);
            if now.duration_since(since) >= self.presence_timeout {
                gone.push(p.as_str());
            }
        }
        if !gone.is_empty() {
            return Err(DataflowError::Fault(format!(
                "{} left run `{}` before finishing and did not come back within {:.1} s (a process died, or lost the bus: {}); {} stops too",
                gone.join(", "),
                self.run,
                self.presence_timeout.as_secs_f64(),
                self.endpoints,
                self.me
            )));
        }
        if let Some(t) = self.stall_timeout {
            if now.duration_since(heard.last_progress) >= t {
                let waiting: Vec<&str> = self
                    .others
                    .iter()
                    .filter(|p| !heard.finished.contains(*p) && p.as_str() != crate::runtime::RECORDER)
                    .map(String::as_str)
                    .collect();
                return Err(DataflowError::Fault(format!(
                    "run `{}` made no progress for {:.1} s: every participant is waiting (a message was lost, or a stage is stuck); unfinished: {}; {} stops (bus.stall_timeout_s sets the limit)",
                    self.run,
                    t.as_secs_f64(),
                    if waiting.is_empty() { "none".to_string() } else { waiting.join(", ") },
                    self.me
                )));
            }
        }
        Ok(())
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        self.alive.store(false, Ordering::Relaxed);
    }
}

fn spawn_heartbeat(beat: Heartbeat, busy: Arc<AtomicBool>, alive: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        while alive.load(Ordering::Relaxed) {
            std::thread::sleep(BEAT_EVERY);
            if busy.load(Ordering::Relaxed) && alive.load(Ordering::Relaxed) {
                beat.beat();
            }
        }
    });
}
