#!/usr/bin/env bash
# A live camera faster than the stream: an external ROS 2 publisher (the
# Python peer tests/python/ros2_publisher.py, CDR over zenoh, congestion
# control Block) sends the embedded room's frames round and round at RATE Hz
# for SECONDS through a zenohd router, and `newton run` maps them live
# (ingest kind ros2, the default pipeline otherwise). Prints what was sent,
# what the recording holds, how far the recording fell behind the camera,
# the wall time and the run's peak resident memory.
#
# usage: tools/live-load.sh [RATE] [SECONDS] [OUT] [--set KEY=VALUE ...]
#   RATE     frames per second (default 30: three times the room's 10 Hz)
#   SECONDS  how long the camera publishes (default 120)
#   OUT      the run's folder (default runs/live-load)
# Needs zenohd and the Python peers (bash tools/test.sh installs both) and a
# release build (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/.."
rate=${1:-30}
seconds=${2:-120}
out=${3:-runs/live-load}
shift $(( $# < 3 ? $# : 3 ))
newton=target/release/newton
[ -x "$newton" ] || { echo "build first: cargo build --release" >&2; exit 2; }
command -v zenohd >/dev/null || { echo "zenohd is needed on PATH (bash tools/test.sh installs it)" >&2; exit 2; }

port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
endpoint="tcp/127.0.0.1:$port"
rm -rf "$out"
mkdir -p "$out"
zenohd -c tools/zenohd.json5 --listen "$endpoint" >"$out/zenohd.log" 2>&1 &
router=$!
trap 'kill $router $publisher 2>/dev/null || true' EXIT
publisher=
for _ in $(seq 100); do
  python3 -c "import socket; socket.create_connection(('127.0.0.1', $port))" 2>/dev/null && break
  sleep 0.1
done

python3 tests/python/ros2_publisher.py recordings/room.mcap "$endpoint" --rate "$rate" --seconds "$seconds" \
  >"$out/publisher.json" 2>"$out/publisher.log" &
publisher=$!
echo "== camera: $rate Hz for $seconds s on $endpoint; newton run (live) into $out/run"
/usr/bin/time -f "%e %M" -o "$out/time.txt" "$newton" run --out "$out/run" \
  --set run.mode=live --set stages.ingest.kind=ros2 --set "stages.ingest.connect=[\"$endpoint\"]" \
  --set stages.ingest.color_topic=/camera/color/image_raw \
  --set stages.ingest.depth_topic=/camera/aligned_depth_to_color/image_raw \
  --set stages.ingest.camera_info_topic=/camera/color/camera_info "$@" >"$out/run.log" 2>&1 || true
wait "$publisher" || true

python3 - "$out" "$rate" <<'EOF'
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
out, rate = sys.argv[1], float(sys.argv[2])
sent = json.load(open(f"{out}/publisher.json"))
wall, peak_kb = open(f"{out}/time.txt").read().split()[-2:]
frames = []  # (camera stamp, recorded at), both in ns
with open(f"{out}/run/run.mcap", "rb") as f:
    for _, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        if channel.topic.endswith("/ingest/frames"):
            frames.append((decoded.header.stamp_ns, message.log_time))
summary = json.load(open(f"{out}/run/summary.json"))
first_stamp, first_log = frames[0] if frames else (0, 0)
behind = max(((log - first_log) - (stamp - first_stamp)) / 1e9 for stamp, log in frames) if frames else 0.0
print(json.dumps({
    "sent": sent["frames"], "recorded": len(frames), "lost": sent["frames"] - len(frames),
    "camera_seconds": sent["seconds"], "camera_blocked_at_most_s": sent["max_lag_s"],
    "recording_behind_the_camera_at_most_s": round(behind, 1),
    "complete": summary.get("complete"), "wall_s": float(wall), "peak_resident_mb": round(int(peak_kb) / 1024),
}))
EOF
