"""Plant-level physics of the rig simulator (acceptance criteria of the rig-simulator issue)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rig_sim.config import RigConfig, benchmark_rig_config, default_rig_config
from rig_sim.offline import closed_loop_frf, plant_frf, run_p_loop, valve_step
from rig_sim.plant import (
    BenchmarkPlant,
    HydraulicPlant,
    PlantSample,
    benchmark_frequency_response,
    build_plant,
    perturbed_benchmark_params,
)
from rths_common import tomlconfig
from rths_common.errors import ConfigError


def variant(base: RigConfig, **dotted) -> RigConfig:
    """``base`` with dotted keys replaced (``cylinder__coulomb_friction_n=0``), fully re-validated."""
    data = tomlconfig.to_mapping(base)
    for key, value in dotted.items():
        tomlconfig.set_dotted(data, key.replace("__", "."), value)
    return tomlconfig.from_mapping(RigConfig, data, source="test variant")


@pytest.fixture(scope="module")
def cfg() -> RigConfig:
    return default_rig_config()


# -- physics ---------------------------------------------------------------------------------------
def test_blocked_piston_pressure_rise_is_beta_q_over_v(cfg):
    """Piston driven onto the +stroke stop: ṗ_A = β Q_A / V_A (minus cross-piston leakage)."""
    c = variant(cfg, specimen__kind="none")
    plant = HydraulicPlant(c, 0)
    h = c.cylinder.half_stroke_m
    while plant.sample().true_disp_m < h:
        plant.advance(4.0, 1e-3)
    # velocity into the stop has been removed and the piston is held there
    plant.advance(4.0, 1e-4)
    s0 = plant.sample()
    assert s0.true_disp_m == h and s0.vel_m_per_s == 0.0
    dt = c.sim.internal_step_s
    va = c.cylinder.dead_volume_a_m3 + c.cylinder.piston_area_m2 * c.cylinder.stroke_m
    kv = c.servo_valve.flow_coefficient
    beta = c.cylinder.bulk_modulus_pa
    checked = 0
    prev = s0
    for _ in range(30):
        plant.advance(4.0, dt)
        s = plant.sample()
        assert s.true_disp_m == h
        pa_mid = 0.5 * (s.p_a_pa + prev.p_a_pa)
        pb_mid = 0.5 * (s.p_b_pa + prev.p_b_pa)
        xv = 0.5 * (s.spool_norm + prev.spool_norm)
        q = kv * xv * math.sqrt(c.cylinder.supply_pressure_pa - pa_mid) \
            - c.cylinder.internal_leakage_m3_per_s_pa * (pa_mid - pb_mid)
        rate = (s.p_a_pa - prev.p_a_pa) / dt
        if c.cylinder.supply_pressure_pa - pa_mid > 1e6:  # away from the laminar transition
            # midpoint rule over one step: O(dt² p''') ~ 1e-3 relative here; tolerance 1 %
            assert rate == pytest.approx(beta * q / va, rel=1e-2)
            checked += 1
        prev = s
    assert checked >= 10
    # blocked long enough, chamber A reaches supply and B return; nothing moves
    plant.advance(4.0, 0.1)
    s = plant.sample()
    assert s.p_a_pa == pytest.approx(c.cylinder.supply_pressure_pa, rel=1e-3)
    assert s.p_b_pa == pytest.approx(c.cylinder.return_pressure_pa, abs=0.05e6)
    assert s.true_disp_m == h


@pytest.mark.parametrize("friction", [False, True])
def test_unloaded_steady_velocity_is_orifice_flow_over_area(cfg, friction):
    kw = dict(specimen__kind="none")
    if not friction:
        kw.update(cylinder__coulomb_friction_n=0.0, cylinder__viscous_friction_n_s_per_m=0.0,
                  cylinder__internal_leakage_m3_per_s_pa=0.0)
    c = variant(cfg, **kw)
    plant = HydraulicPlant(c, 0)
    volts = 2.0
    plant.advance(-volts, 0.05)  # start from the B side to have stroke for the run
    for _ in range(150):
        plant.advance(volts, 1e-3)
    vs, pl = [], []
    for _ in range(100):
        plant.advance(volts, 1e-3)
        s = plant.sample()
        vs.append(s.vel_m_per_s)
        pl.append(s.p_a_pa - s.p_b_pa)
    cyl = c.cylinder
    xv = volts * c.ui_converter.gain_a_per_v / c.servo_valve.rated_current_a
    p_l = float(np.mean(pl))
    if not friction:
        assert abs(p_l) < 1e4  # no load: no load pressure
    else:
        # the load pressure carries the friction: p_L A = c v + F_c (tanh saturated)
        assert p_l * cyl.piston_area_m2 == pytest.approx(
            cyl.viscous_friction_n_s_per_m * np.mean(vs) + cyl.coulomb_friction_n, rel=1e-2)
    q = c.servo_valve.flow_coefficient * xv * math.sqrt(
        0.5 * (cyl.supply_pressure_pa - cyl.return_pressure_pa - p_l))
    q -= cyl.internal_leakage_m3_per_s_pa * p_l
    # residual oscillation after 0.15 s is < 0.1 % (ζ_h from the valve's K_c); regularization 1e-4
    assert np.mean(vs) == pytest.approx(q / cyl.piston_area_m2, rel=2e-3)


def _ringing_frequency_hz(c: RigConfig) -> float:
    plant = HydraulicPlant(c, 0)
    plant.advance(1.0, 2e-3)  # short valve pulse, then a closed, critically centred valve
    plant.advance(0.0, 0.03)  # spool settles (ζ 0.7 at 120 Hz: e^-16 after 30 ms)
    dt = c.sim.internal_step_s
    v = []
    for _ in range(int(0.15 / dt)):
        plant.advance(0.0, dt)
        v.append(plant.sample().vel_m_per_s)
    v = np.array(v)
    sign = np.signbit(v)
    idx = np.nonzero(sign[1:] != sign[:-1])[0]
    # linear interpolation of the zero crossings, half a period between crossings
    tz = (idx + v[idx] / (v[idx] - v[idx + 1])) * dt
    return 1.0 / (2.0 * np.mean(np.diff(tz)))


@pytest.mark.parametrize("specimen", ["none", "linear"])
def test_small_signal_hydraulic_natural_frequency(cfg, specimen):
    c = variant(cfg, specimen__kind=specimen, cylinder__coulomb_friction_n=0.0)
    cyl = c.cylinder
    k_s = 0.0 if specimen == "none" else c.specimen.stiffness_n_per_m
    m = cyl.moving_mass_kg + (0.0 if specimen == "none" else c.specimen.mass_kg)
    f_h = math.sqrt((4 * cyl.bulk_modulus_pa * cyl.piston_area_m2 ** 2 / (cyl.total_volume_m3 * m)
                     + k_s / m)) / (2 * math.pi)
    # the criterion is 5 %. Physics allows far less: damping (ζ ≈ 0.02) shifts the ringing
    # by √(1-ζ²) (0.02 %), the ~0.1 mm offset from mid-stroke changes k_h by < 1e-6, zero-crossing
    # interpolation at 0.1 ms over ~25 half periods < 0.1 %; so 1 % is asserted.
    assert _ringing_frequency_hz(c) == pytest.approx(f_h, rel=0.01)


def test_end_stops_hold_under_long_push(cfg):
    plant = HydraulicPlant(variant(cfg, specimen__kind="none"), 0)
    h = cfg.cylinder.half_stroke_m
    for u in (10.0, -10.0):
        for _ in range(600):
            plant.advance(u, 1e-3)
            assert abs(plant.sample().true_disp_m) <= h
        assert plant.sample().true_disp_m == math.copysign(h, u)


def test_full_scale_valve_slams_stay_finite_and_bounded(cfg):
    for kind in ("none", "linear", "bouc_wen"):
        c = variant(cfg, specimen__kind=kind)
        plant = HydraulicPlant(c, 0)
        cyl = c.cylinder
        h = cyl.half_stroke_m
        m = cyl.moving_mass_kg + (0.0 if kind == "none" else c.specimen.mass_kg)
        v_max = c.servo_valve.flow_coefficient * math.sqrt(0.5 * cyl.supply_pressure_pa) / cyl.piston_area_m2
        # energy bound: stopping m at v_max on the smallest oil column raises a chamber by
        # Δp = v √(m β / V_min) above supply (literature §5.1 oil-spring reading)
        p_bound = cyl.supply_pressure_pa + v_max * math.sqrt(m * cyl.bulk_modulus_pa / cyl.dead_volume_a_m3)
        peak_v = peak_p = peak_x = 0.0
        for k in range(1500):
            u = 25.0 if (k // 40) % 2 == 0 else -25.0  # beyond saturation, reversed every 40 ms
            plant.advance(u, 1e-3)
            s = plant.sample()
            assert all(math.isfinite(x) for x in s)
            assert abs(s.true_disp_m) <= h
            assert 0.0 <= s.p_a_pa <= p_bound and 0.0 <= s.p_b_pa <= p_bound
            peak_v = max(peak_v, abs(s.vel_m_per_s))
            peak_x = max(peak_x, abs(s.true_disp_m))
            peak_p = max(peak_p, s.p_a_pa, s.p_b_pa)
        # the valve can fill a chamber at most at K_v √p_s (chamber at the cavitation floor, 0 Pa);
        # beyond that only the specimen spring can accelerate the piston (energy ½kx² → ω_s x)
        k_s = 0.0 if kind == "none" else c.specimen.stiffness_n_per_m
        v_bound = (c.servo_valve.flow_coefficient * math.sqrt(cyl.supply_pressure_pa) / cyl.piston_area_m2
                   + math.sqrt(k_s / m) * peak_x)
        assert peak_v <= v_bound
        assert peak_v > v_max  # slams do reach full speed
        assert abs(plant.specimen_state) <= 1.0 + 1e-6


def test_supply_loss_stops_the_actuator(cfg):
    plant = HydraulicPlant(variant(cfg, specimen__kind="none"), 0)
    plant.set_supply_pressure_pa(cfg.cylinder.return_pressure_pa)
    plant.advance(5.0, 0.2)
    s = plant.sample()
    assert s.supply_pa == cfg.cylinder.return_pressure_pa
    # chambers bleed to return: no pressure difference to move the piston beyond its first drift
    assert abs(s.vel_m_per_s) < 1e-3
    assert all(math.isfinite(x) for x in s)
    with pytest.raises(ValueError):
        plant.set_supply_pressure_pa(float("nan"))
    plant.reset()
    assert plant.sample().supply_pa == cfg.cylinder.supply_pressure_pa


def test_stiffness_step_shows_in_held_force(cfg):
    c = variant(cfg, specimen__kind="stiffness_step", specimen__step_time_s=1.0,
                specimen__step_stiffness_n_per_m=0.6e6)
    target = np.full(2000, 5e-3)
    y, _ = run_p_loop(c, 8.0, target)
    plant = HydraulicPlant(c, 0)
    forces = []
    u_prev = 0.0
    for _ in range(2000):
        s = plant.sample()
        forces.append((s.force_n, s.true_disp_m))
        u = 800.0 * (5e-3 - s.disp_m)
        plant.advance(u_prev, 1e-3)
        u_prev = max(-10.0, min(10.0, u))
    f_before, x_before = forces[900]
    f_after, x_after = forces[1999]
    # held at 5 mm: F = k x before and after the step (load cell noise 2 N, LSB 1.5 N)
    assert f_before == pytest.approx(1.19e6 * x_before, abs=15.0)
    assert f_after == pytest.approx(0.6e6 * x_after, abs=15.0)
    assert np.allclose(y[-100:], 5e-3, atol=5e-5)


# -- the default rig under a P loop ---------------------------------------------------------------
def test_default_rig_p_loop_lag_and_amplitude(cfg):
    """Kp = 8 V/V at 1 kHz with one sample transport delay: 12–16 ms and 0.9–1.05 at 1 and 5 Hz."""
    r = closed_loop_frf(cfg, 8.0, [1.0, 5.0], amplitude_m=2e-3)
    for f, d, a in zip(r.freqs_hz, r.delay_xcorr_s, r.amplitude_ratio):
        assert 12e-3 <= d <= 16e-3, f"{f} Hz: delay {d * 1e3:.2f} ms"
        assert 0.9 <= a <= 1.05, f"{f} Hz: amplitude ratio {a:.3f}"
    # for a sine the correlation delay and -phase/ω agree (same quantity, two estimators)
    assert np.allclose(r.delay_xcorr_s, r.delay_phase_s, atol=0.1e-3)


def test_internal_step_is_converged(cfg):
    """0.1 ms against 0.025 ms on a hard transient (2 V valve step into the specimen)."""
    fine = variant(cfg, sim__internal_step_s=2.5e-5, transducer__noise_rms_m=0.0)
    coarse = variant(cfg, transducer__noise_rms_m=0.0)
    a = valve_step(coarse, 2.0, 0.06, record_step_s=1e-3)
    b = valve_step(fine, 2.0, 0.06, record_step_s=1e-3)
    scale = np.max(np.abs(b.true_disp_m))
    # RK4 error ∝ dt⁴; a 1e-4 relative trajectory difference is far below transducer noise (5 µm)
    assert np.max(np.abs(a.true_disp_m - b.true_disp_m)) < 1e-4 * scale
    assert np.max(np.abs(a.p_a_pa - b.p_a_pa)) < 1e-4 * np.max(b.p_a_pa)


# -- determinism and API ---------------------------------------------------------------------------
def _drive(plant, commands):
    out = []
    for u in commands:
        plant.advance(u, 1e-3)
        out.append(plant.sample())
    return out


@pytest.mark.parametrize("config_fn", [default_rig_config, benchmark_rig_config])
def test_lockstep_determinism_and_reset(config_fn):
    c = config_fn()
    cmds = list(np.random.default_rng(5).uniform(-3, 3, 300))
    a, b = build_plant(c, seed=11), build_plant(c, seed=11)
    sa = _drive(a, cmds)
    assert sa == _drive(b, cmds)  # bit-identical, field by field
    assert all(isinstance(s, PlantSample) for s in sa)
    other = _drive(build_plant(c, seed=12), cmds)
    assert [s.disp_m for s in other] != [s.disp_m for s in sa]  # noise streams follow the seed
    assert [s.true_disp_m for s in other] == [s.true_disp_m for s in sa]  # physics does not
    a.reset()
    assert _drive(a, cmds) == sa


def test_advance_counts_whole_steps_and_carries_the_rest(cfg):
    plant = HydraulicPlant(cfg, 0)
    plant.advance(0.0, 1e-3)
    assert plant.sample().time_s == pytest.approx(1e-3, abs=1e-15)
    for _ in range(7):
        plant.advance(0.0, 0.33e-3)  # real-time mode: arbitrary wall-clock durations
    assert plant.time_s == pytest.approx(1e-3 + 2.3e-3, abs=0.6e-4)  # remainder carried, no drift
    with pytest.raises(ValueError):
        plant.advance(float("nan"), 1e-3)
    with pytest.raises(ValueError):
        plant.advance(0.0, -1e-3)


def test_build_plant_picks_profile():
    assert isinstance(build_plant(default_rig_config()), HydraulicPlant)
    assert isinstance(build_plant(benchmark_rig_config()), BenchmarkPlant)


def test_step_limit_is_enforced(cfg):
    with pytest.raises(ConfigError) as info:
        variant(cfg, sim__internal_step_s=1e-3)
    assert info.value.key == "sim.internal_step_s"


# -- benchmark plant -------------------------------------------------------------------------------
def test_benchmark_reproduces_published_transfer_function():
    """Stepped sines through advance() at 1 kHz vs the closed form of literature §1.2."""
    c = benchmark_rig_config()
    freqs = np.array([0.1, 0.3, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0])
    f, h = plant_frf(c, freqs, amplitude_v=1.0, settle_s=1.5)
    T = 1e-3
    # the node holds each command for one period: ZOH factor sinc(fT)·e^{-jπfT}
    g = benchmark_frequency_response(c.benchmark, f) / c.benchmark.command_gain_v_per_m \
        * np.sinc(f * T) * np.exp(-1j * np.pi * f * T)
    assert np.all(np.abs(np.abs(h) / np.abs(g) - 1) < 0.01)
    assert np.all(np.abs(np.degrees(np.angle(h / g))) < 0.5)
    # published figures (literature §1.2): DC gain 1.0075, 25.0 ms at 1 Hz, |G| 0.85 at 5 Hz
    g0 = benchmark_frequency_response(c.benchmark, [0.0, 1.0, 5.0])
    assert abs(g0[0]) == pytest.approx(1.0075, abs=1e-4)
    assert -np.angle(g0[1]) / (2 * np.pi) == pytest.approx(25.0e-3, abs=0.1e-3)
    assert abs(g0[2]) == pytest.approx(0.85, abs=0.005)


def test_benchmark_force_is_specimen_force_with_published_noise():
    c = benchmark_rig_config()
    plant = BenchmarkPlant(c, 3)
    p = c.benchmark
    plant.advance(1.0, 2.0)  # 1 V = 10 mm command, settled
    s = plant.sample()
    assert s.true_disp_m == pytest.approx(0.01 * 1.0075, rel=1e-3)
    # force state = m ẍ + c ẋ + k x: at rest that is k x
    quiet = variant(c, benchmark__disp_noise_rms_m=0.0, benchmark__force_noise_rms_n=0.0)
    qp = BenchmarkPlant(quiet, 0)
    xs, fs = [], []
    for k in range(4000):
        qp.advance(math.sin(2 * math.pi * 5.0 * k * 1e-3), 1e-3)
        q = qp.sample()
        xs.append(q.true_disp_m)
        fs.append(q.force_n)
    xs, fs = np.array(xs[2000:]), np.array(fs[2000:])
    w = 2 * np.pi * 5.0
    ratio = np.dot(fs, np.exp(-1j * w * np.arange(xs.size) * 1e-3)) / np.dot(
        xs, np.exp(-1j * w * np.arange(xs.size) * 1e-3))
    cc = 2 * p.damping_ratio * math.sqrt(p.stiffness_n_per_m * p.mass_kg)
    expected = p.stiffness_n_per_m - p.mass_kg * w * w + 1j * cc * w
    assert abs(ratio) == pytest.approx(abs(expected), rel=1e-3)
    # noise: 0.016 mm and 2.18 N rms; 4000 samples → std error 1.1 %, tolerance 5 %
    noise_x, noise_f = [], []
    for _ in range(4000):
        plant.advance(1.0, 1e-3)
        s = plant.sample()
        noise_x.append(s.disp_m - s.true_disp_m)
        noise_f.append(s.force_n - (s.p_a_pa - s.p_b_pa) * c.cylinder.piston_area_m2)
    assert np.std(noise_x) == pytest.approx(p.disp_noise_rms_m, rel=0.05)
    assert np.std(noise_f) == pytest.approx(p.force_noise_rms_n, rel=0.05)


def test_benchmark_perturbations_are_seeded_with_published_sigma():
    p = benchmark_rig_config().benchmark
    a = perturbed_benchmark_params(p, 1)
    assert a == perturbed_benchmark_params(p, 1)
    assert a != perturbed_benchmark_params(p, 2)
    draws = [perturbed_benchmark_params(p, s) for s in range(400)]
    k = np.array([d.stiffness_n_per_m for d in draws])
    b2 = np.array([d.beta2_per_s2 for d in draws])
    # std estimate from 400 draws: ±3.5 % standard error; tolerance 15 %
    assert np.std(k) == pytest.approx(p.stiffness_sigma_n_per_m, rel=0.15)
    assert np.std(b2) == pytest.approx(p.beta2_sigma_per_s2, rel=0.15)
    assert all(d.a3_per_s > 0 for d in draws)
    assert a.mass_kg == p.mass_kg and a.a2_n_per_m == p.a2_n_per_m  # unperturbed in the benchmark
    # the config key selects a perturbed plant
    plant = BenchmarkPlant(variant(benchmark_rig_config(), benchmark__perturbation_seed=1), 0)
    assert dataclasses.replace(plant.params, perturbation_seed=None) == a


def test_sample_follows_every_change_of_state(cfg):
    """sample() is built once per advance; a supply change, an advance and a reset show at once."""
    plant = HydraulicPlant(cfg, 0)
    plant.advance(1.0, 1e-3)
    first = plant.sample()
    assert plant.sample() is first  # no new state: the same sample
    plant.set_supply_pressure_pa(16e6)
    assert plant.sample().supply_pa == 16e6
    plant.advance(1.0, 1e-3)
    assert plant.sample().time_s == pytest.approx(2e-3) and plant.sample().true_disp_m != first.true_disp_m
    plant.reset()
    assert plant.sample().time_s == 0.0 and plant.sample().supply_pa == cfg.cylinder.supply_pressure_pa
