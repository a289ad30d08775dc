"""Figures of a hybrid test (seed Fig. 7): the numerical substructure's floors and the coupling force
against the reference solution of the complete structure, in time and frequency.

Same conventions as :mod:`controller.reports.plots`: output path first, SI arrays (one per run, or a
list with ``labels``), one PNG out.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import numpy.typing as npt

from controller.reports.plot_kit import (
    COLORS,
    REF_STYLE,
    PathArg,
    Signals,
    amplitude_spectrum,
    arr,
    as_list,
    f_limit_hz,
    labels_for,
    match,
    mm,
    new_figure,
    save,
    thin,
)

__all__ = ["floors_time", "floors_fft", "coupling_force"]

Curve = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def _floor_lists(floors_m: Signals, n_floors: int | None = None) -> list[np.ndarray]:
    out = []
    for f in (floors_m if isinstance(floors_m, (list, tuple)) else [floors_m]):
        a = np.asarray(f, dtype=float)
        out.append(a[:, None] if a.ndim == 1 else a)
    return out


def _floor_panels(path: PathArg, t_s: Signals, floors_m: Signals, reference_floors_m: Signals,
                  labels: Sequence[str] | None, curve: Curve, *, ylabel: str, xlabel: str, title: str,
                  x_max: float | None = None) -> Path:
    """One panel per floor: the reference wide and grey under every run; ``curve(t_s, y_m)`` is what is drawn."""
    fl = _floor_lists(floors_m)
    ts = match(as_list(t_s), len(fl))
    ref = _floor_lists(reference_floors_m)[0]
    labs = labels_for(labels, len(fl), "hybrid test")
    n_floors = ref.shape[1]
    fig, axes = new_figure(n_floors, 1, height=2.0)
    for i in range(n_floors):
        ax = axes[i, 0]
        ax.plot(*curve(ts[0][: ref.shape[0]], ref[:, i]), **REF_STYLE)
        for k, (t, f, lab) in enumerate(zip(ts, fl, labs)):
            if f.shape[1] > i:
                ax.plot(*curve(t[: f.shape[0]], f[:, i]), color=COLORS[k % len(COLORS)], lw=0.7, label=lab)
        ax.set_ylabel(ylabel.format(floor=i + 1))
    if x_max is not None:
        axes[0, 0].set_xlim(0, x_max)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[0, 0].set_title(title, fontsize=10)
    axes[-1, 0].set_xlabel(xlabel)
    return save(fig, path)


def floors_time(path: PathArg, t_s: Signals, floors_m: Signals, reference_floors_m: Signals, *,
                labels: Sequence[str] | None = None, title: str = "") -> Path:
    """Floor displacements of the numerical substructure vs the reference solution (seed Fig. 7, time).

    ``floors_m``: array (N, n_floors), or a list of them, one per run (sharing ``t_s`` or with a list).
    """
    return _floor_panels(path, t_s, floors_m, reference_floors_m, labels, lambda t, y: thin(t, mm(y)),
                         ylabel="floor {floor} (mm)", xlabel="time (s)",
                         title=title or "Floor displacements: hybrid test vs reference solution")


def _spectrum_mm(t_s: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f, s = amplitude_spectrum(t_s, y_m)
    return f, mm(s)


def floors_fft(path: PathArg, t_s: Signals, floors_m: Signals, reference_floors_m: Signals, *,
               labels: Sequence[str] | None = None, title: str = "") -> Path:
    """Amplitude spectra of the floor displacements, hybrid vs reference (seed Fig. 7, frequency)."""
    ref = _floor_lists(reference_floors_m)[0]
    t_ref = as_list(t_s)[0][: ref.shape[0]]
    f_hi = max([1.0] + [f_limit_hz(*amplitude_spectrum(t_ref, ref[:, i])) for i in range(ref.shape[1])])
    return _floor_panels(path, t_s, floors_m, reference_floors_m, labels, _spectrum_mm,
                         ylabel="floor {floor}\n|X| (mm)", xlabel="frequency (Hz)", x_max=f_hi,
                         title=title or "Floor displacement spectra (one-sided amplitude)")


def coupling_force(path: PathArg, t_s: Signals, measured_force_n: Signals, reference_force_n: npt.ArrayLike, *,
                   labels: Sequence[str] | None = None, title: str = "") -> Path:
    """Coupling (restoring) force measured vs the reference solution, in time and frequency (Fig. 7)."""
    fs = as_list(measured_force_n)
    ts = match(as_list(t_s), len(fs))
    ref = arr(reference_force_n)
    labs = labels_for(labels, len(fs), "measured")
    fig, axes = new_figure(2, 1, height=2.8, sharex=False)
    ax_t, ax_f = axes[0, 0], axes[1, 0]
    ax_t.plot(*thin(ts[0][: ref.size], 1e-3 * ref), **REF_STYLE)
    f, s = amplitude_spectrum(ts[0][: ref.size], ref)
    ax_f.plot(f, 1e-3 * s, **REF_STYLE)
    f_hi = f_limit_hz(f, s)
    for k, (t, y, lab) in enumerate(zip(ts, fs, labs)):
        color = COLORS[k % len(COLORS)]
        ax_t.plot(*thin(t[: y.size], 1e-3 * y), color=color, lw=0.7, label=lab)
        ff, sk = amplitude_spectrum(t[: y.size], y)
        ax_f.plot(ff, 1e-3 * sk, color=color, lw=0.7, label=lab)
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("force (kN)")
    ax_t.set_title(title or "Coupling force: measured vs reference solution", fontsize=10)
    ax_t.legend(loc="upper right", fontsize=8, ncol=4)
    ax_f.set_xlim(0, f_hi)
    ax_f.set_xlabel("frequency (Hz)")
    ax_f.set_ylabel("|F| (kN)")
    ax_f.legend(loc="upper right", fontsize=8, ncol=4)
    return save(fig, path)
