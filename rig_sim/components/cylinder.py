"""Double-acting, equal-area hydraulic cylinder with chamber compliance, friction and end stops.

Pure numerical core: no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rig_sim.components._check import validated
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param


@dataclass(frozen=True)
class CylinderParams:
    """Parameters of the cylinder and its hydraulic supply (TOML table ``[cylinder]``)."""

    piston_area_m2: float = param(2.0e-3, unit="m2", gt=0, le=1.0, doc="annulus area, both sides")
    stroke_m: float = param(0.20, unit="m", gt=0, le=10.0,
                            doc="total stroke; the piston travels +/- stroke_m/2 about mid-stroke")
    dead_volume_a_m3: float = param(1.0e-4, unit="m3", gt=0, le=1.0,
                                    doc="oil volume of chamber A (valve, hoses) with the piston at its A end")
    dead_volume_b_m3: float = param(1.0e-4, unit="m3", gt=0, le=1.0,
                                    doc="oil volume of chamber B with the piston at its B end")
    bulk_modulus_pa: float = param(1.0e9, unit="Pa", gt=1.0e7, le=3.0e9,
                                   doc="effective bulk modulus of oil, hoses and entrained air")
    moving_mass_kg: float = param(80.0, unit="kg", gt=0, le=1.0e5,
                                  doc="piston + rod + load cell + fixture (the specimen mass is added)")
    viscous_friction_n_s_per_m: float = param(2000.0, unit="N s/m", ge=0, le=1.0e7,
                                              doc="viscous friction of seals and bearings")
    coulomb_friction_n: float = param(300.0, unit="N", ge=0, le=1.0e6,
                                      doc="Coulomb friction, smoothed with tanh")
    coulomb_velocity_m_per_s: float = param(1.0e-3, unit="m/s", gt=0, le=1.0,
                                            doc="velocity scale of the tanh Coulomb friction")
    internal_leakage_m3_per_s_pa: float = param(2.0e-13, unit="m3/(s Pa)", ge=0, le=1.0e-8,
                                                doc="cross-piston leakage coefficient")
    external_leakage_m3_per_s_pa: float = param(0.0, unit="m3/(s Pa)", ge=0, le=1.0e-8,
                                                doc="leakage from each chamber to drain")
    supply_pressure_pa: float = param(21.0e6, unit="Pa", gt=0, le=1.0e8, doc="supply pressure p_s")
    return_pressure_pa: float = param(0.3e6, unit="Pa", ge=0, le=1.0e7, doc="return pressure p_r")

    def validate(self) -> None:
        if not self.supply_pressure_pa > self.return_pressure_pa + 1.0e5:
            raise ConfigError(f"expected supply_pressure_pa > return_pressure_pa + 1e5 = "
                              f"{self.return_pressure_pa + 1.0e5:g} Pa, got {self.supply_pressure_pa:g}",
                              key="supply_pressure_pa")

    @property
    def half_stroke_m(self) -> float:
        return 0.5 * self.stroke_m

    @property
    def total_volume_m3(self) -> float:
        """V_t: both chambers together (independent of the piston position)."""
        return self.dead_volume_a_m3 + self.dead_volume_b_m3 + self.piston_area_m2 * self.stroke_m


class Cylinder:
    """Chamber continuity and piston motion, with end stops that hold.

    Parameters
    ----------
    params:
        Cylinder parameters.
    attached_mass_kg:
        Mass that moves rigidly with the piston beyond the load cell (the specimen's mass).

    Notes
    -----
    Position ``x`` is measured from mid-stroke, ``|x| ≤ h = stroke/2``. Chamber volumes
    ``V_A = V_{0A} + A(h + x)`` and ``V_B = V_{0B} + A(h − x)``. Continuity (literature §5.1,
    Merritt 1967), with the valve flows ``Q_A, Q_B`` *into* the chambers:

    .. math:: \\dot p_A = \\frac{\\beta}{V_A}\\big(Q_A − A\\dot x − C_{il}(p_A − p_B) − C_{el} p_A\\big),\\quad
              \\dot p_B = \\frac{\\beta}{V_B}\\big(Q_B + A\\dot x + C_{il}(p_A − p_B) − C_{el} p_B\\big)

    Piston, with total mass ``m = m_{cyl} + m_{attached}`` and external (specimen) force ``F_s``:

    .. math:: m\\ddot x = A(p_A − p_B) − c\\dot x − F_c\\tanh(\\dot x/v_s) − F_s

    End stops are unilateral constraints: at ``x ≥ h`` with ``ẋ ≥ 0`` the piston is held
    (``ẋ`` used in the equations is 0 and ``ẍ = min(ẍ, 0)``), likewise at ``−h``; the plant projects
    the state back onto ``|x| ≤ h`` after each step (inelastic impact). So a blocked piston is
    simply one driven against a stop.
    """

    __slots__ = ("params", "attached_mass_kg", "mass_kg", "_inv_m", "_area", "_beta", "_v0a", "_v0b",
                 "_h", "_c", "_fc", "_inv_vs", "_cil", "_cel")

    def __init__(self, params: CylinderParams, attached_mass_kg: float = 0.0):
        self.params = validated(params, CylinderParams, "cylinder")
        if not attached_mass_kg >= 0:
            raise ValueError(f"expected attached_mass_kg >= 0, got {attached_mass_kg!r}")
        self.attached_mass_kg = float(attached_mass_kg)
        self.mass_kg = params.moving_mass_kg + self.attached_mass_kg
        self._inv_m = 1.0 / self.mass_kg
        self._area = params.piston_area_m2
        self._beta = params.bulk_modulus_pa
        self._h = params.half_stroke_m
        self._v0a = params.dead_volume_a_m3 + params.piston_area_m2 * self._h
        self._v0b = params.dead_volume_b_m3 + params.piston_area_m2 * self._h
        self._c = params.viscous_friction_n_s_per_m
        self._fc = params.coulomb_friction_n
        self._inv_vs = 1.0 / params.coulomb_velocity_m_per_s
        self._cil = params.internal_leakage_m3_per_s_pa
        self._cel = params.external_leakage_m3_per_s_pa

    @property
    def half_stroke_m(self) -> float:
        return self._h

    def chamber_volumes_m3(self, disp_m: float) -> tuple[float, float]:
        """(V_A, V_B) at piston position ``disp_m``."""
        a = self._area
        return self._v0a + a * disp_m, self._v0b - a * disp_m

    def friction_n(self, vel_m_per_s: float) -> float:
        """Viscous + smooth Coulomb friction force (opposes motion)."""
        return self._c * vel_m_per_s + self._fc * math.tanh(vel_m_per_s * self._inv_vs)

    def rates(self, p_a_pa: float, p_b_pa: float, disp_m: float, vel_m_per_s: float,
              q_a_m3_per_s: float, q_b_m3_per_s: float,
              load_n: float) -> tuple[float, float, float, float]:
        """Time derivatives ``(ẋ, ẍ, ṗ_A, ṗ_B)``; ``load_n`` is the specimen force on the rod."""
        a = self._area
        v = vel_m_per_s
        acc = (a * (p_a_pa - p_b_pa) - self._c * v - self._fc * math.tanh(v * self._inv_vs)
               - load_n) * self._inv_m
        h = self._h
        if disp_m >= h and v >= 0.0:
            v = 0.0
            if acc > 0.0:
                acc = 0.0
        elif disp_m <= -h and v <= 0.0:
            v = 0.0
            if acc < 0.0:
                acc = 0.0
        q_int = self._cil * (p_a_pa - p_b_pa)
        cel = self._cel
        av = a * v
        dpa = self._beta / (self._v0a + a * disp_m) * (q_a_m3_per_s - av - q_int - cel * p_a_pa)
        dpb = self._beta / (self._v0b - a * disp_m) * (q_b_m3_per_s + av + q_int - cel * p_b_pa)
        return v, acc, dpa, dpb

    def project(self, disp_m: float, vel_m_per_s: float) -> tuple[float, float]:
        """Put a state that overshot a stop back on it, with the velocity into the stop removed."""
        h = self._h
        if disp_m > h:
            return h, (vel_m_per_s if vel_m_per_s < 0.0 else 0.0)
        if disp_m < -h:
            return -h, (vel_m_per_s if vel_m_per_s > 0.0 else 0.0)
        return disp_m, vel_m_per_s

    def hydraulic_stiffness_n_per_m(self, disp_m: float = 0.0) -> float:
        """Oil-column stiffness βA²(1/V_A + 1/V_B) at ``disp_m`` (= 4βA²/V_t at mid-stroke, equal V0)."""
        va, vb = self.chamber_volumes_m3(disp_m)
        return self._beta * self._area ** 2 * (1.0 / va + 1.0 / vb)

    def max_pressure_rate_gain_per_m3(self) -> float:
        """β / V_min: the largest ṗ per m³/s of flow (smallest chamber, piston at a stop)."""
        p = self.params
        return self._beta / min(p.dead_volume_a_m3, p.dead_volume_b_m3)
