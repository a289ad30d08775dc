"""``rths benchmark``: the vRTHS benchmark problem, every compensator, nominal and perturbed plants.

The benchmark of Silva, Gomez, Maghareh, Dyke & Spencer (MSSP 135, 2020): the case-1 frame with the
specimen at floor 1, El Centro at 40 %, on the benchmark's linear control plant with its noise
(rig profile ``benchmark``, in-process ``rigsim`` interface, lockstep clock: deterministic and
faster than real time). The perturbed plants draw ``a3, β1, β2, k_e`` from the published 1σ
(``rths_literature.md`` §1.2) with seeds 1..N. Each run is a full controller run (the loop,
the CAN codec with E2E, the safety layer) into a run folder; the table holds J1..J9 of each
(``rths_literature.md`` §1.5; J1 uncapped) and the J2 noise floor.

A perturbed plant is given to the rig as a small rig file (``[profile] kind = "benchmark"``,
``[benchmark] perturbation_seed = s``, the benchmark's 8.9 kN limit), written into the work folder,
so the same plant can be served by ``rig-sim run --config`` over a real bus.
"""
from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from controller.reports.numbers import fmt_number

__all__ = ["BENCHMARK_SCENARIO", "run_benchmark", "benchmark_markdown", "perturbed_rig_toml"]

BENCHMARK_SCENARIO = "hybrid_benchmark_elcentro40.toml"
J_KEYS = ("J1_ms", "J2_pct", "J3_pct", "J4_pct", "J5_pct", "J6_pct", "J7_pct", "J8_pct", "J9_pct")

# the benchmark rig's safety table (rig_sim/data/benchmark_rig.toml); every [benchmark] value not
# given keeps the rig's defaults, which are the published nominal plant
_RIG_TEMPLATE = """# vRTHS benchmark plant, perturbed with seed {seed} (written by rths benchmark)
[profile]
kind = "benchmark"
name = "vRTHS benchmark plant, perturbed (seed {seed})"

[benchmark]
perturbation_seed = {seed}

[safety]
watchdog_timeout_s = 0.020
stroke_limit_m = 0.09
force_limit_n = 8900.0
min_supply_pressure_pa = 15.0e6
"""


def perturbed_rig_toml(seed: int) -> str:
    """Text of a rig file serving the benchmark plant perturbed with ``seed``."""
    return _RIG_TEMPLATE.format(seed=int(seed))


def _bus_spec(channel: str, rate_hz: float):
    from rths_common.link import bus as busmod

    spec = busmod.resolve("rigsim", channel)
    return dataclasses.replace(spec, origin="rths benchmark", extra=(("rate_hz", rate_hz),))


def run_benchmark(*, compensators: Sequence[str] | None = None, perturbed: int = 0,
                  record: str | None = None, scale: float = 0.4, out_dir: Path | None = None,
                  params: dict[str, dict[str, Any]] | None = None,
                  say: Callable[[str], None] = lambda s: None, stop=None) -> dict[str, Any]:
    """Run every (plant, compensator) pair; returns ``{"rows": [...], ...}`` (see :func:`benchmark_markdown`).

    Parameters
    ----------
    compensators:
        Registered names (default: all, in registry order), each with its default parameters.
    perturbed:
        Number of perturbed plants (seeds 1..N) beside the nominal one.
    record:
        Ground-motion file (default the vendored El Centro); relative to the current folder.
    scale:
        Amplitude scale of the record (benchmark: 0.4).
    out_dir:
        Keep the run folders here (default: a temporary folder, removed afterwards).
    params:
        Compensator name -> parameters replacing its defaults (e.g. ``{"polynomial":
        {"delay_s": 0.025}}``); checked before the first run.
    """
    from controller.commands.demo import scenario_path
    from controller.commands.runner import run_test
    from controller.compensation import REGISTRY
    from controller.config.testdef import load_test
    from rths_common.errors import ConfigError

    names = list(compensators) if compensators else list(REGISTRY)
    for n in names:
        if n not in REGISTRY:
            raise ConfigError(f"unknown compensator {n!r}; registered: {', '.join(REGISTRY)}",
                              source="command line", key="compensators")
    if perturbed < 0:
        raise ConfigError(f"expected --perturbed >= 0, got {perturbed}", source="command line", key="perturbed")
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"expected --scale > 0, got {scale}", source="command line", key="scale")
    params = {k: dict(v) for k, v in (params or {}).items()}
    for n, p in params.items():
        if n not in REGISTRY:
            raise ConfigError(f"parameters given for unknown compensator {n!r}; registered: "
                              f"{', '.join(REGISTRY)}", source="command line", key="set")
        try:
            REGISTRY[n](1e-3, **p)
        except ConfigError as err:
            raise ConfigError(err.message, source="command line", key=f"{n}.{err.key}") from None
    scen = scenario_path(BENCHMARK_SCENARIO)
    overrides: dict[str, Any] = {"hybrid.scale": scale, "output.report": False, "output.can_log": "none",
                                 "test.clock": "lockstep"}
    if record is not None:
        overrides["hybrid.record"] = str(Path(record).resolve()) if record.lower() != "elcentro" else record
    base_cfg = load_test(scen, overrides)
    from controller.config.hybrid_source import build_hybrid_source

    build_hybrid_source(base_cfg, scen.parent)  # record/config errors before the first run
    tmp = None
    if out_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="rths-benchmark-")
        work = Path(tmp.name)
    else:
        work = Path(out_dir)
        work.mkdir(parents=True, exist_ok=True)
    plants: list[tuple[str, int | None]] = [("nominal", None)] + [(f"perturbed-{s}", s)
                                                                  for s in range(1, perturbed + 1)]
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    total = len(plants) * len(names)
    try:
        for plant, seed in plants:
            if seed is None:
                channel = "benchmark"
            else:
                rig_file = work / f"rig_benchmark_seed{seed}.toml"
                rig_file.write_text(perturbed_rig_toml(seed))
                channel = str(rig_file)
            spec = _bus_spec(channel, base_cfg.test.rate_hz)
            for comp in names:
                if stop is not None and stop.is_set():
                    raise KeyboardInterrupt
                cfg = load_test(scen, {**overrides, "compensation.name": comp,
                                       "compensation.params": params.get(comp, {}),
                                       "test.name": f"benchmark {plant} {comp}"})
                say(f"[{len(rows) + 1}/{total}] {plant} plant, {comp}")
                t_run = time.monotonic()
                run_dir, metrics = run_test(cfg, bus_spec=spec, out_dir=None, base_dir=scen.parent,
                                            stop=stop, realtime_privileges=False,
                                            run_dir=work / f"{plant}_{comp}")
                wall = time.monotonic() - t_run
                rths = metrics.get("rths") or {}
                row = {"plant": plant, "seed": seed, "compensator": comp,
                       "final_state": metrics.get("final_state"), "abort_reason": metrics.get("abort_reason"),
                       "completed_fraction": rths.get("completed_fraction"),
                       "J2_noise_floor_pct": rths.get("J2_noise_floor_pct"),
                       "loop_area": rths.get("loop_area"), "wall_time_s": wall,
                       "run_dir": str(run_dir) if tmp is None else None}
                row.update({k: rths.get(k) for k in J_KEYS})
                rows.append(row)
                say(f"    {row['final_state']}: J1 {fmt_number(row['J1_ms'])} ms, J2 {fmt_number(row['J2_pct'])} % "
                    f"(floor {fmt_number(row['J2_noise_floor_pct'])} %), J4 {fmt_number(row['J4_pct'])} %  "
                    f"[{wall:.1f} s]")
    finally:
        if tmp is not None:
            tmp.cleanup()
    return {"problem": "vRTHS benchmark (Silva et al. 2020), case 1", "record": record or "elcentro",
            "scale": scale, "rate_hz": base_cfg.test.rate_hz, "plants": [p for p, _ in plants],
            "compensators": names, "params": params, "rows": rows, "wall_time_s": time.monotonic() - t0}


def benchmark_markdown(result: dict[str, Any]) -> str:
    """The J1..J9 table (markdown), one row per run, and a per-compensator summary over plants."""
    head = ["plant", "compensator", "state", "J1 ms", "J2 %", "J2 floor %", "J3 %", "J4 %", "J5 %",
            "J6 %", "J7 %", "J8 %", "J9 %"]
    lines = [f"vRTHS benchmark, case 1, {result['record']} x {result['scale']:g}, "
             f"{result['rate_hz']:g} Hz, lockstep rigsim benchmark plant; compensator parameters: "
             + ("; ".join(f"{k} {v}" for k, v in (result.get("params") or {}).items()) or "defaults"), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["rows"]:
        state = r["final_state"] or "?"
        if state != "DONE":
            frac = r.get("completed_fraction")
            state = f"ABORT ({r['abort_reason']}" + (f", {100 * frac:.0f} %)" if frac is not None else ")")
        cells = [r["plant"], r["compensator"], state, fmt_number(r["J1_ms"]), fmt_number(r["J2_pct"]),
                 fmt_number(r["J2_noise_floor_pct"])] + [fmt_number(r[k]) for k in J_KEYS[2:]]
        lines.append("| " + " | ".join(cells) + " |")
    if len(result["plants"]) > 1:
        lines += ["", "Over all plants (nominal + perturbed): J2 and J4 mean / worst, runs that reached DONE",
                  "", "| compensator | done | J2 % mean | J2 % worst | J4 % mean | J4 % worst |",
                  "|---|---|---|---|---|---|"]
        for comp in result["compensators"]:
            rs = [r for r in result["rows"] if r["compensator"] == comp]
            done = [r for r in rs if r["final_state"] == "DONE"]
            j2 = [r["J2_pct"] for r in done if r["J2_pct"] is not None]
            j4 = [r["J4_pct"] for r in done if r["J4_pct"] is not None]
            lines.append(f"| {comp} | {len(done)}/{len(rs)} | "
                         + (f"{sum(j2) / len(j2):.2f} | {max(j2):.2f} | " if j2 else "– | – | ")
                         + (f"{sum(j4) / len(j4):.2f} | {max(j4):.2f} |" if j4 else "– | – |"))
    return "\n".join(lines)
