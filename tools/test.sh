#!/usr/bin/env bash
# Installs what the tests need, then runs them: the README's test command.
#   lavapipe (Mesa's CPU Vulkan driver) for the wgpu tests, openssl, the Python peers
#   the tests compare against (the official MCAP reader, the zenoh binding,
#   scikit-image, evo), and the zenohd router (built once, kept in ~/.cargo/bin).
# Each install is skipped when already there; extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$HOME/.cargo/bin:$PATH"

echo "== lavapipe (Mesa's CPU Vulkan driver) for the wgpu tests, openssl for tools/secure-bus.sh, iproute2 for the network-fault test"
if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || ! command -v openssl >/dev/null 2>&1 || ! command -v ip >/dev/null 2>&1; then
  if command -v sudo >/dev/null 2>&1 && [ "$(id -u)" != 0 ]; then SUDO=sudo; else SUDO=; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 openssl iproute2
fi

echo "== python peers (official MCAP reader, zenoh binding, scikit-image, evo, rosbags, plyfile, the Rerun CLI, websockets for the Foxglove client; protobuf comes with mcap-protobuf-support)"
python3 -m pip install --quiet --disable-pip-version-check \
  mcap==1.6.0 mcap-protobuf-support==0.6.0 scikit-image==0.26.0 eclipse-zenoh==1.10.2 evo==1.38.1 rosbags==0.11.9 plyfile==1.1.5 \
  rerun-sdk==0.46.1 websockets==15.0.1

echo "== zenohd router (cached in ~/.cargo/bin once built)"
if ! zenohd --version 2>/dev/null | grep -q "1.10.2"; then
  cargo install zenohd --locked --version 1.10.2
fi

echo "== tests"
cargo test --release --workspace "$@"
