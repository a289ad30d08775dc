#!/usr/bin/env python3
"""Robustness matrix of the compensators (issue 13 item 3): lag x specimen stiffness x amplitude x record.

Every cell is a lockstep tracking test on the default servo-hydraulic rig (in-process rig simulator,
the whole controller: loop, DBC codec with E2E, safety layer), run by ``rths compare``'s machinery:

* **lag**: the rig's P loop gain is set so that the loop lags about the nominal lag,
  Kp = 8 V/V x (14.5 - 1.5) / (lag_ms - 1.5) (the default rig lags 14.5 ms at Kp 8, of which about
  1.5 ms is the valve, the current loop and the sample of transport delay, independent of Kp;
  the rest is 1/(Kp x velocity gain)). The lag the sweep then identifies is in the CSV;
* **stiffness**: the specimen's spring x1 or x3 (1.19e6 / 3.57e6 N/m; its mass and damping ratio kept);
* **amplitude**: the target's peak (2, 6, 15 mm);
* **record**: the target is the 2 Hz, 5 % SDOF response to El Centro 1940 NS or to a seeded
  Kanai-Tajimi motion (``controller/substructure/synthetic_motion.py``, seeds 1-3), cut to the
  strong-motion window (first ``--window-s`` seconds, default 10 s: El Centro's strongest pulses are
  at 1.5-6 s and the 2 Hz response peaks inside it; the synthetic envelope builds up over 1.5 s, is
  strong to 7 s and decays after) and tapered 1 s at both ends. The full records are 31 s and 12 s;
  the window keeps the 96 cells (4 x 2 x 3 x 4) x 3 compensators under an hour on the shared
  2-core machine.

One identification sweep per (lag, stiffness) rig (``rths sweep``, 40 s log chirp 0.2-20 Hz, 2 mm)
tunes every cell on that rig exactly as ``rths compare`` does for its scenarios (the anchors get
the delay at the target's frequencies, ``model_based`` the fitted 3-pole model, ``osi`` the largest
lag in the target's band as ``lag_s``); the cells then run with those parameters.

Criteria (issue 13, DESIGN §9), per cell, for the default OSI: J2 <= 1 % and |J1| <= 0.5 ms where
the noise floor allows, J2 <= floor + 0.5 pp where it does not (floor > 0.5 %); never diverging
(DONE, no fallback); best of the compensated rows. Writes ``matrix.csv`` (a row per cell and
compensator) and ``matrix.md`` (a row per cell, the losing cells named) into ``--out``.

    nice -n 10 python tools/robustness_matrix.py --out robustness [--jobs 1] [--max-cells N]
        [--lags-ms 8,15,25,40] [--stiffness 1,3] [--amplitudes-mm 2,6,15] [--records elcentro,kt1,kt2,kt3]
        [--compensators osi,ats,model_based]

Bounded: a cell is a few thousand to 14 000 cycles; ``--max-cells`` stops after that many cells;
``--resume`` keeps the cells already in ``matrix.csv``. ``--jobs`` runs cells in parallel processes
(default 1: the machine is shared).
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DEFAULT_COMPENSATORS = "osi,ats,model_based"
BASE_KP_V_PER_V = 8.0
BASE_LAG_MS = 14.5
FIXED_LAG_MS = 1.5
BASE_STIFFNESS_N_PER_M = 1.19e6
KT_PARAMS = dict(duration_s=12.0, rise_s=1.5, strong_end_s=7.0, decay_per_s=0.4, pga_g=0.3)
FIELDS = ("lag_ms", "kp_v_per_v", "stiffness_x", "amplitude_mm", "record", "compensator", "final_state",
          "J1_ms", "J2_pct", "J2_noise_floor_pct", "fallbacks", "sweep_lag_ms", "osi_lag_s", "run_dir",
          "J2_after_startup_pct")
#: J2 is also reported from this RUNNING time on: OSI starts from theta = 0 and a short record weighs its
#: start-up heavily (docs/benchmarks.md "Registered OSI defaults")
STARTUP_S = 4.0


def j2_after_startup_pct(run_dir: str | None, t0_s: float = STARTUP_S) -> float:
    """J2 over the RUNNING part from t0_s on (NaN without a readable run folder)."""
    if not run_dir or not Path(run_dir).exists():
        return math.nan
    import numpy as np

    from controller.commands.compare import window_j2_pct
    from controller.runtime.safety import RUNNING, STATE_CODE
    from controller.runtime.telemetry import read_telemetry

    tel = read_telemetry(Path(run_dir))
    run = tel[tel["state"] == STATE_CODE[RUNNING]]
    return window_j2_pct(run["target_m"], run["measured_m"], np.arange(len(run)) * 1e-3, t0_s, math.inf)


def kp_for_lag(lag_ms: float) -> float:
    return BASE_KP_V_PER_V * (BASE_LAG_MS - FIXED_LAG_MS) / (lag_ms - FIXED_LAG_MS)


def write_rig(path: Path, stiffness_x: float) -> Path:
    path.write_text("# robustness matrix rig: the default rig with the specimen spring scaled\n"
                    "[specimen]\nkind = \"linear\"\nmass_kg = 29.13\n"
                    f"stiffness_n_per_m = {BASE_STIFFNESS_N_PER_M * stiffness_x:.6g}\ndamping_ratio = 0.0097\n")
    return path


def record_file(out: Path, record: str) -> str:
    """'elcentro' or the path of a two-column file (m/s2) holding the seeded Kanai-Tajimi motion."""
    if record == "elcentro":
        return record
    if not record.startswith("kt") or not record[2:].isdigit():
        raise SystemExit(f"error: unknown record {record!r} (elcentro or ktN, N the seed)")
    from controller.substructure.synthetic_motion import KanaiTajimi, kanai_tajimi_motion

    path = out / "records" / f"{record}.csv"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        m = kanai_tajimi_motion(int(record[2:]), 0.005, KanaiTajimi(**KT_PARAMS))
        lines = [f"# {m.source}", "time_s,acc_m_per_s2"]
        lines += [f"{k * m.dt_s:.6f},{a:.9e}" for k, a in enumerate(m.acc_m_per_s2)]
        path.write_text("\n".join(lines) + "\n")
    return str(path)


def scenario(out: Path, rig: Path, kp: float, record: str, amplitude_mm: float, window_s: float,
             frequency_hz: float, seed: int):
    from controller.config.compare_scenario import CompareSection, Scenario
    from controller.config.scenario_targets import scenario_target_from_mapping
    from rths_common.tomlconfig import from_mapping

    target = {"kind": "sdof_record", "record": record, "units": "m/s2", "frequency_hz": frequency_hz,
              "damping_ratio": 0.05, "peak_m": amplitude_mm * 1e-3, "max_duration_s": window_s, "taper_s": 1.0}
    section = from_mapping(CompareSection, {"rig": str(rig), "seeds": [seed], "tuning": "sweep", "target": target},
                           prefix="compare")
    test_data = {"test": {"kind": "tracking", "name": f"matrix {rig.stem} {Path(record).stem} {amplitude_mm:g} mm",
                          "rate_hz": 1000.0, "clock": "lockstep"},
                 "control": {"law": "pid", "pid": {"kp_v_per_v": kp}}}
    return Scenario(out / "matrix.toml", test_data, section, scenario_target_from_mapping(target))


def sweep_rig(out: Path, lag_ms: float, stiffness_x: float, args) -> dict:
    """One identification sweep of a (lag, stiffness) rig; its result is kept as JSON for --resume."""
    from controller.commands.compare import _Runner, identify_loop

    name = f"lag{lag_ms:g}_k{stiffness_x:g}"
    cache = out / "sweeps" / f"{name}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    work = out / "sweeps" / name
    work.mkdir(parents=True, exist_ok=True)
    rig = write_rig(out / "sweeps" / f"{name}.rig.toml", stiffness_x)
    sc = scenario(out, rig, kp_for_lag(lag_ms), "elcentro", 6.0, args.window_s, args.frequency_hz, args.seed)
    common = {"test.clock": "lockstep", "output.report": False, "output.can_log": "none"}
    ident = identify_loop(sc, _Runner(sc, False), work, None, common=common)
    keep = {"bands": ident["bands"], "delay_ms_overall": ident["delay_ms_overall"],
            "model_based_params": ident["model_based_params"], "rig": str(rig)}
    cache.write_text(json.dumps(keep))
    return keep


def run_cell(cell: tuple, out_s: str, ident: dict, args_d: dict) -> list[dict]:
    """All compensators on one cell (runs in a worker process with --jobs > 1)."""
    import numpy as np

    from controller.commands.compare import (
        _target_band_max_delay_s,
        _target_weighted_delay_s,
        anchor_params,
        run_compare,
    )
    from controller.config.compare_scenario import CompensatorSpec, parse_compensator_spec
    from controller.config.scenario_targets import sdof_record_samples

    lag_ms, stiffness_x, amplitude_mm, record = cell
    out = Path(out_s)
    kp = kp_for_lag(lag_ms)
    rec = record_file(out, record)
    sc = scenario(out, Path(ident["rig"]), kp, rec, amplitude_mm, args_d["window_s"], args_d["frequency_hz"],
                  args_d["seed"])
    dt = 1e-3
    x = sdof_record_samples(sc.target_cfg, dt)
    identified = {"delay_s_at_target": _target_weighted_delay_s(ident["bands"], x, dt),
                  "max_delay_s_at_target": _target_band_max_delay_s(ident["bands"], x, dt),
                  "model_based_params": ident["model_based_params"]}
    md = identified["max_delay_s_at_target"]
    identified["osi_k_lag"] = int(math.ceil(md / dt - 1e-9)) if math.isfinite(md) and md > 0 else None
    specs = []
    for text in args_d["compensators"]:
        s = parse_compensator_spec(text)
        params = {**anchor_params(s.name, identified), **dict(s.params)}
        specs.append(CompensatorSpec(s.name, tuple(params.items()), s.title))
    name = f"lag{lag_ms:g}_k{stiffness_x:g}_a{amplitude_mm:g}_{record}"
    res = run_compare(sc, specs=specs, out_dir=out / "cells" / name, tuning="defaults", plots=False)
    rows = []
    for r in res["rows"]:
        run = r["runs"][0]
        rows.append({"lag_ms": lag_ms, "kp_v_per_v": round(kp, 4), "stiffness_x": stiffness_x,
                     "amplitude_mm": amplitude_mm, "record": record, "compensator": r["compensator"],
                     "final_state": run.get("final_state"), "J1_ms": run.get("J1_ms"), "J2_pct": run.get("J2_pct"),
                     "J2_noise_floor_pct": run.get("J2_noise_floor_pct"), "fallbacks": run.get("fallbacks"),
                     "sweep_lag_ms": round(float(identified["delay_s_at_target"]) * 1e3, 3),
                     "osi_lag_s": identified["max_delay_s_at_target"], "run_dir": run.get("run_dir"),
                     "J2_after_startup_pct": j2_after_startup_pct(run.get("run_dir"))})
    del np
    return rows


# ------------------------------------------------------------------------------------------ verdicts
def j2_limit_pct(floor_pct: float) -> float:
    """J2 <= 1 % where the floor allows (floor <= 0.5 %), floor + 0.5 pp elsewhere."""
    return max(1.0, floor_pct + 0.5)


def cell_verdicts(rows: list[dict], osi_label: str = "osi") -> list[dict]:
    """One verdict per cell: OSI's J2/J1 against the limits, divergence, and the best compensator."""
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        cells.setdefault((float(r["lag_ms"]), float(r["stiffness_x"]), float(r["amplitude_mm"]), r["record"]),
                         []).append(r)
    out = []
    for key in sorted(cells):
        rs = {r["compensator"]: r for r in cells[key]}
        osi = rs.get(osi_label)
        if osi is None:
            continue
        j2 = _f(osi["J2_pct"])
        floor = _f(osi["J2_noise_floor_pct"])
        others = {n: _f(r["J2_pct"]) for n, r in rs.items() if n not in (osi_label, "none")}
        others = {n: v for n, v in others.items() if math.isfinite(v)
                  and rs[n]["final_state"] == "DONE"}
        best_other = min(others, key=others.get) if others else None
        late = {n: _late(r) for n, r in rs.items() if n != "none" and r["final_state"] == "DONE"}
        late = {n: v for n, v in late.items() if math.isfinite(v)}
        late_others = {n: v for n, v in late.items() if n != osi_label}
        # every compensator stopped by the safety layer: the cell asks more than the rig can give (x3 stiffness
        # at 15 mm is 54 kN of spring force against the actuator's 41 kN and the 30 kN limit); not counted
        beyond = all(r["final_state"] != "DONE" for r in rs.values())
        diverged = (not beyond and osi["final_state"] != "DONE") or (_f(osi["fallbacks"]) or 0) > 0 \
            or not math.isfinite(j2)
        out.append({"lag_ms": key[0], "stiffness_x": key[1], "amplitude_mm": key[2], "record": key[3],
                    "beyond_rig": beyond, "state": osi["final_state"],
                    "sweep_lag_ms": _f(osi["sweep_lag_ms"]), "floor_pct": floor, "osi_J2_pct": j2,
                    "osi_J1_ms": _f(osi["J1_ms"]),
                    "none_J2_pct": _f(rs["none"]["J2_pct"]) if "none" in rs else math.nan,
                    "best_other": best_other, "best_other_J2_pct": others.get(best_other, math.nan),
                    "accurate": (not diverged) and j2 <= j2_limit_pct(floor) and abs(_f(osi["J1_ms"])) <= 0.5,
                    "diverged": diverged,
                    "best": (not diverged) and (best_other is None or j2 <= others[best_other]),
                    "osi_late_J2_pct": late.get(osi_label, math.nan),
                    "best_other_late_J2_pct": min(late_others.values()) if late_others else math.nan,
                    "best_late": (not diverged) and osi_label in late
                    and all(late[osi_label] <= v for v in late_others.values())})
    return out


def _late(row: dict) -> float:
    v = _f(row.get("J2_after_startup_pct"))
    return v if math.isfinite(v) else j2_after_startup_pct(row.get("run_dir"))


def _f(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def markdown(verdicts: list[dict], wall_s: float | None = None) -> str:
    beyond = [v for v in verdicts if v["beyond_rig"]]
    counted = [v for v in verdicts if not v["beyond_rig"]]
    n = len(counted)
    acc = sum(v["accurate"] for v in counted)
    best = sum(v["best"] for v in counted)
    div = sum(v["diverged"] for v in counted)
    late = sum(v["best_late"] for v in counted)
    lines = [f"{len(verdicts)} cells, {len(beyond)} beyond the rig (every compensator stopped by the safety "
             f"layer; not counted). Of the other {n}: default OSI accurate (J2 <= max(1 %, floor + 0.5 pp), "
             f"|J1| <= 0.5 ms) in {acc}, best of the compensated rows in {best} ({100.0 * best / max(n, 1):.0f} %), "
             f"diverged or fell back in {div}; best after the start-up (J2 from {STARTUP_S:g} s) in {late}."
             + (f" Wall time {wall_s / 60:.0f} min." if wall_s else ""), "",
             "| lag ms (sweep) | k | amp mm | record | state | floor % | osi J2 % | osi J1 ms | best other (J2 %) "
             f"| none J2 % | accurate | best | from {STARTUP_S:g} s: osi / best other J2 % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def yes(flag: bool, v: dict) -> str:
        return "n/a" if v["beyond_rig"] else ("yes" if flag else "**no**")

    for v in verdicts:
        state = "beyond the rig" if v["beyond_rig"] else v["state"]
        lines.append(f"| {v['lag_ms']:g} ({v['sweep_lag_ms']:.1f}) | x{v['stiffness_x']:g} | {v['amplitude_mm']:g} "
                     f"| {v['record']} | {state} | {v['floor_pct']:.2f} | {v['osi_J2_pct']:.2f} "
                     f"| {v['osi_J1_ms']:+.2f} | {v['best_other']} ({v['best_other_J2_pct']:.2f}) "
                     f"| {v['none_J2_pct']:.1f} | {yes(v['accurate'], v)} | {yes(v['best'], v)} "
                     f"| {v['osi_late_J2_pct']:.2f} / {v['best_other_late_J2_pct']:.2f} |")
    losing = [v for v in counted if not v["best"]]
    if losing:
        lines += ["", "Cells where the default OSI is not the best: " + "; ".join(
            f"lag {v['lag_ms']:g} ms x{v['stiffness_x']:g} {v['amplitude_mm']:g} mm {v['record']} "
            f"({v['osi_J2_pct']:.3f} vs {v['best_other']} {v['best_other_J2_pct']:.3f} %)" for v in losing) + "."]
    return "\n".join(lines) + "\n"


def read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="output folder (matrix.csv, matrix.md, run folders)")
    p.add_argument("--lags-ms", default="8,15,25,40")
    p.add_argument("--stiffness", default="1,3", help="specimen stiffness factors")
    p.add_argument("--amplitudes-mm", default="2,6,15")
    p.add_argument("--records", default="elcentro,kt1,kt2,kt3")
    p.add_argument("--compensators", default=DEFAULT_COMPENSATORS)
    p.add_argument("--window-s", type=float, default=10.0, help="strong-motion window of each record (s)")
    p.add_argument("--frequency-hz", type=float, default=2.0, help="natural frequency of the target's SDOF")
    p.add_argument("--seed", type=int, default=0, help="rig noise seed")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--max-cells", type=int, default=0, help="stop after this many cells (0: all)")
    p.add_argument("--resume", action="store_true", help="keep the cells already in matrix.csv")
    p.add_argument("--table-only", action="store_true", help="only rewrite matrix.md from matrix.csv")
    a = p.parse_args(argv)
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "matrix.csv"
    if a.table_only:
        (out / "matrix.md").write_text(markdown(cell_verdicts(read_csv(csv_path))))
        print((out / "matrix.md").read_text())
        return 0
    lags = [float(v) for v in a.lags_ms.split(",")]
    stiff = [float(v) for v in a.stiffness.split(",")]
    amps = [float(v) for v in a.amplitudes_mm.split(",")]
    records = [v.strip() for v in a.records.split(",")]
    comps = [v.strip() for v in a.compensators.split(",")]
    cells = list(itertools.product(lags, stiff, amps, records))
    done_rows = read_csv(csv_path) if (a.resume and csv_path.exists()) else []
    done = {(float(r["lag_ms"]), float(r["stiffness_x"]), float(r["amplitude_mm"]), r["record"]) for r in done_rows}
    todo = [c for c in cells if c not in done]
    if a.max_cells:
        todo = todo[: a.max_cells]
    t0 = time.monotonic()
    print(f"{len(cells)} cells, {len(todo)} to run, {len(comps)} compensators each, jobs {a.jobs}", file=sys.stderr)
    sweeps = {}
    for lag, k in sorted({(c[0], c[1]) for c in todo}):
        print(f"sweep lag {lag:g} ms (Kp {kp_for_lag(lag):.2f} V/V), stiffness x{k:g} ...", file=sys.stderr, flush=True)
        sweeps[(lag, k)] = sweep_rig(out, lag, k, a)
        print(f"    delay over the sweep {sweeps[(lag, k)]['delay_ms_overall']:.2f} ms", file=sys.stderr)
    args_d = {"window_s": a.window_s, "frequency_hz": a.frequency_hz, "seed": a.seed, "compensators": comps}
    write_header = not (a.resume and csv_path.exists())
    with csv_path.open("w" if write_header else "a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        if write_header:
            writer.writeheader()
        rows_all = list(done_rows)

        def record(rows: list[dict], n: int) -> None:
            for r in rows:
                writer.writerow({k: r.get(k) for k in FIELDS})
            fh.flush()
            rows_all.extend(rows)
            el = time.monotonic() - t0
            summary = ", ".join(f"{r['compensator']} {_f(r['J2_pct']):.2f}" for r in rows)
            r0 = rows[0]
            print(f"[{n}/{len(todo)}] {r0['lag_ms']:g} ms x{r0['stiffness_x']:g} {r0['amplitude_mm']:g} mm "
                  f"{r0['record']}: J2 {summary} ({el / 60:.1f} min, eta {el / n * (len(todo) - n) / 60:.0f} min)",
                  file=sys.stderr, flush=True)

        if a.jobs <= 1:
            for n, c in enumerate(todo, 1):
                record(run_cell(c, str(out), sweeps[(c[0], c[1])], args_d), n)
        else:
            with ProcessPoolExecutor(max_workers=a.jobs) as pool:
                futs = [pool.submit(run_cell, c, str(out), sweeps[(c[0], c[1])], args_d) for c in todo]
                for n, fut in enumerate(as_completed(futs), 1):
                    record(fut.result(), n)
    md = markdown(cell_verdicts(rows_all), time.monotonic() - t0)
    (out / "matrix.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
