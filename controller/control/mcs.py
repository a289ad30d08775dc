"""Minimal control synthesis (Stoten): the adaptive outer part of the displacement law.

Signals are in transducer volts (``x_v = G_x · x_m``, 100 V/m on the default rig), the output is an
additional valve command in volts. The adaptive gains are then dimensionless (V/V) for positions and
in seconds for the velocity state of the second-order model; α is in 1/(V²·s) and β in 1/V².

Pure numerical core: no I/O, no clocks, no logging. O(1) per step, floats only.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from rths_common.errors import ConfigError

#: Stoten's standard ratio: β = α · 0.1 s ("β = α/10" with α in 1/(V² s) and β in 1/V²).
BETA_RATIO_S = 0.1


def _need(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ConfigError(message, key=key)


class MCS:
    """Discrete minimal control synthesis with gain limit and σ-leakage.

    Parameters
    ----------
    dt_s:
        Controller period T [s].
    alpha_per_v2_s:
        Integral adaptive weight α [1/(V² s)], > 0.
    beta_per_v2:
        Proportional adaptive weight β [1/V²], >= 0; default ``0.1 s · α`` (Stoten's β = α/10).
    model_order:
        1: reference model ``τ_m ẋ_r = r − x_r``; 2: ``ẍ_r + 2ζ_m ω_m ẋ_r + ω_m² x_r = ω_m² r``.
    model_time_constant_s:
        τ_m [s] of the first-order model.
    model_frequency_hz, model_damping:
        ω_m/(2π) [Hz] and ζ_m of the second-order model.
    velocity_weight_s:
        Second-order output-error weight c_v [s] in ``y_e = e_x + c_v e_v``. It must satisfy
        ``c_v > 1/(2 ζ_m ω_m)`` (positive realness of ``C_e (sI − A_r)⁻¹ b_r``); default
        ``1/(ζ_m ω_m)``.
    velocity_filter_s:
        Time constant [s] of the first-order filter on the backward-difference velocity of the
        measurement (second-order model only).
    gain_limit_v_per_v:
        Bound L on every adaptive gain: ``|K|, |K_R| <= L`` (V/V; the velocity gain is bounded by
        ``L · c_v``). ``math.inf`` disables it.
    leakage_per_s:
        σ [1/s] of the σ-modification (leak of the integral gains); 0 disables it.
    normalization_v:
        v_n [V] of the normalized adaptation: α and β are divided by
        ``m² = 1 + (x² + r² + (c_v ẋ)²)/v_n²``; 0 disables it (Stoten's unnormalized law).

    Notes
    -----
    Stoten & Benchoubane (1990), Stoten & Bulut (1994), Stoten & Gómez (2001); discrete form after
    Bursi, Tondini, Vulcan & Stoten (``reference/rths_literature.md`` §4). At step k, with demand r,
    plant state x (x = [x_m] or [x_m, ẋ_m]) and reference-model state x_r::

        y_e(k)  = C_e (x_r(k) − x(k))                       C_e = 1 or [1, c_v]
        α, β   ← α/m², β/m²,  m² = 1 + (|x|² + r²)/v_n²    (if v_n > 0)
        K_I(k)  = sat_L( ρ K_I(k−1)  + α T y_e(k) x(k)ᵀ )   ρ = exp(−σ T)
        K_RI(k) = sat_L( ρ K_RI(k−1) + α T y_e(k) r(k) )
        K(k)    = sat_L( K_I(k)  + β y_e(k) x(k)ᵀ )
        K_R(k)  = sat_L( K_RI(k) + β y_e(k) r(k) )
        u(k)    = K(k) x(k) + K_R(k) r(k)
        x_r(k+1) = Φ_r x_r(k) + Γ_r r(k)                    Φ_r = e^{A_r T}, Γ_r = ∫0^T e^{A_r s} ds b_r

    (ZOH-exact reference model; first order: Φ_r = e^{−T/τ_m}, Γ_r = 1 − Φ_r.) ``sat_L`` clips to
    ±L. The leak bounds the integral gains by ``α max|y_e x| / σ`` even where the error never
    vanishes (an unattainable reference model, a delay in the loop); without leak or limit they can
    grow until the loop reaches its stability limit (wind-up, literature §4 check at α = 150).

    Normalization (a project safeguard, the normalized-gradient practice of robust adaptive control,
    Ioannou & Sun, *Robust Adaptive Control*, 1996, §4.3 and §8.5; σ-modification is §8.5 too): the
    proportional term ``β y_e (|x|² + r²)`` acts on y_e like a gain that grows with the square of the
    signal, so an α that is safe at 10 mm makes the valve chatter at 50 mm. Dividing by m² bounds that
    gain by ``β v_n²`` and makes the adaptation rate independent of the test amplitude above v_n.

    Anti-windup: the caller passes ``hold_sign`` = the sign of the valve saturation (+1 high, −1 low).
    The integral adaptation then stops when it would push the command further into saturation: every
    adaptation increment changes u by ``α T y_e (|x|² + r²)``, which has the sign of y_e, so it is
    skipped when ``hold_sign · y_e > 0`` (conditional integration, as in the PID).

    The first step after construction or :meth:`reset` primes the model with the measured position
    (x_r(0) = x_m(0), at rest), so a test starting off zero does not see a spurious model error.
    """

    def __init__(self, dt_s: float, *, alpha_per_v2_s: float, beta_per_v2: float | None = None,
                 model_order: int = 1, model_time_constant_s: float = 0.005,
                 model_frequency_hz: float = 30.0, model_damping: float = 1.0,
                 velocity_weight_s: float | None = None, velocity_filter_s: float = 0.002,
                 gain_limit_v_per_v: float = math.inf, leakage_per_s: float = 0.0,
                 normalization_v: float = 0.0):
        _need(math.isfinite(dt_s) and dt_s > 0, "dt_s", f"expected dt_s > 0 s, got {dt_s!r}")
        _need(math.isfinite(alpha_per_v2_s) and alpha_per_v2_s > 0, "alpha_per_v2_s",
              f"expected alpha_per_v2_s > 0 1/(V^2 s), got {alpha_per_v2_s!r}")
        if beta_per_v2 is None:
            beta_per_v2 = BETA_RATIO_S * alpha_per_v2_s
        _need(math.isfinite(beta_per_v2) and beta_per_v2 >= 0, "beta_per_v2",
              f"expected beta_per_v2 >= 0 1/V^2, got {beta_per_v2!r}")
        _need(model_order in (1, 2), "model_order", f"expected model_order 1 or 2, got {model_order!r}")
        _need(gain_limit_v_per_v > 0, "gain_limit_v_per_v",
              f"expected gain_limit_v_per_v > 0 V/V, got {gain_limit_v_per_v!r}")
        _need(math.isfinite(leakage_per_s) and leakage_per_s >= 0, "leakage_per_s",
              f"expected leakage_per_s >= 0 1/s, got {leakage_per_s!r}")
        _need(math.isfinite(normalization_v) and normalization_v >= 0, "normalization_v",
              f"expected normalization_v >= 0 V, got {normalization_v!r}")
        self.normalization_v = float(normalization_v)
        self._inv_vn2 = 1.0 / normalization_v ** 2 if normalization_v > 0 else 0.0
        self.dt_s = float(dt_s)
        self.alpha_per_v2_s = float(alpha_per_v2_s)
        self.beta_per_v2 = float(beta_per_v2)
        self.model_order = int(model_order)
        self.gain_limit_v_per_v = float(gain_limit_v_per_v)
        self.leakage_per_s = float(leakage_per_s)
        self._rho = math.exp(-self.leakage_per_s * self.dt_s)
        self._aT = self.alpha_per_v2_s * self.dt_s
        if self.model_order == 1:
            _need(math.isfinite(model_time_constant_s) and model_time_constant_s > 0,
                  "model_time_constant_s", f"expected model_time_constant_s > 0 s, got {model_time_constant_s!r}")
            self.model_time_constant_s = float(model_time_constant_s)
            phi = math.exp(-self.dt_s / self.model_time_constant_s)
            self._phi = ((phi, 0.0), (0.0, 0.0))
            self._gam = (1.0 - phi, 0.0)
            self.velocity_weight_s = 0.0
            self._vel_limit = 0.0
            self._a_v = 0.0
        else:
            _need(math.isfinite(model_frequency_hz) and model_frequency_hz > 0, "model_frequency_hz",
                  f"expected model_frequency_hz > 0 Hz, got {model_frequency_hz!r}")
            _need(math.isfinite(model_damping) and model_damping > 0, "model_damping",
                  f"expected model_damping > 0, got {model_damping!r}")
            w = 2.0 * math.pi * model_frequency_hz
            z = float(model_damping)
            self.model_frequency_hz = float(model_frequency_hz)
            self.model_damping = z
            cv_min = 1.0 / (2.0 * z * w)
            if velocity_weight_s is None:
                velocity_weight_s = 2.0 * cv_min
            _need(math.isfinite(velocity_weight_s) and velocity_weight_s > cv_min, "velocity_weight_s",
                  f"expected velocity_weight_s > 1/(2 zeta w) = {cv_min:.6g} s (positive real output "
                  f"error), got {velocity_weight_s!r}")
            self.velocity_weight_s = float(velocity_weight_s)
            _need(math.isfinite(velocity_filter_s) and velocity_filter_s >= 0, "velocity_filter_s",
                  f"expected velocity_filter_s >= 0 s, got {velocity_filter_s!r}")
            self.velocity_filter_s = float(velocity_filter_s)
            self._a_v = velocity_filter_s / (velocity_filter_s + self.dt_s)
            a = np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]])
            b = np.array([0.0, w * w])
            m = np.zeros((3, 3))  # Van Loan: expm([[A, b], [0, 0]] T) = [[Φ, Γ], [0, 1]]
            m[:2, :2] = a
            m[:2, 2] = b
            em = expm(m * self.dt_s)
            self._phi = ((float(em[0, 0]), float(em[0, 1])), (float(em[1, 0]), float(em[1, 1])))
            self._gam = (float(em[0, 2]), float(em[1, 2]))
            self._vel_limit = self.gain_limit_v_per_v * self.velocity_weight_s
        self.reset()

    def reset(self) -> None:
        """Return to initial rest: gains zero, model unprimed."""
        self._ki = 0.0      # integral part of K (position)
        self._kiv = 0.0     # integral part of K (velocity, order 2)
        self._kri = 0.0     # integral part of K_R
        #: Adaptive gains of the last step: K (position, V/V), K_vel (velocity, s), K_R (V/V).
        self.K = 0.0
        self.K_vel = 0.0
        self.K_R = 0.0
        #: Output error y_e of the last step [V].
        self.error_v = 0.0
        #: Last output [V].
        self.u_v = 0.0
        self._xr = 0.0
        self._vr = 0.0
        self._x_prev = 0.0
        self._vel = 0.0
        self._primed = False

    def interrupted(self) -> None:
        """The next measurement is the first after a gap (the loop missed deadlines; the rig held,
        then nulled, its valve): the reference model restarts from it, at rest, as after
        :meth:`reset`, and the adapted gains stay. Without this the model, which went on from where
        the plant was before the gap, would show the gap as an output error and the adaptation would
        act on it (MCS's y_e is a model-following error, not a plant property)."""
        self._primed = False

    def step(self, demand_v: float, measured_v: float, hold_sign: int = 0) -> float:
        """One period: return the additional valve command ``K x + K_R r`` [V].

        Parameters
        ----------
        demand_v, measured_v:
            Demand r and measured position x, in transducer volts.
        hold_sign:
            Sign of the output saturation seen by the caller (+1, −1 or 0): freezes the integral
            adaptation in that direction (anti-windup).
        """
        r = demand_v
        x = measured_v
        order2 = self.model_order == 2
        if not self._primed:
            self._primed = True
            self._xr = x
            self._vr = 0.0
            self._x_prev = x
            self._vel = 0.0
        elif order2:
            self._vel = self._a_v * self._vel + (1.0 - self._a_v) * (x - self._x_prev) / self.dt_s
            self._x_prev = x
        v = self._vel
        ye = self._xr - x
        if order2:
            ye += self.velocity_weight_s * (self._vr - v)
        lim = self.gain_limit_v_per_v
        rho = self._rho
        aT = self._aT
        b = self.beta_per_v2
        if self._inv_vn2:
            cvv = self.velocity_weight_s * v
            m2 = 1.0 + (x * x + r * r + cvv * cvv) * self._inv_vn2
            aT /= m2
            b /= m2
        if hold_sign * ye > 0.0:
            ki, kri, kiv = rho * self._ki, rho * self._kri, rho * self._kiv
        else:
            ki = rho * self._ki + aT * ye * x
            kri = rho * self._kri + aT * ye * r
            kiv = rho * self._kiv + aT * ye * v
        ki = min(max(ki, -lim), lim)
        kri = min(max(kri, -lim), lim)
        k = min(max(ki + b * ye * x, -lim), lim)
        kr = min(max(kri + b * ye * r, -lim), lim)
        u = k * x + kr * r
        self._ki, self._kri = ki, kri
        self.K, self.K_R = k, kr
        if order2:
            vl = self._vel_limit
            kiv = min(max(kiv, -vl), vl)
            kv = min(max(kiv + b * ye * v, -vl), vl)
            self._kiv = kiv
            self.K_vel = kv
            u += kv * v
        # advance the ZOH-exact reference model
        (p00, p01), (p10, p11) = self._phi
        g0, g1 = self._gam
        xr, vr = self._xr, self._vr
        self._xr = p00 * xr + p01 * vr + g0 * r
        self._vr = p10 * xr + p11 * vr + g1 * r
        self.error_v = ye
        self.u_v = u
        return u
