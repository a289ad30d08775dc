#!/usr/bin/env python3
"""Per-cycle compute of each stage of the controller loop, measured in isolation with real inputs.

Stages (the order of one cycle): decode (classify one RIG_Feedback frame), substructure (one control
sub-step of the vRTHS 3-storey numerical substructure: target interpolation, and the CR step with
the measured force once per integration step), compensation (each registered compensator), control (PID,
MCS + PID), encode (RTHS_Command with E2E), telemetry (one row into the run folder chunk).

    python tools/bench_stages.py [--cycles 20000] [--repeat 3]

Prints a markdown table: median and p99 in microseconds per call over all repeats, and the spread of the
medians across repeats.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def timed(fn, n: int) -> np.ndarray:
    out = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t = clock()
        fn(i)
        out[i] = clock() - t
    return out * 1e-3


def stages(n: int) -> dict[str, callable]:
    from controller.compensation import REGISTRY, create
    from controller.control.law import ControlConfig, DisplacementLaw
    from controller.runtime.telemetry import RunFolder
    from controller.substructure.ground_motions import load_motion
    from controller.substructure.hybrid import HybridSubstructure
    from controller.substructure.models import vrths_benchmark_case
    from rths_common.link.codec import Link
    from rths_common.tomlconfig import from_mapping

    dt = 1e-3
    ctrl, rig = Link("RTHS"), Link("RIG")
    frames = [rig.encode("RIG_Feedback", {"command_counter_echo": i % 16, "disp_m": 1e-3 * np.sin(i * 1e-2),
                                          "force_n": 100.0}) for i in range(n)]
    out: dict[str, callable] = {}
    out["decode (classify RIG_Feedback)"] = lambda i: ctrl.classify(frames[i], i * 1_000_000)
    hyb = HybridSubstructure(vrths_benchmark_case(1), load_motion("elcentro"), dt_ctrl_s=dt, n_sub=1)

    def sub(i):
        if hyb.done:
            hyb.reset()
        hyb.next_target_m()
        if hyb.awaiting_force:
            hyb.complete_step(10.0)

    out["substructure (vRTHS 3-DOF, CR)"] = sub
    target = 0.01 * np.sin(2 * np.pi * np.arange(n) * dt)
    measured = np.concatenate([np.zeros(14), target[:-14]])
    for name in sorted(REGISTRY):
        comp = create(name, dt, {})
        out[f"compensation: {name}"] = (lambda c: (lambda i: c.step(target[i], measured[i])))(comp)
    for law_name in ("pid", "mcs_pid"):
        law = DisplacementLaw(from_mapping(ControlConfig, {"law": law_name}), dt)
        out[f"control: {law_name}"] = (lambda lw: (lambda i: lw.step(target[i], measured[i])))(law)
    out["encode (RTHS_Command + E2E)"] = lambda i: ctrl.encode(
        "RTHS_Command", {"command_mode": 1, "valve_cmd_v": 1.0, "cycle_count": i % 65536, "session_id": 0})
    tmp = Path(tempfile.mkdtemp(prefix="bench_stages_"))
    extra = [f"x{k}" for k in range(18)]  # a typical run: 6 law + 12 compensator diagnostics
    run = RunFolder(tmp, extra, 1000)
    row = tuple([1.0] * (14 + len(extra)))
    out["telemetry (one row)"] = lambda i: run.telemetry.append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    from controller.commands.machine import calibrate, calibration_line

    print(calibration_line(calibrate()), flush=True)  # beside the figures: which machine (issue 11, item 8)
    results: dict[str, list[np.ndarray]] = {}
    for _ in range(args.repeat):
        for name, fn in stages(args.cycles).items():
            results.setdefault(name, []).append(timed(fn, args.cycles))
    print(f"| stage | median µs | p99 µs | medians of {args.repeat} repeats |")
    print("|---|---|---|---|")
    for name, runs in results.items():
        allv = np.concatenate(runs)
        meds = ", ".join(f"{np.median(r):.1f}" for r in runs)
        print(f"| {name} | {np.median(allv):.1f} | {np.percentile(allv, 99):.1f} | {meds} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
