"""Decodes every message of an MCAP file with the official Python reader
(mcap + mcap-protobuf-support) and prints per-topic counts as JSON.

Frames (`newton.RgbdFrame`) have their pixel filter undone here, with
numpy, from the description in messages.proto (PNG's Up filter), and
`frames_sha256` is the digest of every frame's plain rgb and depth bytes
in order: equal digests mean the same pixels, however they travelled.

Exits non-zero if any message fails to decode. Used by tests/pipeline.rs.
"""
import hashlib
import json
import sys
from collections import Counter

import numpy as np

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def plain_pixels(frame) -> bytes:
    """rgb then depth (depth_u16, else f32 depth) as they were before any filter."""
    w, h = frame.camera.width, frame.camera.height
    rgb = np.frombuffer(frame.rgb, dtype=np.uint8).reshape(h, w * 3)
    if frame.depth_u16:
        depth = np.frombuffer(frame.depth_u16, dtype="<u2").reshape(h, w)
    else:
        depth = np.frombuffer(frame.depth, dtype=np.uint8).reshape(h, w * 4)
    # A recording written before the field existed carries no filter.
    pixel_filter = getattr(frame, "pixel_filter", 0)
    if pixel_filter == 1:  # Up: each row is its difference from the row above
        rgb = np.cumsum(rgb, axis=0, dtype=np.uint8)
        if frame.depth_u16:
            depth = np.cumsum(depth, axis=0, dtype=np.uint16)
    elif pixel_filter != 0:
        raise SystemExit(f"frame {frame.frame_index}: unknown pixel_filter {pixel_filter}")
    return rgb.tobytes() + depth.astype("<u2" if frame.depth_u16 else np.uint8).tobytes()


def main(path: str) -> None:
    pixels = hashlib.sha256()
    counts: Counter = Counter()
    schemas = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            schemas[channel.topic] = schema.name
            # Touch a field so a schema/data mismatch cannot go unnoticed.
            if schema.name == "newton.RgbdFrame":
                assert len(decoded.rgb) == decoded.camera.width * decoded.camera.height * 3
                if channel.topic.endswith("ingest/frames"):
                    pixels.update(plain_pixels(decoded))
            if schema.name == "foxglove.SceneUpdate":
                frames = {e.frame_id.split("_")[0] for e in decoded.entities}
                if frames != {"keyframe"} or any(not e.spheres for e in decoded.entities):
                    raise SystemExit(f"{channel.topic}: entities not spheres on keyframe frames: {frames}")
            if schema.name.startswith("newton.") and decoded.header.seq != message.sequence:
                raise SystemExit(f"{channel.topic}: header seq {decoded.header.seq} != mcap sequence {message.sequence}")
    print(
        json.dumps(
            {"counts": counts, "schemas": schemas, "metadata": sorted(metadata), "frames_sha256": pixels.hexdigest()}
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
