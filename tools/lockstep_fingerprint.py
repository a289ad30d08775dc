#!/usr/bin/env python3
"""Fingerprint of lockstep runs: proves that a refactoring or a speed-up changed no number.

Runs shipped scenarios in lockstep against the in-process rig simulator (``-i rigsim``) and prints,
per scenario, the SHA-256 of the deterministic telemetry columns (target, command, measured
displacement and force, valve volts, state) and the headline metrics at full precision. Two trees
that print the same lines compute the same test, bit for bit; timing columns are left out because
they measure the machine, not the test.

    python tools/lockstep_fingerprint.py [--out FILE.json] [SCENARIO ...]

Default scenarios: the demo's two cases and the benchmark-plant case (about 50 s). Compare two outputs with
``diff``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = (("hybrid_vrths_elcentro_none.toml", "default"), ("hybrid_vrths_elcentro.toml", "default"),
           ("hybrid_benchmark_elcentro40.toml", "benchmark"))
COLUMNS = ("state", "target_m", "command_m", "measured_m", "force_n", "valve_v")


def fingerprint(scenario: str, rig: str, workdir: Path) -> dict:
    from controller.runtime.telemetry import read_telemetry

    out = workdir / Path(scenario).stem
    cmd = [sys.executable, "-m", "controller", "run", str(ROOT / "controller" / "config" / "scenarios" / scenario),
           "-i", "rigsim", "-c", rig, "--bus-option", "rate_hz=1000", "--clock", "lockstep",
           "--no-report", "--set", 'output.can_log="none"', "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode not in (0, 1):
        raise SystemExit(f"{scenario}: rths run failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    run_dir = next(p.parent for p in out.rglob("metrics.json"))
    tel = read_telemetry(run_dir)
    digest = hashlib.sha256()
    for col in COLUMNS:
        digest.update(np.ascontiguousarray(tel[col]).tobytes())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    keep = {k: v for k, v in metrics.get("rths", metrics.get("tracking", {})).items()
            if isinstance(v, (int, float))}
    return {"scenario": scenario, "rig": rig, "final_state": metrics["final_state"],
            "cycles": metrics["cycles"], "telemetry_sha256": digest.hexdigest(), "metrics": keep}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="*", help="scenario file names (rig 'default'); "
                        "default: the demo cases and the benchmark case")
    parser.add_argument("--out", type=Path, help="also write the result as JSON here")
    args = parser.parse_args(argv)
    todo = [(s, "default") for s in args.scenarios] or list(DEFAULT)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for scenario, rig in todo:
            r = fingerprint(scenario, rig, Path(tmp))
            results.append(r)
            print(f"{scenario} [{rig}] {r['final_state']} {r['cycles']} {r['telemetry_sha256'][:16]} "
                  + " ".join(f"{k}={v!r}" for k, v in sorted(r["metrics"].items())), flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
