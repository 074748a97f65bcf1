//! A consumer that stalls for longer than zenoh's default 5 s `Block` wait
//! slows its producer down and loses nothing: the bus waits as long as the
//! stall watch would (`bus.stall_timeout_s`) instead of closing the link.

#![allow(clippy::unwrap_used, clippy::expect_used)]
use newton_dataflow::Bus;
use newton_dataflow::{BusConfig, BusMode, Envelope};
use newton_msgs::topics;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[test]
fn a_consumer_stalled_for_seven_seconds_loses_no_message() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let producer_cfg = BusConfig { mode: BusMode::Peer, listen: vec![endpoint.clone()], ..BusConfig::default() };
    let consumer_cfg = BusConfig { mode: BusMode::Peer, connect: vec![endpoint], ..BusConfig::default() };
    let producer = Bus::open(&producer_cfg, "stall").unwrap();
    let consumer = Bus::open(&consumer_cfg, "stall").unwrap();

    let received = Arc::new(AtomicU64::new(0));
    let r = received.clone();
    let _sub = consumer
        .subscribe_callback(topics::TRAINER_SNAPSHOT.topic(), move |_| {
            // The first message stalls the consumer, as a long step would.
            if r.fetch_add(1, Ordering::SeqCst) == 0 {
                std::thread::sleep(Duration::from_secs(7));
            }
        })
        .unwrap();
    let publisher = producer.publisher(topics::TRAINER_SNAPSHOT.topic()).unwrap();
    // Let the subscription reach the producer before anything is sent.
    std::thread::sleep(Duration::from_millis(1500));

    // 48 MB: far more than the link's queues and socket buffers hold, so
    // the producer blocks for the whole stall.
    let sent = 96;
    let started = Instant::now();
    for seq in 0..sent {
        let payload = vec![seq as u8; 512 * 1024];
        publisher
            .put(&Envelope { topic: topics::TRAINER_SNAPSHOT.topic(), seq, stamp_ns: seq, payload: payload.into() })
            .unwrap();
    }
    let blocked = started.elapsed();
    let deadline = Instant::now() + Duration::from_secs(30);
    while received.load(Ordering::SeqCst) < sent && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(received.load(Ordering::SeqCst), sent, "messages lost after a stall (publishing took {blocked:?})");
    assert!(blocked > Duration::from_secs(5), "the producer was not slowed down ({blocked:?})");
}

#[test]
fn a_receive_queue_holds_at_most_its_megabytes_and_loses_nothing() {
    let cfg = BusConfig { queue: 256, queue_mb: 1.0, ..BusConfig::default() };
    let bus = Arc::new(Bus::open(&cfg, "queue-bytes").unwrap());
    let (tx, rx) = cfg.receive_queue(1);
    let _sub = bus.subscribe(topics::TRAINER_SNAPSHOT.topic(), tx).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let sent = 12;
    let b = Arc::clone(&bus);
    let producer = std::thread::spawn(move || {
        let publisher = b.publisher(topics::TRAINER_SNAPSHOT.topic()).unwrap();
        for seq in 0..sent {
            let payload = vec![seq as u8; 400 * 1024];
            publisher
                .put(&Envelope { topic: topics::TRAINER_SNAPSHOT.topic(), seq, stamp_ns: seq, payload: payload.into() })
                .unwrap();
        }
    });
    // A slow consumer: the 4.9 MB sent never sit in its queue at once.
    let (mut got, mut most) = (Vec::new(), 0);
    let deadline = Instant::now() + Duration::from_secs(30);
    while got.len() < sent as usize && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
        most = most.max(rx.bytes());
        if let Ok(m) = rx.recv_timeout(Duration::from_millis(50)) {
            got.push(m.seq);
        }
    }
    producer.join().unwrap();
    assert_eq!(got, (0..sent).collect::<Vec<_>>(), "every message, in order");
    assert!(most > 0 && most <= 1_000_000, "the queue held {most} bytes (bound: 1 MB)");
}
