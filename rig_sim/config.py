"""Rig simulator configuration: one frozen dataclass tree loaded strictly from a TOML file.

Each component's parameter table is that component's own parameter class (so a component built in
code and one built from a file get the same checks). ``RigConfig.validate`` adds the cross-field
rules: stroke limit inside the cylinder stroke, supply-loss threshold below the supply, and an
internal step small enough for the explicit integrator with these parameters.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from rig_sim.components.cylinder import CylinderParams
from rig_sim.components.servo_valve import ServoValveParams
from rig_sim.components.specimen import SpecimenParams
from rig_sim.components.transducer import LoadCellParams, TransducerParams
from rig_sim.components.ui_converter import UIConverterParams
from rths_common import tomlconfig
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_RIG_PATH = DATA_DIR / "default_rig.toml"
BENCHMARK_RIG_PATH = DATA_DIR / "benchmark_rig.toml"

PLANT_KINDS = ("hydraulic", "benchmark")

# |λ·dt| bound used for the explicit RK4 step (its real-axis stability limit is 2.785, the
# imaginary-axis one 2.828); the oil column must also be resolved accurately (ω·dt ≤ 1).
RK4_STIFFNESS_LIMIT = 2.0
OIL_COLUMN_OMEGA_DT_LIMIT = 1.0


@dataclass(frozen=True)
class ProfileParams:
    """``[profile]``: which plant model runs."""

    kind: str = param("hydraulic", choices=PLANT_KINDS,
                      doc="hydraulic (component model) or benchmark (vRTHS transfer function)")
    name: str = param("default", doc="free text shown in status and run folders")


@dataclass(frozen=True)
class BenchmarkParams:
    """``[benchmark]``: the vRTHS benchmark control plant (Silva et al. 2020; literature §1.2).

    ``G_p = g·a1β0 / ((s² + β1 s + β2)((s + a3)(m s² + c s + k) + a2 s) + a1β0)``,
    ``c = 2ζ√(k m)``. The ``*_sigma_*`` keys are the published 1σ of the perturbed runs.
    """

    dc_gain: float = param(1.0261, gt=0, le=10.0, doc="calibration gain g")
    a1_beta0_n_per_m_s3: float = param(2.1283e13, unit="N/(m s3)", gt=0, le=1e18,
                                       doc="valve flow gain x inner-loop gain")
    a2_n_per_m: float = param(4.2297e6, unit="N/m", ge=0, le=1e12, doc="oil-column stiffness 2 beta A^2/V")
    a3_per_s: float = param(3.3, unit="1/s", gt=0, le=1e5, doc="flow-pressure term 2 beta k_c/V")
    a3_sigma_per_s: float = param(1.3, unit="1/s", ge=0, le=1e5)
    beta1_per_s: float = param(425.0, unit="1/s", gt=0, le=1e6, doc="valve 2 zeta omega")
    beta1_sigma_per_s: float = param(3.3, unit="1/s", ge=0, le=1e6)
    beta2_per_s2: float = param(9.9976e4, unit="1/s2", gt=0, le=1e10, doc="valve omega^2")
    beta2_sigma_per_s2: float = param(3.3e3, unit="1/s2", ge=0, le=1e10)
    mass_kg: float = param(29.13, unit="kg", gt=0, le=1e6, doc="specimen + moving mass m_e")
    stiffness_n_per_m: float = param(1.19e6, unit="N/m", gt=0, le=1e12, doc="specimen stiffness k_e")
    stiffness_sigma_n_per_m: float = param(5.0e4, unit="N/m", ge=0, le=1e12)
    damping_ratio: float = param(0.0097, ge=0, le=2.0, doc="specimen damping ratio zeta_e")
    disp_noise_rms_m: float = param(1.6e-5, unit="m", ge=0, le=0.1, doc="measurement noise (0.016 mm)")
    force_noise_rms_n: float = param(2.18, unit="N", ge=0, le=1e6, doc="measurement noise (2.18 N)")
    command_gain_v_per_m: float = param(100.0, unit="V/m", gt=0, le=1e6,
                                        doc="command volts per metre: u_m = valve_v / command_gain")
    perturbation_seed: int | None = param(None, ge=0,
                                          doc="draw a3, beta1, beta2, k_e from N(nominal, sigma) "
                                              "with this seed; leave out for the nominal plant")


@dataclass(frozen=True)
class SafetyParams:
    """``[safety]``: limits enforced by the rig node (the node reads them; the plant does not)."""

    watchdog_timeout_s: float = param(0.1, unit="s", gt=0, le=10.0,
                                      doc="no valid command for this long -> valve null, FAULT (the "
                                          "valve is already at null after valve_hold_s; this is when "
                                          "the rig gives up on the controller)")
    valve_hold_s: float | None = param(None, unit="s", ge=0, le=10.0,
                                       doc="no valid command for this long -> valve null, the rig stays "
                                           "RUNNING (a CAN output module's output timeout: a held valve "
                                           "command moves the piston on at its velocity); must exceed the "
                                           "command period; 0 = hold until the watchdog. Default 0.003 "
                                           "for kind hydraulic, 0 for kind benchmark (its command is a "
                                           "position set-point: null there means 'go to 0')")
    stroke_limit_m: float = param(0.09, unit="m", gt=0, le=10.0,
                                  doc="|disp| beyond this -> FAULT (inside the mechanical stroke)")
    force_limit_n: float = param(40.0e3, unit="N", gt=0, le=1e9, doc="|force| beyond this -> FAULT")
    min_supply_pressure_pa: float = param(15.0e6, unit="Pa", ge=0, le=1e8,
                                          doc="supply below this -> FAULT (supply loss)")


@dataclass(frozen=True)
class SimParams:
    """``[sim]``: integration settings."""

    internal_step_s: float = param(1.0e-4, unit="s", gt=0, le=1.0e-3,
                                   doc="fixed internal step of the physics (command held between frames)")
    seed: int = param(0, ge=0, doc="seed of the measurement noise streams")


@dataclass(frozen=True)
class RigConfig:
    """The whole rig simulator configuration (one TOML file per rig)."""

    profile: ProfileParams = dataclasses.field(default_factory=ProfileParams)
    ui_converter: UIConverterParams = dataclasses.field(default_factory=UIConverterParams)
    servo_valve: ServoValveParams = dataclasses.field(default_factory=ServoValveParams)
    cylinder: CylinderParams = dataclasses.field(default_factory=CylinderParams)
    specimen: SpecimenParams = dataclasses.field(default_factory=SpecimenParams)
    transducer: TransducerParams = dataclasses.field(default_factory=TransducerParams)
    load_cell: LoadCellParams = dataclasses.field(default_factory=LoadCellParams)
    benchmark: BenchmarkParams = dataclasses.field(default_factory=BenchmarkParams)
    safety: SafetyParams = dataclasses.field(default_factory=SafetyParams)
    sim: SimParams = dataclasses.field(default_factory=SimParams)

    def validate(self) -> None:
        cyl = self.cylinder
        if self.profile.kind == "benchmark" and self.safety.valve_hold_s:
            raise ConfigError(f"expected valve_hold_s 0 (or left out) for kind 'benchmark': its command is "
                              f"a position set-point, and a null command would drive the actuator to 0 m; "
                              f"got {self.safety.valve_hold_s:g}", key="safety.valve_hold_s")
        if self.profile.kind == "hydraulic":
            if not self.safety.stroke_limit_m < cyl.half_stroke_m:
                raise ConfigError(f"expected stroke_limit_m < cylinder.stroke_m/2 = {cyl.half_stroke_m:g} m "
                                  f"(inside the end stops), got {self.safety.stroke_limit_m:g}",
                                  key="safety.stroke_limit_m")
            if not self.safety.min_supply_pressure_pa < cyl.supply_pressure_pa:
                raise ConfigError(f"expected min_supply_pressure_pa < cylinder.supply_pressure_pa = "
                                  f"{cyl.supply_pressure_pa:g} Pa, got {self.safety.min_supply_pressure_pa:g}",
                                  key="safety.min_supply_pressure_pa")
            dt_max, why = max_internal_step_s(self)
            if not self.sim.internal_step_s <= dt_max:
                raise ConfigError(f"expected internal_step_s <= {dt_max:.3g} s for these parameters "
                                  f"(limited by {why}), got {self.sim.internal_step_s:g}",
                                  key="sim.internal_step_s")


#: Valve hold of a hydraulic rig when its file does not set one: two missed periods at 1 kHz.
DEFAULT_VALVE_HOLD_S = 0.003


def valve_hold_s(config: RigConfig) -> float:
    """The rig's valve hold time (``[safety] valve_hold_s``, or the profile's default; 0 = off)."""
    if config.safety.valve_hold_s is not None:
        return config.safety.valve_hold_s
    return DEFAULT_VALVE_HOLD_S if config.profile.kind == "hydraulic" else 0.0


def max_internal_step_s(config: RigConfig) -> tuple[float, str]:
    """Largest internal step the explicit RK4 integrator takes safely, and what limits it.

    Bounds (|λ|·dt ≤ 2 for the stiff real modes, ω·dt ≤ 1 for the oil column):

    * orifice: ``λ = β/V_0,min · K_v(1 + 2l)/√Δp_t`` (regularized land at full opening, zero drop);
    * friction: ``λ = (c + F_c/v_s + c_s)/m`` (tanh slope at zero velocity);
    * oil column at the stiffest position (piston at a stop): ``ω² = (βA²(1/V_0 + 1/(V_0 + A·S)) + k_s)/m``;
    * Bouc–Wen: ``λ = n(β+|γ|)/x_y · v_max`` with ``v_max = Q_max/A``.
    """
    cyl, valve, spec = config.cylinder, config.servo_valve, config.specimen
    kv = valve.flow_coefficient
    m_spec = 0.0 if spec.kind == "none" else spec.mass_kg
    k_spec = 0.0 if spec.kind == "none" else max(spec.stiffness_n_per_m,
                                                 spec.step_stiffness_n_per_m if spec.kind == "stiffness_step"
                                                 else 0.0)
    c_spec = 0.0 if spec.kind == "none" else spec.damping_n_s_per_m
    m = cyl.moving_mass_kg + m_spec
    v0 = min(cyl.dead_volume_a_m3, cyl.dead_volume_b_m3)
    lam_orifice = (cyl.bulk_modulus_pa / v0 * kv * (1.0 + 2.0 * valve.null_leak_frac)
                   / math.sqrt(valve.transition_pressure_pa))
    lam_friction = (cyl.viscous_friction_n_s_per_m + cyl.coulomb_friction_n / cyl.coulomb_velocity_m_per_s
                    + c_spec) / m
    k_oil = cyl.bulk_modulus_pa * cyl.piston_area_m2 ** 2 * (
        1.0 / v0 + 1.0 / (v0 + cyl.piston_area_m2 * cyl.stroke_m))
    omega = math.sqrt((k_oil + k_spec) / m)
    def bound(lam: float) -> float:
        return RK4_STIFFNESS_LIMIT / lam if lam > 0 else math.inf

    limits = [(bound(lam_orifice), "the orifice law: raise servo_valve.transition_pressure_pa"
               " or cylinder dead volumes"),
              (bound(lam_friction), "friction: raise cylinder.coulomb_velocity_m_per_s"),
              (OIL_COLUMN_OMEGA_DT_LIMIT / omega, "the oil-column frequency at the end stop")]
    if spec.kind == "bouc_wen":
        v_max = kv * math.sqrt(0.5 * (cyl.supply_pressure_pa - cyl.return_pressure_pa)) / cyl.piston_area_m2
        lam_bw = spec.bouc_wen_exponent * (spec.bouc_wen_beta + abs(spec.bouc_wen_gamma)) \
            / spec.bouc_wen_yield_disp_m * v_max
        limits.append((bound(lam_bw), "the Bouc-Wen yield displacement"))
    return min(limits)


def load_rig_config(path: str | Path, *, overrides: dict | None = None) -> RigConfig:
    """Load and validate a rig TOML file (errors name the key, the file and the allowed range)."""
    return tomlconfig.load(RigConfig, path, overrides=overrides)


def default_rig_config() -> RigConfig:
    """The shipped default rig (``rig_sim/data/default_rig.toml``)."""
    return load_rig_config(DEFAULT_RIG_PATH)


def benchmark_rig_config() -> RigConfig:
    """The shipped vRTHS benchmark profile (``rig_sim/data/benchmark_rig.toml``)."""
    return load_rig_config(BENCHMARK_RIG_PATH)


def shipped_rig_paths() -> list[Path]:
    """Every TOML file shipped in ``rig_sim/data``."""
    return sorted(DATA_DIR.glob("*.toml"))
