#!/usr/bin/env python3
"""Where in a run the tracking error is: rms(x_m - x_t) per time window and per frequency band.

J2 over a whole record hides whether a compensator loses during its start-up or all along. For each
run folder given, prints the rms tracking error over the RUNNING part in time windows and in frequency
bands (Welch), both in % of the whole run's sigma(x_t), so the rows of two compensators compare.

    python tools/j2_windows.py RUN_DIR [RUN_DIR ...] [--windows-s 0,2,5,10,20,31,42]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import signal

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

BANDS_HZ = (0.0, 0.5, 1.5, 3.0, 6.0, 10.0, 20.0, 40.0, 80.0, 150.0, 500.0)


def main(argv: list[str] | None = None) -> int:
    from controller.runtime.safety import RUNNING, STATE_CODE
    from controller.runtime.telemetry import read_telemetry

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders (or folders holding one)")
    p.add_argument("--windows-s", default="0,2,5,10,20,31,42")
    a = p.parse_args(argv)
    edges = [float(v) for v in a.windows_s.split(",")]
    print("run | J2 % | " + " | ".join(f"{lo:g}-{hi:g} s" for lo, hi in zip(edges[:-1], edges[1:]))
          + " | " + " | ".join(f"{lo:g}-{hi:g} Hz" for lo, hi in zip(BANDS_HZ[:-1], BANDS_HZ[1:])))
    for path in a.runs:
        run_dir = path if (path / "metrics.json").exists() else next(path.rglob("metrics.json")).parent
        tel = read_telemetry(run_dir)
        run = tel[tel["state"] == STATE_CODE[RUNNING]]
        e = run["measured_m"] - run["target_m"]
        sx = float(np.std(run["target_m"]))
        t = np.arange(len(run)) * 1e-3
        win = [100 * np.sqrt(np.mean(e[(t >= lo) & (t < hi)] ** 2)) / sx if np.any((t >= lo) & (t < hi))
               else float("nan") for lo, hi in zip(edges[:-1], edges[1:])]
        f, pxx = signal.welch(e - e.mean(), fs=1000.0, nperseg=4096)
        df = f[1] - f[0]
        bands = [100 * np.sqrt(np.sum(pxx[(f >= lo) & (f < hi)]) * df) / sx
                 for lo, hi in zip(BANDS_HZ[:-1], BANDS_HZ[1:])]
        print(f"{path} | {100 * np.std(e) / sx:.3f} | " + " | ".join(f"{v:.3f}" for v in win) + " | "
              + " | ".join(f"{v:.3f}" for v in bands))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
