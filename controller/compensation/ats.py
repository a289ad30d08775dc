"""Adaptive time series (ATS) compensation (Chae, Kazemibidokhti & Ricles 2013)."""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy import signal

from controller.compensation._discrete import SosFilter, backward_difference_weights
from controller.compensation.base import Compensator, _InputGuard, finite_or
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param


@dataclasses.dataclass(frozen=True)
class AtsParams:
    delay_s: float = param(0.020, unit="s", ge=0.0, le=0.08,
                           doc="initial delay estimate: a1(0) = delay_s, a2(0) = delay_s^2/2")
    window_s: float = param(1.0, unit="s", gt=0.0, le=10.0, doc="least-squares window tl")
    skip: int = param(16, ge=1, le=10000, doc="re-solve every `skip` samples (SN)")
    threshold_m: float = param(2.54e-4, unit="m", ge=0.0,
                               doc="adaptation starts once |target| exceeds this (0.01 in)")
    a0_min: float = param(0.7, gt=0.0, doc="lower bound of a0")
    a0_max: float = param(1.3, gt=0.0, doc="upper bound of a0")
    a1_max_s: float = param(0.08, unit="s", gt=0.0, doc="upper bound of a1 (lower bound 0)")
    a2_max_s2: float = param(0.0032, unit="s^2", gt=0.0, doc="upper bound of a2 (lower bound 0)")
    mrc_a0_per_s: float = param(2.0, unit="1/s", gt=0.0, doc="max rate of change of a0")
    mrc_a1: float = param(0.05, unit="s/s", gt=0.0, doc="max rate of change of a1")
    mrc_a2_s: float = param(0.001, unit="s^2/s", gt=0.0, doc="max rate of change of a2")
    filter_order: int = param(6, ge=1, le=12, doc="Butterworth order of the measurement filter")
    filter_hz: float = param(20.0, unit="Hz", gt=0.0,
                             doc="Butterworth cut-off of the measurement/command filter")

    def validate(self) -> None:
        if not self.a0_min < self.a0_max:
            raise ConfigError(f"expected a0_min < a0_max, got {self.a0_min:g} >= {self.a0_max:g}",
                              key="a0_min")
        if self.delay_s > self.a1_max_s:
            raise ConfigError(f"expected delay_s <= a1_max_s = {self.a1_max_s:g} s, got "
                              f"{self.delay_s:g}", key="delay_s")


class AdaptiveTimeSeries(Compensator):
    """ATS compensator: u = a0 u_t + a1 u̇_t + a2 ü_t with a_i identified online.

    Notes
    -----
    Chae, Kazemibidokhti & Ricles (2013), EESD 42(11) 1697–1715. The coefficients solve, every
    ``skip`` samples, the least-squares problem over the last ``window_s``

        A = [a0 a1 a2]ᵀ = (X_mᵀX_m)⁻¹ X_mᵀ U_c,   X_m = [u_m u̇_m ü_m],

    where U_c is the command sent and X_m the measured response, both through the same Butterworth
    filter (so the filter's lag cancels), derivatives by central differences of the filtered
    measurement (centred one sample back, the command taken at the same sample). The change of each
    a_i per solve is limited by its maximum rate of change times ``skip``·dt, then a_i is clipped to
    its bounds. For u_m = A_m u_c(t − τ): a0 = 1/A_m, a1 = τ/A_m, a2 ≈ τ²/(2A_m). Target
    derivatives are second-order backward differences: (3u−4u₁+u₂)/(2dt) and (2u−5u₁+4u₂−u₃)/dt²
    (exact for quadratics, so no half-sample lag). A solve is skipped when the window is
    ill-conditioned (column-scaled determinant < 1e-9) or contains a missing measurement.
    Defaults are those of Chae's distributed code (literature notes §2).
    """

    name = "ats"
    Params = AtsParams
    DIAGNOSTIC_KEYS = ("delta_u_m", "healthy", "a0", "a1_s", "a2_s2", "est_delay_s", "adapting")

    def __init__(self, dt_s: float, **params: object) -> None:
        super().__init__(dt_s, **params)
        p = self.params
        nyq = 0.5 / self.dt_s
        if not p.filter_hz < nyq:
            raise ConfigError(f"expected filter_hz < Nyquist = {nyq:g} Hz, got {p.filter_hz:g}",
                              key="filter_hz", source="compensator 'ats'")
        sos = signal.butter(p.filter_order, p.filter_hz, fs=1.0 / self.dt_s, output="sos")
        self._filt_m = SosFilter(sos)
        self._filt_c = SosFilter(sos)
        self._N = max(3, int(round(p.window_s / self.dt_s)))
        self._X = np.zeros((self._N, 3))
        self._Y = np.zeros(self._N)
        self._w1 = backward_difference_weights(1, 3)
        self._w2 = backward_difference_weights(2, 4)
        upd = p.skip * self.dt_s
        self._max_change = np.array([p.mrc_a0_per_s, p.mrc_a1, p.mrc_a2_s]) * upd
        self._lo = np.array([p.a0_min, 0.0, 0.0])
        self._hi = np.array([p.a0_max, p.a1_max_s, p.a2_max_s2])
        a1 = p.delay_s
        self._a_init = np.clip(np.array([1.0, a1, 0.5 * a1 * a1]), self._lo, self._hi)
        self._a = self._a_init.copy()
        self._guard = _InputGuard()
        self.reset()

    def reset(self) -> None:
        self._filt_m.reset()
        self._filt_c.reset()
        self._X[:] = 0.0
        self._Y[:] = 0.0
        self._a[:] = self._a_init
        self._t = [0.0, 0.0, 0.0]  # u_t(n-1), u_t(n-2), u_t(n-3)
        self._zm = [0.0, 0.0]  # filtered measurement at n-1, n-2
        self._last_cmd = 0.0
        self._pos = 0
        self._n = 0
        self._adapting = False
        self._bad_until = 0
        self._du = 0.0
        self._guard.reset()

    def step(self, target_m: float, measured_m: float) -> float:
        p = self.params
        dt = self.dt_s
        n = self._n
        u_t = self._guard.target(target_m)
        u_m, valid = self._guard.measured(measured_m)
        if not valid:
            self._bad_until = n + self._N
        if not self._adapting and abs(u_t) > p.threshold_m:
            self._adapting = True
        # --- identification data: filtered command (sent at n-1) and measurement, centred at n-1
        zc = self._filt_c.step(self._last_cmd)  # filtered command of sample n-1
        zm = self._filt_m.step(u_m)
        zm1, zm2 = self._zm
        row = self._X[self._pos]
        row[0] = zm1
        row[1] = (zm - zm2) / (2.0 * dt)
        row[2] = (zm - 2.0 * zm1 + zm2) / (dt * dt)
        self._Y[self._pos] = zc
        self._zm[1] = zm1
        self._zm[0] = zm
        self._pos = (self._pos + 1) % self._N
        if self._adapting and n % p.skip == 0 and n >= self._bad_until:
            self._solve()
        # --- compensation law on the target
        t1, t2, t3 = self._t
        w1, w2 = self._w1, self._w2
        v_t = (w1[0] * u_t + w1[1] * t1 + w1[2] * t2) / dt
        a_t = (w2[0] * u_t + w2[1] * t1 + w2[2] * t2 + w2[3] * t3) / (dt * dt)
        self._t[2], self._t[1], self._t[0] = t2, t1, u_t
        a0, a1, a2 = self._a.tolist()
        out = finite_or(a0 * u_t + a1 * v_t + a2 * a_t, u_t)
        self._last_cmd = out
        self._du = out - u_t
        self._n = n + 1
        return out

    def _solve(self) -> None:
        X, Y = self._X, self._Y
        M = X.T @ X
        b = X.T @ Y
        d = np.sqrt(np.diag(M))
        if not np.all(d > 0.0) or not np.all(np.isfinite(M)) or not np.all(np.isfinite(b)):
            return
        Ms = M / np.outer(d, d)
        if not np.linalg.det(Ms) > 1e-9:
            return
        sol = np.linalg.solve(Ms, b / d) / d
        if not np.all(np.isfinite(sol)):
            return
        change = np.clip(sol - self._a, -self._max_change, self._max_change)
        np.clip(self._a + change, self._lo, self._hi, out=self._a)

    def diagnostics(self) -> dict[str, float]:
        a0, a1, a2 = (float(x) for x in self._a)
        return {"delta_u_m": self._du, "healthy": 1.0, "a0": a0, "a1_s": a1, "a2_s2": a2,
                "est_delay_s": a1 / a0, "adapting": 1.0 if self._adapting else 0.0}
