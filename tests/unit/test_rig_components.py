"""Component models of the rig simulator against their own equations (closed forms)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rig_sim.components.cylinder import Cylinder, CylinderParams
from rig_sim.components.servo_valve import ServoValve, ServoValveParams
from rig_sim.components.specimen import (
    BoucWenSpecimen,
    LinearSpecimen,
    SpecimenParams,
    StiffnessStepSpecimen,
    build_specimen,
)
from rig_sim.components.transducer import (
    LoadCellParams,
    SensorChain,
    TransducerParams,
    displacement_chain,
    load_cell_chain,
)
from rig_sim.components.ui_converter import UIConverter, UIConverterParams
from rths_common.errors import ConfigError

DT = 1.0e-4
COMPONENTS = Path(__file__).resolve().parents[2] / "rig_sim" / "components"


# -- U/I converter ---------------------------------------------------------------------------------
def test_ui_step_matches_first_order_lag():
    p = UIConverterParams()
    ui = UIConverter(p, DT)
    demand = ui.demand_a(3.0)
    assert demand == pytest.approx(3.0e-3, rel=1e-15)
    for k in range(1, 40):
        ui.step(demand)
        # exact discretization: i(t) = i*(1 - exp(-t/tau)) at the step instants
        assert ui.current_a == pytest.approx(demand * (1 - math.exp(-k * DT / p.time_constant_s)), rel=1e-12)


def test_ui_mean_current_is_the_integral_over_the_step():
    p = UIConverterParams()
    ui = UIConverter(p, DT)
    mean = ui.step(ui.demand_a(5.0))
    tau, i_star = p.time_constant_s, 5.0e-3
    exact = i_star * (1 - tau / DT * (1 - math.exp(-DT / tau)))  # (1/dt)∫0^dt i*(1-e^{-t/τ}) dt
    assert mean == pytest.approx(exact, rel=1e-12)


def test_ui_saturates_at_current_limit():
    ui = UIConverter(UIConverterParams(), DT)
    for _ in range(200):
        ui.step(ui.demand_a(25.0))
    assert ui.current_a == pytest.approx(10.0e-3, rel=1e-9)
    assert ui.demand_a(-1e6) == -10.0e-3


# -- servo valve -------------------------------------------------------------------------------------
def _second_order_step(t, wn, z):
    wd = wn * math.sqrt(1 - z * z)
    return 1 - math.exp(-z * wn * t) * (math.cos(wd * t) + z / math.sqrt(1 - z * z) * math.sin(wd * t))


def test_spool_step_matches_second_order_transfer_function():
    p = ServoValveParams()
    valve = ServoValve(p, DT)
    i = 0.5 * p.rated_current_a
    wn = 2 * math.pi * p.natural_frequency_hz
    for k in range(1, 300):
        x = valve.step(i)
        # exact ZOH: the sampled response equals the continuous step response 0.5*(1 - ...)
        assert x == pytest.approx(0.5 * _second_order_step(k * DT, wn, p.damping_ratio), abs=1e-12)
    # -90 deg at f_n: a sine at f_n lags by a quarter period (ZOH of a sampled sine adds dt/2)
    valve.reset()
    f = p.natural_frequency_hz
    n = int(round(20 / f / DT))
    xs = np.array([valve.step(0.1 * p.rated_current_a * math.sin(2 * math.pi * f * (k + 0.5) * DT))
                   for k in range(n)])
    t = (np.arange(n) + 1) * DT
    win = slice(n // 2, n)
    h = np.dot(xs[win], np.exp(-2j * np.pi * f * t[win])) / np.dot(
        0.1 * np.sin(2 * np.pi * f * t[win]), np.exp(-2j * np.pi * f * t[win]))
    assert abs(h) == pytest.approx(1 / (2 * p.damping_ratio), rel=2e-3)  # |H(jω_n)| = 1/(2ζ)
    assert math.degrees(np.angle(h)) == pytest.approx(-90.0, abs=0.5)


def test_spool_stops_at_full_opening():
    p = ServoValveParams()
    valve = ServoValve(p, DT)
    xs = [valve.step(p.rated_current_a) for _ in range(500)]
    # ζ = 0.7 overshoots by exp(-πζ/√(1-ζ²)) = 4.6 %, the mechanical stop holds it at 1
    assert max(xs) == 1.0
    assert xs[-1] == pytest.approx(1.0, abs=1e-9)


def test_orifice_flow_sqrt_law_and_rated_flow():
    p = ServoValveParams()
    valve = ServoValve(p, DT)
    ps, pr = 21e6, 0.3e6
    # rated flow: full opening, 3.5 MPa per land (7 MPa total)
    pa, pb = ps - 3.5e6, pr + 3.5e6
    qa, qb = valve.flows(1.0, pa, pb, ps, pr)
    # regularization error ≈ (Δp_t/Δp)²/4 = (0.1/3.5)²/4 = 2e-4
    assert qa == pytest.approx(p.rated_flow_m3_per_s, rel=3e-4)
    assert qb == pytest.approx(-p.rated_flow_m3_per_s, rel=3e-4)
    # flow ∝ spool and ∝ √Δp, sign-dependent lands
    kv = p.flow_coefficient
    qa, qb = valve.flows(0.3, 12e6, 9e6, ps, pr)
    assert qa == pytest.approx(kv * 0.3 * math.sqrt(ps - 12e6), rel=1e-4)
    assert qb == pytest.approx(-kv * 0.3 * math.sqrt(9e6 - pr), rel=1e-4)
    qa, qb = valve.flows(-0.3, 12e6, 9e6, ps, pr)
    assert qa == pytest.approx(-kv * 0.3 * math.sqrt(12e6 - pr), rel=1e-4)
    assert qb == pytest.approx(kv * 0.3 * math.sqrt(ps - 9e6), rel=1e-4)
    # reverse flow into the supply when the chamber is above supply
    qa, _ = valve.flows(0.5, ps + 2e6, 9e6, ps, pr)
    assert qa == pytest.approx(-kv * 0.5 * math.sqrt(2e6), rel=1e-3)
    assert valve.flows(0.0, 12e6, 9e6, ps, pr) == (0.0, 0.0)  # critically centred, no leakage


def test_overlap_dead_band_and_leakage():
    ps, pr = 21e6, 0.3e6
    lapped = ServoValve(ServoValveParams(overlap_frac=0.05), DT)
    assert lapped.flows(0.049, 10e6, 10e6, ps, pr) == (0.0, 0.0)
    kv = lapped.k_v
    assert lapped.flows(0.15, 10e6, 10e6, ps, pr)[0] == pytest.approx(kv * 0.10 * math.sqrt(11e6), rel=1e-4)
    leaky = ServoValve(ServoValveParams(null_leak_frac=0.01), DT)
    qa, qb = leaky.flows(0.0, 10.65e6, 10.65e6, ps, pr)
    assert qa == pytest.approx(0.0, abs=1e-12)  # balanced at mid-pressure
    qa, _ = leaky.flows(0.0, 15e6, 10.65e6, ps, pr)
    assert qa == pytest.approx(kv * 0.01 * (math.sqrt(6e6) - math.sqrt(14.7e6)), rel=1e-3)


# -- cylinder --------------------------------------------------------------------------------------
def test_cylinder_continuity_and_force_balance():
    p = CylinderParams()
    cyl = Cylinder(p, attached_mass_kg=20.0)
    va, vb = cyl.chamber_volumes_m3(0.02)
    assert va == pytest.approx(p.dead_volume_a_m3 + p.piston_area_m2 * 0.12)
    assert vb == pytest.approx(p.dead_volume_b_m3 + p.piston_area_m2 * 0.08)
    dx, acc, dpa, dpb = cyl.rates(12e6, 9e6, 0.02, 0.05, 1e-4, -1e-4, 1000.0)
    assert dx == 0.05
    q_leak = p.internal_leakage_m3_per_s_pa * 3e6
    assert dpa == pytest.approx(p.bulk_modulus_pa / va * (1e-4 - p.piston_area_m2 * 0.05 - q_leak))
    assert dpb == pytest.approx(p.bulk_modulus_pa / vb * (-1e-4 + p.piston_area_m2 * 0.05 + q_leak))
    f_fric = p.viscous_friction_n_s_per_m * 0.05 + p.coulomb_friction_n * math.tanh(0.05 / 1e-3)
    assert acc == pytest.approx((p.piston_area_m2 * 3e6 - f_fric - 1000.0) / 100.0)
    assert cyl.hydraulic_stiffness_n_per_m(0.0) == pytest.approx(
        4 * p.bulk_modulus_pa * p.piston_area_m2 ** 2 / p.total_volume_m3)


def test_cylinder_stop_holds_in_rates_and_projection():
    cyl = Cylinder(CylinderParams())
    h = cyl.half_stroke_m
    dx, acc, _, _ = cyl.rates(20e6, 1e6, h, 0.0, 0.0, 0.0, 0.0)
    assert dx == 0.0 and acc == 0.0  # pushed into the stop: held
    dx, acc, _, _ = cyl.rates(1e6, 20e6, h, 0.0, 0.0, 0.0, 0.0)
    assert acc < 0.0  # pulled away from the stop: free
    assert cyl.project(h + 1e-3, 0.3) == (h, 0.0)
    assert cyl.project(-h - 1e-3, -0.3) == (-h, 0.0)
    assert cyl.project(0.01, 0.3) == (0.01, 0.3)


# -- specimens -------------------------------------------------------------------------------------
def test_linear_and_none_specimens():
    p = SpecimenParams()
    s = build_specimen(p)
    assert isinstance(s, LinearSpecimen)
    c = 2 * 0.0097 * math.sqrt(1.19e6 * 29.13)
    assert s.force_and_rate(0.01, 0.1, 0.0) == pytest.approx((1.19e6 * 0.01 + c * 0.1, 0.0))
    none = build_specimen(SpecimenParams(kind="none"))
    assert none.mass_kg == 0.0 and none.force_and_rate(0.01, 0.1, 0.0) == (0.0, 0.0)


def test_stiffness_step_switches_at_step_time():
    s = build_specimen(SpecimenParams(kind="stiffness_step", step_time_s=2.0, step_stiffness_n_per_m=5e5,
                                      damping_ratio=0.0))
    assert isinstance(s, StiffnessStepSpecimen)
    s.begin_step(1.9999)
    assert s.force_and_rate(0.01, 0.0, 0.0)[0] == pytest.approx(1.19e4)
    s.begin_step(2.0)
    assert s.force_and_rate(0.01, 0.0, 0.0)[0] == pytest.approx(5e3)
    s.reset()
    assert s.force_and_rate(0.01, 0.0, 0.0)[0] == pytest.approx(1.19e4)


def _bouc_wen_cycle(spec, amp_m, freq_hz=1.0, cycles=3, n_per_cycle=4000):
    """Integrate z along a prescribed sine (RK4), return (x, F) arrays of the last cycle."""
    dt = 1 / freq_hz / n_per_cycle
    w = 2 * math.pi * freq_hz
    z = 0.0
    xs, fs = [], []
    for k in range(cycles * n_per_cycle):
        t = k * dt

        def rate(tt, zz):
            return spec.force_and_rate(amp_m * math.sin(w * tt), amp_m * w * math.cos(w * tt), zz)[1]
        k1 = rate(t, z)
        k2 = rate(t + dt / 2, z + dt / 2 * k1)
        k3 = rate(t + dt / 2, z + dt / 2 * k2)
        k4 = rate(t + dt, z + dt * k3)
        z += dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if k >= (cycles - 1) * n_per_cycle:
            x = amp_m * math.sin(w * (t + dt))
            xs.append(x)
            fs.append(spec.force_and_rate(x, amp_m * w * math.cos(w * (t + dt)), z)[0])
        assert abs(z) <= 1.0 + 1e-9  # β + γ = 1: z saturates at 1
    return np.array(xs), np.array(fs)


def test_bouc_wen_yields_and_dissipates():
    p = SpecimenParams(kind="bouc_wen", damping_ratio=0.0)
    spec = build_specimen(p)
    assert isinstance(spec, BoucWenSpecimen)
    x, f = _bouc_wen_cycle(spec, amp_m=10 * p.bouc_wen_yield_disp_m)
    k, a, xy = p.stiffness_n_per_m, p.bouc_wen_post_yield_ratio, p.bouc_wen_yield_disp_m
    # at the peak displacement the hysteretic part has saturated: F = αkx + (1-α)k x_y
    i = int(np.argmax(x))
    assert f[i] == pytest.approx(a * k * x[i] + (1 - a) * k * xy, rel=1e-3)
    # loop area (energy per cycle) is positive and, for x_max >> x_y, near the elastic-plastic
    # value 4 (1-α) k x_y (x_max - x_y) (smooth n = 2 knee makes it a little smaller)
    area = -np.trapezoid(x, f)  # ∮F dx = -∮x dF
    e_ep = 4 * (1 - a) * k * xy * (x.max() - xy)
    assert 0.8 * e_ep < area < 1.05 * e_ep


def test_bouc_wen_bounds_checked():
    with pytest.raises(ConfigError, match="bouc_wen"):
        BoucWenSpecimen(SpecimenParams(kind="bouc_wen", bouc_wen_beta=0.2, bouc_wen_gamma=0.5))


# -- transducers -----------------------------------------------------------------------------------
def test_transducer_filter_step_is_first_order():
    p = TransducerParams(noise_rms_m=0.0, adc_bits=32)
    ch = displacement_chain(p, DT, seed=1)
    tau = 1 / (2 * math.pi * p.filter_cutoff_hz)
    for k in range(1, 20):
        ch.filter_step(0.01)
        assert ch.filtered() == pytest.approx(0.01 * (1 - math.exp(-k * DT / tau)), rel=1e-9)
    # 32-bit ADC on 10 V: LSB 4.7e-9 V = 4.7e-11 m, so measure() equals the filter to that
    assert ch.measure() == pytest.approx(ch.filtered(), abs=1e-10)


def test_second_order_filter_has_butterworth_gain():
    p = TransducerParams(noise_rms_m=0.0, filter_order=2, adc_bits=32, filter_cutoff_hz=500.0)
    ch = displacement_chain(p, 1e-5, seed=1)
    f = 500.0
    n = int(round(10 / f / 1e-5))
    ys = []
    for k in range(n):
        ch.filter_step(0.01 * math.sin(2 * math.pi * f * (k + 0.5) * 1e-5))
        ys.append(ch.filtered())
    ys = np.array(ys[n // 2:])
    assert (ys.max() - ys.min()) / 0.02 == pytest.approx(1 / math.sqrt(2), rel=5e-3)  # -3 dB at cutoff


def test_transducer_noise_and_quantization():
    p = TransducerParams()
    ch = displacement_chain(p, DT, seed=7)
    for _ in range(50):
        ch.filter_step(0.0123)
    vals = np.array([ch.measure() for _ in range(20000)])
    lsb = 2 * p.adc_range_v / 2 ** p.adc_bits / p.gain_v_per_m
    assert ch.lsb == pytest.approx(lsb)
    codes = vals / lsb
    assert np.allclose(codes, np.round(codes), atol=1e-6)  # every value is a whole number of LSB
    expected = math.sqrt(p.noise_rms_m ** 2 + lsb ** 2 / 12)
    # std of a std estimate from N samples: σ/√(2N) = 0.5 %; 3 % is > 5 standard errors
    assert vals.std() == pytest.approx(expected, rel=0.03)
    assert vals.mean() == pytest.approx(0.0123, abs=4 * expected / math.sqrt(vals.size) + lsb / 2)


def test_adc_clips_and_offset_is_an_error():
    ch = displacement_chain(TransducerParams(noise_rms_m=0.0, amplifier_offset_v=0.05), DT, seed=0)
    lsb = ch.lsb
    ch.reset()
    assert ch.measure() == pytest.approx(0.05 / 100.0, abs=lsb)  # 50 mV offset reads 0.5 mm
    for _ in range(100):
        ch.filter_step(0.5)  # 50 V demanded, ADC range 10 V
    assert ch.measure() == pytest.approx((2 ** 15 - 1) * lsb)


def test_load_cell_chain_and_noise_streams_are_seeded():
    a = load_cell_chain(LoadCellParams(), DT, seed="3/force")
    b = load_cell_chain(LoadCellParams(), DT, seed="3/force")
    c = load_cell_chain(LoadCellParams(), DT, seed="4/force")
    sa = [a.measure() for _ in range(100)]
    assert sa == [b.measure() for _ in range(100)]
    assert sa != [c.measure() for _ in range(100)]
    a.reset()
    assert [a.measure() for _ in range(100)] == sa  # reset restarts the noise stream


@pytest.mark.parametrize("cls, kwargs, key", [
    (UIConverterParams, {"time_constant_s": 0.0}, "ui_converter.time_constant_s"),
    (ServoValveParams, {"natural_frequency_hz": -5.0}, "servo_valve.natural_frequency_hz"),
    (CylinderParams, {"piston_area_m2": 0.0}, "cylinder.piston_area_m2"),
    (CylinderParams, {"moving_mass_kg": -1.0}, "cylinder.moving_mass_kg"),
    (CylinderParams, {"supply_pressure_pa": 1e5, "return_pressure_pa": 3e5}, "cylinder.supply_pressure_pa"),
    (SpecimenParams, {"mass_kg": -3.0}, "specimen.mass_kg"),
])
def test_components_refuse_nonphysical_params_in_code(cls, kwargs, key):
    builders = {UIConverterParams: lambda p: UIConverter(p, DT), ServoValveParams: lambda p: ServoValve(p, DT),
                CylinderParams: Cylinder, SpecimenParams: build_specimen}
    with pytest.raises(ConfigError) as info:
        builders[cls](cls(**kwargs))
    assert info.value.key == key


def test_sensor_chain_rejects_bad_step():
    with pytest.raises(ValueError):
        SensorChain(sensitivity=1.0, amplifier_gain=1.0, amplifier_offset_v=0.0, filter_cutoff_hz=1e3,
                    filter_order=1, adc_bits=16, adc_range_v=10.0, noise_rms=0.0, dt_s=0.0, seed=0)
