#!/usr/bin/env bash
# Makes what a secured multi-process run needs, in DIR (default: secure):
#   ca.pem                      a test certificate authority (10 days)
#   router.pem, router-key.pem  the router's TLS certificate for localhost / 127.0.0.1
#   mapper.pem, viewer.pem (+ -key.pem)  client certificates, for mutual TLS
#   users.txt                   the router's known users (user:password lines)
#   mapper.password, viewer.password, and P.password for each participant P
#                               of PARTICIPANTS
#   router.json5                zenohd's configuration: TRANSPORT/127.0.0.1:PORT,
#                               user/password authentication, and access rules:
#                               `mapper` (the stages) may do everything with run
#                               RUN's keys, `viewer` may only subscribe, each
#                               participant's own user may publish only as that
#                               participant (subscribe and query as any), nobody
#                               else may do anything
#   mapper.args, viewer.args, P.args   the `--set` flags a participant passes
#
# usage: [TRANSPORT=tcp|tls|quic] tools/secure-bus.sh [DIR] [PORT] [RUN]
#   TRANSPORT (default tcp): tcp authenticates and enforces the rules but does
#   not encrypt; tls and quic encrypt too, but zenoh 1.10.2's TLS link is
#   unsound under traffic both ways (eclipse-zenoh/zenoh#2557) and in our
#   measurements about one secured run in three over tls or quic lost a
#   message and stopped at the stall deadline. Use tls/quic where secrecy
#   matters more than that, or a VPN/ssh tunnel under tcp.
#   NEWTON=path/to/newton (default: newton on PATH, else target/release/newton)
#   PIPELINE=pipeline.toml whose [bus] the router config starts from (default: the repo's)
#   PARTICIPANTS="ingest tracker ..." who gets a user of their own (default: the
#   stages, trainer workers 1 and 2, and the recorder)
# then:
#   zenohd -c DIR/router.json5 &
#   newton stage recorder $(cat DIR/mapper.args) --out runs/secure & ...
# These are test certificates: for a real deployment use your own CA.
set -euo pipefail
DIR=${1:-secure}
PORT=${2:-7447}
RUN=${3:-default}
PARTICIPANTS=${PARTICIPANTS:-ingest tracker allocator trainer trainer.1 trainer.2 renderer metrics recorder}
TRANSPORT=${TRANSPORT:-tcp}
case "$TRANSPORT" in tcp|tls|quic) ;; *) echo "secure-bus.sh: TRANSPORT is tcp, tls or quic, not $TRANSPORT" >&2; exit 2 ;; esac
REPO=$(cd "$(dirname "$0")/.." && pwd)
NEWTON=${NEWTON:-$(command -v newton || echo "$REPO/target/release/newton")}
PIPELINE=${PIPELINE:-$REPO/pipeline.toml}
# Paths given relative to where the script was started.
case "$NEWTON" in */*) NEWTON=$(cd "$(dirname "$NEWTON")" && pwd)/$(basename "$NEWTON") ;; esac
PIPELINE=$(cd "$(dirname "$PIPELINE")" && pwd)/$(basename "$PIPELINE")
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)
case "$DIR" in *" "*) echo "secure-bus.sh: DIR must not contain spaces ($DIR)" >&2; exit 2 ;; esac
cd "$DIR"

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
key ca-key.pem
openssl req -x509 -new -key ca-key.pem -days 10 -subj "/CN=newton test CA" -out ca.pem 2>/dev/null
sign() { # NAME SUBJECT_ALT_NAMES
  key "$1-key.pem"
  openssl req -new -key "$1-key.pem" -subj "/CN=$1" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n' "$2" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 10 -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
sign router "DNS:localhost,IP:127.0.0.1"
sign mapper "DNS:mapper"
sign viewer "DNS:viewer"

: > users.txt
for u in mapper viewer $PARTICIPANTS; do
  openssl rand -hex 16 > "$u.password"
  echo "$u:$(cat "$u.password")" >> users.txt
done
chmod 600 ./*-key.pem ./*.password users.txt

ACCESS='[{users=["mapper"],publish=true,subscribe=true,query=true},{users=["viewer"],subscribe=true}'
for p in $PARTICIPANTS; do
  ACCESS="$ACCESS,{users=[\"$p\"],participants=[\"$p\"],publish=true,subscribe=true,query=true}"
done
ACCESS="$ACCESS]"
TLS=()
HOST=127.0.0.1   # a TLS certificate names localhost, so tls and quic connect by name
[ "$TRANSPORT" = tcp ] || HOST=localhost
if [ "$TRANSPORT" != tcp ]; then
  TLS=(--set "bus.tls.root_ca=\"$DIR/ca.pem\"")
fi
ROUTER_TLS=()
if [ "$TRANSPORT" != tcp ]; then
  ROUTER_TLS=("${TLS[@]}" --set "bus.tls.certificate=\"$DIR/router.pem\"" --set "bus.tls.private_key=\"$DIR/router-key.pem\"")
fi
"$NEWTON" router-config --pipeline "$PIPELINE" --listen "$TRANSPORT/127.0.0.1:$PORT" \
  --set "run.name=\"$RUN\"" "${ROUTER_TLS[@]}" \
  --set "bus.auth.users_file=\"$DIR/users.txt\"" \
  --set "bus.access=$ACCESS" > router.json5

for u in mapper viewer $PARTICIPANTS; do
  printf '%s\n' \
    "--set" "bus.mode=client" \
    "--set" "bus.connect=[\"$TRANSPORT/$HOST:$PORT\"]" \
    "${TLS[@]}" \
    "--set" "bus.auth.user=\"$u\"" \
    "--set" "bus.auth.password_file=\"$DIR/$u.password\"" > "$u.args"
done
echo "wrote $DIR: zenohd -c $DIR/router.json5; participants add \$(cat $DIR/mapper.args) (viewers: viewer.args)"
