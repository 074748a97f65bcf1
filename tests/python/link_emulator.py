"""A faulty network link between this machine and a network namespace, for
the network-fault test (tests/multiprocess.rs).

The kernels this project runs on have no `netem` queueing discipline
(CONFIG_NET_SCH_NETEM is not set: `tc qdisc add ... netem` answers
"Specified qdisc kind is unknown"), so the link is emulated here instead,
packet by packet: two TUN devices, one left in this namespace and one moved
into a new namespace NS, with every IP packet between them carried by this
program, which drops a fraction of them (seeded, so the pattern of drops is
the same each time), delays each by a fixed time, in order, and drops all of
them during an outage.

    link_emulator.py NS HOST_IP NS_IP LOSS DELAY_MS SEED

The namespace's side gets NS_IP, this side HOST_IP (point-to-point
addresses). Commands on stdin: `outage SECONDS` (drop everything for that long,
as an unplugged cable does; the line itself is answered with `outage over`
when it ends). On EOF or SIGTERM the namespace is deleted and the program
prints one JSON line of counts: packets forwarded, dropped by loss, dropped
during outages. It prints `ready` once the link carries packets.
"""
import collections
import fcntl
import json
import os
import random
import select
import signal
import struct
import subprocess
import sys
import time

TUNSETIFF = 0x400454CA
IFF_TUN = 0x0001
IFF_NO_PI = 0x1000
MTU = 65000  # fewer, larger packets: the link, not Python, should set the pace


def tun(name):
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
    return fd


def ip(*args):
    subprocess.run(["ip", *args], check=True)


def main(ns, host_ip, ns_ip, loss, delay_ms, seed):
    tag = f"{os.getpid() % 100000}"
    host_dev, ns_dev = f"nwt{tag}h", f"nwt{tag}n"
    ip("netns", "add", ns)
    try:
        run(ns, host_dev, ns_dev, host_ip, ns_ip, float(loss), float(delay_ms) / 1000.0, int(seed))
    finally:
        subprocess.run(["ip", "netns", "del", ns], check=False)


def run(ns, host_dev, ns_dev, host_ip, ns_ip, loss, delay, seed):
    host_fd, ns_fd = tun(host_dev), tun(ns_dev)
    ip("link", "set", ns_dev, "netns", ns)
    ip("addr", "add", host_ip, "peer", ns_ip, "dev", host_dev)
    ip("link", "set", host_dev, "mtu", str(MTU), "up")
    ip("-n", ns, "addr", "add", ns_ip, "peer", host_ip, "dev", ns_dev)
    ip("-n", ns, "link", "set", ns_dev, "mtu", str(MTU), "up")
    ip("-n", ns, "link", "set", "lo", "up")

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    rng = random.Random(seed)
    counts = {"forwarded": 0, "lost": 0, "outage_dropped": 0, "outages": 0}
    # Each direction is a FIFO of (due time, packet): a fixed delay keeps order.
    queues = {host_fd: collections.deque(), ns_fd: collections.deque()}
    other = {host_fd: ns_fd, ns_fd: host_fd}
    outage_until = 0.0
    announce_end = False
    stdin = sys.stdin.fileno()
    print("ready", flush=True)

    while not stop:
        now = time.monotonic()
        if announce_end and now >= outage_until:
            announce_end = False
            print("outage over", flush=True)
        due = [q[0][0] for q in queues.values() if q]
        if announce_end:
            due.append(outage_until)
        timeout = max(0.0, min(due) - now) if due else 0.5
        readable, _, _ = select.select([host_fd, ns_fd, stdin], [], [], timeout)
        now = time.monotonic()
        for fd in readable:
            if fd == stdin:
                line = sys.stdin.readline()
                if not line:
                    stop.append(True)
                    break
                words = line.split()
                if len(words) == 2 and words[0] == "outage":
                    outage_until = now + float(words[1])
                    announce_end = True
                    counts["outages"] += 1
                continue
            while True:
                try:
                    packet = os.read(fd, MTU + 100)
                except BlockingIOError:
                    break
                if now < outage_until:
                    counts["outage_dropped"] += 1
                elif rng.random() < loss:
                    counts["lost"] += 1
                else:
                    queues[other[fd]].append((now + delay, packet))
        now = time.monotonic()
        for fd, q in queues.items():
            while q and q[0][0] <= now:
                _, packet = q.popleft()
                try:
                    os.write(fd, packet)
                    counts["forwarded"] += 1
                except (BlockingIOError, OSError):
                    counts["lost"] += 1  # the device's queue is full: dropped, as a link would

    print(json.dumps(counts), flush=True)


if __name__ == "__main__":
    if len(sys.argv) != 7:
        sys.exit(__doc__)
    main(*sys.argv[1:])
