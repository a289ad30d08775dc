"""Figures of a test run (matplotlib, Agg backend): one function per figure, numpy arrays in, a PNG out.

Every function takes the output path first, then the arrays, writes one PNG (``DPI`` dots per inch)
and returns the path. Displacements are drawn in mm, forces in kN, times in s, timing in µs; the
arrays themselves are SI as everywhere in the project (``*_m``, ``*_n``, ``*_s``, ``*_us``).

Functions that compare runs (``phase_plane``, ``target_vs_measured``, ``tracking_error``,
``floors_time``, ``floors_fft``, ``coupling_force``) accept either one array or a list of arrays for
the run-dependent quantity, with ``labels`` naming them; the first run's target/reference is drawn once.

The figures follow the seed paper (Nguyen & Dorka): Fig. 5 actuator response vs target
(:func:`actuator_response`), Fig. 6 phase plane with and without compensation (:func:`phase_plane`),
Fig. 7 substructure vs reference solution in time and frequency (:func:`floors_time`,
:func:`floors_fft`, :func:`coupling_force`).

This module writes files, so it is not a numerical core. It never touches pyplot's global figure
manager: figures are :class:`matplotlib.figure.Figure` objects, freed when the function returns.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Literal, Mapping, Sequence, Union, cast

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # headless; never switch an interactive user's backend
    matplotlib.use("Agg")
import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from controller.reports.numbers import percentiles  # noqa: E402

__all__ = ["DPI", "target_vs_measured", "tracking_error", "timing_histograms", "phase_plane",
           "actuator_response", "compensator_diagnostics", "control_signals", "floors_time",
           "floors_fft", "coupling_force"]

#: where a figure goes
PathArg = Union[str, "os.PathLike[str]"]
#: one run's samples, or a list of runs' (one line each)
Signals = Union["npt.ArrayLike", Sequence["npt.ArrayLike"]]

DPI = 110
#: More points than this per line are thinned (min/max envelope or stride) before drawing.
MAX_POINTS = 40_000
COLORS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")
TARGET_STYLE = {"color": "k", "lw": 1.0, "label": "target"}
# the reference solution is drawn wide and grey under the runs, so that it shows where they match it
REF_STYLE = {"color": "0.35", "lw": 2.2, "alpha": 0.6, "label": "reference"}
# Shading of the states that are not RUNNING (codes of controller.runtime.safety.STATE_CODE).
_STATE_SHADE = {2: ("0.85", "ramp in"), 4: ("0.85", "ramp out"), 6: ("mistyrose", "abort")}


# ----------------------------------------------------------------------------------------- helpers

def _arr(x: npt.ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=float).reshape(-1)


def _as_list(x: Signals) -> list[np.ndarray]:
    """One array or a list of arrays -> list of 1-D float arrays."""
    if isinstance(x, (list, tuple)):
        return [_arr(v) for v in x]
    return [_arr(cast("npt.ArrayLike", x))]


def _labels(labels: Sequence[str] | None, n: int, default: str) -> list[str]:
    if labels is None:
        return [default] if n == 1 else [f"{default} {i + 1}" for i in range(n)]
    if len(labels) != n:
        raise ValueError(f"expected {n} labels, got {len(labels)}")
    return list(labels)


def _match(ts: list[np.ndarray], n: int) -> list[np.ndarray]:
    """One time vector per run (a single one is shared)."""
    if len(ts) == 1 and n > 1:
        return ts * n
    if len(ts) != n:
        raise ValueError(f"expected 1 or {n} time vectors, got {len(ts)}")
    return ts


def _stride(n: int, max_points: int = MAX_POINTS) -> int:
    return max(1, int(np.ceil(n / max_points)))


def _thin(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max envelope of y in bins, so that peaks survive thinning (for time plots)."""
    n = min(t.size, y.size)
    t, y = t[:n], y[:n]
    if n <= max_points:
        return t, y
    b = _stride(n, max_points // 2)
    m = n // b
    yb = y[: m * b].reshape(m, b)
    tb = t[: m * b].reshape(m, b)
    with np.errstate(invalid="ignore"):
        i_lo = np.nanargmin(np.where(np.isfinite(yb), yb, np.inf), axis=1)
        i_hi = np.nanargmax(np.where(np.isfinite(yb), yb, -np.inf), axis=1)
    first = np.minimum(i_lo, i_hi)
    second = np.maximum(i_lo, i_hi)
    rows = np.arange(m)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).reshape(-1)
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).reshape(-1)
    return tt, yy


def _new(nrows: int = 1, ncols: int = 1, *, height: float = 3.0, width: float = 10.0,
         sharex: bool | Literal["none", "all", "row", "col"] = True) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(width, max(2.2, height * nrows if ncols == 1 else height)), dpi=DPI,
                 layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    for ax in axes.flat:
        ax.grid(True, lw=0.3, alpha=0.7)
    return fig, axes


def _save(fig: Figure, path: PathArg) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _window(t: np.ndarray, center_s: float, width_s: float) -> slice:
    """Indices of [center − width/2, center + width/2], shifted to stay inside the record."""
    if t.size == 0:
        return slice(0, 0)
    lo = max(float(t[0]), center_s - width_s / 2)
    hi = min(float(t[-1]), lo + width_s)
    lo = max(float(t[0]), hi - width_s)
    i0 = int(np.searchsorted(t, lo, side="left"))
    i1 = int(np.searchsorted(t, hi, side="right"))
    return slice(i0, max(i1, i0 + 1))


def _peak_index(y: np.ndarray) -> int:
    a = np.abs(y)
    if not np.any(np.isfinite(a)):
        return 0
    return int(np.nanargmax(a))


def _shade_states(ax: Axes, t: np.ndarray, state: npt.ArrayLike | None) -> None:
    """Light background over the samples that are not RUNNING (ramp in/out grey, abort pink)."""
    if state is None:
        return
    s = np.asarray(state).reshape(-1)[: t.size]
    if s.size == 0:
        return
    change = np.flatnonzero(np.diff(s)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [s.size]])
    seen = set()
    for i0, i1 in zip(starts, ends):
        code = int(s[i0])
        if code not in _STATE_SHADE:
            continue
        color, name = _STATE_SHADE[code]
        t1 = t[i1] if i1 < t.size else t[-1]
        ax.axvspan(t[i0], t1, color=color, alpha=0.6, lw=0,
                   label=None if name in seen else name, zorder=0)
        seen.add(name)


def _mm(x: np.ndarray) -> np.ndarray:
    return 1e3 * x


def _amplitude_spectrum(t_s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum ``2|X(f)|/N`` of the finite, uniformly sampled part of y."""
    ok = np.isfinite(y)
    n = int(np.argmin(ok)) if not ok.all() else y.size  # up to the first non-finite sample
    y = y[:n]
    if n < 4:
        return np.zeros(0), np.zeros(0)
    dt = float(np.median(np.diff(t_s[:n])))
    spec = 2.0 * np.abs(np.fft.rfft(y - y.mean())) / n
    return np.fft.rfftfreq(n, dt), spec


def _f_limit_hz(f: np.ndarray, spec: np.ndarray, fraction: float = 0.999) -> float:
    """A frequency axis limit: 1.5 × the frequency below which ``fraction`` of the energy lies."""
    if f.size < 2:
        return 1.0
    e = np.cumsum(spec ** 2)
    if e[-1] <= 0:
        return float(f[-1])
    f99 = float(f[min(int(np.searchsorted(e, fraction * e[-1])), f.size - 1)])
    return float(min(f[-1], max(1.5 * f99, 5 * f[1])))


# ------------------------------------------------------------------------------------------ figures

def target_vs_measured(path: PathArg, t_s: Signals, target_m: npt.ArrayLike, measured_m: Signals, *,
                       labels: Sequence[str] | None = None, command_m: npt.ArrayLike | None = None,
                       state: npt.ArrayLike | None = None, running: npt.ArrayLike | None = None, window_s: float = 2.0,
                       title: str = "") -> Path:
    """Target and measured displacement over the whole record, and a ``window_s`` zoom on the peak.

    ``measured_m`` (and ``t_s``) may be lists, one entry per run; the target of the first run is drawn.
    ``command_m`` (the compensated command u_c + Δu) is drawn thin and dashed when given (one run).
    ``running`` (bool per sample of the first run) restricts the search for the peak to RUNNING cycles.
    """
    ms = _as_list(measured_m)
    ts = _match(_as_list(t_s), len(ms))
    labs = _labels(labels, len(ms), "measured")
    t0, x_t = ts[0], _arr(target_m)
    fig, axes = _new(2, 1, height=2.8, sharex=False)
    ax_full, ax_zoom = axes[0, 0], axes[1, 0]
    ok = None if running is None else np.asarray(running, bool)[: x_t.size]
    i_pk = _peak_index(x_t if ok is None or not ok.any() else np.where(ok, x_t, 0.0))
    win = _window(t0, float(t0[i_pk]) if t0.size else 0.0, window_s)
    t_lo, t_hi = (float(t0[win][0]), float(t0[win][-1])) if t0.size else (0.0, 1.0)
    _shade_states(ax_full, t0, state)
    ax_full.plot(*_thin(t0, _mm(x_t)), **TARGET_STYLE)
    ax_zoom.plot(t0[win], _mm(x_t[win]), **TARGET_STYLE)
    if command_m is not None:
        c = _arr(command_m)
        ax_full.plot(*_thin(t0, _mm(c)), color="0.5", lw=0.6, ls="--", label="command")
        ax_zoom.plot(t0[win], _mm(c[win]), color="0.5", lw=0.8, ls="--", label="command")
    for k, (t, m, lab) in enumerate(zip(ts, ms, labs)):
        color = COLORS[k % len(COLORS)]
        n = min(t.size, m.size)
        t, m = t[:n], m[:n]
        ax_full.plot(*_thin(t, _mm(m)), color=color, lw=0.8, label=lab)
        sel = (t >= t_lo) & (t <= t_hi)
        ax_zoom.plot(t[sel], _mm(m[sel]), color=color, lw=1.0, label=lab)
    ax_full.axvspan(t_lo, t_hi, color="gold", alpha=0.25, lw=0, zorder=0)
    ax_full.set_ylabel("displacement (mm)")
    ax_full.set_title(title or "Target vs measured displacement", fontsize=10)
    ax_full.legend(loc="upper right", fontsize=8, ncol=4)
    ax_zoom.set_xlabel("time (s)")
    ax_zoom.set_ylabel("displacement (mm)")
    ax_zoom.set_title(f"zoom: {window_s:g} s around the peak target (|x_t| max at "
                      f"{float(t0[i_pk]) if t0.size else 0:.2f} s)", fontsize=9)
    ax_zoom.legend(loc="upper right", fontsize=8, ncol=4)
    return _save(fig, path)


def tracking_error(path: PathArg, t_s: Signals, error_m: Signals, *, labels: Sequence[str] | None = None,
                   noise_rms_m: float | None = None, state: npt.ArrayLike | None = None, title: str = "") -> Path:
    """Tracking error ``x_m − x_t`` over time, with a ±σ_noise band when the noise level is given."""
    es = _as_list(error_m)
    ts = _match(_as_list(t_s), len(es))
    labs = _labels(labels, len(es), "x_m − x_t")
    fig, axes = _new(1, 1, height=3.2)
    ax = axes[0, 0]
    _shade_states(ax, ts[0], state)
    if noise_rms_m is not None and np.isfinite(noise_rms_m) and ts[0].size:
        b = 1e3 * float(noise_rms_m)
        ax.axhspan(-b, b, color="tab:green", alpha=0.2, lw=0,
                   label=f"±σ measurement noise ({b * 1e3:.1f} µm)")
    for k, (t, e, lab) in enumerate(zip(ts, es, labs)):
        ax.plot(*_thin(t, _mm(e)), color=COLORS[k % len(COLORS)], lw=0.7, label=lab)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tracking error (mm)")
    ax.set_title(title or "Tracking error (measured − target)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    return _save(fig, path)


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
    panels = [("lateness after the deadline", _arr(lateness_us), "tab:blue"),
              ("compute time per cycle", _arr(compute_us), "tab:green")]
    if period_error_us is not None:
        panels.append(("period error |T − T_nominal|", np.abs(_arr(period_error_us)), "tab:orange"))
    fig, axes = _new(1, len(panels), width=4.0 * len(panels), height=3.4, sharex=False)
    for ax, (name, v, color) in zip(axes[0], panels):
        _hist(ax, v, name, color)
        ax.set_title(name, fontsize=9)
    fig.suptitle(title or f"Loop timing ({_arr(lateness_us).size} cycles)", fontsize=10)
    return _save(fig, path)


def phase_plane(path: PathArg, target_m: Signals, measured_m: Signals, *, labels: Sequence[str] | None = None,
                loop_areas: Sequence[float | None] | None = None, title: str = "") -> Path:
    """Measured vs target displacement (seed Fig. 6): a lagging actuator draws a loop, a matched one a line.

    ``target_m`` and ``measured_m`` may be lists, one pair per run (e.g. without and with compensation).
    ``loop_areas`` (normalized loop area, :func:`controller.reports.metrics.loop_area`) go into the legend.
    """
    ms = _as_list(measured_m)
    xs = _as_list(target_m)
    if len(xs) == 1 and len(ms) > 1:
        xs = xs * len(ms)
    labs = _labels(labels, len(ms), "measured")
    fig = Figure(figsize=(6.2, 6.0), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    ax.grid(True, lw=0.3, alpha=0.7)
    lim = 0.0
    for k, (x, m, lab) in enumerate(zip(xs, ms, labs)):
        n = min(x.size, m.size)
        s = _stride(n)
        area = loop_areas[k] if loop_areas is not None else None
        if area is not None and np.isfinite(area):
            lab = f"{lab} (loop area {area:+.3g})"
        ax.plot(_mm(x[:n:s]), _mm(m[:n:s]), color=COLORS[k % len(COLORS)], lw=0.7, label=lab,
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
    return _save(fig, path)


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
    out = [("largest displacement", float(t[_peak_index(xa)])),
           ("highest velocity", float(t[_peak_index(va)]))]
    peak = float(np.nanmax(xa)) if np.any(np.isfinite(xa)) else 0.0
    # small displacement: the window (steps of width/4) whose peak is smallest but still >= 5 % of
    # the record's peak (below that the picture is noise, not response)
    best, best_c = np.inf, None
    step = width_s / 4
    c = float(t[ok][0]) + width_s / 2
    t_end = float(t[ok][-1]) - width_s / 2
    while c <= t_end:
        w = _window(t, c, width_s)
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
    t, x_t, x_m = _arr(t_s), _arr(target_m), _arr(measured_m)
    c = None if command_m is None else _arr(command_m)
    wins = _response_windows(t, x_t, window_s, running)
    fig, axes = _new(1, len(wins), width=4.0 * len(wins), height=3.6, sharex=False)
    for ax, (name, centre) in zip(axes[0], wins):
        w = _window(t, centre, window_s)
        ax.plot(t[w], _mm(x_t[w]), **TARGET_STYLE)
        if c is not None:
            ax.plot(t[w], _mm(c[w]), color="0.5", lw=0.8, ls="--", label="command")
        ax.plot(t[w], _mm(x_m[w]), color="tab:blue", lw=1.0, label="measured")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("displacement (mm)")
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(title or "Actuator response vs target", fontsize=10)
    return _save(fig, path)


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
    t = _arr(t_s)
    items = [(k.removeprefix("comp_"), _arr(v)) for k, v in columns.items()]
    order = {"delta_u_m": 0, "healthy": 1}
    items.sort(key=lambda kv: order.get(kv[0], 2))
    if not items:
        raise ValueError("expected at least one compensator column, got none")
    fig, axes = _new(len(items), 1, height=1.7)
    for ax, (name, y) in zip(axes[:, 0], items):
        _shade_states(ax, t, state)
        quantity, unit, scale = _unit_of(name)
        if name == "healthy":
            ax.step(t[: y.size], y, where="post", color="tab:green", lw=0.9)
            ax.set_ylim(-0.1, 1.1)
            ax.set_yticks([0, 1], ["fallback", "engaged"])
        else:
            ax.plot(*_thin(t, scale * y), color="tab:blue", lw=0.7)
        ax.set_ylabel(f"{quantity}\n({unit})" if unit else quantity, fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].set_title(title or "Compensator diagnostics", fontsize=10)
    return _save(fig, path)


def control_signals(path: PathArg, t_s: npt.ArrayLike, valve_v: npt.ArrayLike, *,
                    parts_v: Mapping[str, np.ndarray] | None = None, gains: Mapping[str, np.ndarray] | None = None,
                    saturated: npt.ArrayLike | None = None, state: npt.ArrayLike | None = None,
                    valve_limit_v: float | None = 10.0, title: str = "") -> Path:
    """Valve voltage (with its PID and MCS parts) and the MCS adaptive gains over time.

    ``parts_v``: e.g. ``{"PID": u_pid_v, "MCS": u_mcs_v}``; ``gains``: e.g. ``{"K": ..., "K_R": ...}``
    (dimensionless, V/V); ``saturated`` (0/1 per sample) marks saturated cycles on the valve panel.
    """
    t = _arr(t_s)
    has_gains = bool(gains)
    fig, axes = _new(2 if has_gains else 1, 1, height=2.8)
    ax = axes[0, 0]
    _shade_states(ax, t, state)
    ax.plot(*_thin(t, _arr(valve_v)), color="k", lw=0.8, label="valve voltage")
    for k, (name, y) in enumerate((parts_v or {}).items()):
        ax.plot(*_thin(t, _arr(y)), color=COLORS[k % len(COLORS)], lw=0.6, alpha=0.8, label=name)
    if valve_limit_v:
        for s in (-1, 1):
            ax.axhline(s * valve_limit_v, color="tab:red", lw=0.6, ls="--")
    if saturated is not None:
        sat = _arr(saturated)[: t.size] > 0.5
        if sat.any():
            ax.plot(t[: sat.size][sat], _arr(valve_v)[: sat.size][sat], "|", color="tab:red", ms=6,
                    label=f"saturated ({int(sat.sum())} cycles)")
    ax.set_ylabel("voltage (V)")
    ax.set_title(title or "Valve voltage and MCS gains", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, ncol=4)
    if has_gains and gains is not None:
        axg = axes[1, 0]
        for k, (name, y) in enumerate(gains.items()):
            axg.plot(*_thin(t, _arr(y)), color=COLORS[k % len(COLORS)], lw=0.8, label=name)
        axg.set_ylabel("adaptive gain (V/V)")
        axg.legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1, 0].set_xlabel("time (s)")
    return _save(fig, path)


def _floor_lists(floors_m: Signals, n_floors: int | None = None) -> list[np.ndarray]:
    out = []
    for f in (floors_m if isinstance(floors_m, (list, tuple)) else [floors_m]):
        a = np.asarray(f, dtype=float)
        out.append(a[:, None] if a.ndim == 1 else a)
    return out


def floors_time(path: PathArg, t_s: Signals, floors_m: Signals, reference_floors_m: Signals, *,
                labels: Sequence[str] | None = None, title: str = "") -> Path:
    """Floor displacements of the numerical substructure vs the reference solution (seed Fig. 7, time).

    ``floors_m``: array (N, n_floors), or a list of them, one per run (sharing ``t_s`` or with a list).
    """
    fl = _floor_lists(floors_m)
    ts = _match(_as_list(t_s), len(fl))
    ref = _floor_lists(reference_floors_m)[0]
    labs = _labels(labels, len(fl), "hybrid test")
    n_floors = ref.shape[1]
    fig, axes = _new(n_floors, 1, height=2.0)
    for i in range(n_floors):
        ax = axes[i, 0]
        ax.plot(*_thin(ts[0][: ref.shape[0]], _mm(ref[:, i])), **REF_STYLE)
        for k, (t, f, lab) in enumerate(zip(ts, fl, labs)):
            if f.shape[1] > i:
                ax.plot(*_thin(t[: f.shape[0]], _mm(f[:, i])), color=COLORS[k % len(COLORS)], lw=0.7,
                        label=lab)
        ax.set_ylabel(f"floor {i + 1} (mm)")
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[0, 0].set_title(title or "Floor displacements: hybrid test vs reference solution", fontsize=10)
    axes[-1, 0].set_xlabel("time (s)")
    return _save(fig, path)


def floors_fft(path: PathArg, t_s: Signals, floors_m: Signals, reference_floors_m: Signals, *,
               labels: Sequence[str] | None = None, title: str = "") -> Path:
    """Amplitude spectra of the floor displacements, hybrid vs reference (seed Fig. 7, frequency)."""
    fl = _floor_lists(floors_m)
    ts = _match(_as_list(t_s), len(fl))
    ref = _floor_lists(reference_floors_m)[0]
    labs = _labels(labels, len(fl), "hybrid test")
    n_floors = ref.shape[1]
    fig, axes = _new(n_floors, 1, height=2.0)
    f_hi = 1.0
    for i in range(n_floors):
        ax = axes[i, 0]
        f, s = _amplitude_spectrum(ts[0][: ref.shape[0]], ref[:, i])
        f_hi = max(f_hi, _f_limit_hz(f, s))
        ax.plot(f, _mm(s), **REF_STYLE)
        for k, (t, fk, lab) in enumerate(zip(ts, fl, labs)):
            if fk.shape[1] > i:
                ff, sk = _amplitude_spectrum(t[: fk.shape[0]], fk[:, i])
                ax.plot(ff, _mm(sk), color=COLORS[k % len(COLORS)], lw=0.7, label=lab)
        ax.set_ylabel(f"floor {i + 1}\n|X| (mm)")
    axes[0, 0].set_xlim(0, f_hi)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[0, 0].set_title(title or "Floor displacement spectra (one-sided amplitude)", fontsize=10)
    axes[-1, 0].set_xlabel("frequency (Hz)")
    return _save(fig, path)


def coupling_force(path: PathArg, t_s: Signals, measured_force_n: Signals, reference_force_n: npt.ArrayLike, *,
                   labels: Sequence[str] | None = None, title: str = "") -> Path:
    """Coupling (restoring) force measured vs the reference solution, in time and frequency (Fig. 7)."""
    fs = _as_list(measured_force_n)
    ts = _match(_as_list(t_s), len(fs))
    ref = _arr(reference_force_n)
    labs = _labels(labels, len(fs), "measured")
    fig, axes = _new(2, 1, height=2.8, sharex=False)
    ax_t, ax_f = axes[0, 0], axes[1, 0]
    ax_t.plot(*_thin(ts[0][: ref.size], 1e-3 * ref), **REF_STYLE)
    f, s = _amplitude_spectrum(ts[0][: ref.size], ref)
    ax_f.plot(f, 1e-3 * s, **REF_STYLE)
    f_hi = _f_limit_hz(f, s)
    for k, (t, y, lab) in enumerate(zip(ts, fs, labs)):
        color = COLORS[k % len(COLORS)]
        ax_t.plot(*_thin(t[: y.size], 1e-3 * y), color=color, lw=0.7, label=lab)
        ff, sk = _amplitude_spectrum(t[: y.size], y)
        ax_f.plot(ff, 1e-3 * sk, color=color, lw=0.7, label=lab)
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("force (kN)")
    ax_t.set_title(title or "Coupling force: measured vs reference solution", fontsize=10)
    ax_t.legend(loc="upper right", fontsize=8, ncol=4)
    ax_f.set_xlim(0, f_hi)
    ax_f.set_xlabel("frequency (Hz)")
    ax_f.set_ylabel("|F| (kN)")
    ax_f.legend(loc="upper right", fontsize=8, ncol=4)
    return _save(fig, path)
