"""PID inner loop: closed-loop time constant, derivative filter, anti-windup, output limit."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.control.pid import PID
from rths_common.errors import ConfigError

G_X = 100.0      # transducer gain [V/m] of the default rig
K_V = 0.09       # valve-to-velocity gain [m/s per V]: K_vel = K_p G_X K_V = 9.0 K_p 1/s (literature §5.2)


def integrator_run(pid: PID, setpoint_m: np.ndarray, dt_s: float, kv: float = K_V) -> tuple[np.ndarray, np.ndarray]:
    """Pure integrator plant x' = K_v u, exact under zero-order hold: x(k+1) = x(k) + K_v T u(k)."""
    n = setpoint_m.size
    x = np.zeros(n)
    u = np.zeros(n)
    xk = 0.0
    for k in range(n):
        x[k] = xk
        u[k] = pid.step(setpoint_m[k], xk)
        xk += kv * dt_s * u[k]
    return x, u


@pytest.mark.parametrize("dt_s", [1e-3, 1e-4])
def test_p_loop_on_integrator_has_time_constant_one_over_kp_kv_g(dt_s):
    kp = 8.0
    lam = kp * G_X * K_V                 # 72 1/s -> tau = 13.9 ms (the rig's P-loop lag)
    pid = PID(dt_s, kp_v_per_v=kp, transducer_gain_v_per_m=G_X)
    n = int(0.1 / dt_s)
    x, u = integrator_run(pid, np.full(n, 1e-3), dt_s)   # 1 mm step: u = 0.8 V, far from the limit
    e = 1e-3 - x
    k = np.arange(n)
    keep = e > 1e-9
    slope = np.polyfit(k[keep], np.log(e[keep]), 1)[0]
    tau_fit = -dt_s / slope
    # exact discrete pole z = 1 - lam T, so tau_d = -T / ln(1 - lam T); to first order in lam T the
    # relative discretization error against 1/lam is lam T / 2: bound it by lam T.
    assert tau_fit == pytest.approx(-dt_s / math.log(1.0 - lam * dt_s), rel=1e-6)
    assert abs(tau_fit * lam - 1.0) <= lam * dt_s


def test_derivative_on_measurement_step_response_matches_filter():
    dt, kd, tf = 1e-3, 0.01, 0.002
    pid = PID(dt, kp_v_per_v=0.0, kd_s=kd, derivative_filter_s=tf, transducer_gain_v_per_m=G_X)
    delta_m = 1e-3
    out = [pid.step(0.0, 0.0)]                      # primes the previous measurement
    out += [pid.step(0.0, delta_m) for _ in range(200)]
    d = np.array(out[1:])
    a, b = tf / (tf + dt), kd / (tf + dt)
    expected = -b * G_X * delta_m * a ** np.arange(d.size)
    np.testing.assert_allclose(d, expected, rtol=1e-12, atol=1e-15)
    # area of the filtered derivative of a step = K_d · G · Δ (the ideal derivative's impulse area)
    assert d.sum() * dt == pytest.approx(-kd * G_X * delta_m, rel=a ** d.size + 1e-12)
    # the filter time constant seen in continuous time: -T/ln(a) = T_f + T/2 + O(T²/T_f)
    assert -dt / math.log(a) == pytest.approx(tf + dt / 2, rel=(dt / tf) ** 2 / 12 + 1e-9)


def test_derivative_converges_to_kd_times_rate_and_ignores_setpoint_steps():
    dt, kd, tf = 1e-3, 0.005, 0.003
    pid = PID(dt, kp_v_per_v=0.0, kd_s=kd, derivative_filter_s=tf, transducer_gain_v_per_m=G_X)
    v = 0.02  # m/s ramp of the measurement
    for k in range(100):
        u = pid.step(0.0 if k < 50 else 0.05, v * k * dt)    # setpoint step at k = 50: no kick
    assert u == pytest.approx(-kd * G_X * v, rel=(tf / (tf + dt)) ** 99 + 1e-12)


def _step_overshoot(mode: str, limit_v: float, step_m: float) -> float:
    dt = 1e-3
    # PI on the integrator: s² + λ s + K_v G K_i with λ = 72 1/s and K_i = λ²/(4 K_v G) = 144 1/s
    # (double pole at -36 1/s); the PI zero at -K_i/K_p = -18 1/s gives the linear loop an overshoot.
    pid = PID(dt, kp_v_per_v=8.0, ki_per_s=144.0, output_limit_v=limit_v, transducer_gain_v_per_m=G_X,
              anti_windup=mode)
    x, _ = integrator_run(pid, np.full(1500, step_m), dt)
    return (x.max() - step_m) / step_m


def test_anti_windup_recovers_from_saturation_without_large_overshoot():
    linear = _step_overshoot("none", 10.0, 1e-3)   # 1 mm: never saturates (u0 = 0.8 V)
    # the linear loop's overshoot from its closed-loop poles and zero (double pole p = 36, zero z = 18):
    # y(t) = 1 - e^{-pt}(1 + (p - p²/z) t), peak where y' = 0 -> about 13.5 %
    p, z = 36.0, 18.0
    t = np.linspace(0, 0.5, 50001)
    y = 1 - np.exp(-p * t) * (1 + (p - p * p / z) * t)
    assert linear == pytest.approx(y.max() - 1, abs=0.01)   # 1 ms sampling of a 28 ms time scale
    big = 0.05                                              # 50 mm: u0 = 40 V, saturated ~50 ms
    wound = _step_overshoot("none", 10.0, big)
    clamp = _step_overshoot("clamp", 10.0, big)
    back = _step_overshoot("back_calculation", 10.0, big)
    # the reference case winds up: during the ~Δ/(K_v u_max) = 56 ms saturated ramp the integrator
    # gathers about K_i G (Δ/2) t_sat = 20 V, twice the limit, which only an overshoot can discharge
    assert wound > 2 * linear
    # with anti-windup the integrator holds its pre-saturation value; leaving saturation the loop is
    # the linear one from a nearer start, so its overshoot is at most the linear fraction
    assert clamp <= linear + 0.01
    assert back <= linear + 0.01


@settings(max_examples=60, deadline=None)
@given(kp=st.floats(0, 100), ki=st.floats(0, 1000), kd=st.floats(0, 0.1), tf=st.floats(0, 0.01),
       limit=st.floats(0.1, 10.0), mode=st.sampled_from(["clamp", "back_calculation", "none"]),
       seed=st.integers(0, 2**31 - 1))
def test_output_never_exceeds_the_limit(kp, ki, kd, tf, limit, mode, seed):
    rng = np.random.default_rng(seed)
    pid = PID(1e-3, kp_v_per_v=kp, ki_per_s=ki, kd_s=kd, derivative_filter_s=tf, output_limit_v=limit,
              anti_windup=mode)
    for sp, y, ff in rng.normal(0, 0.1, (200, 3)):
        u = pid.step(sp, y, 20 * ff)
        assert abs(u) <= limit


def test_reset_returns_to_initial_rest_and_reproduces():
    pid = PID(1e-3, kp_v_per_v=5.0, ki_per_s=50.0, kd_s=0.002, derivative_filter_s=0.001)
    sp = 0.01 * np.sin(np.linspace(0, 6, 500))
    first, _ = integrator_run(pid, sp, 1e-3)
    pid.reset()
    assert pid.integral_v == 0.0 and pid.derivative_v == 0.0
    second, _ = integrator_run(pid, sp, 1e-3)
    np.testing.assert_array_equal(first, second)


def test_back_calculation_without_integral_gain_keeps_integral_at_rest():
    pid = PID(1e-3, kp_v_per_v=8.0, anti_windup="back_calculation", tracking_time_s=0.01)
    for _ in range(100):
        assert pid.step(1.0, 0.0) == 10.0
    assert pid.integral_v == 0.0


@pytest.mark.parametrize("kwargs, key", [
    ({"kp_v_per_v": -1.0}, "kp_v_per_v"),
    ({"kp_v_per_v": 1.0, "ki_per_s": -1.0}, "ki_per_s"),
    ({"kp_v_per_v": 1.0, "output_limit_v": 12.0}, "output_limit_v"),
    ({"kp_v_per_v": 1.0, "output_limit_v": 0.0}, "output_limit_v"),
    ({"kp_v_per_v": 1.0, "anti_windup": "magic"}, "anti_windup"),
    ({"kp_v_per_v": 1.0, "ki_per_s": 1.0, "tracking_time_s": 1e-5}, "tracking_time_s"),
    ({"kp_v_per_v": float("nan")}, "kp_v_per_v"),
])
def test_invalid_parameters_are_config_errors_naming_the_key(kwargs, key):
    with pytest.raises(ConfigError) as info:
        PID(1e-3, **kwargs)
    assert info.value.key == key
