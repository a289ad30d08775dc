#!/usr/bin/env python3
"""Machine-speed calibration (issue 11, item 8): print it beside any benchmark figure.

Two fixed micro-benchmarks (controller/commands/machine.py: calibrate):

* pure Python: ``total = 0; for i in range(10_000_000): total += i`` at module level, seconds
  (issue 11's reference machine: 1.54 s);
* numpy: 200 x (a 64x64 float64 matmul + the ufunc chain sqrt(|sin(x)*1.5 + cos(x)|) on 100 000
  elements), seconds.

    python tools/machine_speed.py [--repeat 3] [--json]

Prints the best of ``--repeat`` runs of each (and every run), with the load average.
"""
from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    from controller.commands.machine import calibrate, calibration_line

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each benchmark; the best counts (default 3)")
    ap.add_argument("--json", action="store_true", help="the figures as JSON")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"expected --repeat >= 1, got {args.repeat}")
    cal = calibrate(args.repeat)
    if args.json:
        print(json.dumps(cal, indent=2))
        return 0
    print(calibration_line(cal))
    print("runs: python " + ", ".join(f"{v:.2f}" for v in cal["python_loop_runs_s"]) + " s; numpy "
          + ", ".join(f"{v:.3f}" for v in cal["numpy_runs_s"]) + " s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
