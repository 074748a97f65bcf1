"""Publishes the frames of a NEWTON recording as a ROS 2 camera would over
zenoh: CDR sensor_msgs/Image (rgb8 colour, 16UC1 depth in millimetres,
stamped 3 ms after colour) and CameraInfo, serialised by the `rosbags`
library, on rmw_zenoh keys (`<domain>/<topic>/<type>/<hash>`) or
zenoh-bridge-ros2dds keys (the topic name). Used by tests/ros2.rs.

    ros2_publisher.py RECORDING.mcap ENDPOINT [--keys rmw-zenoh|bridge] [--domain N]
                      [--max-frames N] [--rate HZ] [--seconds S]

Waits (up to 60 s) until every topic has a subscriber, then publishes at
--rate and exits. With --seconds it publishes for that long instead, going
round the recording's frames again and again, stamped by its own clock (a
camera at --rate), for load tests. Sends are on a fixed schedule; a
consumer that holds them back (congestion control Block) makes them late.
Prints one JSON line: the frames published, the seconds it took, and the
latest any frame was sent after its time.
"""
import argparse
import json
import time

import numpy as np
import zenoh

from write_rosbag import TS, CameraInfo, Header, Image, RegionOfInterest, depth_metres, frames, stamp


TOPICS = {
    "color": ("/camera/color/image_raw", "sensor_msgs/msg/Image"),
    "depth": ("/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image"),
    "info": ("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
}


def key(layout, domain, topic, msgtype):
    name = topic.lstrip("/")
    if layout == "bridge":
        return name
    pkg, _, typ = msgtype.split("/")
    return f"{domain}/{name}/{pkg}::msg::dds_::{typ}_/{TS.hash_rihs01(msgtype)}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("recording")
    ap.add_argument("endpoint")
    ap.add_argument("--keys", default="rmw-zenoh", choices=["rmw-zenoh", "bridge"])
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=0.0)
    a = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([a.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    pubs = {
        name: session.declare_publisher(
            key(a.keys, a.domain, topic, msgtype), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for name, (topic, msgtype) in TOPICS.items()
    }
    deadline = time.time() + 60
    while not all(p.matching_status.matching for p in pubs.values()):
        if time.time() > deadline:
            raise SystemExit("no subscriber for the camera topics within 60 s")
        time.sleep(0.05)

    def schedule():
        """(frame, stamp) in publishing order."""
        recorded = list(frames(a.recording, a.max_frames))
        if a.seconds <= 0:
            yield from ((m, m.header.stamp_ns) for m in recorded)
            return
        first = recorded[0].header.stamp_ns
        for i in range(int(a.seconds * a.rate)):
            yield recorded[i % len(recorded)], first + round(i * 1e9 / a.rate)

    n = 0
    lag = 0.0
    start = time.monotonic()
    for m, ns in schedule():
        due = start + n / a.rate
        now = time.monotonic()
        if now < due:
            time.sleep(due - now)
        lag = max(lag, time.monotonic() - due)
        cam = m.camera
        wd, ht = cam.width, cam.height
        mm = np.round(depth_metres(m).astype(np.float64) * 1000.0).astype("<u2")
        h = Header(stamp=stamp(ns), frame_id="camera_color_optical_frame")
        color = Image(header=h, height=ht, width=wd, encoding="rgb8", is_bigendian=0, step=wd * 3,
                      data=np.frombuffer(m.rgb, dtype=np.uint8))
        depth = Image(header=Header(stamp=stamp(ns + 3_000_000), frame_id="camera_color_optical_frame"),
                      height=ht, width=wd, encoding="16UC1", is_bigendian=0, step=wd * 2,
                      data=np.frombuffer(mm.tobytes(), dtype=np.uint8))
        info = CameraInfo(header=h, height=ht, width=wd, distortion_model="plumb_bob", d=np.zeros(5),
                          k=np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1], dtype=np.float64),
                          r=np.eye(3).reshape(-1),
                          p=np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], dtype=np.float64),
                          binning_x=0, binning_y=0,
                          roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        pubs["info"].put(bytes(TS.serialize_cdr(info, "sensor_msgs/msg/CameraInfo")))
        pubs["color"].put(bytes(TS.serialize_cdr(color, "sensor_msgs/msg/Image")))
        pubs["depth"].put(bytes(TS.serialize_cdr(depth, "sensor_msgs/msg/Image")))
        n += 1
    took = time.monotonic() - start
    time.sleep(0.5)
    session.close()
    print(json.dumps({"frames": n, "seconds": round(took, 3), "max_lag_s": round(lag, 4)}))


if __name__ == "__main__":
    main()
