"""The Chen–Ricles step as loops over small arrays, compiled by numba (rths_common/jit.py).

The same arithmetic as :meth:`ChenRicles._complete_step_numpy`, one element at a time: numba turns
it into ~100 machine instructions where the numpy version makes twelve calls of 1.5–5 µs each on
the project's VM. When compilation is off the class runs its numpy code (tests/unit/test_jit_kernels.py
compares the two). Pure numerical core: no I/O.
"""
from __future__ import annotations

import numpy as np


def complete_step(mats: np.ndarray, dt_s: float, force: np.ndarray, state: np.ndarray, first: bool) -> None:
    """a_i = M⁻¹(f_i − C v_i − K x_i);  x_{i+1} = x_i + Δt v_i + Δt² α a_i;  v_{i+1} = v_i + Δt α a_i.

    ``mats`` = [K, C, M⁻¹, Δt α, Δt² α] (5, n, n); ``state`` rows = [x_i, v_i, a_i, x_{i+1}, v_{i+1},
    v0'] (6, n), the integrator's arrays (one array: fewer arguments to pass per call).
    ``first``: step 0, where a non-zero a_0 (a start from non-rest conditions) uses the corrected
    velocity v0' = v0 + Δt(I/2 − α) a0 (see ChenRicles)."""
    stiffness, damping, m_inv, h_alpha, h2_alpha = mats[0], mats[1], mats[2], mats[3], mats[4]
    disp, vel, acc, disp_next, vel_next, vel_start = state[0], state[1], state[2], state[3], state[4], state[5]
    n = disp.shape[0]
    for i in range(n):
        disp[i] = disp_next[i]
        vel[i] = vel_next[i]
    t = np.empty(n)
    for i in range(n):
        kx = 0.0
        cv = 0.0
        for j in range(n):
            kx += stiffness[i, j] * disp[j]
            cv += damping[i, j] * vel[j]
        t[i] = force[i] - (kx + cv)
    nonzero = False
    for i in range(n):
        a = 0.0
        for j in range(n):
            a += m_inv[i, j] * t[j]
        acc[i] = a
        if a != 0.0:
            nonzero = True
    v = vel
    if first and nonzero:
        for i in range(n):
            ha = 0.0
            for j in range(n):
                ha += h_alpha[i, j] * acc[j]
            vel_start[i] = ((-ha) + vel[i]) + (0.5 * dt_s) * acc[i]
        v = vel_start
    for i in range(n):
        h2a = 0.0
        ha = 0.0
        for j in range(n):
            h2a += h2_alpha[i, j] * acc[j]
            ha += h_alpha[i, j] * acc[j]
        disp_next[i] = (h2a + disp[i]) + v[i] * dt_s
        vel_next[i] = v[i] + ha


SIGNATURE = "void(float64[:, :, ::1], float64, float64[::1], float64[:, ::1], boolean)"
