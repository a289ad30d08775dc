#!/usr/bin/env python3
"""Side-by-side table of every registered compensator on the toy actuator, and per-step compute.

Usage:  .venv/bin/python tools/bench_compensators.py [--seeds 0 1 2] [--noise-um 5] [--no-timing]

Plant: 12 ms first-order lag + 2 ms delay at 1 kHz (tests.kits.toy); target: 1.5 Hz
SDOF response to synthetic band-limited ground motion, 20 mm peak, 20 s. J2 and delay are computed
on the true plant displacement over the second half (steady state) and over the whole run.
Timing: perf_counter_ns around each step() call, 20 000 calls, median / p99 / max.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.kits from a checkout

from controller.compensation import REGISTRY, create  # noqa: E402
from controller.reports.metrics import nrms_error_pct as j2_percent  # noqa: E402
from controller.reports.metrics import tracking_delay_s
from tests.kits.toy import ToyActuator, earthquake_like_target, simulate  # noqa: E402

CASES = [("none", {}), ("osi", {}), ("osi", {"n_u": 3}), ("polynomial", {"order": 1}),
         ("polynomial", {"order": 3}), ("inverse", {}), ("adaptive_inverse", {}), ("ats", {}),
         ("model_based", {})]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--noise-um", type=float, default=5.0)
    ap.add_argument("--dt-ms", type=float, default=1.0)
    ap.add_argument("--no-timing", action="store_true")
    args = ap.parse_args(argv)
    from controller.commands.machine import calibrate, calibration_line

    print(calibration_line(calibrate()), flush=True)  # beside the figures: which machine (issue 11, item 8)
    dt = args.dt_ms * 1e-3
    noise = args.noise_um * 1e-6
    half = None
    print(f"{'compensator':28s} {'J2 ss %':>16s} {'delay ss ms':>18s} {'J2 all %':>16s}")
    for name, params in CASES:
        j2s, dels, j2a = [], [], []
        for seed in args.seeds:
            x_t = earthquake_like_target(dt, seed=seed)
            half = slice(x_t.size // 2, None)
            comp = create(name, dt, params)
            _, pos = simulate(comp, x_t, ToyActuator(dt, noise_m=noise, seed=seed + 100))
            j2s.append(j2_percent(pos[half], x_t[half]))
            dels.append(tracking_delay_s(pos[half], x_t[half], dt)[0] * 1e3)
            j2a.append(j2_percent(pos, x_t))
        label = name + ("" if not params else " " + ",".join(f"{k}={v}" for k, v in params.items()))
        print(f"{label:28s} {min(j2s):6.2f} – {max(j2s):6.2f}   {min(dels):6.2f} – {max(dels):6.2f}"
              f"   {min(j2a):6.2f} – {max(j2a):6.2f}")
    if args.no_timing:
        return 0
    print("\nper-step compute of step() (µs):")
    x_t = earthquake_like_target(dt, seed=0)
    for name in REGISTRY:
        comp = create(name, dt, {})
        plant = ToyActuator(dt, noise_m=noise)
        ts = np.empty(x_t.size)
        pc = time.perf_counter_ns
        for i in range(x_t.size):
            measured = plant.measure()
            t0 = pc()
            u = comp.step(float(x_t[i]), measured)
            ts[i] = pc() - t0
            plant.advance(u)
        print(f"  {name:18s} median {np.median(ts) / 1e3:6.2f}  p99 {np.percentile(ts, 99) / 1e3:6.2f}"
              f"  max {ts.max() / 1e3:7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
