"""A caller outside the dataflow using the renderer's query API, with the
official Python zenoh binding and protobuf runtime only.

It takes the camera and ground-truth pose of one ingested frame from
newton/<run>/ingest/frames, then asks newton-query/<run>/renderer for a
render of that pose (a newton.RenderRequest) until one comes back (the
renderer has no field before the trainer's first snapshots). It also sends
a request with a 0x0 camera, which must be refused with an error reply,
then the first request again with `fresh` set (the renderer asks the
trainer for its current snapshots first),
and asks newton-query/<run>/trainer for the current snapshots (one reply
per model). Prints one JSON line: the render's size, models and mean
colour, the error text, and the models whose snapshots came back.
usage: render_query.py ENDPOINT SCHEMAS.bin RUN FRAME_INDEX
"""
import json
import queue
import sys
import time

import zenoh
from newton_peer import classes, client_config


def ask(session, key, payload):
    """The first reply to a get: ("ok", bytes) or ("err", text); None if none came."""
    for reply in session.get(key, payload=payload, timeout=5.0):
        if reply.ok is not None:
            return "ok", reply.ok.payload.to_bytes()
        return "err", reply.err.payload.to_bytes().decode("utf-8", "replace")
    return None


def main(endpoint, schemas, run, frame_index):
    RgbdFrame, RenderRequest, RenderedView, TrainerSnapshot = classes(schemas, "newton.RgbdFrame", "newton.RenderRequest", "newton.RenderedView", "newton.TrainerSnapshot")
    conf = client_config(endpoint)
    frames = queue.Queue()
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(f"newton/{run}/ingest/frames", lambda x: frames.put(x.payload.to_bytes()))
        print("ready", flush=True)
        while True:
            f = RgbdFrame.FromString(frames.get(timeout=60))
            if f.frame_index >= frame_index:
                break
        sub.undeclare()
        key = f"newton-query/{run}/renderer"
        request = RenderRequest()
        request.header.schema_version = 1
        request.camera.CopyFrom(f.camera)
        request.pose.CopyFrom(f.gt_pose)
        deadline = time.time() + 120
        view, last_error = None, None
        while time.time() < deadline:
            got = ask(s, key, request.SerializeToString())
            if got and got[0] == "ok":
                view = RenderedView.FromString(got[1])
                break
            last_error = got[1] if got else "no reply"
            time.sleep(0.2)
        if view is None:
            print(json.dumps({"error": f"no render: {last_error}"}), flush=True)
            return 1
        bad = RenderRequest()
        bad.CopyFrom(request)
        bad.camera.width = 0
        refused = ask(s, key, bad.SerializeToString())
        request.fresh = True
        got = ask(s, key, request.SerializeToString())
        fresh = RenderedView.FromString(got[1]) if got and got[0] == "ok" else None
        snapshots = [TrainerSnapshot.FromString(r.ok.payload.to_bytes()) for r in s.get(f"newton-query/{run}/trainer", timeout=5.0) if r.ok is not None]
        rgb = view.rgb
        print(json.dumps({
            "width": view.camera.width,
            "height": view.camera.height,
            "rgb_bytes": len(rgb),
            "depth_bytes": len(view.depth),
            "models": [m.model_id for m in view.models],
            "mean_rgb": sum(rgb) / max(len(rgb), 1),
            "refused": refused[1] if refused and refused[0] == "err" else None,
            "fresh_models": [m.model_id for m in fresh.models] if fresh else got,
            "snapshot_models": [m.model_id for m in snapshots if len(m.parameters) > 0],
        }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])))
