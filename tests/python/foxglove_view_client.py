"""A Foxglove WebSocket client (subprotocol foxglove.sdk.v1) written from
the protocol's public description, independent of the server we test.

Connects to URL, subscribes to every channel the server advertises,
decodes each message with the protobuf descriptors the server sent, and
prints one JSON object when the server closes the connection (or after
TIMEOUT seconds): per topic the schema, message count and a few decoded
facts that the Rust test checks.

usage: foxglove_view_client.py URL TIMEOUT
"""

import base64
import json
import math
import struct
import sys
import time

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf import duration_pb2, timestamp_pb2  # noqa: F401 (register the well-known types)
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect


def message_class(schema_name, schema_b64):
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64)).file
    pool = descriptor_pool.DescriptorPool()
    done = set()
    # Well-known types the set leaves out come from protobuf itself.
    for name in {d for f in files for d in f.dependency} - {f.name for f in files}:
        proto = descriptor_pb2.FileDescriptorProto()
        descriptor_pool.Default().FindFileByName(name).CopyToProto(proto)
        pool.Add(proto)
        done.add(name)
    pending = list(files)
    # Add files once their dependencies are in (the set's order is not promised).
    while pending:
        ready = [f for f in pending if all(d in done for d in f.dependency)]
        if not ready:
            raise ValueError(f"{schema_name}: unresolved dependencies in the descriptor set")
        for f in ready:
            pool.Add(f)
            done.add(f.name)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def facts(schema, msg, seen):
    """What the test checks of each schema, accumulated in `seen`."""
    if schema == "foxglove.RawImage":
        per_pixel = {"rgb8": 3, "32FC1": 4}[msg.encoding]
        assert len(msg.data) == msg.width * msg.height * per_pixel, "image size"
        seen["sizes"] = sorted(set(seen.get("sizes", [])) | {f"{msg.width}x{msg.height} {msg.encoding}"})
    elif schema == "foxglove.FrameTransform":
        seen["children"] = sorted(set(seen.get("children", [])) | {msg.child_frame_id.split("_")[0]})
        assert math.isclose(
            msg.rotation.x**2 + msg.rotation.y**2 + msg.rotation.z**2 + msg.rotation.w**2, 1.0, rel_tol=1e-6
        ), "unit rotation"
    elif schema == "newton.ViewMetrics":
        seen["max_psnr"] = max(seen.get("max_psnr", 0.0), msg.psnr)
    elif schema == "foxglove.SceneUpdate":
        seen["max_entities"] = max(seen.get("max_entities", 0), len(msg.entities))
        seen["frames"] = sorted({e.frame_id.split("_")[0] for e in msg.entities})


def main():
    url, timeout = sys.argv[1], float(sys.argv[2])
    deadline = time.time() + timeout
    channels, classes, subscribed, topics = {}, {}, {}, {}
    next_sub = 1
    with connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None, open_timeout=10) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1", ws.subprotocol
        while time.time() < deadline:
            try:
                frame = ws.recv(timeout=max(0.1, deadline - time.time()))
            except TimeoutError:
                break
            except ConnectionClosed:
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    subs = []
                    for c in op["channels"]:
                        channels[c["id"]] = c
                        subscribed[next_sub] = c["id"]
                        subs.append({"id": next_sub, "channelId": c["id"]})
                        next_sub += 1
                    try:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    except ConnectionClosed:
                        break  # the run ended as it advertised its last channels
                continue
            if frame[0] != 1:  # only message data is of interest
                continue
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            channel = channels[subscribed[sub]]
            assert channel["encoding"] == "protobuf", channel
            name = channel["schemaName"]
            if channel["id"] not in classes:
                classes[channel["id"]] = message_class(name, channel["schema"])
            msg = classes[channel["id"]].FromString(frame[13:])
            t = topics.setdefault(channel["topic"], {"schema": name, "messages": 0, "last_log_time": 0})
            t["messages"] += 1
            t["last_log_time"] = max(t["last_log_time"], log_time)
            facts(name, msg, t)
    print(json.dumps({"advertised": sorted(c["topic"] for c in channels.values()), "topics": topics}))


if __name__ == "__main__":
    main()
