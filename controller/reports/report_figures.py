"""The figures of a run report: which ones a run folder's data allows, drawn by :mod:`controller.reports.plots`.

Every figure is handed to a ``make(name, caption, draw)`` collector, so that one figure that fails is
named in the report instead of stopping it.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from controller.reports.run_folder import SUBSTRUCTURE_NPZ, RunData, floors_2d

__all__ = ["Figure", "collector", "run_figures", "substructure_figures", "j2_floor_pct"]

log = logging.getLogger(__name__)

Figure = tuple[Path, str]  # (png path, caption)
Make = Callable[[str, str, Callable[[Path], Path]], None]


def collector(plots_dir: Path, figs: list[Figure], problems: list[str]) -> Make:
    """``make(name, caption, draw)``: draws ``plots_dir/name.png`` into ``figs``, or names the failure."""
    def make(name: str, caption: str, fn: Callable[[Path], Path]) -> None:
        try:
            figs.append((fn(plots_dir / f"{name}.png"), caption))
        except Exception as err:  # noqa: BLE001 - one bad figure must not lose the report
            log.warning("figure %s failed: %s", name, err, exc_info=True)
            problems.append(f"figure {name} failed ({type(err).__name__}: {err})")

    return make


def j2_floor_pct(tracking: dict) -> float | None:
    """The J2 noise floor in % (the runner writes J2_noise_floor_pct; older folders noise_floor_pct)."""
    value = tracking.get("J2_noise_floor_pct", tracking.get("noise_floor_pct"))
    return None if value is None else float(value)


def _noise_rms_m(run: RunData) -> float | None:
    tr = run.metrics.get("tracking") or {}
    if tr.get("noise_rms_m") is not None:
        return float(tr["noise_rms_m"])
    pct, target, mask = j2_floor_pct(tr), run.column("target_m"), run.running_mask()
    if pct is None or target is None or mask is None:
        return None
    x = target[mask]
    x = x[np.isfinite(x)]
    return float(pct) / 100.0 * float(np.std(x)) if x.size > 1 else None


def _columns(run: RunData, names: Sequence[str], *, nonzero: bool = False) -> dict[str, np.ndarray]:
    """The columns of ``names`` that the telemetry has (and, with ``nonzero``, that are ever non-zero)."""
    out = {}
    for name in names:
        col = run.column(name)
        if col is not None and (not nonzero or np.any(col != 0)):
            out[name] = col
    return out


def _comp_columns(run: RunData) -> dict[str, np.ndarray]:
    tel = run.telemetry
    names = tel.dtype.names if tel is not None and tel.dtype.names is not None else ()
    return _columns(run, [n for n in names if n.startswith("comp_")])


def run_figures(run: RunData, plots_dir: Path, problems: list) -> list[Figure]:
    """Every figure of one run that its data allows; failures go to ``problems``."""
    from controller.reports import plots

    figs: list[Figure] = []
    make = collector(plots_dir, figs, problems)
    t, tgt, meas = run.column("t_s"), run.column("target_m"), run.column("measured_m")
    state, cmd = run.column("state"), run.column("command_m")
    if t is not None and t.size >= 2 and tgt is not None and meas is not None:
        mask = run.running_mask()
        tr = run.metrics.get("tracking") or {}
        make("target_vs_measured", "Target and measured displacement; below, a 2-s zoom around the peak "
             "target (grey: ramp in/out, pink: abort; dashed: the compensated command).",
             lambda p: plots.target_vs_measured(p, t, tgt, meas, command_m=cmd, state=state,
                                                running=mask))
        noise = _noise_rms_m(run)
        make("tracking_error", "Tracking error x_m − x_t over time"
             + (" with the ±σ band of the measurement noise (the J2 noise floor)." if noise else "."),
             lambda p: plots.tracking_error(p, t, meas - tgt, noise_rms_m=noise, state=state))
        make("phase_plane", "Phase plane, measured vs target, RUNNING cycles (seed Fig. 6): a lagging "
             "actuator draws a loop (negative damping), a matched one the diagonal.",
             lambda p: plots.phase_plane(p, tgt[mask], meas[mask], loop_areas=[_number(tr.get("loop_area"))]))
        make("actuator_response", "Actuator response vs target at the largest displacement, the "
             "highest velocity and a small displacement (seed Fig. 5).",
             lambda p: plots.actuator_response(p, t, tgt, meas, command_m=cmd, running=mask))
    late, comp, period = run.column("lateness_us"), run.column("compute_us"), run.column("period_us")
    if late is not None and late.size and comp is not None and period is not None:
        make("timing", "Loop timing per cycle, log scale: lateness after the deadline, compute time and "
             "period error, with p50/p99/max lines.",
             lambda p: plots.timing_histograms(p, late, comp, period_error_us=period - 1e6 * run.dt_s))
    comps = _comp_columns(run)
    if comps and t is not None and t.size >= 2:
        make("compensator", "Compensator diagnostics: Δu added to the target, health (engaged or "
             "fallback to the uncompensated command) and the compensator's other outputs.",
             lambda p: plots.compensator_diagnostics(p, t, comps, state=state))
    valve = run.column("valve_v")
    if valve is not None and t is not None and t.size >= 2:
        part_cols = {"law_u_pid_v": "PID part", "law_u_mcs_v": "MCS part"}
        gain_cols = {"law_K": "K", "law_K_vel": "K_vel", "law_K_R": "K_R"}
        parts = {part_cols[c]: v for c, v in _columns(run, list(part_cols), nonzero=True).items()}
        gains = {gain_cols[c]: v for c, v in _columns(run, list(gain_cols), nonzero=True).items()}
        make("control", "Valve voltage (±10 V limit dashed) with its PID and MCS parts, and the MCS "
             "adaptive gains.",
             lambda p: plots.control_signals(p, t, valve, parts_v=parts, gains=gains,
                                              saturated=run.column("law_saturated"), state=state))
    substructure_figures([run], ["hybrid test"], plots_dir, problems, make)
    return figs


def _number(v: object) -> float | None:
    return float(v) if isinstance(v, (int, float)) else None


def substructure_figures(runs: Sequence[RunData], labels: Sequence[str], plots_dir: Path,
                         problems: list, make: Make) -> None:
    """Floors and coupling force vs the reference (seed Fig. 7), from substructure.npz (if any).

    Figures are handed to ``make(name, caption, draw)``, which collects them.
    """
    from controller.reports import plots_hybrid as plots

    have = [(r.substructure, lab) for r, lab in zip(runs, labels) if r.substructure is not None]
    if not have:
        return
    sub0 = have[0][0]
    need = {"t_s", "floors_m", "reference_floors_m"}
    if not need <= sub0.keys():
        problems.append(f"{SUBSTRUCTURE_NPZ} lacks {sorted(need - sub0.keys())}: no floor figures")
        return
    ok = [(sub, lab) for sub, lab in have if need <= sub.keys()]
    ts = [np.asarray(sub["t_s"], dtype=float) for sub, _ in ok]
    fl = [floors_2d(sub["floors_m"]) for sub, _ in ok]
    labs = [lab for _, lab in ok]
    ref = floors_2d(sub0["reference_floors_m"])
    make("floors_time", "Floor displacements of the numerical substructure vs the reference solution of "
         "the complete structure (seed Fig. 7, time domain).",
         lambda p: plots.floors_time(p, ts, fl, ref, labels=labs))
    make("floors_fft", "Amplitude spectra of the floor displacements, hybrid test vs reference "
         "(seed Fig. 7, frequency domain).",
         lambda p: plots.floors_fft(p, ts, fl, ref, labels=labs))
    fok = [(sub, lab) for sub, lab in ok if "measured_force_n" in sub]
    if "reference_force_n" in sub0 and fok:
        make("coupling_force", "Coupling force measured at the specimen vs the reference solution, in "
             "time and frequency (seed Fig. 7).",
             lambda p: plots.coupling_force(
                 p, [np.asarray(sub["t_s"], dtype=float) for sub, _ in fok],
                 [np.asarray(sub["measured_force_n"], dtype=float) for sub, _ in fok],
                 np.asarray(sub0["reference_force_n"], dtype=float),
                 labels=[lab for _, lab in fok] if len(fok) > 1 else ["measured"]))

