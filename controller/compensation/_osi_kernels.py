"""OSI's per-sub-step arithmetic as loops over arrays, compiled by numba (rths_common/jit.py).

The same equations as :meth:`OnlineSystemIdentification._update_numpy` and the Eq. (4)-(6) lines of
``step``, written element by element so that numba turns them into a few hundred machine
instructions instead of ~25 numpy calls (each 1.5-5 µs on the project's VM, whatever its size).
When compilation is off the class runs its numpy code, not these loops (in CPython the loops would
be slower than numpy): ``tests/unit/test_jit_kernels.py`` runs both on the same input and compares.

History layout (see the class): ``hist`` is a doubled ring buffer of rows ``[-Δu/A, v·K·dt/A, e/A]``
so that every regressor window is one strided slice; row ``pos`` is sample n.

Pure numerical core: no I/O, no Python objects.
"""
from __future__ import annotations

import math

import numpy as np

# update() outcomes
GATED = 0            # no update (state, missing samples in the window, or too little excitation)
UPDATED = 1
FALLBACK = 2         # updated, but |θ| above theta_max: ramp down, keep the last good blend
FALLBACK_NOW = 3     # updated into a non-finite θ or P: drop the compensation at once
BAD_EQUATION = 4     # a non-finite or non-positive denominator or residual: no update, drop at once


def update(hist: np.ndarray, pos: int, D: int, nu: int, K: int, e_scaled: float, vscale: float,
           floor2: float, normalize: bool, lam: float, gate_vel: float, peak_m: float, gate_disp: float, allowed: bool,
           trace_max: float, theta_max: float, P: np.ndarray, theta: np.ndarray, theta_prev: np.ndarray,
           theta_blend: np.ndarray, dtheta: np.ndarray, phi: np.ndarray, Pphi: np.ndarray) -> int:
    """One recursive pseudo-linear regression step, target y = Δu(n−D) + e(n), regressor φ(n−D).

    ``theta``, ``theta_prev``, ``theta_blend``, ``dtheta`` are flat (3·nu); ``P`` is (3·nu, 3·nu);
    ``phi``, ``Pphi`` are scratch. ``e_scaled`` = e(n)/A. Returns one of the outcome codes above."""
    npar = 3 * nu
    # finish the Eq. (4) blend exactly at the old estimate
    for i in range(npar):
        theta_prev[i] = theta[i]
        theta_blend[i] = theta[i]
        dtheta[i] = 0.0
    if not allowed:
        return GATED
    base = pos - D - nu * K
    vmax = 0.0
    for i in range(nu):
        a = abs(hist[base + i * K, 1])
        if a > vmax:
            vmax = a
    if vmax / vscale < gate_vel or peak_m < gate_disp:
        return GATED
    s2 = 0.0
    for i in range(nu):
        r = base + i * K
        phi[3 * i] = hist[r, 0]
        v = hist[r, 1]
        phi[3 * i + 1] = v
        phi[3 * i + 2] = hist[r, 2]
        s2 += v * v
    y = -hist[pos - D, 0] + e_scaled
    # normalized regression: weight 1/s^2 per equation (theta keeps its meaning); off: plain RLS
    s_norm = math.sqrt(s2 + floor2) if normalize else 1.0
    for i in range(npar):
        phi[i] /= s_norm
    y /= s_norm
    tr_old = 0.0
    for i in range(npar):
        tr_old += P[i, i]
    denom = 0.0
    pred = 0.0
    for i in range(npar):
        acc = 0.0
        for j in range(npar):
            acc += P[i, j] * phi[j]
        Pphi[i] = acc
        denom += phi[i] * acc
        pred += phi[i] * theta[i]
    denom += lam
    eps = y - pred
    if not (denom > 0.0 and math.isfinite(denom) and math.isfinite(eps)):
        return BAD_EQUATION
    # θ += g ε with g = Pφ/denom;  P ← (P − g (Pφ)ᵀ)/λ, then symmetrized
    for i in range(npar):
        theta[i] += (Pphi[i] / denom) * eps
    for i in range(npar):
        gi = Pphi[i] / denom
        for j in range(npar):
            P[i, j] = (P[i, j] - gi * Pphi[j]) / lam
    tr = 0.0
    finite = True  # θ and P; checked before the ratchet, which would hide an infinite trace
    for i in range(npar):
        d = P[i, i]
        tr += d
        if not math.isfinite(d):
            finite = False
        for j in range(i + 1, npar):
            m = (P[i, j] + P[j, i]) * 0.5
            P[i, j] = m
            P[j, i] = m
            if not math.isfinite(m):
                finite = False
    tmax = 0.0
    for i in range(npar):
        a = abs(theta[i])
        if not math.isfinite(a):
            finite = False
        elif a > tmax:
            tmax = a
    if not finite:
        return FALLBACK_NOW
    if tr > trace_max and tr > tr_old:  # ratchet: no growth above max(limit, min so far)
        f = max(trace_max, tr_old) / tr
        for i in range(npar):
            for j in range(npar):
                P[i, j] *= f
    if tmax > theta_max:
        return FALLBACK
    # Eq. (4): blend from the previous estimate to the new one over the next K sub-steps
    for i in range(npar):
        dtheta[i] = (theta[i] - theta_prev[i]) / K
    return UPDATED


UPDATE_SIGNATURE = ("int64(float64[:, ::1], int64, int64, int64, int64, float64, float64, float64, boolean,"
                    " float64, float64, float64, float64, boolean, float64, float64, float64[:, ::1], float64[::1],"
                    " float64[::1], float64[::1], float64[::1], float64[::1], float64[::1])")


def predict(hist: np.ndarray, pos: int, nu: int, K: int, theta_blend: np.ndarray, dtheta: np.ndarray) -> float:
    """Eq. (4) then (5)-(6): advance the blend one sub-step, return φ(n)ᵀθ in scaled units."""
    base = pos - nu * K
    acc = 0.0
    for i in range(nu):
        r = base + i * K
        for j in range(3):
            k = 3 * i + j
            tb = theta_blend[k] + dtheta[k]
            theta_blend[k] = tb
            acc += hist[r, j] * tb
    return acc


PREDICT_SIGNATURE = "float64(float64[:, ::1], int64, int64, int64, float64[::1], float64[::1])"


def store(hist: np.ndarray, pos: int, L: int, r0: float, r1: float, r2: float) -> None:
    """Row n into both copies of the doubled ring buffer."""
    hist[pos, 0] = r0
    hist[pos, 1] = r1
    hist[pos, 2] = r2
    i2 = pos - L
    hist[i2, 0] = r0
    hist[i2, 1] = r1
    hist[i2, 2] = r2


STORE_SIGNATURE = "void(float64[:, ::1], int64, int64, float64, float64, float64)"


def figures(theta: np.ndarray, P: np.ndarray, nu: int, K: int, dt_s: float) -> tuple[float, float, float]:
    """|θ|, trace(P) and the identified quasi-static lead τ = Σb·K·dt / (1 + Σa) (0 when undefined)."""
    n2 = 0.0
    tr = 0.0
    sa = 0.0
    sb = 0.0
    for i in range(3 * nu):
        n2 += theta[i] * theta[i]
        tr += P[i, i]
    for i in range(nu):
        sa += theta[3 * i]
        sb += theta[3 * i + 1]
    den = 1.0 + sa
    num = sb * K * dt_s
    delay = 0.0
    if abs(den) >= 1e-6:
        delay = num / den
        if not math.isfinite(delay):
            delay = 0.0
    return math.sqrt(n2), tr, delay


FIGURES_SIGNATURE = "UniTuple(float64, 3)(float64[::1], float64[:, ::1], int64, int64, float64)"
