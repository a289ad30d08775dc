#!/usr/bin/env python3
"""Cost of one OpenSees integration step against the model's DOF count (issue 16, docs/benchmarks.md).

A nonlinear shear chain of N storeys (Steel02 springs, 100 kg floors, mass-proportional
damping a0 = 0.5 1/s) under a ground motion that makes it yield, stepped at 1 ms, with the two schemes a hybrid
test would use: explicit ``CentralDifference`` (``Linear`` algorithm, what engine "opensees" runs)
and implicit ``Newmark`` average acceleration with ``Newton`` iterations (``NormDispIncr`` 1e-10).
Per (N, scheme): the time of each ``analyze(1)`` call over ``--steps`` steps, p50 / p99, median of
``--runs`` runs interleaved (every configuration once per round). Prints the machine-speed
calibration first, and the load average.

    python tools/bench_opensees.py [--dofs 3 30 100 300] [--steps 3000] [--runs 3]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np


def build_chain(ops, n: int, scheme: str, dt_s: float, factor_once: bool = False) -> None:
    ops.wipe()
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(0, 0.0)
    ops.fix(0, 1)
    k, fy = 2.0e6, 2.0e3 * np.linspace(1.0, 0.3, n)       # storey stiffness, yield shear tapering up
    for i in range(1, n + 1):
        ops.node(i, 0.0, "-mass", 100.0)
        ops.uniaxialMaterial("Steel02", i, float(fy[i - 1]), k, 0.02, 18.0, 0.925, 0.15)
        ops.element("zeroLength", i, i - 1, i, "-mat", i, "-dir", 1)
    ops.rayleigh(0.5, 0.0, 0.0, 0.0)
    t = np.arange(0, 40.0, dt_s)
    acc = 6.0 * np.sin(2 * np.pi * 1.5 * t) * np.minimum(t / 2.0, 1.0)   # yields the lower storeys
    ops.timeSeries("Path", 1, "-dt", dt_s, "-values", *acc.tolist())
    ops.pattern("UniformExcitation", 1, 1, "-accel", 1)
    ops.constraints("Plain")
    ops.numberer("RCM")
    ops.system("BandGeneral")
    if scheme == "explicit":
        ops.algorithm("Linear", *(["-factorOnce"] if factor_once else []))
        ops.integrator("CentralDifference")
    else:
        ops.test("NormDispIncr", 1e-10, 50)
        ops.algorithm("Newton")
        ops.integrator("Newmark", 0.5, 0.25)
    ops.analysis("Transient")


def one_run(ops, n: int, scheme: str, steps: int, dt_s: float) -> tuple[float, float, float]:
    build_chain(ops, n, scheme, dt_s)
    for _ in range(200):  # past the start, into the yielding
        ops.analyze(1, dt_s)
    times = np.empty(steps)
    clock = time.perf_counter_ns
    analyze = ops.analyze
    for i in range(steps):
        t0 = clock()
        if analyze(1, dt_s) != 0:
            raise SystemExit(f"N={n} {scheme}: analyze failed at step {i}")
        times[i] = clock() - t0
    peak_drift_over_yield = abs(ops.nodeDisp(1, 1)) / (2.0e3 / 2.0e6)
    return float(np.percentile(times, 50)) / 1e3, float(np.percentile(times, 99)) / 1e3, peak_drift_over_yield


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dofs", type=int, nargs="+", default=[3, 30, 100, 300])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args(argv)
    from controller.commands.machine import calibrate, calibration_line
    from controller.substructure.opensees_engine import import_opensees

    print(calibration_line(calibrate()), flush=True)
    ops = import_opensees()
    ops.logFile(os.devnull, "-noEcho")  # CentralDifference's start-up warning, once per model
    print(f"openseespy {ops.version()}; load average {os.getloadavg()[0]:.2f} at start", flush=True)
    configs = [(n, s) for n in args.dofs for s in ("explicit", "newmark")]
    res: dict[tuple[int, str], list[tuple[float, float, float]]] = {c: [] for c in configs}
    for _ in range(args.runs):
        for n, s in configs:
            res[(n, s)].append(one_run(ops, n, s, args.steps, 1e-3))
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    print(f"{'DOF':>5} {'scheme':<22} {'p50 us':>8} {'p99 us':>8}   (median of {args.runs} runs of {args.steps} steps)")
    for n, s in configs:
        p50 = statistics.median(r[0] for r in res[(n, s)])
        p99 = statistics.median(r[1] for r in res[(n, s)])
        name = "CentralDifference" if s == "explicit" else "Newmark + Newton"
        print(f"{n:>5} {name:<22} {p50:8.1f} {p99:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
