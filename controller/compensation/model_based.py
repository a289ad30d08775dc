"""Model-based feedforward compensation (Carrion & Spencer) and the 3-pole model fit."""
from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import numpy as np

from controller.compensation._discrete import backward_difference_weights
from controller.compensation.base import Compensator, _InputGuard, finite_or
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param

# Default model: a 10 ms first-order lag times a 50 Hz, zeta 0.7 second-order servo, i.e. about
# 14.5 ms of low-frequency delay (10 ms + 2*zeta/wn). A placeholder: fit your rig (`rths sweep`).
_TAU = 0.010
_WN = 2.0 * math.pi * 50.0
_ZETA = 0.7
_A2 = 1.0 / _TAU + 2.0 * _ZETA * _WN
_A1 = _WN * _WN + 2.0 * _ZETA * _WN / _TAU
_A0 = _WN * _WN / _TAU
_B0 = _A0


@dataclasses.dataclass(frozen=True)
class ModelBasedParams:
    b0: float = param(_B0, unit="1/s^3", gt=0.0, doc="model gain b0 of b0/(s^3+a2 s^2+a1 s+a0)")
    a0: float = param(_A0, unit="1/s^3", gt=0.0, doc="model coefficient a0")
    a1: float = param(_A1, unit="1/s^2", ge=0.0, doc="model coefficient a1")
    a2: float = param(_A2, unit="1/s", ge=0.0, doc="model coefficient a2")
    kp_fb: float = param(0.0, ge=0.0, le=10.0,
                         doc="proportional feedback gain on e = target - measured (m/m)")


def _model_from_mapping(model: Mapping[str, float]) -> dict[str, float]:
    return {k: float(model[k]) for k in ("b0", "a0", "a1", "a2")}


class ModelBasedFeedforward(Compensator):
    """Inverse-model feedforward plus optional P feedback (Carrion & Spencer 2007; Phillips &
    Spencer 2013).

    Notes
    -----
    With the identified command-to-displacement model G(s) = b0/(s³ + a2 s² + a1 s + a0), the
    feedforward is G⁻¹ applied to the target,

        u_ff = (x⃛_t + a2 ẍ_t + a1 ẋ_t + a0 x_t) / b0,   u = u_ff + k_fb (x_t − x_m),

    with the derivatives from second-order backward differences of the target
    (:func:`~controller.compensation._discrete.backward_difference_weights`: 3, 4 and 5 points), so
    they carry no half-sample lag. A target that is interpolated linearly between integration steps
    has a piecewise-constant velocity: its x⃛ is a train of spikes, so feed this compensator a smooth
    target (or the integrator's predicted states, as Phillips & Spencer do). A missing measurement
    disables the feedback term for that sample. The parameters may be given as the dict returned by
    :func:`fit_three_pole_model`.
    """

    name = "model_based"
    Params = ModelBasedParams
    DIAGNOSTIC_KEYS = ("delta_u_m", "healthy", "u_ff_m", "est_delay_s")

    def __init__(self, dt_s: float, **params: object) -> None:
        super().__init__(dt_s, **params)
        p = self.params
        dt = self.dt_s
        w1 = backward_difference_weights(1, 3)
        w2 = backward_difference_weights(2, 4)
        w3 = backward_difference_weights(3, 5)
        # u_ff = Σ_k c_k x_t(n-k): combine the difference weights once
        c = np.zeros(5)
        c[0] += p.a0
        c[:3] += p.a1 * np.array(w1) / dt
        c[:4] += p.a2 * np.array(w2) / dt ** 2
        c[:5] += np.array(w3) / dt ** 3
        self._c = [float(x) / p.b0 for x in c]
        self._hist = [0.0] * 5
        self._guard = _InputGuard()
        self.reset()

    @classmethod
    def from_model(cls, dt_s: float, model: Mapping[str, float], **params: object
                   ) -> "ModelBasedFeedforward":
        """Build from a model dict (e.g. :func:`fit_three_pole_model`'s result; keys other than
        b0, a0, a1, a2 are ignored)."""
        try:
            coeffs = _model_from_mapping(model)
        except KeyError as err:
            raise ConfigError(f"model dict needs b0, a0, a1, a2; missing {err}",
                              key=str(err.args[0]), source="compensator 'model_based'") from err
        return cls(dt_s, **coeffs, **params)

    def reset(self) -> None:
        for i in range(5):
            self._hist[i] = 0.0
        self._pos = 0
        self._du = 0.0
        self._uff = 0.0
        self._guard.reset()

    def step(self, target_m: float, measured_m: float) -> float:
        x_t = self._guard.target(target_m)
        u_m, valid = self._guard.measured(measured_m)
        h = self._hist
        pos = (self._pos + 1) % 5
        self._pos = pos
        h[pos] = x_t
        c = self._c
        u_ff = (c[0] * x_t + c[1] * h[(pos - 1) % 5] + c[2] * h[(pos - 2) % 5]
                + c[3] * h[(pos - 3) % 5] + c[4] * h[(pos - 4) % 5])
        out = u_ff + (self.params.kp_fb * (x_t - u_m) if valid else 0.0)
        out = finite_or(out, x_t)
        self._uff = finite_or(u_ff, x_t)
        self._du = out - x_t
        return out

    def diagnostics(self) -> dict[str, float]:
        p = self.params
        return {"delta_u_m": self._du, "healthy": 1.0, "u_ff_m": self._uff,
                "est_delay_s": p.a1 / p.a0}


def fit_three_pole_model(freq_hz: np.ndarray, frf_complex: np.ndarray, *,
                         iterations: int = 5) -> dict[str, float]:
    """Least-squares fit of G(s) = b0/(s³ + a2 s² + a1 s + a0) to a measured frequency response.

    Parameters
    ----------
    freq_hz:
        Frequencies in Hz (> 0), at least 2 of them.
    frf_complex:
        Complex response x_m/u at those frequencies (displacement per commanded displacement).
    iterations:
        Sanathanan–Koerner re-weighting passes after the first (Levy) solve.

    Returns
    -------
    dict
        ``b0, a0, a1, a2``: exactly the :class:`ModelBasedFeedforward` parameters, so the result
        can be passed to ``create("model_based", dt_s, model)``. Judge the fit with
        :func:`three_pole_frf` (e.g. RMS of |G_fit − G|/|G|).

    Notes
    -----
    Levy's linearization: G(jω)·D(jω) = b0 with D(s) = s³ + a2 s² + a1 s + a0 is linear in
    p = [b0, a2, a1, a0]: b0 − a2 G s² − a1 G s − a0 G = G s³, real and imaginary parts stacked.
    The Sanathanan–Koerner iteration divides each equation by |D_prev(jω)| so that the fit
    minimizes the relative output error instead of the error weighted by |D|.
    Raises :class:`~rths_common.errors.ConfigError` for unusable data.
    """
    f = np.asarray(freq_hz, dtype=float).ravel()
    g = np.asarray(frf_complex, dtype=complex).ravel()
    if f.size != g.size or f.size < 2:
        raise ConfigError(f"expected >= 2 frequencies with one FRF value each, got {f.size} and "
                          f"{g.size}", key="freq_hz")
    if not (np.all(np.isfinite(f)) and np.all(f > 0) and np.all(np.isfinite(g))):
        raise ConfigError("expected finite frequencies > 0 Hz and finite FRF values",
                          key="freq_hz")
    s = 2j * np.pi * f
    cols = np.stack([np.ones_like(s), -g * s ** 2, -g * s, -g], axis=1)
    rhs = g * s ** 3
    w = np.ones(f.size)
    sol = None
    for _ in range(iterations + 1):
        a_mat = np.vstack([(cols.real * w[:, None]), (cols.imag * w[:, None])])
        b_vec = np.concatenate([rhs.real * w, rhs.imag * w])
        col_scale = np.linalg.norm(a_mat, axis=0)
        col_scale[col_scale == 0] = 1.0
        sol = np.linalg.lstsq(a_mat / col_scale, b_vec, rcond=None)[0] / col_scale
        b0, a2, a1, a0 = sol
        den = s ** 3 + a2 * s ** 2 + a1 * s + a0
        w = 1.0 / np.maximum(np.abs(den), 1e-300)
    b0, a2, a1, a0 = (float(x) for x in sol)
    return {"b0": b0, "a0": a0, "a1": a1, "a2": a2}


def three_pole_frf(model: Mapping[str, float], freq_hz: np.ndarray) -> np.ndarray:
    """G(j2πf) = b0/(s³ + a2 s² + a1 s + a0) of a model dict, at ``freq_hz``."""
    m = _model_from_mapping(model)
    s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
    return m["b0"] / (s ** 3 + m["a2"] * s ** 2 + m["a1"] * s + m["a0"])
