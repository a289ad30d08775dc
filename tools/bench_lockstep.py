#!/usr/bin/env python3
"""How many times faster than real time a lockstep run against the in-process rig goes.

Runs ``rths run SCENARIO -i rigsim -c RIG --clock lockstep --no-report`` (no CAN log) several times
and prints, per run, the wall time, the CPU time of the process, the real-time factor (simulated
test time / wall time, start-up included) and the per-cycle compute p50/p99 of the run's
``metrics.json`` (which in lockstep includes the in-process rig plant), then the medians and the
load average. With ``--tree`` given more than once, the runs of the trees are interleaved (A B A B
...), so that two versions are compared under the same load::

    python tools/bench_lockstep.py [--runs 3] [--tree DIR ...] [SCENARIO] [--rig default]

The CPU time is the steadier figure on a shared machine: the wall time also counts the waits for a
core. The default scenario is the demo's OSI case on the default rig (43.18 s of test).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCENARIO = "controller/config/scenarios/hybrid_vrths_elcentro.toml"


def one_run(tree: Path, scenario: str, rig: str, workdir: Path) -> dict:
    out = Path(tempfile.mkdtemp(dir=workdir))
    path = tree / scenario
    if not path.exists() and scenario.startswith("controller/config/"):
        path = tree / scenario.replace("controller/config/", "controller/", 1)  # a tree of the older layout
    cmd = [sys.executable, "-m", "controller", "run", str(path), "-i", "rigsim", "-c", rig,
           "--bus-option", "rate_hz=1000", "--clock", "lockstep", "--no-report",
           "--set", 'output.can_log="none"', "--out", str(out)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    wall_s = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode not in (0, 1):
        raise SystemExit(f"rths run failed ({proc.returncode}) in {tree}:\n{proc.stderr[-2000:]}")
    metrics = json.loads(next(out.rglob("metrics.json")).read_text())
    timing = metrics["timing"]
    test_s = metrics["cycles"] / metrics["rate_hz"]
    return {"tree": str(tree), "final_state": metrics["final_state"], "wall_s": wall_s,
            "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "test_s": test_s, "factor": test_s / wall_s,
            "compute_p50_us": timing["compute_us"]["p50"], "compute_p99_us": timing["compute_us"]["p99"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario path, relative to the tree")
    parser.add_argument("--rig", default="default", help="rigsim channel (default, benchmark or a rig TOML)")
    parser.add_argument("--runs", type=int, default=3, help="runs per tree (default 3)")
    parser.add_argument("--tree", type=Path, action="append",
                        help="source tree to run (repeat to interleave; default: this one)")
    parser.add_argument("--json", type=Path, help="also write every run as JSON here")
    args = parser.parse_args(argv)
    trees = [t.resolve() for t in (args.tree or [ROOT])]
    sys.path.insert(0, str(ROOT))
    from controller.commands.machine import calibrate, calibration_line

    cal = calibrate()
    print(calibration_line(cal), flush=True)  # beside the figures: which machine (issue 11, item 8)
    load0 = os.getloadavg()
    runs: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for tree in trees:
                r = one_run(tree, args.scenario, args.rig, Path(tmp))
                runs.append(r)
                print(f"{tree.name:>14} run {i + 1}: {r['final_state']} wall {r['wall_s']:.2f} s, cpu "
                      f"{r['cpu_s']:.2f} s, {r['factor']:.2f}x real time, compute p50 "
                      f"{r['compute_p50_us']:.0f} us p99 {r['compute_p99_us']:.0f} us", flush=True)
    load1 = os.getloadavg()
    for tree in trees:
        mine = [r for r in runs if r["tree"] == str(tree)]
        med = {k: statistics.median(r[k] for r in mine)
               for k in ("wall_s", "cpu_s", "factor", "compute_p50_us", "compute_p99_us")}
        print(f"{tree.name:>14} median of {len(mine)}: wall {med['wall_s']:.2f} s, cpu {med['cpu_s']:.2f} s, "
              f"{med['factor']:.2f}x real time ({mine[0]['test_s']:.2f} s of test), compute p50 "
              f"{med['compute_p50_us']:.0f} us p99 {med['compute_p99_us']:.0f} us")
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f} (1 min); {os.cpu_count()} CPUs")
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "load_before": load0, "load_after": load1,
                                         "machine_speed": cal}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
