"""A tracker in another process: the reference peer for tracker kind
`external`. It follows the NEWTON wire contract with the official Python
zenoh binding and protobuf runtime only:

- messages are protobuf (schemas from `newton schemas --out FILE`), each
  with a Header (schema_version 1, stage, per-topic seq from 0, stamp_ns,
  consumed cut) and a 16-byte zenoh attachment (seq, stamp_ns, u64 LE);
- it declares the liveliness token newton-presence/<run>/external;
- after each ingest step it publishes external/watermark (through the
  step's stamp, with the last seq it published per topic), and a finished
  watermark when ingest finishes.

Every `every`-th frame becomes a keyframe with the frame's ground-truth pose.
usage: external_tracker.py ENDPOINT SCHEMAS.bin RUN EVERY
"""
import queue
import struct
import sys
import time

import zenoh
from newton_peer import classes, client_config


def main(endpoint, schemas, run, every):
    RgbdFrame, Keyframe, Watermark = classes(schemas, "newton.RgbdFrame", "newton.Keyframe", "newton.Watermark")
    conf = client_config(endpoint)
    events = queue.Queue()
    with zenoh.open(conf) as s:
        base = f"newton/{run}"
        kf_pub = s.declare_publisher(f"{base}/external/keyframe", congestion_control=zenoh.CongestionControl.BLOCK)
        wm_pub = s.declare_publisher(f"{base}/external/watermark", congestion_control=zenoh.CongestionControl.BLOCK)
        subs = [
            s.declare_subscriber(f"{base}/ingest/frames", lambda x: events.put(("frame", x.payload.to_bytes()))),
            s.declare_subscriber(f"{base}/ingest/watermark", lambda x: events.put(("wm", x.payload.to_bytes()))),
        ]
        token = s.liveliness().declare_token(f"newton-presence/{run}/external")
        seq = {"keyframe": 0, "watermark": 0}
        last = {}  # consumed cut: topic -> last seq
        frames_seen = -1
        pending = []  # ingest watermarks waiting for the frames they announce
        stamp = 0

        def header(topic):
            h = {"schema_version": 1, "stage": "external", "seq": seq[topic], "stamp_ns": stamp}
            return h, [(t, q) for t, q in sorted(last.items())]

        def put(pub, topic, msg):
            att = struct.pack("<QQ", seq[topic], stamp)
            pub.put(msg.SerializeToString(), attachment=att)
            seq[topic] += 1

        def fill(msg, topic):
            h, cut = header(topic)
            for k, v in h.items():
                setattr(msg.header, k, v)
            for t, q in cut:
                c = msg.header.consumed.add()
                c.topic, c.seq = t, q

        done = False
        n_kf = 0
        while not done:
            kind, data = events.get(timeout=60)
            if kind == "frame":
                f = RgbdFrame.FromString(data)
                frames_seen = f.header.seq
                stamp = max(stamp, f.header.stamp_ns)
                last["ingest/frames"] = f.header.seq
                if f.header.seq % every == 0:
                    k = Keyframe()
                    fill(k, "keyframe")
                    k.keyframe_id, k.frame_index, k.frame_seq = n_kf, f.frame_index, f.header.seq
                    k.pose.CopyFrom(f.gt_pose)
                    if n_kf > 0:
                        c = k.covisible.add()
                        c.keyframe_id, c.weight = n_kf - 1, 0.5
                    put(kf_pub, "keyframe", k)
                    n_kf += 1
            else:
                pending.append(Watermark.FromString(data))
            # Release ingest watermarks whose frames have all been handled.
            while pending:
                w = pending[0]
                need = max([p.seq for p in w.produced if p.topic == "ingest/frames"], default=-1)
                if need > frames_seen:
                    break
                pending.pop(0)
                last["ingest/watermark"] = w.header.seq
                stamp = max(stamp, w.header.stamp_ns)
                out = Watermark()
                fill(out, "watermark")
                out.through_stamp_ns = stamp
                out.finished = w.finished
                if seq["keyframe"] > 0:
                    p = out.produced.add()
                    p.topic, p.seq = "external/keyframe", seq["keyframe"] - 1
                if seq["watermark"] > 0:
                    p = out.produced.add()
                    p.topic, p.seq = "external/watermark", seq["watermark"] - 1
                put(wm_pub, "watermark", out)
                done = done or w.finished
        # Stay until the recorder has closed the file.
        deadline = time.time() + 60
        while time.time() < deadline:
            if not list(s.liveliness().get(f"newton-presence/{run}/recorder")):
                break
            time.sleep(0.1)
        token.undeclare()
        for x in subs:
            x.undeclare()
    print(f"published {n_kf} keyframes", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]))
