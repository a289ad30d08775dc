"""Evaluation metrics of a hybrid test (pure: numpy arrays in, numbers out).

The benchmark criteria J1–J9 of Silva et al., "Benchmark control problem for real-time hybrid
simulation", MSSP 135 (2020) 106381, as coded in the benchmark's ``F4_evaluation.m``
(``rths_literature.md`` §1.5), with two deliberate differences:

* **J1 is not capped** (the benchmark searches 0..49 samples at 4096 Hz, so every delay ≥ 12 ms
  reads 12.0) and has **sub-sample resolution** (parabolic interpolation of the correlation peak);
  the search also covers negative lags (a compensated actuator may lead), reported as a negative J1.
* Degenerate denominators (a zero target) give ``nan`` rather than an error.

Beside them: the phase-plane loop area (seed Fig. 6), the J2 noise floor, and the frequency
evaluation index FEI of Guo, Chen, Xu & Sanchez (Smart Mater. Struct. 2014).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from rths_common.delay import sample_pair as _pair
from rths_common.delay import samples as _vec
from rths_common.delay import tracking_delay_s

__all__ = ["tracking_delay_s", "nrms_error_pct", "peak_error_pct", "loop_area",
           "j2_noise_floor_pct", "fei", "tracking_metrics", "rths_metrics"]


def _ratio_pct(num: float, den: float) -> float:
    return 100.0 * num / den if den > 0 else math.nan


def nrms_error_pct(measured: npt.ArrayLike, target: npt.ArrayLike) -> float:
    """``100·σ(x_m − x_t)/σ(x_t)`` (J2 form; std, not RMS, as the benchmark)."""
    m, t = _pair(measured, target)
    return _ratio_pct(float(np.std(m - t)), float(np.std(t)))


def peak_error_pct(measured: npt.ArrayLike, target: npt.ArrayLike) -> float:
    """``100·max|x_m − x_t| / max|x_t|`` (J3 form)."""
    m, t = _pair(measured, target)
    return _ratio_pct(float(np.max(np.abs(m - t))), float(np.max(np.abs(t))))


def loop_area(measured: npt.ArrayLike, target: npt.ArrayLike, dt_s: float) -> dict[str, float]:
    """Phase-plane loop of measured vs target displacement (the seed's Fig. 6 picture).

    Returns
    -------
    dict with
        ``area_m2``: the signed area ``A = ∫ (x_m − x_t) dx_t`` (trapezoidal; equals ``∮ x_m dx_t``
        for a closed loop, the ``∫ x_t dx_t`` boundary term of an open record removed). Negative when
        the measured displacement lags: for a spring specimen, ``−k_e A`` is the energy the delay
        feeds into the numerical substructure (negative damping).
        ``normalized``: ``−A / √(∫ẋ_t² dt · ∫x_m² dt)``, in [−1, 1] by Cauchy–Schwarz; for
        harmonic motion with phase lag φ it is ``sin φ`` (zero: no loop; positive: lag).
        ``delay_ms``: ``−A / ∫ẋ_t² dt`` in ms, the energy-equivalent delay: for
        ``x_m(t) = x_t(t − τ)`` it is ≈ τ (``sin(ωτ)/ω`` for a sinusoid).

    Notes
    -----
    For ``x_t = X sin ωt``, ``x_m = X sin(ωt − φ)``: ``∮ x_m dx_t = −π X² sin φ`` per cycle, while
    ``∫ẋ_t² dt = π X² ω`` and ``∫x_m² dt = π X²/ω`` per cycle.
    """
    m, t = _pair(measured, target)
    dxt = np.diff(t)
    e = m - t
    area = float(np.sum(0.5 * (e[1:] + e[:-1]) * dxt))
    vel_energy = float(np.sum(dxt * dxt) / dt_s)        # ∫ ẋ_t² dt
    m_energy = float(np.sum(m * m) * dt_s)             # ∫ x_m² dt
    den = math.sqrt(vel_energy * m_energy)
    return {
        "area_m2": area,
        "normalized": -area / den if den > 0 else math.nan,
        "delay_ms": -1e3 * area / vel_energy if vel_energy > 0 else math.nan,
    }


def j2_noise_floor_pct(noise_rms_m: float, target: npt.ArrayLike) -> float:
    """The J2 a perfect actuator would score with measurement noise: ``100·σ_noise/σ(x_t)``."""
    t = _vec(target, "target")
    return _ratio_pct(float(noise_rms_m), float(np.std(t)))


def fei(measured: npt.ArrayLike, target: npt.ArrayLike, dt_s: float) -> dict[str, float]:
    """Frequency evaluation index (Guo, Chen, Xu & Sanchez, Smart Mater. Struct. 23 (2014)).

    Notes
    -----
    With one-sided FFTs ``X_m``, ``X_t`` and weights ``|X_t(f)|²``::

        f_eq = Σ|X_t|² f / Σ|X_t|²,   FEI = Σ X_m |X_t|²/X_t / Σ|X_t|² = Σ X_m X_t* / Σ|X_t|²
        A = |FEI|,  φ = ∠FEI,  delay = −φ/(2π f_eq)

    Returns ``{"amplitude", "phase_rad", "f_eq_hz", "delay_ms"}``.
    """
    m, t = _pair(measured, target)
    xm = np.fft.rfft(m - m.mean())
    xt = np.fft.rfft(t - t.mean())
    f = np.fft.rfftfreq(t.size, dt_s)
    w = np.abs(xt) ** 2
    sw = float(w.sum())
    if sw <= 0:
        return {"amplitude": math.nan, "phase_rad": math.nan, "f_eq_hz": math.nan, "delay_ms": math.nan}
    f_eq = float((w * f).sum() / sw)
    val = complex((xm * np.conj(xt)).sum() / sw)
    phase = math.atan2(val.imag, val.real)
    return {"amplitude": abs(val), "phase_rad": phase, "f_eq_hz": f_eq,
            "delay_ms": -1e3 * phase / (2 * math.pi * f_eq) if f_eq > 0 else math.nan}


def tracking_metrics(target: npt.ArrayLike, measured: npt.ArrayLike, dt_s: float, *,
                     max_delay_s: float = 0.2) -> dict[str, Any]:
    """Actuator tracking: J1 (ms, uncapped), J2, J3 (%) and the phase-plane loop.

    Keys: ``J1_ms``, ``J1_at_search_limit``, ``J2_pct``, ``J3_pct``, ``loop_area`` (normalized, see
    :func:`loop_area`), ``loop_area_m2``, ``loop_delay_ms``.
    """
    m, t = _pair(measured, target)
    delay_s, at_limit = tracking_delay_s(m, t, dt_s, max_delay_s=max_delay_s)
    loop = loop_area(m, t, dt_s)
    return {
        "J1_ms": 1e3 * delay_s,
        "J1_at_search_limit": at_limit,
        "J2_pct": nrms_error_pct(m, t),
        "J3_pct": peak_error_pct(m, t),
        "loop_area": loop["normalized"],
        "loop_area_m2": loop["area_m2"],
        "loop_delay_ms": loop["delay_ms"],
    }


def rths_metrics(target: npt.ArrayLike, measured: npt.ArrayLike, dt_s: float, *, ref_floor1_m: npt.ArrayLike,
                 num_disp_m: npt.ArrayLike, ref_disp_m: npt.ArrayLike, max_delay_s: float = 0.2) -> dict[str, Any]:
    """The benchmark criteria J1–J9 (literature §1.5), generalised to N floors.

    Parameters
    ----------
    target, measured:
        Target and measured displacement of the specimen DOF at the control rate (``dt_s``).
    ref_floor1_m:
        Reference (complete structure) displacement of the specimen DOF at the same times.
    num_disp_m, ref_disp_m:
        Floor displacements, numerical substructure and reference, shape (N, n_floors), at the same
        times (the integration grid).

    Returns
    -------
    dict
        ``J1_ms``, ``J2_pct``, ``J3_pct`` (tracking); ``J4_pct``/``J5_pct`` NRMS/peak of measured vs
        reference at the specimen DOF; ``J6_pct``/``J7_pct`` NRMS and ``J8_pct``/``J9_pct`` peak of
        numerical vs reference for floors 2 and 3 (``None`` if the structure has fewer floors);
        ``floor_nrms_pct`` and ``floor_peak_pct``: the same for every floor (lists, floor 1 first);
        plus the loop keys of :func:`tracking_metrics`.
    """
    out = tracking_metrics(target, measured, dt_s, max_delay_s=max_delay_s)
    m, r1 = _pair(measured, ref_floor1_m, ("measured", "ref_floor1_m"))
    out["J4_pct"] = nrms_error_pct(m, r1)
    out["J5_pct"] = peak_error_pct(m, r1)
    num = np.asarray(num_disp_m, float)
    ref = np.asarray(ref_disp_m, float)
    if num.ndim == 1:
        num = num[:, None]
    if ref.ndim == 1:
        ref = ref[:, None]
    if num.shape != ref.shape:
        raise ValueError(f"expected num_disp_m and ref_disp_m of equal shape, got {num.shape} and {ref.shape}")
    nrms = [nrms_error_pct(num[:, i], ref[:, i]) for i in range(num.shape[1])]
    peak = [peak_error_pct(num[:, i], ref[:, i]) for i in range(num.shape[1])]
    out["floor_nrms_pct"] = nrms
    out["floor_peak_pct"] = peak
    out["J6_pct"] = nrms[1] if len(nrms) > 1 else None
    out["J7_pct"] = nrms[2] if len(nrms) > 2 else None
    out["J8_pct"] = peak[1] if len(peak) > 1 else None
    out["J9_pct"] = peak[2] if len(peak) > 2 else None
    return {k: out[k] for k in ("J1_ms", "J2_pct", "J3_pct", "J4_pct", "J5_pct", "J6_pct", "J7_pct",
                                "J8_pct", "J9_pct", "J1_at_search_limit", "loop_area", "loop_area_m2",
                                "loop_delay_ms", "floor_nrms_pct", "floor_peak_pct")}
