#!/usr/bin/env python3
"""How the clock's spin margin changes the loop's per-cycle compute time on this machine.

Runs the machine probe (``rths check``'s loop: the real per-cycle work of a test at its rate, no bus,
SCHED_FIFO on the controller's CPU when permitted) for each spin margin in turn, interleaved, several
repeats, and prints the medians of compute p50/p99 and the late cycles per margin, with the
machine-speed calibration first.

    python tools/bench_spin.py [--margins-us 200,450,650] [--runs 5] [--duration 3] [--test TEST.toml]
"""
from __future__ import annotations

import argparse
import statistics
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_TEST = ROOT / "controller" / "config" / "scenarios" / "hybrid_vrths_elcentro.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--margins-us", default="200,450,650", help="spin margins to compare, µs (comma list)")
    ap.add_argument("--runs", type=int, default=5, help="repeats of each margin (interleaved)")
    ap.add_argument("--duration", type=float, default=3.0, help="probe length per run, s")
    ap.add_argument("--test", type=Path, default=DEFAULT_TEST, help="test whose per-cycle work is probed")
    args = ap.parse_args()

    from controller.commands.machine import calibrate, calibration_line
    from controller.commands.machine_probe import run_probe
    from controller.config.testdef import load_test
    from controller.runtime import timing

    print(calibration_line(calibrate()), flush=True)
    cfg = load_test(args.test)
    margins = [float(m) * 1e-6 for m in args.margins_us.split(",")]
    period_s = 1.0 / cfg.test.rate_hz
    results: dict[float, list] = {m: [] for m in margins}
    original = timing.default_spin_margin_s
    try:
        for rep in range(args.runs):
            for m in margins:
                if not m < period_s:
                    raise SystemExit(f"--margins-us: {m * 1e6:g} µs is not below the period {period_s * 1e6:g} µs")
                timing.default_spin_margin_s = lambda _p, m=m: m
                r = run_probe(cfg, args.test.parent, duration_s=args.duration, realtime=True)
                results[m].append(r)
                print(f"run {rep + 1} spin {m * 1e6:4.0f} µs: compute p50 {r.compute_us['p50']:6.1f} "
                      f"p99 {r.compute_us['p99']:6.1f} µs, late {r.late_cycles}, CPU {100 * r.cpu_share:.0f} %",
                      flush=True)
    finally:
        timing.default_spin_margin_s = original
    print("| spin margin | compute p50 (median) | compute p99 (median) | late cycles per run | CPU share |")
    print("|---|---|---|---|---|")
    for m, rs in results.items():
        print(f"| {m * 1e6:.0f} µs | {statistics.median(r.compute_us['p50'] for r in rs):.0f} µs "
              f"| {statistics.median(r.compute_us['p99'] for r in rs):.0f} µs "
              f"| {', '.join(str(r.late_cycles) for r in rs)} "
              f"| {100 * statistics.median(r.cpu_share for r in rs):.0f} % |")


if __name__ == "__main__":
    main()
