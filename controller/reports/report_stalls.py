"""The "Stalls and late feedback" section of a run report: what each stall did, with a zoom plot.

Reads the ``ride_through`` part of metrics.json (:mod:`controller.reports.ridethrough`) and the telemetry;
writes ``plots/stalls.png`` (target and measured displacement, and the tracking error, around up to
four stalls, strongest first). The HTML helpers are the report's own, passed in.
"""
from __future__ import annotations

import html
import sys
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # headless; never switch an interactive user's backend
    matplotlib.use("Agg")
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from controller.reports.ridethrough import describe_stall  # noqa: E402

MAX_PLOTTED = 4
MAX_LISTED = 20
BEFORE_S, AFTER_S = 0.05, 0.25


def stalls_figure(path: Path, t_s: np.ndarray, target_m: np.ndarray, measured_m: np.ndarray,
                  stalls: Sequence[Mapping[str, Any]], cycle: np.ndarray) -> Path:
    """One column per stall: displacement (mm) on top, tracking error (mm) below, time from resume."""
    n = len(stalls)
    fig = Figure(figsize=(3.2 * n + 1.0, 4.6), dpi=110, layout="constrained")
    axes = fig.subplots(2, n, sharex="col", squeeze=False)
    for i, s in enumerate(stalls):
        k = int(np.searchsorted(cycle, int(s["cycle"])))
        dt = float(t_s[1] - t_s[0]) if t_s.size > 1 else 1e-3
        lo, hi = max(0, k - int(BEFORE_S / dt)), min(t_s.size, k + int(AFTER_S / dt))
        tt = (t_s[lo:hi] - t_s[k]) * 1e3
        top, bot = axes[0, i], axes[1, i]
        top.plot(tt, target_m[lo:hi] * 1e3, "k", lw=1.0, label="target")
        top.plot(tt, measured_m[lo:hi] * 1e3, "tab:red", lw=1.0, label="measured")
        bot.plot(tt, (measured_m[lo:hi] - target_m[lo:hi]) * 1e3, "tab:red", lw=1.0)
        for ax in (top, bot):
            ax.axvline(0.0, color="0.4", lw=0.8, ls="--")
            ax.grid(True, lw=0.3, alpha=0.7)
        top.set_title(f"{s['duration_s'] * 1e3:.0f} ms at t = {s['record_t_s']:.3f} s", fontsize=9)
        bot.set_xlabel("ms from the resuming cycle")
        if i == 0:
            top.set_ylabel("displacement, mm")
            bot.set_ylabel("x_m − x_t, mm")
            top.legend(fontsize=8, loc="best")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def section(ride: Mapping[str, Any] | None, column: Callable[[str], np.ndarray | None], plots_dir: Path,
            problems: list, img: Callable[[Path, str], str], table: Callable[..., str]) -> list[str]:
    """HTML of the section (empty when the run had no stall and nothing was injected)."""
    if not ride:
        return []
    out = ["<h2>Stalls and late feedback</h2>"]
    stalls = list(ride.get("stalls") or [])
    out.append(f"<p>{ride.get('stalls_total', ride.get('stalls_recorded', 0))} cycles started more than a "
               f"period late and skipped {ride.get('missed_cycles', 0)} deadlines; the test paused over "
               f"each (the target and the numerical substructure advance per executed cycle). "
               + (f"{ride['no_new_feedback_fraction']:.1%} of RUNNING cycles had no new feedback."
                  if isinstance(ride.get("no_new_feedback_fraction"), float) else "") + "</p>")
    inj = ride.get("injection")
    if inj:
        out.append("<p>Injected: " + html.escape("; ".join(
            ", ".join(f"{k}={v}" for k, v in f.items()) for f in inj.get("faults", [])))
            + f" (samples held back: {inj.get('late_samples', 0)}).</p>")
    if stalls:
        rows = [[s.get("record_t_s"), s.get("duration_s", 0.0) * 1e3, s.get("missed_cycles"),
                 _mm(s.get("peak_error_before_m")), _mm(s.get("peak_error_m")),
                 None if s.get("recovery_s") is None else s["recovery_s"] * 1e3,
                 _mm(max(s["floor_peak_error_m"])) if s.get("floor_peak_error_m") else None,
                 "yes" if s.get("injected") else "no"] for s in stalls[:MAX_LISTED]]
        out.append(table(["t (s)", "stall (ms)", "skipped", "peak error before (mm)", "peak error after (mm)",
                          "recovery (ms)", "floors: peak error after (mm)", "injected"], rows))
        strongest = sorted(stalls, key=lambda s: -(s.get("peak_error_m") or 0.0))[:MAX_PLOTTED]
        out += [f"<p>{html.escape(describe_stall(s))}</p>" for s in strongest]
        t, tgt, meas, cyc = column("t_s"), column("target_m"), column("measured_m"), column("cycle")
        if t is not None and tgt is not None and meas is not None and cyc is not None and t.size > 1:
            try:
                png = stalls_figure(plots_dir / "stalls.png", t, tgt, meas,
                                    sorted(strongest, key=lambda s: s["cycle"]), cyc)
                out.append(img(png, "Around each stall (the largest peak errors first, at most four): "
                                    "target and measured displacement, and the tracking error; dashed: "
                                    "the cycle that resumed."))
            except Exception as err:  # noqa: BLE001 - one bad figure must not lose the report
                text = f"figure stalls failed ({type(err).__name__}: {err})"
                problems.append(text)
                out.append(f'<div class="warn">{html.escape(text)}</div>')
    return out


def _mm(v: float | None) -> float | None:
    return None if v is None else v * 1e3
