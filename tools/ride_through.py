#!/usr/bin/env python3
"""Ride-through matrix: the demo case in lockstep with injected stalls and late feedback.

Runs ``hybrid_vrths_elcentro.toml`` (OSI) and its uncompensated twin against the in-process rig, with
the demo's ride-through limits (``controller.commands.demo.DEMO_SAFETY``, rig watchdog 0.2 s), stall-free and
with each stall, and prints one row per run: final state, J2, J4, the stall's peak tracking error and
recovery time (metrics.json ``ride_through``). Deterministic: two runs print the same numbers.

    python tools/ride_through.py [--law pid|mcs_pid] [--duration 8] [--at 2.2] [--stalls 5,10,20,50]
                                 [--late 0.3] [--set KEY=VALUE ...] [--bus-option KEY=VALUE ...]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def run_case(scenario: str, overrides: dict, faults: list[str], bus_extra: dict, out: Path) -> dict:
    from controller.commands.demo import DEMO_RIG_WATCHDOG_S, DEMO_SAFETY, scenario_path
    from controller.commands.runner import run_test
    from controller.config.testdef import load_test
    from rths_common.link import bus as busmod

    path = scenario_path(scenario)
    cfg = load_test(path, {"output.report": False, "output.can_log": "none", "test.clock": "lockstep",
                           **DEMO_SAFETY, **overrides}, faults=faults)
    extra = {"rate_hz": 1000.0, "watchdog_s": DEMO_RIG_WATCHDOG_S, **bus_extra}
    spec = dataclasses.replace(busmod.resolve("rigsim", "default"), extra=tuple(extra.items()))
    _, metrics = run_test(cfg, bus_spec=spec, out_dir=None, base_dir=path.parent, realtime_privileges=False,
                          run_dir=out)
    return metrics


def _row(label: str, m: dict) -> str:
    r = m.get("rths", {})
    rt = m.get("ride_through") or {}
    stalls = rt.get("stalls") or []
    s = stalls[0] if stalls else {}
    peak = s.get("peak_error_m")
    rec = s.get("recovery_s")
    lf = rt.get("no_new_feedback_fraction")
    return (f"{label:28s} {m.get('final_state', '?'):6s} J2 {r.get('J2_pct', float('nan')):7.3f} %  "
            f"J4 {r.get('J4_pct', float('nan')):7.3f} %  "
            + (f"peak err {peak * 1e3:6.3f} mm  recovery {rec * 1e3 if rec is not None else float('nan'):6.1f} ms"
               if peak is not None else "")
            + (f"  floors peak err {max(s['floor_peak_error_m']) * 1e3:.3f} mm "
               f"(before {max(s['floor_peak_error_before_m']) * 1e3:.3f})" if s.get("floor_peak_error_m") else "")
            + (f"  no new feedback {lf:.1%}" if lf else "")
            + (f"  ({m.get('abort_reason')}: {m.get('abort_detail')})" if m.get("abort_reason") else ""))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--law", default="pid", choices=("pid", "mcs_pid"))
    p.add_argument("--duration", type=float, default=8.0, help="record seconds (hybrid.duration_s); 0 = all")
    p.add_argument("--pad", type=float, default=1.0, help="free vibration after it (hybrid.pad_s)")
    p.add_argument("--at", type=float, default=2.2, help="stall instant, s of test time")
    p.add_argument("--stalls", default="5,10,20,50", help="stall lengths in ms")
    p.add_argument("--late", type=float, default=0.3, help="late-feedback fraction (0 = skip)")
    p.add_argument("--cases", default="osi,none", help="osi, none or both")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--bus-option", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    from rths_common.cliutil import parse_key_values

    overrides = {"control.law": args.law, **parse_key_values(args.set, "--set")}
    if args.duration > 0:
        overrides.update({"hybrid.duration_s": args.duration, "hybrid.pad_s": args.pad})
    bus_extra = parse_key_values(args.bus_option, "--bus-option")
    scen = {"osi": "hybrid_vrths_elcentro.toml", "none": "hybrid_vrths_elcentro_none.toml"}
    with tempfile.TemporaryDirectory() as tmp:
        n = 0
        for case in args.cases.split(","):
            plans = [("stall-free", [])]
            plans += [(f"stall {s} ms at {args.at:g} s", [f"stall:at_s={args.at},duration_s={float(s) / 1e3}"])
                      for s in args.stalls.split(",") if s]
            if args.late > 0:
                plans.append((f"late feedback {args.late:.0%}", [f"late_feedback:fraction={args.late}"]))
            for label, faults in plans:
                n += 1
                m = run_case(scen[case], overrides, faults, bus_extra, Path(tmp) / f"run{n}")
                print(_row(f"{case} {args.law} {label}", m), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
