"""Counts messages per key on a zenoh router with the official Python
binding (eclipse-zenoh), until `expected` arrived, or until the publisher
is done (a line on stdin) and nothing more came for a few seconds, or a
timeout.

usage: zenoh_count.py ENDPOINT KEYEXPR EXPECTED
Prints `ready` once subscribed, then one JSON object of per-key counts.
"""
import json
import sys
import threading
import time

import zenoh

from newton_peer import client_config

QUIET_S = 10.0  # after the publisher is done, how long a silence ends the count
TIMEOUT_S = 300.0


def main(endpoint: str, keyexpr: str, expected: int) -> None:
    conf = client_config(endpoint)
    counts: dict = {}
    last = [time.time()]
    lock = threading.Lock()
    done = threading.Event()

    def on_sample(sample) -> None:
        with lock:
            k = str(sample.key_expr)
            counts[k] = counts.get(k, 0) + 1
            last[0] = time.time()

    def wait_for_publisher() -> None:
        sys.stdin.readline()
        done.set()

    threading.Thread(target=wait_for_publisher, daemon=True).start()
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(keyexpr, on_sample)
        print("ready", flush=True)
        deadline = time.time() + TIMEOUT_S
        while time.time() < deadline:
            with lock:
                if sum(counts.values()) >= expected:
                    break
                if done.is_set() and time.time() - last[0] > QUIET_S:
                    break
            time.sleep(0.05)
        sub.undeclare()
    print(json.dumps(counts), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
