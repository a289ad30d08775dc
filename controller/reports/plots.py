"""Figures of a test run (matplotlib, Agg backend): one function per figure, numpy arrays in, a PNG out.

Every function takes the output path first, then the arrays, writes one PNG (``DPI`` dots per inch)
and returns the path. Displacements are drawn in mm, forces in kN, times in s, timing in µs; the
arrays themselves are SI as everywhere in the project (``*_m``, ``*_n``, ``*_s``, ``*_us``).

Functions that compare runs (``phase_plane``, ``target_vs_measured``, ``tracking_error``, and the
hybrid test's figures in :mod:`controller.reports.plots_hybrid`) accept either one array or a list of arrays for
the run-dependent quantity, with ``labels`` naming them; the first run's target/reference is drawn once.

The figures follow the seed paper (Nguyen & Dorka): Fig. 5 actuator response vs target
(:func:`actuator_response`), Fig. 6 phase plane with and without compensation (:func:`phase_plane`),
Fig. 7 substructure vs reference solution in time and frequency (:mod:`controller.reports.plots_hybrid`).
What the figures share (styles, thinning, saving) is :mod:`controller.reports.plot_kit`.

This module writes files, so it is not a numerical core. It never touches pyplot's global figure
manager: figures are :class:`matplotlib.figure.Figure` objects, freed when the function returns.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from controller.reports.numbers import percentiles
from controller.reports.plot_kit import (
    COLORS,
    DPI,
    TARGET_STYLE,
    PathArg,
    Signals,
    arr,
    as_list,
    labels_for,
    match,
    mm,
    new_figure,
    peak_index,
    save,
    shade_states,
    stride,
    thin,
    window,
)

__all__ = ["target_vs_measured", "tracking_error", "timing_histograms", "phase_plane", "actuator_response",
           "compensator_diagnostics", "control_signals"]


def target_vs_measured(path: PathArg, t_s: Signals, target_m: npt.ArrayLike, measured_m: Signals, *,
                       labels: Sequence[str] | None = None, command_m: npt.ArrayLike | None = None,
                       state: npt.ArrayLike | None = None, running: npt.ArrayLike | None = None, window_s: float = 2.0,
                       title: str = "") -> Path:
    """Target and measured displacement over the whole record, and a ``window_s`` zoom on the peak.

    ``measured_m`` (and ``t_s``) may be lists, one entry per run; the target of the first run is drawn.
    ``command_m`` (the compensated command u_c + Δu) is drawn thin and dashed when given (one run).
    ``running`` (bool per sample of the first run) restricts the search for the peak to RUNNING cycles.
    """
    ms = as_list(measured_m)
    ts = match(as_list(t_s), len(ms))
    labs = labels_for(labels, len(ms), "measured")
    t0, x_t = ts[0], arr(target_m)
    fig, axes = new_figure(2, 1, height=2.8, sharex=False)
    ax_full, ax_zoom = axes[0, 0], axes[1, 0]
    ok = None if running is None else np.asarray(running, bool)[: x_t.size]
    i_pk = peak_index(x_t if ok is None or not ok.any() else np.where(ok, x_t, 0.0))
    win = window(t0, float(t0[i_pk]) if t0.size else 0.0, window_s)
    t_lo, t_hi = (float(t0[win][0]), float(t0[win][-1])) if t0.size else (0.0, 1.0)
    shade_states(ax_full, t0, state)
    ax_full.plot(*thin(t0, mm(x_t)), **TARGET_STYLE)
    ax_zoom.plot(t0[win], mm(x_t[win]), **TARGET_STYLE)
    if command_m is not None:
        c = arr(command_m)
        ax_full.plot(*thin(t0, mm(c)), color="0.5", lw=0.6, ls="--", label="command")
        ax_zoom.plot(t0[win], mm(c[win]), color="0.5", lw=0.8, ls="--", label="command")
    for k, (t, m, lab) in enumerate(zip(ts, ms, labs)):
        color = COLORS[k % len(COLORS)]
        n = min(t.size, m.size)
        t, m = t[:n], m[:n]
        ax_full.plot(*thin(t, mm(m)), color=color, lw=0.8, label=lab)
        sel = (t >= t_lo) & (t <= t_hi)
        ax_zoom.plot(t[sel], mm(m[sel]), color=color, lw=1.0, label=lab)
    ax_full.axvspan(t_lo, t_hi, color="gold", alpha=0.25, lw=0, zorder=0)
    ax_full.set_ylabel("displacement (mm)")
    ax_full.set_title(title or "Target vs measured displacement", fontsize=10)
    ax_full.legend(loc="upper right", fontsize=8, ncol=4)
    ax_zoom.set_xlabel("time (s)")
    ax_zoom.set_ylabel("displacement (mm)")
    ax_zoom.set_title(f"zoom: {window_s:g} s around the peak target (|x_t| max at "
                      f"{float(t0[i_pk]) if t0.size else 0:.2f} s)", fontsize=9)
    ax_zoom.legend(loc="upper right", fontsize=8, ncol=4)
    return save(fig, path)


def tracking_error(path: PathArg, t_s: Signals, error_m: Signals, *, labels: Sequence[str] | None = None,
                   noise_rms_m: float | None = None, state: npt.ArrayLike | None = None, title: str = "") -> Path:
    """Tracking error ``x_m − x_t`` over time, with a ±σ_noise band when the noise level is given."""
    es = as_list(error_m)
    ts = match(as_list(t_s), len(es))
    labs = labels_for(labels, len(es), "x_m − x_t")
    fig, axes = new_figure(1, 1, height=3.2)
    ax = axes[0, 0]
    shade_states(ax, ts[0], state)
    if noise_rms_m is not None and np.isfinite(noise_rms_m) and ts[0].size:
        b = 1e3 * float(noise_rms_m)
        ax.axhspan(-b, b, color="tab:green", alpha=0.2, lw=0,
                   label=f"±σ measurement noise ({b * 1e3:.1f} µm)")
    for k, (t, e, lab) in enumerate(zip(ts, es, labs)):
        ax.plot(*thin(t, mm(e)), color=COLORS[k % len(COLORS)], lw=0.7, label=lab)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tracking error (mm)")
    ax.set_title(title or "Tracking error (measured − target)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    return save(fig, path)


def _hist(ax: Axes, values: np.ndarray, name: str, color: str, lines: Mapping[str, float] | None = None) -> None:
    v = values[np.isfinite(values)]
    if v.size == 0:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center")
        return
    counts, edges = np.histogram(v, bins=100)
    ax.stairs(counts, edges, fill=True, color=color, alpha=0.8)  # stairs: one patch, not 100 bars
    ax.set_yscale("log")
    ax.set_ylim(0.7, None)
    qs = percentiles(v)
    qs.update(lines or {})
    styles = {"p50": ("k", ":"), "p99": ("tab:red", "--"), "p999": ("tab:purple", "-."),
              "max": ("0.4", "-")}
    for key in ("p50", "p99", "max"):
        color_l, ls = styles[key]
        ax.axvline(qs[key], color=color_l, ls=ls, lw=1.0, label=f"{key} {qs[key]:.1f} µs")
    ax.set_xlabel(f"{name} (µs)")
    ax.set_ylabel("cycles (log)")
    ax.legend(loc="upper right", fontsize=8)


def timing_histograms(path: PathArg, lateness_us: npt.ArrayLike, compute_us: npt.ArrayLike, *,
                      period_error_us: npt.ArrayLike | None = None, title: str = "") -> Path:
    """Histograms (log y) of lateness, compute time and, when given, period error; p50/p99/max lines."""
    panels = [("lateness after the deadline", arr(lateness_us), "tab:blue"),
              ("compute time per cycle", arr(compute_us), "tab:green")]
    if period_error_us is not None:
        panels.append(("period error |T − T_nominal|", np.abs(arr(period_error_us)), "tab:orange"))
    fig, axes = new_figure(1, len(panels), width=4.0 * len(panels), height=3.4, sharex=False)
    for ax, (name, v, color) in zip(axes[0], panels):
        _hist(ax, v, name, color)
        ax.set_title(name, fontsize=9)
    fig.suptitle(title or f"Loop timing ({arr(lateness_us).size} cycles)", fontsize=10)
    return save(fig, path)


def phase_plane(path: PathArg, target_m: Signals, measured_m: Signals, *, labels: Sequence[str] | None = None,
                loop_areas: Sequence[float | None] | None = None, title: str = "") -> Path:
    """Measured vs target displacement (seed Fig. 6): a lagging actuator draws a loop, a matched one a line.

    ``target_m`` and ``measured_m`` may be lists, one pair per run (e.g. without and with compensation).
    ``loop_areas`` (normalized loop area, :func:`controller.reports.metrics.loop_area`) go into the legend.
    """
    ms = as_list(measured_m)
    xs = as_list(target_m)
    if len(xs) == 1 and len(ms) > 1:
        xs = xs * len(ms)
    labs = labels_for(labels, len(ms), "measured")
    fig = Figure(figsize=(6.2, 6.0), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    ax.grid(True, lw=0.3, alpha=0.7)
    lim = 0.0
    for k, (x, m, lab) in enumerate(zip(xs, ms, labs)):
        n = min(x.size, m.size)
        s = stride(n)
        area = loop_areas[k] if loop_areas is not None else None
        if area is not None and np.isfinite(area):
            lab = f"{lab} (loop area {area:+.3g})"
        ax.plot(mm(x[:n:s]), mm(m[:n:s]), color=COLORS[k % len(COLORS)], lw=0.7, label=lab,
                alpha=0.9 if k == 0 else 0.8)
        both = np.concatenate([x[:n], m[:n]])
        both = both[np.isfinite(both)]
        if both.size:
            lim = max(lim, float(np.max(np.abs(both))))
    lim = 1e3 * lim * 1.05 if lim > 0 else 1.0
    ax.plot([-lim, lim], [-lim, lim], color="k", lw=0.6, ls=":", label="measured = target")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("target displacement (mm)")
    ax.set_ylabel("measured displacement (mm)")
    ax.set_title(title or "Phase plane: measured vs target", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    return save(fig, path)


def _response_windows(t: np.ndarray, x: np.ndarray, width_s: float,
                      running: npt.ArrayLike | None = None) -> list[tuple[str, float]]:
    """Centres of three windows: largest displacement, highest velocity, small displacement."""
    if t.size < 3:
        return [("record", float(t[0]) if t.size else 0.0)]
    ok = np.ones(t.size, bool) if running is None else np.asarray(running, bool)[: t.size]
    if not ok.any():
        ok = np.ones(t.size, bool)
    xa = np.where(ok, np.abs(x), 0.0)
    v = np.abs(np.gradient(x, t))
    va = np.where(ok, v, 0.0)
    out = [("largest displacement", float(t[peak_index(xa)])),
           ("highest velocity", float(t[peak_index(va)]))]
    peak = float(np.nanmax(xa)) if np.any(np.isfinite(xa)) else 0.0
    # small displacement: the window (steps of width/4) whose peak is smallest but still >= 5 % of
    # the record's peak (below that the picture is noise, not response)
    best, best_c = np.inf, None
    step = width_s / 4
    c = float(t[ok][0]) + width_s / 2
    t_end = float(t[ok][-1]) - width_s / 2
    while c <= t_end:
        w = window(t, c, width_s)
        p = float(np.max(xa[w])) if xa[w].size else 0.0
        if 0.05 * peak <= p < best:
            best, best_c = p, c
        c += step
    if best_c is not None:
        out.append(("small displacement", best_c))
    return out


def actuator_response(path: PathArg, t_s: npt.ArrayLike, target_m: npt.ArrayLike, measured_m: npt.ArrayLike, *,
                      command_m: npt.ArrayLike | None = None, running: npt.ArrayLike | None = None,
                      window_s: float = 2.0, title: str = "") -> Path:
    """Actuator response vs target in windows of large and small displacement and high velocity.

    The seed's Fig. 5 ("excellent for both large and small displacements as well as different
    velocities"). ``running`` (bool per sample) restricts the window search to the RUNNING state.
    """
    t, x_t, x_m = arr(t_s), arr(target_m), arr(measured_m)
    c = None if command_m is None else arr(command_m)
    wins = _response_windows(t, x_t, window_s, running)
    fig, axes = new_figure(1, len(wins), width=4.0 * len(wins), height=3.6, sharex=False)
    for ax, (name, centre) in zip(axes[0], wins):
        w = window(t, centre, window_s)
        ax.plot(t[w], mm(x_t[w]), **TARGET_STYLE)
        if c is not None:
            ax.plot(t[w], mm(c[w]), color="0.5", lw=0.8, ls="--", label="command")
        ax.plot(t[w], mm(x_m[w]), color="tab:blue", lw=1.0, label="measured")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("displacement (mm)")
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(title or "Actuator response vs target", fontsize=10)
    return save(fig, path)


def _unit_of(name: str) -> tuple[str, str, float]:
    """Quantity name, axis unit and scale from a column name's SI suffix (``delta_u_m`` -> mm)."""
    for suffix, unit, scale in (("_m_per_s", "mm/s", 1e3), ("_m", "mm", 1e3), ("_s", "ms", 1e3),
                                ("_v", "V", 1.0), ("_n", "kN", 1e-3)):
        if name.endswith(suffix):
            return name[: -len(suffix)], unit, scale
    return name, "", 1.0


def compensator_diagnostics(path: PathArg, t_s: npt.ArrayLike, columns: Mapping[str, np.ndarray], *,
                            state: npt.ArrayLike | None = None, title: str = "") -> Path:
    """One panel per compensator diagnostic (``delta_u_m``, ``healthy``, ...) over time.

    ``columns`` maps the diagnostic name (``comp_`` prefix optional) to its samples; units come
    from the name suffix (``_m`` drawn in mm, ``_s`` in ms); ``healthy`` is drawn as a step.
    """
    t = arr(t_s)
    items = [(k.removeprefix("comp_"), arr(v)) for k, v in columns.items()]
    order = {"delta_u_m": 0, "healthy": 1}
    items.sort(key=lambda kv: order.get(kv[0], 2))
    if not items:
        raise ValueError("expected at least one compensator column, got none")
    fig, axes = new_figure(len(items), 1, height=1.7)
    for ax, (name, y) in zip(axes[:, 0], items):
        shade_states(ax, t, state)
        quantity, unit, scale = _unit_of(name)
        if name == "healthy":
            ax.step(t[: y.size], y, where="post", color="tab:green", lw=0.9)
            ax.set_ylim(-0.1, 1.1)
            ax.set_yticks([0, 1], ["fallback", "engaged"])
        else:
            ax.plot(*thin(t, scale * y), color="tab:blue", lw=0.7)
        ax.set_ylabel(f"{quantity}\n({unit})" if unit else quantity, fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].set_title(title or "Compensator diagnostics", fontsize=10)
    return save(fig, path)


def control_signals(path: PathArg, t_s: npt.ArrayLike, valve_v: npt.ArrayLike, *,
                    parts_v: Mapping[str, np.ndarray] | None = None, gains: Mapping[str, np.ndarray] | None = None,
                    saturated: npt.ArrayLike | None = None, state: npt.ArrayLike | None = None,
                    valve_limit_v: float | None = 10.0, title: str = "") -> Path:
    """Valve voltage (with its PID and MCS parts) and the MCS adaptive gains over time.

    ``parts_v``: e.g. ``{"PID": u_pid_v, "MCS": u_mcs_v}``; ``gains``: e.g. ``{"K": ..., "K_R": ...}``
    (dimensionless, V/V); ``saturated`` (0/1 per sample) marks saturated cycles on the valve panel.
    """
    t = arr(t_s)
    has_gains = bool(gains)
    fig, axes = new_figure(2 if has_gains else 1, 1, height=2.8)
    ax = axes[0, 0]
    shade_states(ax, t, state)
    ax.plot(*thin(t, arr(valve_v)), color="k", lw=0.8, label="valve voltage")
    for k, (name, y) in enumerate((parts_v or {}).items()):
        ax.plot(*thin(t, arr(y)), color=COLORS[k % len(COLORS)], lw=0.6, alpha=0.8, label=name)
    if valve_limit_v:
        for s in (-1, 1):
            ax.axhline(s * valve_limit_v, color="tab:red", lw=0.6, ls="--")
    if saturated is not None:
        sat = arr(saturated)[: t.size] > 0.5
        if sat.any():
            ax.plot(t[: sat.size][sat], arr(valve_v)[: sat.size][sat], "|", color="tab:red", ms=6,
                    label=f"saturated ({int(sat.sum())} cycles)")
    ax.set_ylabel("voltage (V)")
    ax.set_title(title or "Valve voltage and MCS gains", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, ncol=4)
    if has_gains and gains is not None:
        axg = axes[1, 0]
        for k, (name, y) in enumerate(gains.items()):
            axg.plot(*thin(t, arr(y)), color=COLORS[k % len(COLORS)], lw=0.8, label=name)
        axg.set_ylabel("adaptive gain (V/V)")
        axg.legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1, 0].set_xlabel("time (s)")
    return save(fig, path)
