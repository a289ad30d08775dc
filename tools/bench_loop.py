#!/usr/bin/env python3
"""Loop timing benchmark: real-time runs of the controller against rig-sim over a cross-process bus.

For each rate, starts `rig-sim run` (real time) and runs `rths run` on a sine tracking test with the
paper's compensation and PID + MCS (the full per-cycle computation), `--repeat` times, and prints one
markdown row per run: period error p50/p99/p99.9/max, cycles more than 0.5 ms late, misses, compute p50/p99.

    python tools/bench_loop.py --rates 1000,2000 --duration 30 --repeat 3
    python tools/bench_loop.py --interface udp_multicast ...   (inside a private network namespace only)

Everything runs on the embedded default bus (the host bus here) unless --interface is given.
"""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TEST = """
[test]
kind = "tracking"
name = "loop timing {rate} Hz"
rate_hz = {rate}

[target]
kind = "multisine"
amplitudes_m = [0.006, 0.002]
frequencies_hz = [1.0, 3.3]
duration_s = {duration}
taper_s = 1.0

[control]
law = "mcs_pid"

[compensation]
name = "osi"

[safety]
feedback_timeout_cycles = {timeout_cycles}
overrun_streak = 1000

[output]
report = false
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", default="1000,2000")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--interface")
    ap.add_argument("--channel")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from controller.commands.machine import calibrate, calibration_line

    print(calibration_line(calibrate()), flush=True)  # beside the figures: which machine (issue 11, item 8)
    bus = []
    if args.interface:
        bus += ["--interface", args.interface]
    if args.channel:
        bus += ["--channel", args.channel]
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_loop_"))
    rows = []
    print("| rate Hz | run | cycles | period error p50 / p99 / p99.9 / max (µs) | > 0.5 ms late | missed | "
          "compute p50 / p99 (µs) | final |")
    print("|---|---|---|---|---|---|---|---|")
    for rate in [float(r) for r in args.rates.split(",")]:
        for k in range(args.repeat):
            test = out / f"loop_{int(rate)}.toml"
            # ride through 0.2 s without feedback: this measures timing; on this VM the rig and hub
            # processes are descheduled for 4+ ms every few seconds, which the default detector (4
            # cycles) would stop on
            test.write_text(TEST.format(rate=rate, duration=args.duration,
                                        timeout_cycles=int(round(0.2 * rate))))
            rig = subprocess.Popen([sys.executable, "-m", "rig_sim", "run", "--quiet", "--rate", str(rate),
                                    *bus], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                rig.stdout.readline()  # ready line
                res = subprocess.run([sys.executable, "-m", "controller", "run", str(test), "--json", "--quiet",
                                      "--out", str(out), *bus], capture_output=True, text=True)
            finally:
                rig.send_signal(signal.SIGTERM)
                rig.wait(timeout=30)
            m = json.loads(res.stdout)
            t = m["timing"]
            pe, cu = t["period_error_us"], t["compute_us"]
            row = (f"| {rate:g} | {k + 1} | {t['cycles']} | {pe['p50']:.0f} / {pe['p99']:.0f} / {pe['p999']:.0f} / "
                   f"{pe['max']:.0f} | {t['late_over_0_5ms']} ({100 * t['late_over_0_5ms'] / t['cycles']:.3f} %) | "
                   f"{t['missed_cycles']} | {cu['p50']:.0f} / {cu['p99']:.0f} | {m['final_state']} |")
            rows.append(row)
            print(row, flush=True)
            time.sleep(2.0)  # let the hub exit between runs
    print(f"\nrun folders: {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
