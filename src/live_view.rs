//! `--view [ADDR:PORT]`: a run as Foxglove shows it live, over the Foxglove
//! WebSocket protocol (the `foxglove` crate's server).
//!
//! The view is a passive subscriber of the run's bus. It never publishes, so
//! a recording is the same with and without it, and it never holds the run
//! back: what it cannot keep up with is dropped, counted and said at the
//! end. It serves every message of the run on its own topic (`ingest/frames`,
//! `metrics/view`, `tracker/poses`, ...) in our protobuf schemas, which
//! Foxglove decodes from the descriptors it is sent, so metrics plot and
//! loop closures list as they are; it leaves out the trainer's parameter
//! snapshots and hand-offs (megabytes that no panel can draw) and the
//! watermarks. Beside them: what [`crate::viewer`] derives in Foxglove
//! schemas (images, renders beside their held-out frames, camera and
//! keyframe transforms, the models as a scene).

use crate::viewer::ViewerMessages;
use anyhow::{bail, Context as _, Result};
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use newton_dataflow::Envelope;
use newton_dataflow::{Bus, Subscription};
use newton_msgs::{topics, Topic};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Where `--view` serves when given no address.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";
/// Messages waiting for the view before it drops them (a frame, its
/// mirrors and a render each; at 640x480 about 1 MB apiece).
const QUEUE: usize = 256;

/// What the view needs to know of the pipeline.
#[derive(Debug, Clone, Copy)]
pub struct ViewConfig {
    /// Derive `ingest/image` and `ingest/depth` (the run does not publish them).
    pub frame_images: bool,
    /// The allocator's `d_th`: the radius of a model's sphere in the scene.
    pub model_radius_m: f64,
}

/// A running live view; closing (or dropping) it stops the server.
pub struct LiveView {
    context: Arc<Context>,
    config: ViewConfig,
    subscription: Option<Subscription>,
    closing: Arc<AtomicBool>,
    worker: Option<JoinHandle<u64>>,
    server: Option<foxglove::WebSocketServerHandle>,
    dropped: Arc<AtomicU64>,
}

/// `ADDR:PORT` (port 0: any free port) as host and port.
pub fn parse_addr(addr: &str) -> Result<(String, u16)> {
    let Some((host, port)) = addr.rsplit_once(':') else {
        bail!("--view {addr}: give ADDR:PORT, such as {DEFAULT_ADDR}");
    };
    let port: u16 = port.parse().with_context(|| format!("--view {addr}: the port must be a number up to 65535"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        bail!("--view {addr}: give the address to listen on, such as 127.0.0.1 (this machine only) or 0.0.0.0");
    }
    Ok((host.to_string(), port))
}

impl LiveView {
    /// Starts serving on `addr` for run `run` (nothing to show until
    /// [`LiveView::watch`]), so that an address in use is said before a run
    /// starts.
    pub fn serve(addr: &str, run: &str, config: ViewConfig) -> Result<LiveView> {
        let (host, port) = parse_addr(addr)?;
        let context = Context::new();
        let server = WebSocketServer::new()
            .name(format!("newton run `{run}`"))
            .bind(host.clone(), port)
            .context(&context)
            .start_blocking()
            .map_err(|e| anyhow::anyhow!("--view {addr}: cannot serve the live view: {e}"))?;
        let port = server.port();
        log::info!("view: Foxglove live view on ws://{host}:{port} (in Foxglove: Open connection, Foxglove WebSocket; layout: tools/foxglove-layout.json)");
        eprintln!("live view: ws://{host}:{port}");
        Ok(LiveView {
            context,
            config,
            subscription: None,
            closing: Arc::new(AtomicBool::new(false)),
            worker: None,
            server: Some(server),
            dropped: Arc::new(AtomicU64::new(0)),
        })
    }

    /// Shows what is published on `bus` from now on.
    pub fn watch(&mut self, bus: &Bus) -> Result<()> {
        let (tx, rx) = sync_channel::<Envelope>(QUEUE);
        let lost = self.dropped.clone();
        self.subscription = Some(bus.subscribe_all_callback(move |m| {
            if tx.try_send(m).is_err() {
                lost.fetch_add(1, Ordering::Relaxed);
            }
        })?);
        let (closing, context, config) = (self.closing.clone(), self.context.clone(), self.config);
        self.worker =
            Some(std::thread::Builder::new().name("view".into()).spawn(move || serve(rx, &context, config, &closing))?);
        Ok(())
    }
}

impl Drop for LiveView {
    /// Stops serving; says how many messages were shown and dropped.
    fn drop(&mut self) {
        drop(self.subscription.take());
        self.closing.store(true, Ordering::Relaxed);
        let shown = self.worker.take().and_then(|w| w.join().ok()).unwrap_or(0);
        if let Some(server) = self.server.take() {
            server.stop().wait_blocking();
        }
        let dropped = self.dropped.load(Ordering::Relaxed);
        log::info!("view: closed ({shown} messages shown, {dropped} dropped while the view was behind)");
    }
}

/// The view's thread: turns bus messages into Foxglove channels' messages
/// until closed; returns how many it handled.
fn serve(rx: Receiver<Envelope>, context: &Arc<Context>, config: ViewConfig, closing: &AtomicBool) -> u64 {
    let mut show = Show {
        context: context.clone(),
        channels: BTreeMap::new(),
        viewer: ViewerMessages::new(config.frame_images, config.model_radius_m),
        failed: false,
    };
    // Every channel the run can carry is advertised before any message:
    // a channel made at its first message raced a client's subscription
    // (a Foxglove client then missed a whole topic now and then).
    for t in topics::ALL.iter().filter(|t| !is_opaque(t)) {
        let schema = Schema::new(t.schema, "protobuf", crate::viewer::schema_data(*t));
        if let Err(e) = show.channel(&t.name(), schema) {
            log::warn!("view: {e:#}");
        }
    }
    let mut shown = 0;
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(m) => {
                show.message(&m);
                shown += 1;
            }
            Err(RecvTimeoutError::Timeout) if !closing.load(Ordering::Relaxed) => {}
            Err(_) => break,
        }
    }
    shown
}

/// Topics the view does not show: watermarks, and the trainer's parameter
/// snapshots and hand-offs.
fn is_opaque(t: &Topic) -> bool {
    t.is_watermark() || t.is(topics::TRAINER_SNAPSHOT) || t.is(topics::TRAINER_HANDOFF)
}

struct Show {
    context: Arc<Context>,
    channels: BTreeMap<String, Arc<RawChannel>>,
    viewer: ViewerMessages,
    /// Whether a failure was logged already (one warning, not one per message).
    failed: bool,
}

impl Show {
    fn message(&mut self, m: &Envelope) {
        if let Err(e) = self.try_message(m) {
            if !self.failed {
                log::warn!(
                    "view: cannot show a message on {}: {e:#} (further failures are not logged)",
                    m.topic.name()
                );
                self.failed = true;
            }
        }
    }

    fn try_message(&mut self, m: &Envelope) -> Result<()> {
        let t = m.topic;
        if !is_opaque(&t) {
            let schema = Schema::new(t.schema, "protobuf", newton_msgs::file_descriptor_set());
            self.log(&t.name(), schema, m.stamp_ns, &m.payload)?;
        }
        for d in self.viewer.derive(m)? {
            let schema = Schema::new(d.topic.schema, "protobuf", crate::viewer::schema_data(d.topic));
            self.log(&d.topic.name(), schema, d.stamp_ns, &d.payload)?;
        }
        Ok(())
    }

    fn log(&mut self, topic: &str, schema: Schema, stamp_ns: u64, payload: &[u8]) -> Result<()> {
        let channel = self.channel(topic, schema)?;
        channel.log_with_meta(payload, PartialMetadata::with_log_time(stamp_ns));
        Ok(())
    }

    /// The channel of `topic`, made (and advertised) the first time.
    fn channel(&mut self, topic: &str, schema: Schema) -> Result<Arc<RawChannel>> {
        let channel = match self.channels.get(topic) {
            Some(c) => c.clone(),
            None => {
                let c = ChannelBuilder::new(topic)
                    .context(&self.context)
                    .message_encoding("protobuf")
                    .schema(schema)
                    .build_raw()
                    .map_err(|e| anyhow::anyhow!("cannot open the view's channel {topic}: {e}"))?;
                self.channels.insert(topic.to_string(), c.clone());
                c
            }
        };
        Ok(channel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_or_say_what_to_give() {
        assert_eq!(parse_addr("127.0.0.1:8765").unwrap(), ("127.0.0.1".to_string(), 8765));
        assert_eq!(parse_addr("[::1]:0").unwrap(), ("::1".to_string(), 0));
        assert!(parse_addr("8765").unwrap_err().to_string().contains("ADDR:PORT"));
        assert!(parse_addr("localhost:http").unwrap_err().to_string().contains("port must be a number"));
        assert!(parse_addr(":8765").unwrap_err().to_string().contains("address to listen on"));
    }
}
