"""What the report's figures share: the headless backend, styles, thinning, figure and file handling.

Arrays are SI (``*_m``, ``*_n``, ``*_s``); :func:`mm` converts for drawing. Figures are
:class:`matplotlib.figure.Figure` objects, never pyplot's global manager: freed when a function returns.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Literal, Sequence, Union, cast

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # headless; never switch an interactive user's backend
    matplotlib.use("Agg")
import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

__all__ = ["DPI", "MAX_POINTS", "COLORS", "TARGET_STYLE", "REF_STYLE", "PathArg", "Signals", "arr", "as_list",
           "labels_for", "match", "stride", "thin", "new_figure", "save", "window", "peak_index", "shade_states",
           "mm", "amplitude_spectrum", "f_limit_hz"]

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

def arr(x: npt.ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=float).reshape(-1)


def as_list(x: Signals) -> list[np.ndarray]:
    """One array or a list of arrays -> list of 1-D float arrays."""
    if isinstance(x, (list, tuple)):
        return [arr(v) for v in x]
    return [arr(cast("npt.ArrayLike", x))]


def labels_for(labels: Sequence[str] | None, n: int, default: str) -> list[str]:
    if labels is None:
        return [default] if n == 1 else [f"{default} {i + 1}" for i in range(n)]
    if len(labels) != n:
        raise ValueError(f"expected {n} labels, got {len(labels)}")
    return list(labels)


def match(ts: list[np.ndarray], n: int) -> list[np.ndarray]:
    """One time vector per run (a single one is shared)."""
    if len(ts) == 1 and n > 1:
        return ts * n
    if len(ts) != n:
        raise ValueError(f"expected 1 or {n} time vectors, got {len(ts)}")
    return ts


def stride(n: int, max_points: int = MAX_POINTS) -> int:
    return max(1, int(np.ceil(n / max_points)))


def thin(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max envelope of y in bins, so that peaks survive thinning (for time plots)."""
    n = min(t.size, y.size)
    t, y = t[:n], y[:n]
    if n <= max_points:
        return t, y
    b = stride(n, max_points // 2)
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


def new_figure(nrows: int = 1, ncols: int = 1, *, height: float = 3.0, width: float = 10.0,
         sharex: bool | Literal["none", "all", "row", "col"] = True) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(width, max(2.2, height * nrows if ncols == 1 else height)), dpi=DPI,
                 layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    for ax in axes.flat:
        ax.grid(True, lw=0.3, alpha=0.7)
    return fig, axes


def save(fig: Figure, path: PathArg) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def window(t: np.ndarray, center_s: float, width_s: float) -> slice:
    """Indices of [center − width/2, center + width/2], shifted to stay inside the record."""
    if t.size == 0:
        return slice(0, 0)
    lo = max(float(t[0]), center_s - width_s / 2)
    hi = min(float(t[-1]), lo + width_s)
    lo = max(float(t[0]), hi - width_s)
    i0 = int(np.searchsorted(t, lo, side="left"))
    i1 = int(np.searchsorted(t, hi, side="right"))
    return slice(i0, max(i1, i0 + 1))


def peak_index(y: np.ndarray) -> int:
    a = np.abs(y)
    if not np.any(np.isfinite(a)):
        return 0
    return int(np.nanargmax(a))


def shade_states(ax: Axes, t: np.ndarray, state: npt.ArrayLike | None) -> None:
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


def mm(x: np.ndarray) -> np.ndarray:
    return 1e3 * x


def amplitude_spectrum(t_s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum ``2|X(f)|/N`` of the finite, uniformly sampled part of y."""
    ok = np.isfinite(y)
    n = int(np.argmin(ok)) if not ok.all() else y.size  # up to the first non-finite sample
    y = y[:n]
    if n < 4:
        return np.zeros(0), np.zeros(0)
    dt = float(np.median(np.diff(t_s[:n])))
    spec = 2.0 * np.abs(np.fft.rfft(y - y.mean())) / n
    return np.fft.rfftfreq(n, dt), spec


def f_limit_hz(f: np.ndarray, spec: np.ndarray, fraction: float = 0.999) -> float:
    """A frequency axis limit: 1.5 × the frequency below which ``fraction`` of the energy lies."""
    if f.size < 2:
        return 1.0
    e = np.cumsum(spec ** 2)
    if e[-1] <= 0:
        return float(f[-1])
    f99 = float(f[min(int(np.searchsorted(e, fraction * e[-1])), f.size - 1)])
    return float(min(f[-1], max(1.5 * f99, 5 * f[1])))
