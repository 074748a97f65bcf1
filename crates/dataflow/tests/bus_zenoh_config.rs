//! `bus.zenoh_config`: a zenoh JSON5 file read before `[bus]`'s own keys,
//! for everything they do not cover.

#![allow(clippy::unwrap_used, clippy::expect_used)]
use newton_dataflow::Bus;
use newton_dataflow::BusConfig;

#[test]
fn the_zenoh_file_is_read_and_its_endpoints_stand() {
    let dir = tempfile::tempdir().unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let file = dir.path().join("zenoh.json5");
    let text = format!(
        "{{ // a comment, as JSON5 allows\n  listen: {{ endpoints: [\"tcp/127.0.0.1:{port}\"] }},\n  scouting: {{ multicast: {{ enabled: false }} }},\n}}\n"
    );
    std::fs::write(&file, text).unwrap();
    let cfg = BusConfig { zenoh_config: Some(file), ..BusConfig::default() };
    let _bus = Bus::open(&cfg, "z").unwrap();
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_ok(), "the file's listener is up");

    let missing = BusConfig { zenoh_config: Some(dir.path().join("missing.json5")), ..BusConfig::default() };
    let e = Bus::open(&missing, "z").err().expect("a missing file is an error").to_string();
    assert!(e.contains("bus.zenoh_config") && e.contains("missing.json5"), "{e}");
}
