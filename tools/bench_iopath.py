#!/usr/bin/env python3
"""CPU per cycle of the controller loop's I/O paths (read, send, record) in real time, against a rig peer.

    python tools/bench_iopath.py                               # this tree, 3 runs of 4000 cycles
    python tools/bench_iopath.py --trees /tmp/base . --repeat 5   # two code trees, runs interleaved

Each run is a fresh process that imports ``controller`` from one tree and builds a real
:class:`controller.runtime.loop.ControlLoop` for the demo's OSI case (``hybrid_vrths_elcentro.toml``) on a host
bus of its own. A peer process on that bus answers every ``RTHS_Command`` as ``rig-sim run`` does:
``RIG_Feedback`` echoing the command's alive counter (a stand-in actuator integrating the valve command,
force from the specimen's spring), ``RIG_Hydraulics`` every 10 commands, ``RIG_Status`` every 100. The
controller side sleeps to each 1 kHz deadline on the loop's own :class:`DeadlineClock` (so every cycle
starts cold, as in the real loop) and runs, timed per path:

* read: ``ControlLoop._drain`` (receive, frame record, classify, take the values);
* work: the target, compensator, control law and safety check (not ours to cut; run so that the caches
  are as cold as in the real loop, timed for reference);
* send: ``ControlLoop._cycle_io`` (encode, bus send, frame record);
* record: ``source.feedback`` is not counted; ``ControlLoop._record`` (diagnostics, telemetry row).

The controller is pinned to the last CPU at SCHED_FIFO 50 and the peer to the first at 40 (as ``rths
run`` and ``rig-sim run`` do), where permitted. Prints the machine-speed calibration, then per tree the
median over runs of each path's p50 / p90 / p99 (µs) and the load average. ``--json`` for one run's raw
percentiles (used by the interleaving driver).

Instruction counts (deterministic, for the pure-Python parts), per path, with ``--inproc``: the same
loop objects in one process, the peer a second bus member driven by raw socket calls, no sleeps::

    for m in none read send record; do PYTHONHASHSEED=0 valgrind --tool=callgrind \
        --callgrind-out-file=/dev/null python tools/bench_iopath.py --inproc $m --cycles 2000; done

(``Ir(path) - Ir(none)``) / 2000 is the path's count per cycle. numba's cache does not match valgrind's
CPU: the first run under valgrind compiles the kernels (its count is not comparable), later runs load them.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
PATHS = ("read", "work", "send", "record", "cycle")

PEER = r"""
import os, sys
sys.path.insert(0, sys.argv[1])
from rths_common.link.codec import Link
from rths_common.link.hostbus import HostBus
from rths_common.realtime import enter_realtime
cpu = int(sys.argv[3])
if cpu >= 0:
    enter_realtime(priority=40, cpu=cpu, role="rig")
bus = HostBus(channel=sys.argv[2])
link = Link("RIG")
cmd_id, ctl_id = link.frame_id("RTHS_Command"), link.frame_id("RTHS_Control")
print("ready", flush=True)
x_m, n = 0.0, 0
while True:
    m = bus.recv(timeout=5.0)
    if m is None:
        break
    if m.arbitration_id == ctl_id:
        rx = link.classify(m, 0)
        if rx.usable and rx.values["control_request"] == 4:  # REQ_STOP: the bench is over
            break
        continue
    if m.arbitration_id != cmd_id:
        continue
    rx = link.classify(m, n * 1_000_000)
    if not rx.usable:
        continue
    # stand-in actuator: 0.0525 m/s per V (63 L/min over 2e-3 m2 at 10 V), the specimen's spring
    x_m = max(-0.4, min(0.4, x_m + 0.0525e-3 * rx.values["valve_cmd_v"]))
    bus.send(link.encode("RIG_Feedback", {"command_counter_echo": rx.counter, "disp_m": x_m,
                                          "force_n": 1.19e6 * x_m}))
    n += 1
    if n % 10 == 0:
        bus.send(link.encode("RIG_Hydraulics", {"p_a_pa": 11e6, "p_b_pa": 10e6, "supply_pa": 21e6,
                                                "valve_current_a": 1e-3 * rx.values["valve_cmd_v"]}))
    if n % 100 == 1:
        bus.send(link.encode("RIG_Status", {"rig_state": 2, "first_fault": 0, "fault_watchdog": 0,
                                            "fault_stroke": 0, "fault_force": 0, "fault_supply": 0,
                                            "fault_command_e2e": 0, "fault_sensor": 0,
                                            "fault_stop_request": 0, "fault_internal": 0,
                                            "rx_error_count": 0, "rig_time_s": (n * 1e-3) % 16000}))
bus.shutdown()
"""


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def one_run(tree: Path, cycles: int, rt: bool) -> dict:
    """One measurement in this process (``controller`` imported from ``tree``)."""
    sys.path.insert(0, str(tree))
    import math

    import numpy as np

    import controller
    from controller.commands.runner import _diagnostic_keys, build_source
    from controller.config.testdef import load_test
    from controller.runtime import safety as sf
    from controller.runtime.loop import ControlLoop
    from controller.runtime.telemetry import RunFolder
    from controller.runtime.timing import DeadlineClock
    from rths_common.link.codec import Link
    from rths_common.link.hostbus import HostBus
    from rths_common.realtime import enter_realtime, leave_realtime

    assert Path(controller.__file__).resolve().is_relative_to(tree.resolve()), controller.__file__
    cfg = load_test(tree / "controller" / "config" / "scenarios" / "hybrid_vrths_elcentro.toml")
    tmp = Path(tempfile.mkdtemp(prefix="rths-bench-iopath-"))
    channel = str(tmp / "bus")
    cpus = sorted(os.sched_getaffinity(0))
    peer = subprocess.Popen([sys.executable, "-c", PEER, str(tree), channel,
                             str(cpus[0] if rt and len(cpus) > 1 else -1)],
                            stdout=subprocess.PIPE, text=True)
    try:
        if peer.stdout.readline().strip() != "ready":
            raise RuntimeError("the peer did not start")
        bus = HostBus(channel=channel)
        source = build_source(cfg, None)
        law_keys, comp_keys = _diagnostic_keys(cfg)
        run = RunFolder(tmp / "run", [f"law_{k}" for k in law_keys] + [f"comp_{k}" for k in comp_keys],
                        cfg.output.chunk_cycles)
        loop = ControlLoop(bus, Link("RTHS"), cfg, source, run)
        loop.state = sf.RUNNING
        n_cycles = min(cycles, source.n_cycles)
        times = np.zeros((n_cycles, len(PATHS)), np.int64)
        clock_ns = time.perf_counter_ns
        setup = enter_realtime(role="controller") if rt else None
        try:
            clock = DeadlineClock(loop.dt_s)
            loop._clock = clock
            clock.start()
            last = None
            for _ in range(50):  # the peer answers: settle the counters, then measure
                clock.wait()
                loop._drain()
                loop._cycle_io(0.0, active=False)
            loop._drain()
            loop.fb_new = False
            for j in range(n_cycles):
                late = clock.wait()
                t0 = clock_ns()
                period = 0 if last is None else t0 - last
                last = t0
                loop._drain()
                t1 = clock_ns()
                fb_new, loop.fb_new = loop.fb_new, False
                x_m, f_n = loop.fb_disp_m, loop.fb_force_n
                age_s = (t1 - loop.fb_ns) * 1e-9
                target = source.target_m(j)
                command = loop.comp.step(target, x_m)
                valve = loop.law.step(command, x_m, f_n) if math.isfinite(x_m) else 0.0
                loop.safety.check(cycle=loop.cycle, feedback_new=fb_new, feedback_age_s=age_s, measured_m=x_m,
                                  force_n=f_n, target_m=target, command_m=command, valve_v=valve,
                                  late=False, tracking=True, rig_fault=None)
                t2 = clock_ns()
                loop._cycle_io(valve, active=True)
                t3 = clock_ns()
                source.feedback(j, x_m, f_n)
                t4 = clock_ns()
                loop._record(sf.RUNNING, target, command, x_m, f_n, valve, age_s, fb_new, period, late, t0)
                t5 = clock_ns()
                times[j] = (t1 - t0, t2 - t1, t3 - t2, t5 - t4, t5 - t0 - (t4 - t3))
            loop._send("RTHS_Control", loop.session.control(4))
        finally:
            if setup is not None:
                leave_realtime()
        run.close()
        bus.shutdown()
        peer.wait(timeout=10)
        stats = loop.link.stats.as_dict()
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait()
    us = times * 1e-3
    out = {"tree": str(tree), "cycles": n_cycles, "load": loadavg(),
           "rt": setup.summary() if setup is not None else "not requested",
           "feedback_valid": stats["per_message"]["RIG_Feedback"]["valid"],
           "errors": {k: v for k, v in stats["classes"].items() if v and k != "valid"}}
    for i, name in enumerate(PATHS):
        p50, p90, p99 = np.percentile(us[:, i], (50, 90, 99))
        out[name] = {"p50": p50, "p90": p90, "p99": p99, "mean": float(us[:, i].mean())}
    return out


def inproc(tree: Path, mode: str, cycles: int, timed: bool = False) -> None:
    """``mode``'s work for ``cycles`` cycles in one process, for an instruction count (callgrind): the peer
    is a second member of the bus driven by raw socket calls (pre-encoded records, the same in every mode
    and tree); both sides empty their queues every 100 cycles. ``none``: the peer only (the baseline)."""
    sys.path.insert(0, str(tree))
    import math

    from controller.commands.runner import _diagnostic_keys, build_source
    from controller.config.testdef import load_test
    from controller.runtime import safety as sf
    from controller.runtime.loop import ControlLoop
    from controller.runtime.telemetry import RunFolder
    from rths_common.link import hostbus_frame
    from rths_common.link.codec import Link
    from rths_common.link.hostbus import HostBus

    cfg = load_test(tree / "controller" / "config" / "scenarios" / "hybrid_vrths_elcentro.toml")
    tmp = Path(tempfile.mkdtemp(prefix="rths-bench-iopath-"))
    peer = HostBus(channel=str(tmp / "bus"))
    bus = HostBus(channel=str(tmp / "bus"))
    _ = peer.members, bus.members  # accept each other
    rig = Link("RIG")

    def records(name, values):
        return [hostbus_frame.encode(rig.encode(name, values), 7, fd_allowed=False) for _ in range(16)]

    fb = records("RIG_Feedback", {"command_counter_echo": 0, "disp_m": 1e-3, "force_n": 1190.0})
    hyd = records("RIG_Hydraulics", {"p_a_pa": 11e6, "p_b_pa": 10e6, "supply_pa": 21e6, "valve_current_a": 1e-3})
    st = records("RIG_Status", {"rig_state": 2, "first_fault": 0, "fault_watchdog": 0, "fault_stroke": 0,
                                "fault_force": 0, "fault_supply": 0, "fault_command_e2e": 0, "fault_sensor": 0,
                                "fault_stop_request": 0, "fault_internal": 0, "rx_error_count": 0,
                                "rig_time_s": 1.0})
    out, back, mine = peer._tx[0], peer._links[0], bus._links[0]
    scratch = bytearray(128)

    def empty(sock):
        while True:
            try:
                sock.recv_into(scratch)
            except BlockingIOError:
                return

    source = build_source(cfg, None)
    law_keys, comp_keys = _diagnostic_keys(cfg)
    run = RunFolder(tmp / "run", [f"law_{k}" for k in law_keys] + [f"comp_{k}" for k in comp_keys],
                    cfg.output.chunk_cycles)
    loop = ControlLoop(bus, Link("RTHS"), cfg, source, run)
    loop.state = sf.RUNNING
    read, send, record = (mode in (m, "all") for m in ("read", "send", "record"))
    x_m, f_n = 1e-3, 1190.0
    gc.collect()
    gc.freeze()  # as the real-time loop does (timing.enter_realtime): collections see only the cycle's objects
    clock_ns = time.perf_counter_ns
    spent = [[], [], []]
    for j in range(cycles):
        out.send(fb[j % 16])
        if j % 10 == 9:
            out.send(hyd[(j // 10) % 16])
        if j % 100 == 0:
            out.send(st[(j // 100) % 16])
        t0 = clock_ns()
        if read:
            loop._drain()
        t1 = clock_ns()
        target = source.target_m(j)
        command = loop.comp.step(target, x_m)
        valve = loop.law.step(command, x_m, f_n) if math.isfinite(x_m) else 0.0
        t2 = clock_ns()
        if send:
            loop._cycle_io(valve, active=True)
        t3 = clock_ns()
        source.feedback(j, x_m, f_n)
        t4 = clock_ns()
        if record:
            loop._record(sf.RUNNING, target, command, x_m, f_n, valve, 1e-3, True, 1_000_000, 1000, 0)
        t5 = clock_ns()
        spent[0].append(t1 - t0)
        spent[1].append(t3 - t2)
        spent[2].append(t5 - t4)
        if j % 100 == 99:
            empty(back)
            empty(mine)
    run.close()
    peer.shutdown()
    bus.shutdown()
    if timed and cycles:
        import statistics

        print(f"{mode}: hot p50 read {statistics.median(spent[0]) * 1e-3:.2f} us, send "
              f"{statistics.median(spent[1]) * 1e-3:.2f} us, record {statistics.median(spent[2]) * 1e-3:.2f} us "
              f"(timer overhead included)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trees", nargs="+", type=Path, default=[HERE],
                    help="code trees to compare (runs interleaved); default this one")
    ap.add_argument("--repeat", type=int, default=3, help="runs per tree")
    ap.add_argument("--cycles", type=int, default=4000, help="measured cycles per run (1 kHz)")
    ap.add_argument("--no-rt", action="store_true", help="no SCHED_FIFO / pinning")
    ap.add_argument("--json", action="store_true", help="one run in this process, raw JSON (internal)")
    ap.add_argument("--inproc", choices=("none", "read", "send", "record", "all"),
                    help="one path in one process without sleeps, for valgrind --tool=callgrind")
    ap.add_argument("--hot", action="store_true", help="with --inproc: print the per-path medians (hot)")
    args = ap.parse_args(argv)
    if args.inproc:
        inproc(args.trees[0].resolve(), args.inproc, args.cycles, timed=args.hot)
        return 0
    if args.json:
        print(json.dumps(one_run(args.trees[0].resolve(), args.cycles, not args.no_rt)))
        return 0
    sys.path.insert(0, str(HERE))
    from controller.commands.machine import calibrate, calibration_line

    print(calibration_line(calibrate()))
    results: dict[str, list[dict]] = {str(t): [] for t in args.trees}
    for r in range(args.repeat):
        for tree in args.trees:
            cmd = [sys.executable, __file__, "--json", "--trees", str(tree), "--cycles", str(args.cycles)]
            if args.no_rt:
                cmd.append("--no-rt")
            for attempt in range(3):  # a loaded machine can keep the peer from starting in time
                done = subprocess.run(cmd, capture_output=True, text=True)
                if done.returncode == 0:
                    break
                print(f"run {r + 1} {tree} failed (attempt {attempt + 1}): "
                      f"{(done.stderr.strip().splitlines() or ['?'])[-1]}", flush=True)
            else:
                return 1
            res = json.loads(done.stdout)
            results[str(tree)].append(res)
            print(f"run {r + 1} {tree}: " + ", ".join(f"{p} {res[p]['p50']:.1f}/{res[p]['p99']:.0f}"
                                                      for p in PATHS)
                  + f" (p50/p99 us; load {res['load']}; fb valid {res['feedback_valid']}"
                  + (f"; {res['errors']}" if res["errors"] else "") + ")", flush=True)
    print(f"\n{args.cycles} cycles per run, {args.repeat} runs per tree, interleaved; median over runs "
          f"(µs); {results[str(args.trees[0])][0]['rt']}\n")
    print("| tree | " + " | ".join(f"{p} p50 | {p} p90 | {p} p99" for p in PATHS) + " |")
    print("|---|" + "---|" * (3 * len(PATHS)))
    import statistics

    for tree, runs in results.items():
        cells = []
        for p in PATHS:
            for q in ("p50", "p90", "p99"):
                cells.append(f"{statistics.median(r[p][q] for r in runs):.1f}")
        print(f"| {tree} | " + " | ".join(cells) + " |")
    print(f"\nload average at the end {loadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
