"""The displacement-control law: command displacement and measurement in, valve volts out.

Three laws, chosen by name in the test or rig configuration (``[control] law = "..."``):

``"pid"``
    the PID inner loop alone;
``"mcs_pid"``
    the seed's layout (Nguyen & Dorka §3): PID inner loop plus Stoten's MCS outer adaptive loop,
    ``u = sat(u_PID + K x + K_R r)``, with the saturation seen by both parts (anti-windup);
``"direct"``
    no feedback, ``u = sat(G_x · command_m)``: for plants with their own inner loop (the vRTHS benchmark
    plant takes its command in "V ≈ m" with the loop inside the transfer function).

Pure numerical core: no I/O, no clocks, no logging.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from controller.control.mcs import MCS
from controller.control.pid import ANTI_WINDUP, PID
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param

#: Law names accepted by :class:`ControlConfig` ``law``.
LAWS = ("pid", "mcs_pid", "direct")

#: Keys of :meth:`DisplacementLaw.diagnostics`, always all present (0.0 where a part is absent).
DIAGNOSTIC_KEYS = ("u_pid_v", "u_mcs_v", "K", "K_vel", "K_R", "saturated", "dp_gain")


@dataclass(frozen=True)
class PidConfig:
    """PID inner-loop gains (parallel form, on the error in transducer volts)."""

    kp_v_per_v: float = param(8.0, unit="V/V", ge=0.0, le=1000.0,
                              doc="proportional gain; 8 V/V at 100 V/m gives the rig's 12-16 ms lag")
    ki_per_s: float = param(0.0, unit="1/s", ge=0.0, doc="integral gain (0 = none)")
    kd_s: float = param(0.0, unit="s", ge=0.0, doc="derivative gain on the measurement (0 = none)")
    derivative_filter_s: float = param(0.0005, unit="s", ge=0.0,
                                       doc="first-order derivative filter time constant")
    anti_windup: str = param("clamp", choices=ANTI_WINDUP, doc="integrator anti-windup strategy")
    tracking_time_s: float | None = param(None, unit="s", gt=0.0,
                                          doc="back-calculation tracking time (default from Ti, Td)")


@dataclass(frozen=True)
class McsConfig:
    """MCS outer-loop parameters (signals in transducer volts)."""

    alpha_per_v2_s: float = param(100.0, unit="1/(V^2 s)", gt=0.0, doc="integral adaptive weight α")
    beta_per_v2: float | None = param(None, unit="1/V^2", ge=0.0,
                                      doc="proportional adaptive weight β (default α/10, i.e. 0.1 s·α)")
    model_order: int = param(1, choices=(1, 2), doc="order of the reference model")
    model_time_constant_s: float = param(0.005, unit="s", gt=0.0, doc="first-order model τ_m")
    model_frequency_hz: float = param(30.0, unit="Hz", gt=0.0, doc="second-order model frequency")
    model_damping: float = param(1.0, gt=0.0, doc="second-order model damping ratio")
    velocity_weight_s: float | None = param(None, unit="s", gt=0.0,
                                            doc="second-order output-error weight c_v (default 1/(ζω))")
    velocity_filter_s: float = param(0.002, unit="s", ge=0.0,
                                     doc="filter on the measured velocity (second-order model)")
    gain_limit_v_per_v: float = param(4.0, unit="V/V", gt=0.0, doc="bound on |K| and |K_R|")
    leakage_per_s: float = param(0.05, unit="1/s", ge=0.0, doc="σ-leakage of the integral gains")
    normalization_v: float = param(1.0, unit="V", ge=0.0,
                                   doc="normalized adaptation: α, β / (1 + (x²+r²)/v_n²); 0 = off")


@dataclass(frozen=True)
class DeltaPConfig:
    """Load-pressure ("delta-P") compensation of the valve command (TOML table ``[control.delta_p]``).

    A critically centred servo valve meters flow through a land whose pressure drop depends on the
    load: with load pressure p_L = F/A and Δp_s = p_s − p_r, the flow gain is √(1 − p_L/Δp_s) of the
    unloaded one when the spool opens towards the loaded chamber (extending against a compressive
    load) and √(1 + p_L/Δp_s) the other way. Under an 18 kN specimen force on the default rig (p_L
    9 MPa) the loop gain therefore changes by −25 % / +20 % with the direction of motion, and the
    tracking error in a record's strong phase is that nonlinearity, which no linear compensator
    removes. Dividing the command by the same square root (what commercial servo controllers call
    delta-P compensation) restores the unloaded gain; F is the load-cell force of the same cycle.
    """

    enabled: bool = param(False, doc="divide the valve command by the valve's load-pressure gain factor")
    piston_area_m2: float = param(2.0e-3, unit="m^2", gt=0.0, doc="piston area A (p_L = F/A)")
    supply_pressure_pa: float = param(21.0e6, unit="Pa", gt=0.0, doc="supply pressure p_s")
    return_pressure_pa: float = param(0.3e6, unit="Pa", ge=0.0, doc="return pressure p_r")
    force_sign: int = param(1, choices=(1, -1),
                            doc="+1 if a positive load-cell force needs a positive load pressure (the "
                                "rig simulator's convention: extending against the specimen)")
    min_ratio: float = param(0.1, gt=0.0, le=1.0,
                             doc="floor of 1 ∓ p_L/Δp_s, so the command is amplified at most "
                                 "1/√min_ratio (near the stall force the correction would diverge)")

    def validate(self) -> None:
        if not self.supply_pressure_pa > self.return_pressure_pa:
            raise ConfigError(f"expected supply_pressure_pa > return_pressure_pa, got "
                              f"{self.supply_pressure_pa:g} <= {self.return_pressure_pa:g} Pa",
                              key="supply_pressure_pa")


def delta_p_gain(valve_v: float, force_n: float, cfg: DeltaPConfig) -> float:
    """1/√(1 − sgn(u)·p_L/Δp_s) for a command u and load-cell force F (p_L = sign·F/A), floored."""
    p_load = cfg.force_sign * force_n / cfg.piston_area_m2
    ratio = 1.0 - math.copysign(1.0, valve_v) * p_load / (cfg.supply_pressure_pa - cfg.return_pressure_pa)
    return 1.0 / math.sqrt(max(ratio, cfg.min_ratio))


@dataclass(frozen=True)
class ControlConfig:
    """The displacement-control law and its parameters (TOML table ``[control]``)."""

    law: str = param("mcs_pid", choices=LAWS, doc="pid, mcs_pid (seed) or direct (no feedback)")
    transducer_gain_v_per_m: float = param(100.0, unit="V/m", gt=0.0,
                                           doc="displacement transducer gain: the controller's volts")
    output_limit_v: float = param(10.0, unit="V", gt=0.0, le=10.0, doc="valve command limit ±")
    pid: PidConfig = dataclasses.field(default_factory=PidConfig)
    mcs: McsConfig = dataclasses.field(default_factory=McsConfig)
    delta_p: DeltaPConfig = dataclasses.field(default_factory=DeltaPConfig)

    def validate(self) -> None:
        """Cross-field rules (raise :class:`ConfigError` naming the key)."""
        if self.law == "direct" and self.delta_p.enabled:
            raise ConfigError("delta_p compensation needs a valve command (law 'pid' or 'mcs_pid'); law "
                              "'direct' drives a plant with its own inner loop", key="delta_p.enabled")
        m = self.mcs
        if m.model_order == 2 and m.velocity_weight_s is not None:
            cv_min = 1.0 / (2.0 * m.model_damping * 2.0 * math.pi * m.model_frequency_hz)
            if not m.velocity_weight_s > cv_min:
                raise ConfigError(f"expected velocity_weight_s > 1/(2 zeta w) = {cv_min:.6g} s, got "
                                  f"{m.velocity_weight_s!r}", key="mcs.velocity_weight_s")
        if self.law == "pid" and self.pid.kp_v_per_v == 0.0 and self.pid.ki_per_s == 0.0:
            raise ConfigError("law 'pid' with kp_v_per_v = 0 and ki_per_s = 0 has no feedback; "
                              "expected a positive gain", key="pid.kp_v_per_v")


class DisplacementLaw:
    """Command displacement [m] and measured displacement [m] in, valve command [V] out.

    Parameters
    ----------
    config:
        The law and its parameters.
    dt_s:
        Controller period [s].

    Notes
    -----
    With G_x the transducer gain, r = G_x·command_m, x = G_x·measured_m (volts)::

        pid:      u = sat(u_PID(r, x))
        mcs_pid:  u = sat(u_PID(r, x) + K(k) x + K_R(k) r)        (MCS: see controller.control.mcs)
        direct:   u = sat(r)

    With ``[control.delta_p] enabled``, the valve command of ``pid``/``mcs_pid`` is then divided by the
    valve's load-pressure gain factor: u ← sat(u / √(1 − sgn(u) p_L/Δp_s)), p_L from the load-cell
    force of the cycle (:func:`delta_p_gain`). The PID's anti-windup sees the command before this
    factor; with the P law there is no integrator to wind up.

    Anti-windup in ``mcs_pid``: the PID gets the MCS part as feedforward, so it saturates and clamps
    its integrator on the total in the same cycle; the MCS gets the sign of the previous cycle's
    saturation and freezes its integral adaptation in that direction (one period late, because the
    MCS output is needed before the total is known; one period of adaptation is α T |y_e x|, small).
    """

    def __init__(self, config: ControlConfig, dt_s: float):
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"expected dt_s > 0 s, got {dt_s!r}", key="dt_s")
        self.config = config
        self.dt_s = float(dt_s)
        self.law = config.law
        self._g = config.transducer_gain_v_per_m
        self._lim = config.output_limit_v
        self._dp = config.delta_p if config.delta_p.enabled else None
        p = config.pid
        try:
            self.pid = None if config.law == "direct" else PID(
                dt_s, kp_v_per_v=p.kp_v_per_v, ki_per_s=p.ki_per_s, kd_s=p.kd_s,
                derivative_filter_s=p.derivative_filter_s, output_limit_v=config.output_limit_v,
                transducer_gain_v_per_m=config.transducer_gain_v_per_m, anti_windup=p.anti_windup,
                tracking_time_s=p.tracking_time_s)
        except ConfigError as err:  # a rule that needs dt_s (e.g. tracking_time_s >= dt_s)
            raise err.located(key_prefix="pid") from None
        m = config.mcs
        try:
            self.mcs = None if config.law != "mcs_pid" else MCS(
                dt_s, alpha_per_v2_s=m.alpha_per_v2_s, beta_per_v2=m.beta_per_v2, model_order=m.model_order,
                model_time_constant_s=m.model_time_constant_s, model_frequency_hz=m.model_frequency_hz,
                model_damping=m.model_damping, velocity_weight_s=m.velocity_weight_s,
                velocity_filter_s=m.velocity_filter_s, gain_limit_v_per_v=m.gain_limit_v_per_v,
                leakage_per_s=m.leakage_per_s, normalization_v=m.normalization_v)
        except ConfigError as err:
            raise err.located(key_prefix="mcs") from None
        self.reset()

    def reset(self) -> None:
        """Return to initial rest (all parts)."""
        if self.pid is not None:
            self.pid.reset()
        if self.mcs is not None:
            self.mcs.reset()
        self._sat = 0
        self._u_pid = 0.0
        self._u_mcs = 0.0
        self._dp_gain = 1.0
        self.valve_v = 0.0

    def interrupted(self) -> None:
        """The next measurement is the first after a gap (a stall): the adaptive part restarts its
        reference model from it (:meth:`MCS.interrupted`); the PID has no model to restart."""
        if self.mcs is not None:
            self.mcs.interrupted()

    def step(self, command_m: float, measured_m: float, force_n: float = 0.0) -> float:
        """One period: return the saturated valve command [V].

        Displacements must be finite: the loop's safety checks reject NaN feedback before the law (a
        NaN would otherwise reach the valve and stay in the integral and adaptive states). A
        non-finite ``force_n`` only switches the delta-P factor off for that cycle.
        """
        if self.law == "direct":
            v = self._g * command_m
            lim = self._lim
            u = lim if v > lim else (-lim if v < -lim else v)
            self._sat = (v > lim) - (v < -lim)
            self.valve_v = u
            return u
        u_mcs = 0.0
        if self.mcs is not None:
            g = self._g
            u_mcs = self.mcs.step(g * command_m, g * measured_m, self._sat)
        u = self.pid.step(command_m, measured_m, u_mcs)
        self._sat = self.pid.saturation_sign
        self._u_pid = self.pid.u_pid_v
        self._u_mcs = u_mcs
        if self._dp is not None:
            gain = delta_p_gain(u, force_n, self._dp) if math.isfinite(force_n) else 1.0
            self._dp_gain = gain
            lim = self._lim
            u *= gain
            u = lim if u > lim else (-lim if u < -lim else u)
        self.valve_v = u
        return u

    def diagnostics(self) -> dict[str, float]:
        """Per-cycle telemetry of the last step, keys :data:`DIAGNOSTIC_KEYS` (all floats)."""
        mcs = self.mcs
        return {
            "u_pid_v": self._u_pid,
            "u_mcs_v": self._u_mcs,
            "K": mcs.K if mcs is not None else 0.0,
            "K_vel": mcs.K_vel if mcs is not None else 0.0,
            "K_R": mcs.K_R if mcs is not None else 0.0,
            "saturated": float(self._sat),
            "dp_gain": self._dp_gain,
        }
