//! Golden bytes: the wire encoding of each message kind is pinned, so a
//! schema change that would break old recordings fails here. If a change is
//! intended, bump `SCHEMA_VERSION` and regenerate with
//! `GOLDEN_PRINT=1 cargo test --release -p newton-msgs --test golden -- --nocapture`.

#![allow(clippy::unwrap_used, clippy::expect_used)]
use newton_msgs::{decode, encode, pb, Message};

fn header(stage: &str, seq: u64) -> pb::Header {
    pb::Header {
        schema_version: newton_msgs::SCHEMA_VERSION,
        stage: stage.into(),
        seq,
        stamp_ns: 1_500_000_000,
        consumed: vec![pb::TopicSeq { topic: "ingest/frames".into(), seq: 3 }],
    }
}

fn pose() -> pb::Pose {
    pb::Pose { tx: 1.0, ty: -2.0, tz: 0.5, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0 }
}

fn camera() -> pb::Camera {
    pb::Camera { width: 2, height: 1, fx: 500.0, fy: 501.0, cx: 0.5, cy: 0.0 }
}

fn samples() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        (
            "RgbdFrame",
            encode(&pb::RgbdFrame {
                header: Some(header("ingest", 4)),
                frame_index: 7,
                camera: Some(camera()),
                rgb: vec![1, 2, 3, 4, 5, 6],
                depth: newton_msgs::codec::depth_to_bytes(&[1.25, 0.0]),
                gt_pose: Some(pose()),
                source: "color/1.png".into(),
                depth_u16: Vec::new(),
                depth_scale: 0.0,
                pixel_filter: pb::PixelFilter::None as i32,
            }),
        ),
        (
            "Keyframe",
            encode(&pb::Keyframe {
                header: Some(header("tracker", 2)),
                keyframe_id: 2,
                frame_index: 9,
                frame_seq: 9,
                pose: Some(pose()),
                covisible: vec![pb::Covisibility { keyframe_id: 1, weight: 0.75 }],
            }),
        ),
        (
            "PoseSnapshot",
            encode(&pb::PoseSnapshot {
                header: Some(header("tracker", 0)),
                cause: pb::PoseUpdateCause::LoopClosure as i32,
                poses: vec![pb::KeyframePose { keyframe_id: 0, pose: Some(pose()) }],
            }),
        ),
        (
            "Assignment",
            encode(&pb::Assignment {
                header: Some(header("allocator", 1)),
                keyframe_id: 5,
                primary_model: 1,
                extra_models: vec![0],
                role: pb::ViewRole::Train as i32,
            }),
        ),
        (
            "Watermark",
            encode(&pb::Watermark {
                header: Some(header("metrics", 8)),
                through_stamp_ns: 1_500_000_000,
                finished: true,
                produced: vec![pb::TopicSeq { topic: "metrics/summary".into(), seq: 0 }],
                partial: false,
            }),
        ),
    ]
}

const GOLDEN: &[(&str, &str)] = &[
    // GOLDEN-BEGIN
    ("RgbdFrame", "0a2508011206696e6765737418042080dea0cb052a110a0d696e676573742f6672616d6573100310071a1f08021001190000000000407f40210000000000507f4029000000000000e03f22060102030405062a080000a03f00000000322409000000000000f03f1100000000000000c019000000000000e03f39000000000000f03f3a0b636f6c6f722f312e706e67"),
    ("Keyframe", "0a2608011207747261636b657218022080dea0cb052a110a0d696e676573742f6672616d657310031002180920092a2409000000000000f03f1100000000000000c019000000000000e03f39000000000000f03f320b080111000000000000e83f"),
    ("PoseSnapshot", "0a2408011207747261636b65722080dea0cb052a110a0d696e676573742f6672616d6573100310011a26122409000000000000f03f1100000000000000c019000000000000e03f39000000000000f03f"),
    ("Assignment", "0a2808011209616c6c6f6361746f7218012080dea0cb052a110a0d696e676573742f6672616d65731003100518012201002801"),
    ("Watermark", "0a26080112076d65747269637318082080dea0cb052a110a0d696e676573742f6672616d657310031080dea0cb05180122110a0f6d6574726963732f73756d6d617279"),
    // GOLDEN-END
];

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn round_trip<M: Message + PartialEq + std::fmt::Debug>(bytes: &[u8]) {
    let m: M = decode("golden", bytes).unwrap();
    assert_eq!(encode(&m), bytes);
}

#[test]
fn wire_bytes_are_pinned() {
    let s = samples();
    if std::env::var("GOLDEN_PRINT").is_ok() {
        for (name, bytes) in &s {
            println!("    (\"{name}\", \"{}\"),", hex(bytes));
        }
    }
    assert_eq!(GOLDEN.len(), s.len(), "regenerate the golden table (see the file's doc)");
    for ((name, bytes), (gname, ghex)) in s.iter().zip(GOLDEN) {
        assert_eq!(name, gname);
        assert_eq!(&hex(bytes), ghex, "{name}: encoding changed; old recordings would not decode");
    }
    round_trip::<pb::RgbdFrame>(&s[0].1);
    round_trip::<pb::Keyframe>(&s[1].1);
    round_trip::<pb::PoseSnapshot>(&s[2].1);
    round_trip::<pb::Assignment>(&s[3].1);
    round_trip::<pb::Watermark>(&s[4].1);
}
