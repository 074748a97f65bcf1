#!/usr/bin/env bash
# Checks whether the installed zenohd accepts a client by public key, as
# issue 16's public-key authentication would need. zenohd 1.10.2 does not:
# its `known_keys_file` is ignored (eclipse-zenoh/zenoh#1339), so every key
# is refused. Once this prints "accepted", `[bus.auth]` can map a key pair
# and known keys onto zenoh's `transport.auth.pubkey`.
#
# Needs zenohd, openssl and the Python zenoh binding (`bash tools/test.sh`
# installs zenohd and the Python packages). Usage:
# tools/zenoh-pubkey-check.sh [PORT]
set -euo pipefail
port=${1:-17447}
dir=$(mktemp -d)
trap 'kill "${router:-0}" 2>/dev/null || true; rm -rf "$dir"' EXIT
for who in router client; do
    openssl genrsa -traditional -out "$dir/$who.key" 2048 2>/dev/null
    openssl rsa -in "$dir/$who.key" -RSAPublicKey_out -out "$dir/$who.pub" 2>/dev/null
done
cat > "$dir/router.json5" <<EOF
{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:$port"] }, scouting: { multicast: { enabled: false } },
  transport: { auth: { pubkey: { public_key_file: "$dir/router.pub", private_key_file: "$dir/router.key",
                                 known_keys_file: "$dir/client.pub" } } } }
EOF
RUST_LOG=zenoh_transport=debug zenohd -c "$dir/router.json5" > "$dir/zenohd.log" 2>&1 &
router=$!
sleep 2
verdict=$(python3 - "$dir" "$port" <<'EOF'
import json, sys
import zenoh
d, port = sys.argv[1], sys.argv[2]
conf = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"pubkey": {"public_key_file": f"{d}/client.pub", "private_key_file": f"{d}/client.key"}}}}
try:
    zenoh.open(zenoh.Config.from_json5(json.dumps(conf))).close()
    print("accepted")
except Exception as e:
    print(f"refused ({e})")
EOF
)
echo "$(zenohd --version 2>/dev/null | tail -1): a client whose key is in known_keys_file is $verdict"
grep -o "PubKey extension[^.]*\. [^.]*\." "$dir/zenohd.log" | head -1 || true
