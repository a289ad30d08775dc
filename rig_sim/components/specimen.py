"""Specimens (the experimental substructure) loaded by the actuator.

Pure numerical cores: no I/O. Each specimen gives the restoring force on the rod as a function of
displacement, velocity and (for hysteretic models) an internal state, and its mass, which moves with
the piston beyond the load cell so that the load cell reads ``F_s + m_s ẍ``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rig_sim.components._check import validated
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param

SPECIMEN_KINDS = ("none", "linear", "bouc_wen", "stiffness_step")


@dataclass(frozen=True)
class SpecimenParams:
    """Parameters of the specimen (TOML table ``[specimen]``).

    ``kind`` picks the model; keys of the other kinds are ignored. The default is the vRTHS
    benchmark specimen (Silva et al. 2020; ``reference/rths_literature.md`` §1.2).
    """

    kind: str = param("linear", choices=SPECIMEN_KINDS,
                      doc="none | linear | bouc_wen | stiffness_step")
    mass_kg: float = param(29.13, unit="kg", ge=0, le=1.0e5, doc="specimen mass moving with the rod")
    stiffness_n_per_m: float = param(1.19e6, unit="N/m", ge=0, le=1.0e10,
                                     doc="(initial) elastic stiffness")
    damping_ratio: float = param(0.0097, ge=0, le=2.0,
                                 doc="viscous damping c = 2 zeta sqrt(k m) (with the initial k)")
    bouc_wen_yield_disp_m: float = param(2.0e-3, unit="m", gt=0, le=1.0,
                                         doc="bouc_wen: yield displacement x_y (z saturates at 1)")
    bouc_wen_post_yield_ratio: float = param(0.1, ge=0, le=1.0,
                                             doc="bouc_wen: post-yield to elastic stiffness ratio alpha")
    bouc_wen_beta: float = param(0.5, gt=0, le=10.0, doc="bouc_wen: shape parameter beta")
    bouc_wen_gamma: float = param(0.5, ge=-10.0, le=10.0, doc="bouc_wen: shape parameter gamma")
    bouc_wen_exponent: float = param(2.0, ge=1.0, le=20.0, doc="bouc_wen: smoothness exponent n")
    step_time_s: float = param(5.0, unit="s", ge=0, le=1.0e6,
                               doc="stiffness_step: time at which the stiffness changes")
    step_stiffness_n_per_m: float = param(0.6e6, unit="N/m", ge=0, le=1.0e10,
                                          doc="stiffness_step: stiffness after step_time_s")

    def validate(self) -> None:
        if self.kind == "bouc_wen" and not (self.bouc_wen_beta + self.bouc_wen_gamma > 0
                                            and self.bouc_wen_beta >= abs(self.bouc_wen_gamma)):
            raise ConfigError(f"expected bouc_wen_beta >= |bouc_wen_gamma| and beta + gamma > 0 "
                              f"(bounded hysteresis), got beta={self.bouc_wen_beta:g}, "
                              f"gamma={self.bouc_wen_gamma:g}", key="bouc_wen_gamma")

    @property
    def damping_n_s_per_m(self) -> float:
        return 2.0 * self.damping_ratio * math.sqrt(self.stiffness_n_per_m * self.mass_kg)


class LinearSpecimen:
    """Spring–dashpot–mass: ``F_s = k x + c ẋ`` (plus inertia ``m ẍ`` seen by the load cell).

    ``kind = "none"`` is the same class with zero mass, stiffness and damping (unloaded actuator).
    """

    n_states = 0
    __slots__ = ("params", "mass_kg", "stiffness_n_per_m", "damping_n_s_per_m")

    def __init__(self, params: SpecimenParams):
        self.params = validated(params, SpecimenParams, "specimen")
        if params.kind == "none":
            self.mass_kg = self.stiffness_n_per_m = self.damping_n_s_per_m = 0.0
        else:
            self.mass_kg = params.mass_kg
            self.stiffness_n_per_m = params.stiffness_n_per_m
            self.damping_n_s_per_m = params.damping_n_s_per_m

    def reset(self) -> None:
        """Nothing to reset (no internal state)."""

    def begin_step(self, time_s: float) -> None:
        """Time-varying models update here, once per internal step (no-op for a linear one)."""

    def force_and_rate(self, disp_m: float, vel_m_per_s: float, z: float) -> tuple[float, float]:
        """Restoring force on the rod (N) and the internal-state rate (0 here)."""
        return self.stiffness_n_per_m * disp_m + self.damping_n_s_per_m * vel_m_per_s, 0.0

    def tangent_stiffness_n_per_m(self) -> float:
        """Small-signal stiffness about rest (for derived figures)."""
        return self.stiffness_n_per_m


class StiffnessStepSpecimen(LinearSpecimen):
    """Linear specimen whose stiffness steps from ``k_0`` to ``k_1`` at ``t = step_time_s``.

    Notes
    -----
    ``F_s = k(t) x + c ẋ`` with ``k(t) = k_0`` for ``t < t_s`` and ``k_1`` after; the damping stays
    that of ``k_0``. The switch is evaluated at the start of each internal step, so it happens at the
    first step starting at or after ``t_s`` (resolution: one internal step).
    """

    __slots__ = ("_k0", "_k1", "_t_step")

    def __init__(self, params: SpecimenParams):
        super().__init__(params)
        self._k0 = params.stiffness_n_per_m
        self._k1 = params.step_stiffness_n_per_m
        self._t_step = params.step_time_s

    def reset(self) -> None:
        """Back to the initial stiffness."""
        self.stiffness_n_per_m = self._k0

    def begin_step(self, time_s: float) -> None:
        self.stiffness_n_per_m = self._k1 if time_s >= self._t_step else self._k0


class BoucWenSpecimen:
    """Bouc–Wen hysteretic specimen (one internal state ``z``, dimensionless, |z| ≤ 1).

    Notes
    -----
    Normalized Bouc–Wen model (Wen 1976; Ikhouane & Rodellar 2007) with elastic stiffness ``k``,
    yield displacement ``x_y``, post-yield ratio ``α`` and shape parameters ``β, γ, n``:

    .. math:: F_s = α k x + (1 − α) k x_y z + c\\dot x, \\qquad
              \\dot z = \\frac{\\dot x}{x_y}\\big(1 − |z|^n(γ + β\\,\\operatorname{sign}(\\dot x z))\\big)

    With ``β + γ = 1`` the hysteretic force saturates at the yield force ``k x_y``; ``β ≥ |γ|`` and
    ``β + γ > 0`` keep ``z`` bounded (checked on construction).
    """

    n_states = 1
    __slots__ = ("params", "mass_kg", "_k_el", "_k_hys", "_c", "_inv_xy", "_beta", "_gamma", "_n")

    def __init__(self, params: SpecimenParams):
        self.params = validated(params, SpecimenParams, "specimen")
        a = params.bouc_wen_post_yield_ratio
        k = params.stiffness_n_per_m
        self.mass_kg = params.mass_kg
        self._k_el = a * k
        self._k_hys = (1.0 - a) * k * params.bouc_wen_yield_disp_m
        self._c = params.damping_n_s_per_m
        self._inv_xy = 1.0 / params.bouc_wen_yield_disp_m
        self._beta = params.bouc_wen_beta
        self._gamma = params.bouc_wen_gamma
        self._n = params.bouc_wen_exponent

    def reset(self) -> None:
        """No state kept here: the plant owns ``z`` (initial rest z = 0)."""

    def begin_step(self, time_s: float) -> None:
        """Time-invariant."""

    def force_and_rate(self, disp_m: float, vel_m_per_s: float, z: float) -> tuple[float, float]:
        """Restoring force (N) and ż (1/s)."""
        v = vel_m_per_s
        az = abs(z)
        zn = az * az if self._n == 2.0 else az ** self._n
        sgn = self._beta if v * z > 0.0 else -self._beta
        zdot = v * self._inv_xy * (1.0 - zn * (self._gamma + sgn))
        return self._k_el * disp_m + self._k_hys * z + self._c * v, zdot

    def tangent_stiffness_n_per_m(self) -> float:
        """Initial (elastic) stiffness k."""
        return self.params.stiffness_n_per_m

    def max_rate_slope_per_m(self) -> float:
        """|∂ż/∂z| per unit velocity at |z| = 1: n(β+|γ|)/x_y (sets the step limit with ẋ_max)."""
        return self._n * (self._beta + abs(self._gamma)) * self._inv_xy


Specimen = LinearSpecimen | StiffnessStepSpecimen | BoucWenSpecimen


def build_specimen(params: SpecimenParams) -> Specimen:
    """The specimen model named by ``params.kind``."""
    if params.kind in ("none", "linear"):
        return LinearSpecimen(params)
    if params.kind == "stiffness_step":
        return StiffnessStepSpecimen(params)
    if params.kind == "bouc_wen":
        return BoucWenSpecimen(params)
    raise ConfigError(f"expected one of {', '.join(SPECIMEN_KINDS)}, got {params.kind!r}",
                      key="specimen.kind")
