"""Counts messages per key on a zenoh router with the official Python
binding (eclipse-zenoh), until `expected` arrived or a timeout.

usage: zenoh_count.py ENDPOINT KEYEXPR EXPECTED
Prints `ready` once subscribed, then one JSON object of per-key counts.
"""
import json
import sys
import threading
import time

import zenoh

from newton_peer import client_config


def main(endpoint: str, keyexpr: str, expected: int) -> None:
    conf = client_config(endpoint)
    counts: dict = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            k = str(sample.key_expr)
            counts[k] = counts.get(k, 0) + 1

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(keyexpr, on_sample)
        print("ready", flush=True)
        deadline = time.time() + 60
        while time.time() < deadline:
            with lock:
                if sum(counts.values()) >= expected:
                    break
            time.sleep(0.05)
        sub.undeclare()
    print(json.dumps(counts), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
