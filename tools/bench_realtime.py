#!/usr/bin/env python3
"""Repeat the real-time acceptance runs the way the README tells a user, and tabulate them.

Two jobs, each run N times with the installed programs (``rths``, ``rig-sim`` on PATH or beside this
Python), on the embedded default bus:

* ``demo``: ``rths demo --json`` (both cases, the rig simulator as its own process);
* ``readme``: the README's real-time example, ``rig-sim run &`` then
  ``rths run tests/files/sine_1hz_10mm.toml``.

``--load`` runs ``tools/load_generator.py`` (one CPU-bound and one file-I/O-heavy normal-priority
process) beside every run. Prints the machine-speed calibration first, then one row per run (final
states, J2/J4, per-cycle compute p50/p99 and late cycles read from each run's ``metrics.json``) and a
summary line. Each run gets its own host-bus channel (``RTHS_HOSTBUS_CHANNEL``) and, when run as root,
its own private network namespace (``unshare -n``, for the hub and udp_multicast), so that two
benchmarks never share a bus.

    python tools/bench_realtime.py demo --runs 5 [--load] [--json OUT.json]
    python tools/bench_realtime.py readme --runs 5 [--load]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from controller.reports.numbers import fmt_number as fmt

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def program(name: str) -> list[str]:
    exe = BIN / name
    return [str(exe)] if exe.exists() else [name]


def own_channel() -> None:
    """A host-bus channel of this benchmark run's own (a path-named bus: a netns does not separate it)."""
    os.environ["RTHS_HOSTBUS_CHANNEL"] = f"bench-{os.getpid()}-{time.monotonic_ns()}"


def isolate(cmd: list[str]) -> list[str]:
    """Run ``cmd`` in a private network namespace (loopback up) when we may; unchanged otherwise."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return cmd
    inner = "ip link set lo up 2>/dev/null; exec " + " ".join(f"'{c}'" for c in cmd)
    return ["unshare", "-n", "sh", "-c", inner]


def calibration() -> str:
    from controller.commands.machine import calibrate, calibration_line

    return calibration_line(calibrate())


def start_load(duration_s: float) -> subprocess.Popen | None:
    gen = ROOT / "tools" / "load_generator.py"
    if not gen.exists():
        raise SystemExit(f"--load needs {gen}")
    return subprocess.Popen([sys.executable, str(gen), "--duration", str(duration_s)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def timing(run_dir: Path) -> dict:
    m = json.loads((run_dir / "metrics.json").read_text())
    t = m.get("timing") or {}
    c = t.get("compute_us") or {}
    return {"final_state": m.get("final_state"), "abort_reason": m.get("abort_reason"),
            "J2_pct": (m.get("rths") or m.get("tracking") or {}).get("J2_pct"),
            "J4_pct": (m.get("rths") or {}).get("J4_pct"),
            "compute_p50_us": c.get("p50"), "compute_p99_us": c.get("p99"),
            "late_over_0_5ms": t.get("late_over_0_5ms"), "cycles": t.get("cycles")}


def run_demo(out: Path) -> dict:
    cmd = isolate(program("rths") + ["demo", "--out", str(out), "--json"])
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if proc.returncode not in (0, 1) or not proc.stdout.strip():
        return {"error": f"rths demo exited {proc.returncode}: {proc.stderr[-600:]}", "wall_s": wall}
    result = json.loads(proc.stdout)
    cases = [dict(label=c["label"], **timing(Path(c["run_dir"]))) for c in result["cases"]]
    return {"wall_s": wall, "cases": cases}


def run_readme(out: Path) -> dict:
    test = ROOT / "tests" / "files" / "sine_1hz_10mm.toml"
    script = (f"{' '.join(program('rig-sim'))} run > {out}/rig.log 2>&1 & rig=$!; "
              f"{' '.join(program('rths'))} run {test} --out {out} > {out}/rths.log 2>&1; rc=$?; "
              f"kill -TERM $rig; wait $rig; exit $rc")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    proc = subprocess.run(isolate(["bash", "-c", script]), capture_output=True, text=True)
    wall = time.monotonic() - t0
    metrics = list(out.rglob("metrics.json"))
    if not metrics:
        return {"error": f"no run folder (exit {proc.returncode}): "
                         f"{(out / 'rths.log').read_text(errors='replace')[-600:]}", "wall_s": wall}
    return {"wall_s": wall, "cases": [dict(label="sine 1 Hz", **timing(metrics[0].parent))]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("job", choices=("demo", "readme"))
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--load", action="store_true", help="run the background load generator beside")
    parser.add_argument("--out", type=Path, help="keep the run folders here (default: a temp folder)")
    parser.add_argument("--json", type=Path, help="write all results as JSON")
    args = parser.parse_args(argv)
    print(calibration(), flush=True)
    print(f"job {args.job}, {args.runs} runs, load generator {'on' if args.load else 'off'}, "
          f"load average at start {os.getloadavg()[0]:.2f}", flush=True)
    base = args.out or Path(tempfile.mkdtemp(prefix=f"bench-{args.job}-"))
    results = []
    for i in range(args.runs):
        own_channel()
        load = start_load(400.0) if args.load else None
        try:
            time.sleep(1.0 if load else 0.0)
            res = (run_demo if args.job == "demo" else run_readme)(base / f"run{i + 1}")
        finally:
            stop(load)
        res["load_average"] = os.getloadavg()[0]
        results.append(res)
        if "error" in res:
            print(f"run {i + 1}: ERROR {res['error']}", flush=True)
            continue
        for c in res["cases"]:
            print(f"run {i + 1} {c['label']:>14}: {c['final_state']:5} {c['abort_reason'] or '':16} "
                  f"J2 {fmt(c['J2_pct'])} %  J4 {fmt(c['J4_pct'])} %  compute p50/p99 "
                  f"{fmt(c['compute_p50_us'], '.0f')}/{fmt(c['compute_p99_us'], '.0f')} µs  "
                  f"late>0.5ms {c['late_over_0_5ms']}  wall {res['wall_s']:.0f} s  "
                  f"load {res['load_average']:.2f}", flush=True)
    done = sum(all(c["final_state"] == "DONE" for c in r.get("cases", [])) and "error" not in r
               for r in results)
    print(f"summary: {done} of {len(results)} runs with every case DONE (folders: {base})")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0 if done == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
