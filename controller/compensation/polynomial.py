"""Horiuchi polynomial (Lagrange) extrapolation of the target over a fixed delay."""
from __future__ import annotations

import dataclasses

import numpy as np

from controller.compensation.base import Compensator, _InputGuard, finite_or
from rths_common.tomlconfig import param


def lagrange_extrapolation_coefficients(order: int, r: float) -> np.ndarray:
    """Coefficients c_k of x(i + r) ≈ Σ_k c_k x(i − k), k = 0..order (Lagrange through equally spaced
    samples, spacing 1).

    For order 3: c0 = (r+1)(r+2)(r+3)/6, c1 = −r(r+2)(r+3)/2, c2 = r(r+1)(r+3)/2,
    c3 = −r(r+1)(r+2)/6 (Horiuchi et al. 1996, 1999).
    """
    nodes = -np.arange(order + 1, dtype=float)  # sample positions 0, −1, ..., −order
    coeffs = np.empty(order + 1)
    for k in range(order + 1):
        others = np.delete(nodes, k)
        coeffs[k] = np.prod((r - others) / (nodes[k] - others))
    return coeffs


@dataclasses.dataclass(frozen=True)
class PolynomialParams:
    delay_s: float = param(0.014, unit="s", ge=0.0, le=0.2,
                           doc="delay to predict over (the actuator lag)")
    order: int = param(3, choices=(1, 2, 3), doc="polynomial order (1, 2 or 3)")
    spacing: int = param(1, ge=1, le=100,
                         doc="spacing of the history samples in sub-steps (use the integration-step "
                             "ratio when the target is interpolated linearly between steps)")


class PolynomialExtrapolation(Compensator):
    """Fixed-delay polynomial extrapolation (Horiuchi et al. 1996, 1999).

    Notes
    -----
    With r = τ/(h·dt) (h = ``spacing``), the command is the Lagrange extrapolation of the last
    order+1 targets spaced h sub-steps apart, evaluated r spacings ahead:

        u_ctrl(n) = Σ_{k=0..order} c_k(r) u_c(n − k·h)

    Order 1: (1+r, −r); order 2: ((r+1)(r+2)/2, −r(r+2), r(r+1)/2); order 3 see
    :func:`lagrange_extrapolation_coefficients`. The gain at high frequency is Σ|c_k| > 1: higher
    orders amplify noise (Horiuchi et al. 1999).
    """

    name = "polynomial"
    Params = PolynomialParams
    DIAGNOSTIC_KEYS = ("delta_u_m", "healthy")

    def __init__(self, dt_s: float, **params: object) -> None:
        super().__init__(dt_s, **params)
        p = self.params
        self._h = int(p.spacing)
        r = p.delay_s / (self._h * self.dt_s)
        self._coeffs = [float(c) for c in lagrange_extrapolation_coefficients(int(p.order), r)]
        self._idx = [k * self._h for k in range(int(p.order) + 1)]
        self._len = int(p.order) * self._h + 1
        self._buf = [0.0] * self._len
        self._guard = _InputGuard()
        self.reset()

    def reset(self) -> None:
        for i in range(self._len):
            self._buf[i] = 0.0
        self._pos = 0
        self._du = 0.0
        self._guard.reset()

    def step(self, target_m: float, measured_m: float) -> float:
        u_c = self._guard.target(target_m)
        self._pos = (self._pos + 1) % self._len
        buf = self._buf
        buf[self._pos] = u_c
        out = 0.0
        for c, k in zip(self._coeffs, self._idx):
            out += c * buf[(self._pos - k) % self._len]
        out = finite_or(out, u_c)
        self._du = out - u_c
        return out

    def diagnostics(self) -> dict[str, float]:
        return {"delta_u_m": self._du, "healthy": 1.0}
