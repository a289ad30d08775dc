#!/usr/bin/env python3
"""The host bus against the loopback hub, without the protocol: what the transport itself costs.

    python tools/bench_hostbus.py timeouts            # how long a 0.4 ms receive timeout really waits
    python tools/bench_hostbus.py calls               # CPU per send() and per empty recv(timeout=0)
    python tools/bench_hostbus.py echo --repeat 3     # round trip through an echo process at 1 kHz

``echo`` starts a second process that sends back every frame it receives (no codec, no physics), and
alternates the buses run by run so that both see the same machine load. Prefix with ``chrt -f 20`` to
run everything at SCHED_FIFO (the echo process and a hub it starts inherit it). Prints markdown tables.
"""
from __future__ import annotations

import argparse
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.reports.numbers import percentiles  # noqa: E402
from rths_common.link import hub  # noqa: E402

ECHO = """
import sys, can
sys.path.insert(0, sys.argv[3])
from rths_common.link import hub
bus = hub.open_client(int(sys.argv[2])) if sys.argv[1] == "hub" else can.Bus(interface="hostbus", channel=sys.argv[2])
print("ready", flush=True)
while True:
    m = bus.recv(timeout=2.0)
    if m is None:
        break
    if m.arbitration_id == 0x7FF:
        break
    bus.send(can.Message(arbitration_id=m.arbitration_id + 1, data=m.data, is_extended_id=False))
bus.shutdown()
"""


def pct(v: list[float] | np.ndarray) -> str:
    return " | ".join(f"{q:.0f}" for q in percentiles(v, ("p50", "p90", "p99", "max")).values())


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def open_bus(kind: str, where: str) -> can.BusABC:
    if kind == "hub":
        return hub.open_client(int(where))
    return can.Bus(interface="hostbus", channel=where)


def part_timeouts(n: int) -> None:
    t_s = 0.0004
    hb_dir = tempfile.mkdtemp(prefix="rths-bench-") + "/bus"
    a, b = can.Bus(interface="hostbus", channel=hb_dir), can.Bus(interface="hostbus", channel=hb_dir)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(f"\0rths-bench-{os.getpid()}")
    s.setblocking(False)
    p = select.poll()
    p.register(s, select.POLLIN)
    e = select.epoll()
    e.register(s.fileno(), select.EPOLLIN)
    t = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    t.bind(f"\0rths-bench-t-{os.getpid()}")
    t.settimeout(t_s)

    def settimeout_recv():
        try:
            t.recv(64)
        except socket.timeout:
            pass

    waits = {"hostbus recv(timeout)": lambda: b.recv(timeout=t_s),
             "select.select": lambda: select.select([s], [], [], t_s),
             "select.poll (ms argument)": lambda: p.poll(t_s * 1e3),
             "select.epoll": lambda: e.poll(t_s),
             "socket.settimeout + recv": settimeout_recv,
             "time.sleep": lambda: time.sleep(t_s)}
    res: dict[str, list[float]] = {k: [] for k in waits}
    for _ in range(n // 10):
        for name, f in waits.items():  # interleaved, ten at a time
            for _ in range(10):
                t0 = time.perf_counter_ns()
                f()
                res[name].append((time.perf_counter_ns() - t0) / 1e3)
    print(f"\nEmpty wait of {t_s * 1e3:.1f} ms, {n} each, Python {sys.version.split()[0]}, "
          f"load average {loadavg()}\n")
    print("| wait | p50 µs | p90 µs | p99 µs | max µs |\n|---|---|---|---|---|")
    for name, v in res.items():
        print(f"| {name} | {pct(v)} |")
    a.shutdown()
    b.shutdown()


def part_calls(n: int, hub_port: int) -> None:
    hb_dir = tempfile.mkdtemp(prefix="rths-bench-") + "/bus"
    print(f"\nCPU per call, {n} calls x 5 rounds (median of rounds), load average {loadavg()}\n")
    print("| bus | send() µs | empty recv(timeout=0) µs |\n|---|---|---|")
    for kind, where in (("hostbus", hb_dir), ("hub", str(hub_port))):
        tx, rx = open_bus(kind, where), open_bus(kind, where)
        m = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
        sends, drains = [], []
        for _ in range(5):
            t0 = time.process_time_ns()
            for _ in range(n):
                tx.send(m)
            sends.append((time.process_time_ns() - t0) / n / 1e3)
            time.sleep(0.2)
            while rx.recv(timeout=0.05) is not None:
                pass
            t0 = time.process_time_ns()
            for _ in range(n):
                rx.recv(timeout=0.0)
            drains.append((time.process_time_ns() - t0) / n / 1e3)
        print(f"| {kind} | {np.median(sends):.1f} | {np.median(drains):.1f} |")
        tx.shutdown()
        rx.shutdown()


def echo_run(kind: str, where: str, count: int) -> np.ndarray:
    child = subprocess.Popen([sys.executable, "-c", ECHO, kind, where, str(Path(__file__).resolve().parents[1])],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        bus = open_bus(kind, where)
        time.sleep(0.3)
        rtt = np.full(count, np.nan)
        period_ns = 1_000_000
        t_next = time.perf_counter_ns()
        for k in range(count):
            t_next += period_ns
            t0 = time.perf_counter_ns()
            bus.send(can.Message(arbitration_id=0x100, data=k.to_bytes(4, "little"), is_extended_id=False))
            while True:
                left = (t_next - time.perf_counter_ns()) * 1e-9
                m = bus.recv(timeout=max(left, 0.0))
                if m is None:
                    break
                if m.arbitration_id == 0x101 and int.from_bytes(m.data, "little") == k:
                    rtt[k] = (time.perf_counter_ns() - t0) / 1e3
            while time.perf_counter_ns() < t_next:
                pass
        bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
        bus.shutdown()
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return rtt


def part_echo(count: int, repeat: int, hub_port: int) -> None:
    hb_dir = tempfile.mkdtemp(prefix="rths-bench-") + "/bus"
    print(f"\nRound trip through an echo process, {count} frames at 1 kHz per run "
          f"(policy {os.sched_getscheduler(0)}: 0 normal, 1 FIFO)\n")
    print("| bus | answered in the period | p50 µs | p90 µs | p99 µs | max µs | load average |\n"
          "|---|---|---|---|---|---|---|")
    for _ in range(repeat):
        for kind, where in (("hostbus", hb_dir), ("hub", str(hub_port))):
            rtt = echo_run(kind, where, count)
            ok = rtt[np.isfinite(rtt)]
            print(f"| {kind} | {ok.size}/{count} | {pct(ok)} | {loadavg()} |", flush=True)
            time.sleep(2.0 if kind == "hub" else 0.2)  # let the hub leave between runs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=("timeouts", "calls", "echo"))
    ap.add_argument("--count", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--hub-port", type=int, default=55888)
    args = ap.parse_args()
    if args.part == "timeouts":
        part_timeouts(args.count)
    elif args.part == "calls":
        part_calls(args.count, args.hub_port)
    else:
        part_echo(args.count, args.repeat, args.hub_port)
    return 0


if __name__ == "__main__":
    sys.exit(main())
