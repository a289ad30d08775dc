"""J1: the delay of one signal behind another from the peak of their correlation (pure numpy).

The one implementation both programs use: the controller's metrics (J1 of every run, the sweep's
per-band delays) and the rig simulator's offline tools (the P loop's FRF and chirp delay). It lives
here because ``rig_sim`` must not import ``controller``.

As J1 of Silva et al., "Benchmark control problem for real-time hybrid simulation", MSSP 135 (2020)
106381 (``F4_evaluation.m``, ``rths_literature.md`` §1.5), but **not capped** (the benchmark searches
0..49 samples at 4096 Hz, so every delay >= 12 ms reads 12.0), with **sub-sample resolution**
(parabolic interpolation of the correlation peak), and over negative lags too (a compensated actuator
may lead, reported as a negative delay).
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import scipy.fft

__all__ = ["tracking_delay_s", "samples", "sample_pair"]


def samples(x: npt.ArrayLike, name: str) -> np.ndarray:
    """``x`` as a 1-D float array of at least 2 samples (a ValueError naming ``name`` otherwise)."""
    arr = np.asarray(x, dtype=float).reshape(-1)
    if arr.size < 2:
        raise ValueError(f"expected at least 2 samples of {name}, got {arr.size}")
    return arr


def sample_pair(a: npt.ArrayLike, b: npt.ArrayLike,
                names: tuple[str, str] = ("measured", "target")) -> tuple[np.ndarray, np.ndarray]:
    """Two 1-D float arrays of equal length (a ValueError naming both otherwise)."""
    a = samples(a, names[0])
    b = samples(b, names[1])
    if a.shape != b.shape:
        raise ValueError(f"expected {names[0]} and {names[1]} of equal length, got {a.size} and {b.size}")
    return a, b


def _lagged_correlation(m: np.ndarray, t: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Pearson correlation of the overlapping parts of m shifted by j against t, j = −L..L.

    For j ≥ 0 it is ``corr(m[j:], t[:N−j])`` (the benchmark's J1 correlation); for j < 0
    ``corr(m[:N+j], t[−j:])``. Sums of products come from one FFT, sums and sums of squares of
    each overlap from cumulative sums.
    """
    n = m.size
    m = m - m.mean()
    t = t - t.mean()
    nfft = scipy.fft.next_fast_len(2 * n - 1)
    xc = scipy.fft.irfft(scipy.fft.rfft(m, nfft) * np.conj(scipy.fft.rfft(t, nfft)), nfft)
    lags = np.arange(-max_lag, max_lag + 1)
    sab = xc[lags % nfft]  # Σ_k m[k+j] t[k]
    cm = np.concatenate([[0.0], np.cumsum(m)])
    cm2 = np.concatenate([[0.0], np.cumsum(m * m)])
    ct = np.concatenate([[0.0], np.cumsum(t)])
    ct2 = np.concatenate([[0.0], np.cumsum(t * t)])
    pos = lags >= 0
    # overlap of m: [j, N) for j >= 0, [0, N+j) for j < 0 ; of t: [0, N−j) or [−j, N)
    m_lo = np.where(pos, lags, 0)
    m_hi = np.where(pos, n, n + lags)
    t_lo = np.where(pos, 0, -lags)
    t_hi = np.where(pos, n - lags, n)
    length = (n - np.abs(lags)).astype(float)
    sa = cm[m_hi] - cm[m_lo]
    sa2 = cm2[m_hi] - cm2[m_lo]
    sb = ct[t_hi] - ct[t_lo]
    sb2 = ct2[t_hi] - ct2[t_lo]
    cov = sab - sa * sb / length
    var = np.clip(sa2 - sa * sa / length, 0, None) * np.clip(sb2 - sb * sb / length, 0, None)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(var > 0, cov / np.sqrt(var), np.nan)
    return lags, rho


def tracking_delay_s(measured: npt.ArrayLike, target: npt.ArrayLike, dt_s: float, *,
                     max_delay_s: float = 0.2) -> tuple[float, bool]:
    """Delay of ``measured`` behind ``target`` from the peak of their correlation (J1, in s).

    Parameters
    ----------
    max_delay_s:
        Search range ±max_delay_s (clipped to half the record).

    Returns
    -------
    delay_s, at_limit:
        The delay (positive: measured lags), and whether the peak sits at the edge of the search
        range (then the delay is only a bound).

    Notes
    -----
    ``ρ(j) = corr(x_m[j:], x_t[:N−j])`` as in the benchmark's ``F4_evaluation.m``, at every integer
    lag; the peak ``j*`` is refined by a parabola through ``ρ(j*−1), ρ(j*), ρ(j*+1)``:
    ``δ = ½ (ρ₋ − ρ₊)/(ρ₋ − 2ρ₀ + ρ₊)``, delay = ``(j* + δ)·dt``.
    """
    m, t = sample_pair(measured, target)
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"expected dt_s > 0, got {dt_s!r}")
    max_lag = int(min(round(max_delay_s / dt_s), (m.size - 1) // 2))
    max_lag = max(max_lag, 1)
    lags, rho = _lagged_correlation(m, t, max_lag)
    if not np.any(np.isfinite(rho)):
        return math.nan, False
    i = int(np.nanargmax(rho))
    if i == 0 or i == lags.size - 1:
        return float(lags[i] * dt_s), True
    r_m, r_0, r_p = rho[i - 1], rho[i], rho[i + 1]
    den = r_m - 2 * r_0 + r_p
    delta = 0.5 * (r_m - r_p) / den if den < 0 else 0.0
    return float((lags[i] + delta) * dt_s), False
