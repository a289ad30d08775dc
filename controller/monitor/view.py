"""What the page shows, from a window of telemetry columns: one function for a live feed and a run folder.

Arrays in, a JSON-ready dict out (no I/O). The page plots ``series`` and prints ``numbers``.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from controller.runtime.safety import STATES
from rths_common.delay import tracking_delay_s
from rths_common.jsonsafe import sanitize

WINDOW_S = 10.0
RUNNING_CODE = STATES.index("RUNNING")
# (page name, telemetry column); the OSI ones exist only when OSI runs
PLOTTED = (("t_s", "t_s"), ("target_m", "target_m"), ("measured_m", "measured_m"), ("command_m", "command_m"),
           ("valve_v", "valve_v"), ("force_n", "force_n"), ("compute_us", "compute_us"),
           ("lateness_us", "lateness_us"), ("period_us", "period_us"), ("osi_healthy", "comp_healthy"),
           ("osi_theta_norm", "comp_theta_norm"), ("osi_cov_trace", "comp_cov_trace"),
           ("osi_est_delay_s", "comp_est_delay_s"))


class RunningScore:
    """J2 over the RUNNING samples seen so far (the monitor's samples: 100 Hz, not every cycle)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self._sums = np.zeros(5)  # e, e², t, t², (unused)

    def add(self, target_m: np.ndarray, measured_m: np.ndarray, state: np.ndarray) -> None:
        ok = (state == RUNNING_CODE) & np.isfinite(target_m) & np.isfinite(measured_m)
        if not ok.any():
            return
        e = measured_m[ok] - target_m[ok]
        t = target_m[ok]
        self._sums += (e.sum(), (e * e).sum(), t.sum(), (t * t).sum(), 0.0)
        self.n += int(ok.sum())

    def j2_pct(self) -> float:
        """``100·σ(x_m − x_t)/σ(x_t)``, the J2 of :func:`controller.reports.metrics.nrms_error_pct`."""
        if self.n < 2:
            return math.nan
        se, se2, st, st2, _ = self._sums
        var_e = max(0.0, se2 / self.n - (se / self.n) ** 2)
        var_t = st2 / self.n - (st / self.n) ** 2
        return 100.0 * math.sqrt(var_e / var_t) if var_t > 0 else math.nan


def build_view(cols: Mapping[str, np.ndarray], *, dt_s: float, score: RunningScore, snapshot: Mapping[str, Any],
               mode: str, seq: int, floors: Mapping[str, Any] | None = None,
               extra: Mapping[str, Any] | None = None, after_t_s: float | None = None,
               window: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The page's data: the last :data:`WINDOW_S` of ``cols`` (sample spacing ``dt_s``) and the numbers.

    With ``after_t_s`` the series hold only the samples after that time (the page appends them to what
    it has: a few rows per update instead of the whole window). The numbers over the whole window are
    ``window`` when given (a caller that refreshes them less often than it builds views), else
    :func:`window_numbers` of ``cols``."""
    series: dict[str, list] = {}
    t_all = np.asarray(cols.get("t_s", ()), dtype=float)
    first = 0 if after_t_s is None else int(np.searchsorted(t_all, after_t_s, side="right"))
    for name, col in PLOTTED:
        if col in cols:
            series[name] = _finite_list(np.asarray(cols[col], dtype=float)[first:])
    t = cols.get("target_m")
    m = cols.get("measured_m")
    if t is not None and m is not None and len(t):
        series["error_m"] = _finite_list((np.asarray(m, float) - np.asarray(t, float))[first:])
    numbers: dict[str, Any] = {"J2_running_pct": score.j2_pct(), "samples_scored": score.n}
    numbers.update(window if window is not None else window_numbers(cols, dt_s=dt_s, snapshot=snapshot))
    # the series are JSON-safe already (_finite_list): no second walk over thousands of floats per poll
    out = sanitize({"mode": mode, "seq": seq, "snapshot": dict(snapshot), "numbers": numbers,
                    "floors": dict(floors) if floors else None, **(extra or {})})
    out["series"] = series
    return out


def window_numbers(cols: Mapping[str, np.ndarray], *, dt_s: float, snapshot: Mapping[str, Any]) -> dict[str, Any]:
    """J1, period error p99 and compute p50 over the window ``cols`` (a cross-correlation and two
    percentiles: the costly part of a view, ~1-3 ms here)."""
    numbers: dict[str, Any] = {}
    t = cols.get("target_m")
    m = cols.get("measured_m")
    state = cols.get("state")
    if t is not None and m is not None and len(t):
        run = (np.asarray(state) == RUNNING_CODE) if state is not None else np.ones(len(t), bool)
        numbers["J1_window_ms"] = math.nan
        if run.sum() > 50:
            try:
                delay_s, _ = tracking_delay_s(np.asarray(m, float)[run], np.asarray(t, float)[run], dt_s,
                                              max_delay_s=0.1)
                numbers["J1_window_ms"] = 1e3 * delay_s
            except (ValueError, ZeroDivisionError):
                pass
    if "period_us" in cols and len(cols["period_us"]):
        period = np.asarray(cols["period_us"], float)
        nominal_us = 1e6 * float(snapshot.get("dt_s") or (1.0 / float(snapshot.get("rate_hz") or 1000.0)))
        err = np.abs(period[period > 0] - nominal_us)
        numbers["period_error_p99_us"] = float(np.percentile(err, 99)) if err.size else math.nan
        comp = np.asarray(cols.get("compute_us", []), float)
        numbers["compute_p50_us"] = float(np.median(comp)) if comp.size else math.nan
    return numbers


def _finite_list(a: np.ndarray) -> list:
    """``a`` as a list with None for NaN and ±inf (JSON has neither)."""
    finite = np.isfinite(a)
    if finite.all():
        return a.tolist()
    out = a.astype(object)
    out[~finite] = None
    return out.tolist()
