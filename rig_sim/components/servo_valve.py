"""Servo valve: second-order spool dynamics and a critically centred 4-way orifice bridge.

Pure numerical core: no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rig_sim.components._check import validated
from rig_sim.components._lti import second_order_zoh
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param


@dataclass(frozen=True)
class ServoValveParams:
    """Parameters of the servo valve (TOML table ``[servo_valve]``)."""

    rated_current_a: float = param(10.0e-3, unit="A", gt=0, le=10.0,
                                   doc="coil current that opens the spool fully (normalizes the spool)")
    natural_frequency_hz: float = param(120.0, unit="Hz", gt=1.0, le=2000.0,
                                        doc="spool second-order natural frequency")
    damping_ratio: float = param(0.7, gt=0.05, le=5.0, doc="spool damping ratio")
    rated_flow_m3_per_s: float = param(1.05e-3, unit="m3/s", gt=0, le=1.0,
                                       doc="flow at full opening and the rated total valve drop "
                                           "(63 L/min = 1.05e-3 m3/s)")
    rated_pressure_drop_pa: float = param(7.0e6, unit="Pa", gt=1.0e5, le=1.0e8,
                                          doc="total valve pressure drop at rated flow (half per land)")
    overlap_frac: float = param(0.0, ge=0.0, lt=0.5,
                                doc="spool overlap as a fraction of full opening (dead band)")
    null_leak_frac: float = param(0.0, ge=0.0, le=0.1,
                                  doc="leakage of each land as an equivalent opening (fraction of full)")
    transition_pressure_pa: float = param(1.0e5, unit="Pa", gt=0, le=2.0e6,
                                          doc="land drop below which the sqrt law turns laminar "
                                              "(numerical regularization; keep << supply)")

    def validate(self) -> None:
        if self.transition_pressure_pa >= 0.5 * self.rated_pressure_drop_pa:
            raise ConfigError(f"expected transition_pressure_pa < rated_pressure_drop_pa/2 = "
                              f"{0.5 * self.rated_pressure_drop_pa:g} Pa, got "
                              f"{self.transition_pressure_pa:g}", key="transition_pressure_pa")

    @property
    def flow_coefficient(self) -> float:
        """K_v = Q_rated / sqrt(Δp_rated / 2) in m³/(s·√Pa)."""
        return self.rated_flow_m3_per_s / math.sqrt(0.5 * self.rated_pressure_drop_pa)


class ServoValve:
    """Spool dynamics (exact ZOH, second order) and the orifice flows into the two chambers.

    Parameters
    ----------
    params:
        Valve parameters.
    dt_s:
        Internal step of the plant.

    Notes
    -----
    Spool, normalized so that ``x_v = ±1`` is full opening (literature §5.1):

    .. math:: \\ddot x_v + 2\\zeta_v\\omega_v \\dot x_v + \\omega_v^2 x_v = \\omega_v^2\\, i/i_{rated}

    discretized exactly with the current held over the step (the U/I converter supplies the mean
    current of the step). The spool stops mechanically at ``|x_v| = 1``.

    Orifice bridge (4 lands, critically centred, optional overlap ``o`` and leak opening ``l``):
    effective opening ``x_e = sign(x_v) max(|x_v| − o, 0)``; land openings
    ``a_PA = a_BT = max(x_e, 0) + l`` and ``a_AT = a_PB = max(−x_e, 0) + l``; flows *into* the
    chambers

    .. math:: Q_A = K_v [a_{PA}\\, g(p_s − p_A) − a_{AT}\\, g(p_A − p_r)], \\quad
              Q_B = K_v [a_{PB}\\, g(p_s − p_B) − a_{BT}\\, g(p_B − p_r)]

    with ``K_v = Q_rated/√(Δp_rated/2)`` and ``g(Δp) = Δp (Δp² + Δp_t²)^{−1/4}``, which is
    ``sign(Δp)√|Δp|`` for ``|Δp| ≫ Δp_t`` and laminar (finite slope ``1/√Δp_t``) near zero; the
    regularization bounds the stiffness of the chamber equations so an explicit integrator stays
    stable. With ``o = l = 0`` this is exactly Merritt's sign-dependent pair of equations.
    """

    __slots__ = ("params", "dt_s", "k_v", "_phi", "_gamma", "_dpt2", "_overlap", "_leak",
                 "_inv_i_rated", "spool_norm", "spool_rate_per_s")

    def __init__(self, params: ServoValveParams, dt_s: float):
        self.params = validated(params, ServoValveParams, "servo_valve")
        if not dt_s > 0:
            raise ValueError(f"expected dt_s > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)
        self.k_v = params.flow_coefficient
        self._dpt2 = params.transition_pressure_pa ** 2
        self._overlap = params.overlap_frac
        self._leak = params.null_leak_frac
        self._inv_i_rated = 1.0 / params.rated_current_a
        w = 2.0 * math.pi * params.natural_frequency_hz
        z = params.damping_ratio
        self._phi, self._gamma = second_order_zoh(w, z, self.dt_s)
        self.spool_norm = 0.0
        self.spool_rate_per_s = 0.0

    def reset(self) -> None:
        """Initial rest: spool centred and still."""
        self.spool_norm = 0.0
        self.spool_rate_per_s = 0.0

    def step(self, current_a: float) -> float:
        """Advance the spool one step with ``current_a`` held; return the new spool position."""
        (p11, p12), (p21, p22) = self._phi
        g1, g2 = self._gamma
        u = current_a * self._inv_i_rated
        x, v = self.spool_norm, self.spool_rate_per_s
        x, v = p11 * x + p12 * v + g1 * u, p21 * x + p22 * v + g2 * u
        if x > 1.0:
            x = 1.0
            if v > 0.0:
                v = 0.0
        elif x < -1.0:
            x = -1.0
            if v < 0.0:
                v = 0.0
        self.spool_norm, self.spool_rate_per_s = x, v
        return x

    def orifice(self, dp_pa: float) -> float:
        """g(Δp): regularized signed square root (√Pa)."""
        return dp_pa / math.sqrt(math.sqrt(dp_pa * dp_pa + self._dpt2))

    def flows(self, spool_norm: float, p_a_pa: float, p_b_pa: float, supply_pa: float,
              return_pa: float) -> tuple[float, float]:
        """Flows into chambers A and B (m³/s) at the given spool position and pressures."""
        o = self._overlap
        if spool_norm > o:
            xe = spool_norm - o
            a_pa = xe + self._leak
            a_at = self._leak
        elif spool_norm < -o:
            xe = -spool_norm - o
            a_pa = self._leak
            a_at = xe + self._leak
        else:
            a_pa = a_at = self._leak
        dpt2 = self._dpt2
        sqrt = math.sqrt
        d = supply_pa - p_a_pa
        g_pa = d / sqrt(sqrt(d * d + dpt2))
        d = p_a_pa - return_pa
        g_at = d / sqrt(sqrt(d * d + dpt2))
        d = supply_pa - p_b_pa
        g_pb = d / sqrt(sqrt(d * d + dpt2))
        d = p_b_pa - return_pa
        g_bt = d / sqrt(sqrt(d * d + dpt2))
        k = self.k_v
        # a_PB = a_AT and a_BT = a_PA (symmetric bridge)
        return k * (a_pa * g_pa - a_at * g_at), k * (a_at * g_pb - a_pa * g_bt)

    def max_flow_slope_m3_per_s_pa(self) -> float:
        """Largest |∂Q/∂p| of one chamber (full opening, zero land drop): sets the step limit."""
        return self.k_v * (1.0 + 2.0 * self._leak) / math.sqrt(self.params.transition_pressure_pa)

