"""Decodes every message of an MCAP file with the official Python reader
(mcap + mcap-protobuf-support) and prints per-topic counts as JSON.

Exits non-zero if any message fails to decode. Used by tests/pipeline.rs.
"""
import json
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path: str) -> None:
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
            if schema.name == "foxglove.SceneUpdate":
                frames = {e.frame_id.split("_")[0] for e in decoded.entities}
                if frames != {"keyframe"} or any(not e.spheres for e in decoded.entities):
                    raise SystemExit(f"{channel.topic}: entities not spheres on keyframe frames: {frames}")
            if schema.name.startswith("newton.") and decoded.header.seq != message.sequence:
                raise SystemExit(f"{channel.topic}: header seq {decoded.header.seq} != mcap sequence {message.sequence}")
    print(json.dumps({"counts": counts, "schemas": schemas, "metadata": sorted(metadata)}))


if __name__ == "__main__":
    main(sys.argv[1])
