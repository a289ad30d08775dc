"""Derived figures of a rig configuration (for ``rig-sim describe``): linearized analysis only.

Formulas (``reference/rths_literature.md`` §5.1–5.2, Merritt 1967):

* oil-column stiffness at mid-stroke ``k_h = βA²(1/V_A + 1/V_B)`` (= ``4βA²/V_t`` for equal
  chambers); hydraulic natural frequency ``f_h = √((k_h + k_s)/m)/2π`` with ``m`` the moving mass
  plus the specimen mass;
* flow gain at null ``K_q = K_v √((p_s − p_r)/2)``; max flow (unloaded, full opening)
  ``Q_max = K_v √((p_s − p_r)/2)``; max velocity ``Q_max/A``; max force ``A(p_s − p_r)``;
* valve bandwidth: the −90° frequency of the spool (= its natural frequency) and of U/I + spool;
* P-loop lag: velocity gain ``K_vel = K_p K_x G_amp K_ui/i_rated · K_q/A · k_h/(k_h + k_s)`` (the last
  factor is the flow taken by compressing the oil against the specimen spring); the low-frequency
  delay of a P loop around an integrator is ``1/K_vel`` — lags inside the loop do not add at DC.
"""
from __future__ import annotations

import math

from rig_sim.benchmark_plant import benchmark_frequency_response
from rig_sim.components.cylinder import Cylinder
from rig_sim.config import RigConfig


def _neg90_frequency_hz(tau_s: float, f_n_hz: float, zeta: float) -> float:
    """Frequency where a first-order lag τ in series with a 2nd-order (f_n, ζ) reaches −90°."""
    def phase(f: float) -> float:
        w = 2 * math.pi * f
        wn = 2 * math.pi * f_n_hz
        return math.atan(w * tau_s) + math.atan2(2 * zeta * w * wn, wn * wn - w * w)

    lo, hi = 1e-3, f_n_hz
    for _ in range(100):  # bisection: phase is monotonic in f
        mid = 0.5 * (lo + hi)
        if phase(mid) < 0.5 * math.pi:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def derived_figures(config: RigConfig, kp_v_per_v: float = 8.0, rate_hz: float = 1000.0) -> dict[str, float]:
    """Figures an engineer checks before running a rig, as a flat dict (SI units in the keys).

    Parameters
    ----------
    config:
        Rig configuration (hydraulic profile; for the benchmark profile the benchmark's own figures).
    kp_v_per_v, rate_hz:
        Proportional gain and rate of the displacement loop used for the lag estimate.
    """
    if config.profile.kind == "benchmark":
        return _benchmark_figures(config)
    cyl, valve, spec, ui, xd = (config.cylinder, config.servo_valve, config.specimen,
                                config.ui_converter, config.transducer)
    m_spec = 0.0 if spec.kind == "none" else spec.mass_kg
    k_spec = 0.0 if spec.kind == "none" else spec.stiffness_n_per_m
    mass = cyl.moving_mass_kg + m_spec
    k_h = Cylinder(cyl).hydraulic_stiffness_n_per_m(0.0)
    f_h = math.sqrt((k_h + k_spec) / mass) / (2 * math.pi)
    f_h_unloaded = math.sqrt(k_h / mass) / (2 * math.pi)
    kv = valve.flow_coefficient
    dp = cyl.supply_pressure_pa - cyl.return_pressure_pa
    q_max = kv * math.sqrt(0.5 * dp)
    kq = q_max  # per unit normalized spool at null, no load
    k_x = xd.gain_v_per_m * xd.amplifier_gain
    k_vel = (kp_v_per_v * k_x * ui.gain_a_per_v / valve.rated_current_a * kq / cyl.piston_area_m2
             * k_h / (k_h + k_spec))
    period = 1.0 / rate_hz
    zeta_h = (cyl.viscous_friction_n_s_per_m + (0.0 if spec.kind == "none" else spec.damping_n_s_per_m)) \
        / (2.0 * math.sqrt((k_h + k_spec) * mass)) \
        + cyl.internal_leakage_m3_per_s_pa / cyl.piston_area_m2 * math.sqrt(cyl.bulk_modulus_pa * mass
                                                                           / cyl.total_volume_m3)
    return {
        "hydraulic_natural_frequency_hz": f_h,
        "hydraulic_natural_frequency_unloaded_hz": f_h_unloaded,
        "oil_column_stiffness_n_per_m": k_h,
        "hydraulic_damping_ratio": zeta_h,
        "moving_mass_kg": mass,
        "max_flow_m3_per_s": q_max,
        "max_velocity_m_per_s": q_max / cyl.piston_area_m2,
        "max_force_n": cyl.piston_area_m2 * dp,
        "flow_gain_m3_per_s": kq,
        "valve_coefficient_m3_per_s_sqrt_pa": kv,
        "valve_bandwidth_hz": valve.natural_frequency_hz,
        "valve_chain_bandwidth_hz": _neg90_frequency_hz(ui.time_constant_s, valve.natural_frequency_hz,
                                                        valve.damping_ratio),
        "p_loop_kp_v_per_v": kp_v_per_v,
        "p_loop_velocity_gain_per_s": k_vel,
        "p_loop_lag_estimate_s": 1.0 / k_vel,
        "p_loop_lag_upper_estimate_s": (1.0 / k_vel + 2 * valve.damping_ratio
                                        / (2 * math.pi * valve.natural_frequency_hz)
                                        + ui.time_constant_s + 1.0 / (2 * math.pi * xd.filter_cutoff_hz)
                                        + 1.5 * period),
        "transducer_lsb_m": 2 * xd.adc_range_v / 2 ** xd.adc_bits / k_x,
        "transducer_noise_floor_m": math.hypot(xd.noise_rms_m,
                                               2 * xd.adc_range_v / 2 ** xd.adc_bits / k_x / math.sqrt(12)),
    }


def _benchmark_figures(config: RigConfig) -> dict[str, float]:
    import numpy as np

    from rig_sim.benchmark_plant import BenchmarkPlant, benchmark_state_space

    plant = BenchmarkPlant(config, config.sim.seed)
    p = plant.params
    a, _ = benchmark_state_space(p)
    poles = np.linalg.eigvals(a)
    out: dict[str, float] = {"dc_gain": float(abs(benchmark_frequency_response(p, [0.0])[0]))}
    osc = sorted((abs(pl) / (2 * math.pi), -pl.real / abs(pl)) for pl in poles if pl.imag > 0)
    for i, (f, z) in enumerate(osc):
        out[f"mode_{i + 1}_frequency_hz"] = float(f)
        out[f"mode_{i + 1}_damping_ratio"] = float(z)
    for f in (1.0, 5.0, 10.0):
        h = benchmark_frequency_response(p, [f])[0]
        out[f"delay_at_{f:g}_hz_s"] = float(-np.angle(h) / (2 * math.pi * f))
        out[f"magnitude_at_{f:g}_hz"] = float(abs(h))
    out["oil_column_frequency_hz"] = math.sqrt((p.a2_n_per_m + p.stiffness_n_per_m) / p.mass_kg) / (2 * math.pi)
    out["disp_noise_rms_m"] = p.disp_noise_rms_m
    out["force_noise_rms_n"] = p.force_noise_rms_n
    return out
