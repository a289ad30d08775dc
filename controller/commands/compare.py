"""``rths compare``: every compensator on the same scenario, side by side.

A *compare scenario* is an ordinary test definition (``[test]``, ``[target]``, ``[control]``,
``[safety]``, ...) plus one ``[compare]`` table that says which rig serves it and how the anchors
are tuned (see ``docs/compare.md``)::

    [compare]
    rig = "rig_stiffness_step.toml"   # default | benchmark | a rig TOML (relative to this file)
    seeds = [0]                       # rig noise seeds: one run per compensator and seed
    tuning = "sweep"                  # sweep: identify the loop first and give the anchors its
                                      # delay and model; defaults: every compensator as registered
    event_s = 16.0                    # optional: a plant change at this target time (J2 after it)

    [compare.target]                  # optional, instead of [target]: SDOF response to a record
    kind = "sdof_record"
    frequency_hz = 2.0
    peak_m = 0.015

Each (compensator, seed) is a full controller run (loop, DBC codec with E2E, safety layer) into its
own run folder under the output folder; the table holds J1, J2, J3 (``controller.reports.metrics``), the
phase-plane loop area, the loop's compute time per cycle and the compensator's own ``step()`` time
(replayed offline on the run's recorded target and measurement, so it times the compensator alone).

**Fair anchors.** With ``tuning = "sweep"`` (the default) a ``rths sweep`` run (log chirp, no
compensation, the scenario's rig, control law and rate) is made first; the fixed-delay anchors
(``polynomial``, ``inverse``) and the initial delay of the adaptive ones (``adaptive_inverse``,
``ats``) get the delay it identifies *at the scenario's frequencies* (the band delays weighted by the
target's power spectrum), and ``model_based`` gets the fitted 3-pole model. OSI gets what its own
rule asks for: ``lag_s`` = the largest identified lag in the target's frequency band, so that its
identification delay D is the smallest with D·dt >= that lag (seed Eq. 3, applied to D); its update
interval stays the registered K 2. ``osi:k_lag=K:id_delay=K`` with K from Eq. 3 is the method as
published. It still starts from θ = 0. Parameters given in a compensator spec or in
``[compare.params.NAME]`` always win over identified ones.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from controller.config.compare_scenario import (
    CompareSection,
    CompensatorSpec,
    Scenario,
    default_specs,
    load_scenario,
    parse_compensator_spec,
)
from controller.reports.compare_report import compare_markdown, compare_plots, identified_summary, verdict_text
from controller.reports.numbers import fmt_number, percentiles
from rths_common.errors import ConfigError, RthsError
from rths_common.tomlconfig import from_mapping, set_dotted

log = logging.getLogger(__name__)

# re-exported: a comparison is loaded (config/compare_scenario), run and printed (reports/compare_report) here
__all__ = ["CompareSection", "CompensatorSpec", "Scenario", "load_scenario", "parse_compensator_spec",
           "default_specs", "identify_loop", "anchor_params", "run_compare", "compare_markdown", "verdict_text",
           "window_j2_pct", "replay_step_time_us"]

#: compensators that take an identified delay (key delay_s) when the sweep tunes the anchors
DELAY_ANCHORS = ("polynomial", "inverse", "adaptive_inverse", "ats")
#: the sweep's band delays are trusted where the coherence is above this
MIN_COHERENCE = 0.9
#: window after a plant change over which J2 is reported (s)
AFTER_EVENT_S = 2.0


class CompareError(RthsError, RuntimeError):
    """A comparison could not run (the sweep failed, the rig did not start, ...)."""


# ------------------------------------------------------------------------------------------ helpers
def window_j2_pct(target_m: np.ndarray, measured_m: np.ndarray, t_s: np.ndarray, t0_s: float,
                  t1_s: float) -> float:
    """J2 over ``t0 <= t < t1``: 100·rms(x_m − x_t)/σ(x_t) with σ of the target in the same window."""
    sel = (t_s >= t0_s) & (t_s < t1_s) & np.isfinite(measured_m)
    if sel.sum() < 10:
        return float("nan")
    x, m = target_m[sel], measured_m[sel]
    sx = float(np.std(x))
    return 100.0 * float(np.std(m - x)) / sx if sx > 0 else float("nan")


def replay_step_time_us(name: str, params: Mapping[str, Any], dt_s: float, target_m: np.ndarray,
                        measured_m: np.ndarray) -> dict[str, float]:
    """Median, p99 and max of one ``step()`` of a fresh compensator fed a run's recorded signals.

    The loop's own ``compute_us`` includes the codec, the law, telemetry (and, in lockstep, the rig);
    this times the compensator alone on the same inputs.
    """
    from controller.compensation import create

    comp = create(name, dt_s, dict(params))
    n = int(target_m.size)
    out = np.empty(n)
    clock = time.perf_counter_ns
    step = comp.step
    for i in range(n):
        t0 = clock()
        step(float(target_m[i]), float(measured_m[i]))
        out[i] = clock() - t0
    out *= 1e-3
    return percentiles(out)


def _target_weighted_delay_s(bands: list[dict[str, float]], target_m: np.ndarray, dt_s: float) -> float:
    """Delay of the loop at the target's frequencies: band delays weighted by the target's power."""
    from scipy import signal

    good = [b for b in bands if b["coherence"] > MIN_COHERENCE]
    if not good:
        return float("nan")
    x = np.asarray(target_m, float)
    nper = int(min(x.size, 2 ** 14))
    f, pxx = signal.welch(x - x.mean(), fs=1.0 / dt_s, nperseg=nper)
    fb = np.array([b["freq_hz"] for b in good])
    db = np.array([b["delay_ms"] for b in good]) * 1e-3
    sel = (f >= fb.min()) & (f <= fb.max())
    if not sel.any() or pxx[sel].sum() <= 0:
        return float(np.interp(f[np.argmax(pxx)], fb, db))
    # interpolate over log frequency (the bands are log spaced)
    d_at_f = np.interp(np.log(f[sel]), np.log(fb), db)
    return float(np.sum(d_at_f * pxx[sel]) / np.sum(pxx[sel]))


def _target_band_max_delay_s(bands: list[dict[str, float]], target_m: np.ndarray, dt_s: float) -> float:
    """Largest trusted band delay inside the band that holds 98 % of the target's power (1 % each side)."""
    from scipy import signal

    good = [b for b in bands if b["coherence"] > MIN_COHERENCE]
    if not good:
        return float("nan")
    x = np.asarray(target_m, float)
    f, pxx = signal.welch(x - x.mean(), fs=1.0 / dt_s, nperseg=int(min(x.size, 2 ** 14)))
    cum = np.cumsum(pxx) / max(float(np.sum(pxx)), 1e-300)
    f_lo = float(f[np.searchsorted(cum, 0.01)])
    f_hi = float(f[min(np.searchsorted(cum, 0.99), f.size - 1)])
    fb = np.array([b["freq_hz"] for b in good])
    db = np.array([b["delay_ms"] for b in good]) * 1e-3
    inside = db[(fb >= f_lo) & (fb <= f_hi)]
    ends = np.interp(np.log([max(f_lo, 1e-6), max(f_hi, 1e-6)]), np.log(fb), db)
    return float(max(np.max(inside) if inside.size else -math.inf, float(np.max(ends))))


# ------------------------------------------------------------------------------------------ running

@dataclass
class _Runner:
    """Runs one test config against the scenario's rig, in-process (lockstep) or over a bus (real time)."""

    scenario: Scenario
    realtime: bool
    bus_spec: Any = None
    bus_args: Sequence[str] = ()
    realtime_privileges: bool = False
    stop: Any = None
    say: Callable[[str], None] = lambda s: None

    def spec_for(self, seed: int):
        from rths_common.link import bus as busmod

        if not self.realtime:
            spec = busmod.resolve("rigsim", self.scenario.rig_channel())
            return dataclasses.replace(spec, origin="rths compare", extra=(("seed", int(seed)),))
        return self.bus_spec

    def rig_args(self, seed: int, rate_hz: float) -> list[str]:
        """``rig-sim run`` arguments serving the scenario's rig (real-time mode)."""
        channel = self.scenario.rig_channel()
        args = list(self.bus_args)
        if channel == "benchmark":
            raise ConfigError("--realtime needs the rig as a file: give rig = the path of "
                              "rig_sim/data/benchmark_rig.toml instead of 'benchmark'",
                              source=str(self.scenario.path), key="compare.rig")
        if channel != "default":
            args += ["--config", channel]
        args += ["--clock", "realtime", "--seed", str(int(seed)), "--rate", f"{rate_hz:g}"]
        if not self.realtime_privileges:
            args.append("--no-rt")  # rig-sim run asks for real-time privileges by default
        return args

    def run(self, cfg, run_dir: Path, seed: int, base_dir: Path, progress=None) -> dict[str, Any]:
        from controller.commands.runner import run_test

        rig = None
        if self.realtime:  # one rig process per run: every run starts from the same rig state
            from controller.commands.rigproc import start_rig

            run_dir.parent.mkdir(parents=True, exist_ok=True)
            rig = start_rig(self.rig_args(seed, cfg.test.rate_hz),
                             run_dir.parent / f"{run_dir.name}.rig-sim.log", self.say)
        try:
            _, metrics = run_test(cfg, bus_spec=self.spec_for(seed), out_dir=None, base_dir=base_dir,
                                  stop=self.stop, progress=progress, reset_rig=True,
                                  realtime_privileges=self.realtime_privileges and self.realtime,
                                  run_dir=run_dir)
        finally:
            if rig is not None:
                from controller.commands.rigproc import stop_rig

                stop_rig(rig)
        return metrics


def _config(scenario: Scenario, overrides: Mapping[str, Any], source: str):
    from controller.config.testdef import TestConfig

    data = json.loads(json.dumps(scenario.test_data))  # deep copy of plain TOML data
    for key, value in overrides.items():
        set_dotted(data, key, value)
    return from_mapping(TestConfig, data, source=source)


def identify_loop(scenario: Scenario, runner: _Runner, work: Path, target_m: np.ndarray | None,
                  *, common: Mapping[str, Any]) -> dict[str, Any]:
    """The ``rths sweep`` identification on the scenario's rig and law; adds ``delay_s_at_target``."""
    from controller.commands import sweep as sw

    c = scenario.compare
    settings = sw.SweepSettings(amplitude_m=c.sweep_amplitude_m, f1_hz=c.sweep_f1_hz,
                                duration_s=c.sweep_duration_s)
    overrides = dict(common)
    overrides.update({"test.name": "sweep", "test.kind": "tracking", "compensation.name": "none",
                      "compensation.params": {}, "target": sw.sweep_target(settings)})
    cfg = _config(scenario, overrides, f"{scenario.path} (sweep)")
    run_dir = work / "sweep"
    metrics = runner.run(cfg, run_dir, scenario.compare.seeds[0], scenario.path.parent)
    if metrics.get("final_state") != "DONE":
        raise CompareError(f"the identification sweep aborted ({metrics.get('abort_reason')}: "
                           f"{metrics.get('abort_detail')}); run folder {run_dir}")
    result = sw.analyse(run_dir, settings, cfg.test.rate_hz)
    dt = 1.0 / cfg.test.rate_hz
    result["delay_s_at_target"] = (_target_weighted_delay_s(result["bands"], target_m, dt)
                                   if target_m is not None else result["delay_ms_overall"] * 1e-3)
    max_delay = _target_band_max_delay_s(result["bands"], target_m, dt) if target_m is not None else math.nan
    result["max_delay_s_at_target"] = max_delay
    # seed Eq. (3): K·dt >= the largest lag in the considered frequency range
    result["osi_k_lag"] = (int(math.ceil(max_delay / dt - 1e-9)) if math.isfinite(max_delay) and max_delay > 0
                           else None)
    result["run_dir"] = str(run_dir)
    try:
        sw.plot_sweep(result, run_dir / "sweep.png")
    except Exception as err:  # noqa: BLE001 - a plot failure must not lose the comparison
        log.warning("sweep plot failed: %s", err)
    from rths_common.jsonsafe import sanitize

    (run_dir / "sweep.json").write_text(json.dumps(sanitize(result), indent=2))
    return result


def anchor_params(name: str, identified: Mapping[str, Any] | None) -> dict[str, Any]:
    """The identified parameters a compensator gets under ``tuning = "sweep"`` (may be empty)."""
    if not identified:
        return {}
    delay = identified.get("delay_s_at_target")
    if name in DELAY_ANCHORS and delay is not None and math.isfinite(delay) and delay > 0:
        return {"delay_s": float(delay)}
    if name == "model_based" and identified.get("model_based_params"):
        return dict(identified["model_based_params"])
    if name == "osi" and identified.get("osi_k_lag"):
        # seed Eq. 3 for the identification delay: D = ceil(lag/dt) = osi_k_lag sub-steps (the
        # update interval keeps its default or what the spec sets)
        max_delay = identified.get("max_delay_s_at_target")
        if max_delay is not None and math.isfinite(max_delay) and max_delay > 0:
            return {"lag_s": float(max_delay)}
        return {"id_delay": int(identified["osi_k_lag"])}
    return {}


def _scenario_target(scenario: Scenario, dt_s: float, work: Path) -> tuple[dict[str, Any] | None, np.ndarray | None]:
    """([target] override pointing at a generated file, samples) or (None, samples of [target])."""
    from controller.config import targets as tg
    from controller.config.scenario_targets import sdof_record_samples, write_two_column

    if scenario.target_cfg is not None:
        x = sdof_record_samples(scenario.target_cfg, dt_s, base_dir=scenario.path.parent)
        path = write_two_column(work / "target.csv", x, dt_s,
                                header=f"rths compare target of {scenario.path.name}: {scenario.target_cfg}")
        return {"kind": "file", "path": str(path.resolve())}, x
    tdata = scenario.test_data.get("target")
    if not tdata:
        return None, None
    cfg = tg.target_from_mapping(tdata, source=str(scenario.path))
    return None, tg.generate(cfg, dt_s, base_dir=scenario.path.parent)


def _row(spec: CompensatorSpec, seed: int, run_dir: Path, metrics: dict, params: Mapping[str, Any],
         scenario: Scenario, noise_rms_m: float | None, dt_s: float) -> dict[str, Any]:
    from controller.reports import metrics as mt
    from controller.runtime.safety import RUNNING, STATE_CODE
    from controller.runtime.telemetry import read_telemetry

    tr = metrics.get("tracking") or {}
    row: dict[str, Any] = {
        "compensator": spec.title, "name": spec.name, "seed": seed, "params": dict(params),
        "run_dir": str(run_dir), "final_state": metrics.get("final_state"),
        "abort_reason": metrics.get("abort_reason"),
        "J1_ms": tr.get("J1_ms"), "J2_pct": tr.get("J2_pct"), "J3_pct": tr.get("J3_pct"),
        "loop_area": tr.get("loop_area"),
        "loop_compute_us_p50": ((metrics.get("timing") or {}).get("compute_us") or {}).get("p50"),
    }
    tel = read_telemetry(run_dir)
    run = tel[tel["state"] == STATE_CODE[RUNNING]]
    if len(run) > 10:
        t = np.arange(len(run)) * dt_s
        x, m = run["target_m"], run["measured_m"]
        if noise_rms_m:
            row["J2_noise_floor_pct"] = mt.j2_noise_floor_pct(noise_rms_m, x)
        c = scenario.compare
        if c.event_s is not None:
            row["J2_after_event_pct"] = window_j2_pct(x, m, t, c.event_s, c.event_s + AFTER_EVENT_S)
            row["J2_steady_after_event_pct"] = window_j2_pct(x, m, t, c.event_s + AFTER_EVENT_S, math.inf)
            row["J2_before_event_pct"] = window_j2_pct(x, m, t, max(0.0, c.event_s - 2 * AFTER_EVENT_S),
                                                       c.event_s)
        if c.steady_from_s is not None:
            row["J2_steady_pct"] = window_j2_pct(x, m, t, c.steady_from_s, math.inf)
        for key in ("comp_fallbacks", "comp_healthy"):
            if key in run.dtype.names:
                row[key[5:]] = float(run[key][-1]) if key == "comp_fallbacks" else float(run[key].min())
        ok = np.isfinite(m)
        row["step_us"] = replay_step_time_us(spec.name, params, dt_s, x[ok], m[ok])
    return row


def _aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds of the numeric figures, plus the J2 range; per-seed rows under ``runs``."""
    first = rows[0]
    out: dict[str, Any] = {"compensator": first["compensator"], "name": first["name"],
                           "params": first["params"], "seeds": [r["seed"] for r in rows]}
    keys = [k for k, v in first.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
            and k not in ("seed",)]
    for k in keys:
        vals = [r.get(k) for r in rows if isinstance(r.get(k), (int, float))]
        vals = [v for v in vals if v is not None and math.isfinite(v)]
        out[k] = float(np.mean(vals)) if vals else None
    j2 = [r["J2_pct"] for r in rows if r.get("J2_pct") is not None]
    out["J2_pct_min"] = float(min(j2)) if j2 else None
    out["J2_pct_max"] = float(max(j2)) if j2 else None
    out["step_us_p50"] = float(np.median([r["step_us"]["p50"] for r in rows if "step_us" in r])) \
        if any("step_us" in r for r in rows) else None
    out["step_us_p99"] = float(np.median([r["step_us"]["p99"] for r in rows if "step_us" in r])) \
        if any("step_us" in r for r in rows) else None
    out["all_done"] = all(r.get("final_state") == "DONE" for r in rows)
    out["runs"] = rows
    return out


def run_compare(scenario: Scenario, *, specs: Sequence[CompensatorSpec] | None = None,
                seeds: Sequence[int] | None = None, out_dir: Path | None = None, realtime: bool = False,
                bus_spec=None, bus_args: Sequence[str] = (), realtime_privileges: bool = False,
                tuning: str | None = None, plots: bool = True, say: Callable[[str], None] = lambda s: None,
                progress_factory=None, stop=None, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Run every compensator spec on the scenario for every seed; returns the comparison.

    Returns
    -------
    dict with ``scenario``, ``law``, ``clock``, ``identified`` (sweep result or None), ``rows`` (one per
    spec, seeds aggregated; per-seed rows in ``rows[i]["runs"]``), ``out_dir``, ``plots``,
    ``wall_time_s``.
    """
    t_start = time.monotonic()
    c = scenario.compare
    if specs is None:
        specs = ([parse_compensator_spec(s) for s in c.compensators] if c.compensators else default_specs())
    seeds = list(seeds) if seeds is not None else list(c.seeds)
    if not seeds:
        raise ConfigError("expected at least one seed", key="seeds")
    tuning = tuning or c.tuning
    out = Path(out_dir) if out_dir is not None else Path(f"compare-{scenario.path.stem}-"
                                                         f"{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    common: dict[str, Any] = {"test.clock": "realtime" if realtime else "lockstep", "output.report": False,
                              "output.can_log": "none"}
    common.update(overrides or {})
    from controller.config.testdef import TestSection

    rate_hz = float(common.get("test.rate_hz", scenario.test_data.get("test", {}).get("rate_hz",
                                                                                      TestSection().rate_hz)))
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ConfigError(f"expected rate_hz > 0, got {rate_hz!r}", source=str(scenario.path), key="test.rate_hz")
    target_override, target_m = _scenario_target(scenario, 1.0 / rate_hz, out)
    if target_override is not None:
        common["target"] = target_override
    base_cfg = _config(scenario, {**common, "compensation.name": "none"}, str(scenario.path))
    dt = 1.0 / base_cfg.test.rate_hz
    # every spec's parameters are checked before anything moves
    from controller.compensation import create

    for s in specs:
        create(s.name, dt, {**c.params.get(s.name, {}), **dict(s.params)})
    runner = _Runner(scenario, realtime, bus_spec, tuple(bus_args), realtime_privileges, stop, say)
    identified = None
    if tuning == "sweep" and any(anchor_params(s.name, {"delay_s_at_target": 0.01, "osi_k_lag": 16,
                                                        "model_based_params": {"b0": 1}}) for s in specs):
        say(f"identifying the loop (rths sweep, {base_cfg.control.law}) on rig {c.rig!r}")
        identified = identify_loop(scenario, runner, out, target_m, common=common)
        say(f"sweep: delay at the target's frequencies {identified['delay_s_at_target'] * 1e3:.2f} ms "
            f"(cross-correlation over the sweep {identified['delay_ms_overall']:.2f} ms)")
    noise = scenario.rig_noise_rms_m()
    rows: list[dict[str, Any]] = []
    total = len(specs) * len(seeds)
    k = 0
    for s in specs:
        per_seed = []
        params = {**anchor_params(s.name, identified), **c.params.get(s.name, {}), **dict(s.params)}
        for seed in seeds:
            if stop is not None and stop.is_set():
                break
            k += 1
            slug = "".join(ch if ch.isalnum() or ch in "-_=." else "_" for ch in s.title)
            run_dir = out / f"{slug}-seed{seed}"
            cfg = _config(scenario, {**common, "test.seed": int(seed), "test.name": f"{scenario.name} / {s.title}",
                                     "compensation.name": s.name, "compensation.params": params},
                          str(scenario.path))
            say(f"[{k}/{total}] {s.title}, seed {seed} -> {run_dir}")
            progress, close = progress_factory(s.title) if progress_factory else (None, lambda: None)
            try:
                metrics = runner.run(cfg, run_dir, seed, scenario.path.parent, progress)
            finally:
                close()
            row = _row(s, seed, run_dir, metrics, params, scenario, noise, dt)
            say(f"    {row['final_state']}: J1 {fmt_number(row['J1_ms'])} ms, J2 {fmt_number(row['J2_pct'])} %")
            per_seed.append(row)
        if per_seed:
            rows.append(_aggregate(per_seed))
    result: dict[str, Any] = {
        "scenario": str(scenario.path), "name": scenario.name, "rig": c.rig, "law": base_cfg.control.law,
        "clock": "realtime" if realtime else "lockstep", "rate_hz": base_cfg.test.rate_hz, "seeds": seeds,
        "tuning": tuning, "identified": identified_summary(identified), "event_s": c.event_s,
        "rows": rows, "out_dir": str(out), "plots": [],
    }
    if plots and rows:
        try:
            result["plots"] = [str(p) for p in compare_plots(rows, out, scenario, dt)]
        except Exception as err:  # noqa: BLE001 - a plot failure must not lose the numbers
            log.warning("comparison plots failed: %s", err)
    result["wall_time_s"] = time.monotonic() - t_start
    from rths_common.jsonsafe import sanitize

    (out / "compare.json").write_text(json.dumps(sanitize(result), indent=2))
    (out / "compare.md").write_text(compare_markdown(result) + "\n")
    return result
