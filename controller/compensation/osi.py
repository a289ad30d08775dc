"""Online system identification (OSI) phase-lag compensation (Nguyen & Dorka), with safeguards.

Equation numbers refer to the seed paper (V. T. Nguyen and U. E. Dorka, "Phase lag compensation in
real-time substructure testing based on online system identification"); docs/osi.md maps every
equation to the code below and states how the regression target is read.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.compensation import _osi_kernels as kern
from controller.compensation._discrete import SosFilter
from controller.compensation.base import Compensator, _InputGuard
from controller.compensation.osi_params import OsiParams, butter2_lowpass_sos, velocity_notch_sos
from rths_common import jit
from rths_common.errors import ConfigError

_ENGAGED = 1
_FALLBACK = 0


class OnlineSystemIdentification(Compensator):
    """Phase-lag compensation by online system identification (Nguyen & Dorka).

    Parameters
    ----------
    dt_s:
        Sub-step dt in s.
    **params:
        See :class:`OsiParams` (``lambda`` is an alias of ``forgetting_factor``).

    Notes
    -----
    Sub-step n, update interval K = ``k_lag``, order n_u. Seed Eqs. (1)-(7):

    * (1) u_ctrl(n) = u_c(n) + Δu(n);  (2) e(n) = u_c(n) − u_m(n);  v(n) = (u_c(n) − u_c(n−1))/dt.
    * (6) φ(n) = [−Δu(n−iK), v(n−iK), e(n−iK)], i = 1..n_u;  (7) θ = [a_i, b_i, c_i].
    * (5) Δu(n) = φ(n)ᵀ θ(n), θ(n) blended per (4) between the last two estimates:
      θ = (1 − jj/K) θ_{ii−1} + (jj/K) θ_ii, jj = 1..K sub-steps after update ii.
    * θ is updated once every K sub-steps by recursive pseudo-linear regression (Ljung 1999) with
      forgetting factor λ. Regression target (not spelled out in the seed; DESIGN §6 reading): the
      command applied at n−D has reached the actuator by n, so the ideal compensation of sample n−D
      is known at n as y = Δu*(n−D) = Δu(n−D) + e(n), paired with φ(n−D):

          ε = y − φ(n−D)ᵀθ,  g = Pφ/(λ + φᵀPφ),  θ ← θ + g ε,  P ← (P − g φᵀP)/λ.

      D = ``id_delay``, default ⌈``lag_s``/dt⌉. Seed Eq. 3 (K·dt ≥ lag) is what makes the target
      right in DESIGN §6's reading (D = K); here it is D that covers the lag, and K (default 2) can
      be shorter. ``id_delay = k_lag`` with K from Eq. 3 is the method as published.

    Safeguards (not in the seed; docs/osi.md lists them and which ones the published method needs):
    P(0) small on the −Δu and e groups (``p0_ar_ratio``); regressors scaled to O(1) by
    ``disp_scale_m``; each equation normalized by its velocity group (``normalize``); trace(P)
    ratcheted (``trace_max``); updates gated on excitation; |Δu| ≤ min(``du_max_m``,
    ``du_vel_factor``·max(K, D)·dt·peak|v|); a health monitor (non-finite or large θ, or rms(e) above
    ``health_ratio``·rms(max(K, D)·dt·v), the error a lag that long would give) ramps Δu to 0 and,
    after ``reengage_s``, restarts identification from θ = 0 (at most ``max_reengage`` times).

    The Δu stored in the history, used in φ and in the target y, is the applied (bounded, ramped)
    one: y = Δu_applied(n−K) + e(n) is the compensation that would have been right, whatever was
    applied, so identification stays consistent while the safeguards act.
    """

    name = "osi"
    Params = OsiParams
    DIAGNOSTIC_KEYS = ("delta_u_m", "healthy", "gain", "theta_norm", "cov_trace", "est_delay_s",
                       "rms_e_m", "rms_e_uncomp_m", "updates", "gated", "fallbacks", "nan_inputs")

    def __init__(self, dt_s: float, **params: Any) -> None:
        if "lambda" in params:
            if "forgetting_factor" in params:
                raise ConfigError("give either 'lambda' or 'forgetting_factor', not both",
                                  key="lambda", source="compensator 'osi'")
            params["forgetting_factor"] = params.pop("lambda")
        super().__init__(dt_s, **params)
        p = self.params
        self._K = int(p.k_lag)
        self._nu = int(p.n_u)
        self._npar = 3 * self._nu
        self._lam = float(p.forgetting_factor)
        self._A = float(p.disp_scale_m)
        self._vscale = self._K * self.dt_s / self._A  # v -> scaled regressor
        self._trace_max = float(p.trace_max)
        # D: how long a sample waits for the residual that judges it; the lag it must cover is
        # max(K, D) sub-steps (the bound on delta_u and the health threshold scale with it)
        self._D = int(p.id_delay) or max(1, int(math.ceil(p.lag_s / self.dt_s - 1e-9)))
        self._lead_s = max(self._K, self._D) * self.dt_s
        self._du_vel = p.du_vel_factor * self._lead_s
        self._floor2 = (p.norm_floor_m / self._A) ** 2
        # ring buffer of rows [-du/A, v*K*dt/A, e/A], doubled so every window is one strided view
        self._L = self._D + self._nu * self._K + 1
        self._hist = np.zeros((2 * self._L, 3))
        self._theta_prev = np.zeros((self._nu, 3))
        self._theta = np.zeros((self._nu, 3))
        self._theta_blend = np.zeros((self._nu, 3))
        self._dtheta = np.zeros((self._nu, 3))
        self._P = np.zeros((self._npar, self._npar))
        self._Pphi = np.zeros(self._npar)
        self._gain_vec = np.zeros(self._npar)
        self._tmp = np.zeros((self._npar, self._npar))
        self._phi_upd = np.zeros(self._npar)
        # flat views for the compiled kernels (None: the numpy code runs, rths_common/jit.py)
        self._theta_f = self._theta.reshape(-1)
        self._theta_prev_f = self._theta_prev.reshape(-1)
        self._theta_blend_f = self._theta_blend.reshape(-1)
        self._dtheta_f = self._dtheta.reshape(-1)
        self._k_update = jit.kernel(kern.update, kern.UPDATE_SIGNATURE)
        self._k_predict = jit.kernel(kern.predict, kern.PREDICT_SIGNATURE)
        self._k_store = jit.kernel(kern.store, kern.STORE_SIGNATURE)
        self._k_figures = jit.kernel(kern.figures, kern.FIGURES_SIGNATURE)
        self._a_h = min(1.0, self.dt_s / p.health_window_s)
        self._peak_decay = math.exp(-self.dt_s / 1.0)
        self._ramp_step = min(1.0, self.dt_s / p.fallback_ramp_s)
        self._grace_steps = int(math.ceil(p.health_window_s / self.dt_s))
        self._reengage_steps = int(math.ceil(p.reengage_s / self.dt_s))
        self._guard = _InputGuard()
        # optional filters on v before it enters the regressor (None = off)
        self._vfilt = self._velocity_filter("velocity_filter_hz", p.velocity_filter_hz,
                                            lambda f: butter2_lowpass_sos(f, self.dt_s))
        self._vnotch = self._velocity_filter("velocity_notch_hz", p.velocity_notch_hz,
                                             lambda f: velocity_notch_sos(f, p.velocity_notch_q, self.dt_s))
        self.reset()

    def _velocity_filter(self, key: str, freq_hz: float, design) -> SosFilter | None:
        """The filter ``design(freq_hz)`` as a per-sample SOS, None when 0; refused at or above Nyquist."""
        if freq_hz <= 0.0:
            return None
        if not freq_hz < 0.5 / self.dt_s:
            raise ConfigError(f"expected {key} < the Nyquist frequency {0.5 / self.dt_s:g} Hz, got {freq_hz:g}",
                              key=key, source="compensator 'osi'")
        return SosFilter(design(freq_hz))

    def stale_cycles_passed(self) -> int:
        return int(self.params.stale_cycles_passed)

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        self._hist[:] = 0.0
        self._n = 0
        self._prev_target_m = 0.0
        self._last_e_m = 0.0
        self._skip_until = 0
        self._guard.reset()
        if self._vfilt is not None:
            self._vfilt.reset()
        if self._vnotch is not None:
            self._vnotch.reset()
        self._restart_identification()
        self._state = _ENGAGED
        self._frozen_zero = True
        self._gain = 1.0
        self._since_state = 0
        self._fallbacks = 0
        self._ms_e = 0.0
        self._ms_unc = 0.0
        self._peak_m = 0.0
        self._vpeak = 0.0
        self._du = 0.0
        self._updates = 0
        self._gated = 0.0

    def _restart_identification(self) -> None:
        """θ = θ(0) and P(0): p0 on the velocity group, p0·p0_ar_ratio on the −Δu and e groups.

        θ(0) = 0 (the seed), or with ``initial_lead`` b_i = D/(K·n_u) on every velocity regressor: the
        scaled regressor is v·K·dt/A, so Δu(0) = D·dt·(mean of the n_u velocities in φ), the lead a lag
        of D sub-steps asks for.
        """
        self._restarts = getattr(self, "_restarts", 0) + 1  # θ and P changed without an update
        self._theta[:] = 0.0
        if self.params.initial_lead:
            self._theta[:, 1] = self._D / (self._K * self._nu)
        self._theta_prev[:] = self._theta
        self._theta_blend[:] = self._theta
        self._dtheta[:] = 0.0
        self._P[:] = 0.0
        diag = self._P.reshape(-1)[:: self._npar + 1].reshape(self._nu, 3)
        diag[:] = self.params.p0 * self.params.p0_ar_ratio
        diag[:, 1] = self.params.p0

    # ------------------------------------------------------------------ per sub-step
    def step(self, target_m: float, measured_m: float) -> float:
        p = self.params
        K, L, n = self._K, self._L, self._n
        u_c = self._guard.target(target_m)
        u_m, valid = self._guard.measured(measured_m)
        if valid:
            e = u_c - u_m
            self._last_e_m = e
        else:  # missing measurement: hold e, no identification from windows that contain it
            e = self._last_e_m
            self._skip_until = n + self._D + self._nu * K + 1
        v = (u_c - self._prev_target_m) / self.dt_s if n > 0 else 0.0
        if self._vfilt is not None:
            v = self._vfilt.step(v)
        if self._vnotch is not None:
            v = self._vnotch.step(v)
        self._prev_target_m = u_c
        pos = n % L + L  # index of sample n in the doubled buffer (second copy)
        hist = self._hist

        # running health statistics and target peak
        self._ms_e += self._a_h * (e * e - self._ms_e)
        vk = v * self._lead_s
        self._ms_unc += self._a_h * (vk * vk - self._ms_unc)
        self._peak_m = max(abs(u_c), self._peak_m * self._peak_decay)
        self._vpeak = max(abs(v), self._vpeak * self._peak_decay)

        # ---- parameter update every K sub-steps (regression target y = du(n-K) + e(n))
        jj = n % K
        if jj == 0 and n > 0:
            self._update(pos, e, n)
        predict = self._k_predict
        if predict is not None:  # Eqs. (4)-(6) compiled
            du_model = self._A * predict(hist, pos, self._nu, K, self._theta_blend_f, self._dtheta_f)
        else:
            # ---- Eq. (4): blended theta, one increment per sub-step (exact at jj = K-1 -> next update)
            self._theta_blend += self._dtheta
            # ---- Eq. (5)-(6): du(n) = phi(n)^T theta
            phi = hist[pos - self._nu * K: pos - K + 1: K]
            du_model = self._A * float(np.vdot(phi, self._theta_blend))
        if not math.isfinite(du_model):
            du_model = 0.0
            self._enter_fallback(immediate=True)
        bound = min(p.du_max_m, self._du_vel * self._vpeak)
        du_model = min(max(du_model, -bound), bound)

        # ---- health state machine
        self._since_state += 1
        if self._state == _ENGAGED:
            self._gain = min(1.0, self._gain + self._ramp_step)
            if self._since_state > self._grace_steps:
                thr = p.health_ratio * math.sqrt(self._ms_unc) + p.health_floor_m
                if math.sqrt(self._ms_e) > thr:
                    self._enter_fallback(immediate=False)
        else:
            self._gain = max(0.0, self._gain - self._ramp_step)
            if self._gain == 0.0 and not self._frozen_zero:
                self._restart_identification()
                self._frozen_zero = True
            if (self._since_state > self._reengage_steps
                    and self._fallbacks <= p.max_reengage and self._frozen_zero):
                self._state = _ENGAGED
                self._since_state = 0
        du = self._gain * du_model
        self._du = du

        # ---- store row n (the applied du)
        row0, row1, row2 = -du / self._A, v * self._vscale, e / self._A
        if self._k_store is not None:
            self._k_store(hist, pos, L, row0, row1, row2)
        else:
            i2 = pos - L
            hist[pos, 0] = hist[i2, 0] = row0
            hist[pos, 1] = hist[i2, 1] = row1
            hist[pos, 2] = hist[i2, 2] = row2
        self._n = n + 1
        out = u_c + du
        return out if math.isfinite(out) else u_c

    def _enter_fallback(self, *, immediate: bool) -> None:
        if self._state == _ENGAGED:
            self._fallbacks += 1
        self._state = _FALLBACK
        self._since_state = 0
        self._frozen_zero = False
        if immediate:
            self._gain = 0.0
            self._restart_identification()
            self._frozen_zero = True
        else:  # keep the last good blend while the gain ramps down; no more updates
            self._theta_prev[:] = self._theta_blend
            self._theta[:] = self._theta_blend
            self._dtheta[:] = 0.0

    def _update(self, pos: int, e: float, n: int) -> None:
        """Recursive pseudo-linear regression step with target y = Δu(n−D) + e(n), regressor φ(n−D)."""
        upd = self._k_update
        if upd is None:
            self._update_numpy(pos, e, n)
            return
        p = self.params
        outcome = upd(self._hist, pos, self._D, self._nu, self._K, e / self._A, self._vscale, self._floor2,
                      self.params.normalize, self._lam, p.gate_vel_m_per_s, self._peak_m, p.gate_disp_m,
                      self._state == _ENGAGED and n >= self._skip_until, self._trace_max, p.theta_max,
                      self._P, self._theta_f, self._theta_prev_f, self._theta_blend_f, self._dtheta_f,
                      self._phi_upd, self._Pphi)
        self._gated = 1.0 if outcome == kern.GATED else 0.0
        if outcome == kern.BAD_EQUATION:
            self._enter_fallback(immediate=True)
            return
        if outcome != kern.GATED:
            self._updates += 1
        if outcome == kern.FALLBACK:
            self._enter_fallback(immediate=False)
        elif outcome == kern.FALLBACK_NOW:
            self._enter_fallback(immediate=True)

    def _update_numpy(self, pos: int, e: float, n: int) -> None:
        """:meth:`_update` in numpy (RTHS_JIT=0, no numba): the reference of the compiled kernel."""
        p = self.params
        K, nu = self._K, self._nu
        hist = self._hist
        # finish the Eq. (4) blend exactly at the old estimate
        self._theta_prev[:] = self._theta
        self._theta_blend[:] = self._theta
        self._dtheta[:] = 0.0
        if self._state != _ENGAGED or n < self._skip_until:
            self._gated = 1.0
            return
        D = self._D
        phi_win = hist[pos - D - nu * K: pos - D - K + 1: K]
        vmax = float(np.max(np.abs(phi_win[:, 1]))) / self._vscale
        if vmax < p.gate_vel_m_per_s or self._peak_m < p.gate_disp_m:
            self._gated = 1.0
            return
        self._gated = 0.0
        phi = self._phi_upd
        phi.reshape(nu, 3)[:] = phi_win
        y = -hist[pos - D, 0] + e / self._A  # (du(n-D) + e(n)) / A
        # normalized regression: weight 1/s^2 per equation (theta keeps its meaning)
        vgrp = phi_win[:, 1]
        s_norm = math.sqrt(float(np.dot(vgrp, vgrp)) + self._floor2) if p.normalize else 1.0
        phi /= s_norm
        y /= s_norm
        P, Pphi, g, tmp = self._P, self._Pphi, self._gain_vec, self._tmp
        tr_old = float(np.trace(P))
        theta = self._theta.reshape(-1)
        np.dot(P, phi, out=Pphi)
        denom = self._lam + float(np.dot(phi, Pphi))
        eps = y - float(np.dot(phi, theta))
        if not (denom > 0.0 and math.isfinite(denom) and math.isfinite(eps)):
            self._enter_fallback(immediate=True)
            return
        np.divide(Pphi, denom, out=g)
        theta += g * eps
        np.multiply.outer(g, Pphi, out=tmp)
        P -= tmp
        P /= self._lam
        np.add(P, P.T, out=tmp)
        np.multiply(tmp, 0.5, out=P)
        self._updates += 1
        # an overflow into θ or P drops the compensation at once; checked before the ratchet, which
        # would scale an infinite trace back to a finite one and leave NaN in P
        if not (np.isfinite(theta).all() and np.isfinite(P).all()):
            self._enter_fallback(immediate=True)
            return
        tr = float(np.trace(P))
        if tr > self._trace_max and tr > tr_old:  # ratchet: no growth above max(limit, min so far)
            P *= max(self._trace_max, tr_old) / tr
        if float(np.max(np.abs(theta))) > p.theta_max:
            self._enter_fallback(immediate=False)
            return
        # Eq. (4): blend from the previous estimate to the new one over the next K sub-steps
        np.subtract(self._theta, self._theta_prev, out=self._dtheta)
        self._dtheta /= K

    # ------------------------------------------------------------------ telemetry
    def estimated_delay_s(self) -> float:
        """Quasi-static lead of the identified model: Δu ≈ τ v with τ = Σb_i / (1 + Σa_i)."""
        th = self._theta
        den = 1.0 + float(np.sum(th[:, 0]))
        num = float(np.sum(th[:, 1])) * self._K * self.dt_s
        if abs(den) < 1e-6 or not math.isfinite(num / den):
            return 0.0
        return num / den

    def diagnostics(self) -> dict[str, float]:
        # θ and P change only at parameter updates, at a fallback (θ frozen at its blend) and at a
        # restart of the identification (θ = 0, P = P(0)): derive their figures then, not every cycle
        # (this is called once per cycle for telemetry).
        key = (self._updates, self._fallbacks, self._restarts)
        if getattr(self, "_diag_at", None) != key:
            self._diag_at = key
            if self._k_figures is not None:
                self._diag_cache = self._k_figures(self._theta_f, self._P, self._nu, self._K, self.dt_s)
            else:
                th_norm = float(np.linalg.norm(self._theta))
                tr = float(np.trace(self._P))
                self._diag_cache = (th_norm, tr, self.estimated_delay_s())
        th_norm, tr, est_delay = self._diag_cache
        return {
            "delta_u_m": self._du,
            "healthy": 1.0 if self._state == _ENGAGED else 0.0,
            "gain": self._gain,
            "theta_norm": th_norm if math.isfinite(th_norm) else 0.0,
            "cov_trace": tr if math.isfinite(tr) else 0.0,
            "est_delay_s": est_delay,
            "rms_e_m": math.sqrt(self._ms_e),
            "rms_e_uncomp_m": math.sqrt(self._ms_unc),
            "updates": float(self._updates),
            "gated": self._gated,
            "fallbacks": float(self._fallbacks),
            "nan_inputs": float(self._guard.nan_inputs),
        }
