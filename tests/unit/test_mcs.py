"""MCS outer loop and the composed displacement law (pid, mcs_pid, direct).

Plants (exact zero-order-hold discretizations, 1 kHz):
* "first-order": the pure integrator x' = K_v u; under the P loop it is a first-order closed loop;
* "rig": integrator + 2 ms first-order valve lag + 1 ms transport delay, K_vel = 9.0 K_p 1/s
  (``reference/rths_literature.md`` §5.2: the default rig's loop velocity gain).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from controller.control.law import DIAGNOSTIC_KEYS, ControlConfig, DisplacementLaw, McsConfig, PidConfig
from controller.control.mcs import MCS
from rths_common.errors import ConfigError
from rths_common.tomlconfig import check_defaults, from_mapping

DT = 1e-3
G_X = 100.0
K_V = 0.09   # m/s per V


class LagDelayIntegrator:
    """x' = K_v s, τ_v s' = u(t − d) − s; exact ZOH; d = whole samples of transport delay."""

    def __init__(self, tau_v_s: float = 0.002, delay_samples: int = 1, kv: float = K_V, dt_s: float = DT):
        self.delay = delay_samples
        if tau_v_s > 0:
            m = np.zeros((3, 3))
            m[0, 1] = kv
            m[1, 1] = -1.0 / tau_v_s
            m[1, 2] = 1.0 / tau_v_s
            e = expm(m * dt_s)
            self.phi = e[:2, :2].copy()
            self.gam = e[:2, 2].copy()
        else:  # pure integrator: the "spool" state is the input itself
            self.phi = np.array([[1.0, 0.0], [0.0, 0.0]])
            self.gam = np.array([kv * dt_s, 0.0])
        self.s = np.zeros(2)
        self.buf = [0.0] * delay_samples

    def step(self, u: float) -> float:
        if self.delay:
            self.buf.append(u)
            u = self.buf.pop(0)
        self.s = self.phi @ self.s + self.gam * u
        return float(self.s[0])


def simulate(law: DisplacementLaw, plant, target_m: np.ndarray):
    n = target_m.size
    xm = np.zeros(n)
    gains = np.zeros((n, 2))
    u = np.zeros(n)
    x = 0.0
    for k in range(n):
        xm[k] = x
        u[k] = law.step(target_m[k], x)
        d = law.diagnostics()
        gains[k] = d["K"], d["K_R"]
        x = plant.step(u[k])
    return xm, gains, u


def nrms_pct(xm, xt):
    """J2 of the benchmark: 100 σ(x_m − x_t)/σ(x_t)."""
    return 100.0 * np.std(xm - xt) / np.std(xt)


def sine(duration_s=20.0, amp_m=0.01, f_hz=1.0):
    t = np.arange(int(round(duration_s / DT)) + 1) * DT
    return amp_m * np.sin(2 * np.pi * f_hz * t)


def last(seconds):
    return slice(-int(seconds / DT), None)


def steady_error_pct(h_of_z, f_hz):
    """100 |1 − H(e^{jωT})|: steady-state NRMS of the error of a loop H tracking a sine."""
    z = np.exp(1j * 2 * np.pi * f_hz * DT)
    return 100.0 * abs(1.0 - h_of_z(z))


def mcs_pid(**mcs):
    return ControlConfig(law="mcs_pid", mcs=dataclasses.replace(McsConfig(), **mcs))


# ----------------------------------------------------------------------------- reference model


def test_first_order_reference_model_is_zoh_exact():
    tau = 0.005
    m = MCS(DT, alpha_per_v2_s=1e-9, model_time_constant_s=tau)
    m.step(0.0, 0.0)                       # primes x_r = 0
    ye = []
    for _ in range(50):
        m.step(1.0, 0.0)                   # unit step demand, plant held at 0: y_e = x_r
        ye.append(m.error_v)
    k = np.arange(50)
    np.testing.assert_allclose(ye, 1.0 - np.exp(-k * DT / tau), atol=1e-12)


def test_second_order_reference_model_is_zoh_exact():
    f, cv = 30.0, 0.02
    w = 2 * np.pi * f
    m = MCS(DT, alpha_per_v2_s=1e-9, model_order=2, model_frequency_hz=f, model_damping=1.0,
            velocity_weight_s=cv)
    m.step(0.0, 0.0)
    ye = []
    for _ in range(60):
        m.step(1.0, 0.0)
        ye.append(m.error_v)
    t = np.arange(60) * DT
    xr = 1 - (1 + w * t) * np.exp(-w * t)   # critically damped step response
    vr = w * w * t * np.exp(-w * t)
    np.testing.assert_allclose(ye, xr + cv * vr, atol=1e-10)


def test_second_order_output_error_must_be_positive_real():
    with pytest.raises(ConfigError) as info:
        MCS(DT, alpha_per_v2_s=1.0, model_order=2, model_frequency_hz=30.0, model_damping=1.0,
            velocity_weight_s=1.0 / (2 * 2 * np.pi * 30.0))
    assert info.value.key == "velocity_weight_s"


def test_hold_sign_freezes_integral_adaptation_in_the_saturated_direction():
    def run(hold):
        m = MCS(DT, alpha_per_v2_s=100.0, beta_per_v2=0.0)
        m.step(0.0, 0.0)
        for _ in range(20):
            m.step(1.0, 0.0, hold)        # y_e > 0: adaptation would raise u
        return m.K_R
    assert run(+1) == 0.0                 # saturated high: frozen
    assert run(-1) > 0.0                  # saturated low: adapting upwards moves out of saturation
    assert run(0) == run(-1)


# ----------------------------------------------------------------------------- tracking


def test_mcs_pid_lowers_tracking_error_on_first_order_plant():
    xt = sine(20.0)
    pid_x, _, _ = simulate(DisplacementLaw(ControlConfig(law="pid"), DT), LagDelayIntegrator(0.0, 0), xt)
    mcs_x, gains, _ = simulate(DisplacementLaw(ControlConfig(), DT), LagDelayIntegrator(0.0, 0), xt)
    e_pid = nrms_pct(pid_x[last(5)], xt[last(5)])
    e_mcs = nrms_pct(mcs_x[last(5)], xt[last(5)])
    # harness check: the P loop is x(k+1) = (1 − ε) x + ε r, ε = K_p G K_v T, so the error is exactly
    # |1 − ε/(z − 1 + ε)| (8.70 % at 1 Hz); 0.05 points allow for the transient left after 15 s
    eps = 8.0 * G_X * K_V * DT
    assert e_pid == pytest.approx(steady_error_pct(lambda z: eps / (z - 1 + eps), 1.0), abs=0.05)
    # MCS makes the plant follow the 5 ms reference model: it cannot do better than the model's own
    # error |1 − (1 − Φ)/(z − Φ)| (3.5 %); it must remove a worthwhile share (>= 10 %) of the P error
    phi = math.exp(-DT / 0.005)
    e_model = steady_error_pct(lambda z: (1 - phi) / (z - phi), 1.0)
    assert e_model < e_mcs <= 0.9 * e_pid
    assert np.all(np.abs(gains) <= McsConfig().gain_limit_v_per_v)


def test_mcs_gains_move_monotonically_toward_model_matching_values():
    # first-order plant, 10 ms model: x(k+1) = (1 − K_vT(K_p − K))x + K_vT(K_p + K_R)r matches
    # x_r(k+1) = Φ x_r + (1 − Φ) r exactly at K* = K_p − (1 − Φ)/(G K_v T), K_R* = −K*
    cfg = mcs_pid(alpha_per_v2_s=1000.0, model_time_constant_s=0.01, leakage_per_s=0.0, gain_limit_v_per_v=100.0)
    xt = sine(20.0)
    _, gains, _ = simulate(DisplacementLaw(cfg, DT), LagDelayIntegrator(0.0, 0), xt)
    phi = math.exp(-DT / 0.01)
    k_star = 8.0 - (1 - phi) / (G_X * K_V * DT)          # -2.57
    at = [gains[int(s / DT)] for s in (2, 5, 10, 15, 20)]
    dist = [abs(g[0] - k_star) + abs(g[1] + k_star) for g in at]
    assert all(b < a for a, b in zip(dist, dist[1:]))
    assert all(k_star < g[0] < 0 and 0 < g[1] < -k_star for g in at)   # approach without overshoot


def test_mcs_pid_lowers_tracking_error_on_rig_like_plant():
    xt = sine(20.0)
    pid_x, _, _ = simulate(DisplacementLaw(ControlConfig(law="pid"), DT), LagDelayIntegrator(), xt)
    mcs_x, gains, u = simulate(DisplacementLaw(ControlConfig(), DT), LagDelayIntegrator(), xt)
    e_pid = nrms_pct(pid_x[last(5)], xt[last(5)])
    e_mcs = nrms_pct(mcs_x[last(5)], xt[last(5)])
    # measured (docs/control.md): P alone 8.7 %, default mcs_pid 7.1 % after 20 s
    assert e_mcs <= 0.9 * e_pid
    assert np.all(np.abs(gains) <= McsConfig().gain_limit_v_per_v)
    # no chatter: a sine command of amplitude A volts has a total variation of 4 A f per second; the
    # valve needs A = 2π f X / K_v = 0.70 V for X = 10 mm at 1 Hz; allow twice that
    a_v = 2 * np.pi * 1.0 * 0.01 / K_V
    tv_per_s = np.abs(np.diff(u[last(5)])).sum() / 5.0
    assert tv_per_s < 2 * 4 * a_v * 1.0


# ----------------------------------------------------------------------------- wind-up


def _windup_run(**mcs):
    """30 s of the 1 Hz, 10 mm sine at α = 2000: returns K, its integral part K_I, and y_e·x."""
    cfg = mcs_pid(alpha_per_v2_s=2000.0, **mcs)
    law = DisplacementLaw(cfg, DT)
    plant = LagDelayIntegrator()
    xt = sine(30.0)
    k_tot, k_int, yex = (np.zeros(xt.size) for _ in range(3))
    x = 0.0
    for i, r in enumerate(xt):
        u = law.step(r, x)
        k_tot[i], k_int[i], yex[i] = law.mcs.K, law.mcs._ki, law.mcs.error_v * G_X * x
        x = plant.step(u)
    return k_tot, k_int, yex


def test_unbounded_adaptation_winds_up_and_limit_or_leak_keep_gains_bounded():
    off = dict(normalization_v=0.0)
    k_free, _, _ = _windup_run(gain_limit_v_per_v=1e9, leakage_per_s=0.0, **off)
    # wind-up: |K| far beyond any useful value (K_p + |K| = 28 V/V puts K_vel = 250 1/s past the loop's
    # phase-margin limit with 3.5 ms of lag and delay) and still growing over the second half
    assert abs(k_free[-1]) > 20.0
    assert abs(k_free[-1]) > 1.5 * abs(k_free[15000])
    k_lim, _, _ = _windup_run(gain_limit_v_per_v=4.0, leakage_per_s=0.0, **off)
    assert np.max(np.abs(k_lim)) <= 4.0
    # σ-leakage alone: K_I(k) = ρ K_I(k−1) + α T y_e x with ρ = e^{−σT}, so
    # |K_I| <= α T max|y_e x| / (1 − ρ) (≈ α max|y_e x| / σ), and it settles instead of growing:
    # the last 10 s are no larger than the 10 s before (20 % for the oscillation within a cycle)
    sigma = 0.5
    _, ki_leak, yex = _windup_run(gain_limit_v_per_v=1e9, leakage_per_s=sigma, **off)
    bound = 2000.0 * DT * np.max(np.abs(yex)) / (1 - math.exp(-sigma * DT))
    assert np.max(np.abs(ki_leak)) <= bound
    assert np.max(np.abs(ki_leak[-10000:])) <= 1.2 * np.max(np.abs(ki_leak[10000:20000]))
    assert np.max(np.abs(ki_leak[-10000:])) < 0.5 * abs(k_free[-1])


def test_default_safeguards_bound_gains_at_high_alpha():
    k, _, _ = _windup_run()
    assert np.max(np.abs(k)) <= McsConfig().gain_limit_v_per_v


# ----------------------------------------------------------------------------- the law


def test_reset_reproduces_the_run():
    law = DisplacementLaw(ControlConfig(), DT)
    xt = sine(3.0)
    a = simulate(law, LagDelayIntegrator(), xt)
    law.reset()
    b = simulate(law, LagDelayIntegrator(), xt)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_direct_law_is_transducer_gain_times_command_saturated():
    law = DisplacementLaw(ControlConfig(law="direct", output_limit_v=5.0), DT)
    assert law.step(0.01, 123.0) == pytest.approx(1.0)
    assert law.step(0.2, 0.0) == 5.0
    assert law.diagnostics()["saturated"] == 1.0
    assert law.step(-0.2, 0.0) == -5.0


@pytest.mark.parametrize("name", ["pid", "mcs_pid", "direct"])
def test_diagnostics_have_fixed_float_keys_and_output_respects_limit(name):
    law = DisplacementLaw(ControlConfig(law=name, output_limit_v=2.0), DT)
    for k in range(50):
        u = law.step(0.05 * math.sin(k / 5), 0.0)
        assert abs(u) <= 2.0
        d = law.diagnostics()
        assert tuple(d) == DIAGNOSTIC_KEYS
        assert all(isinstance(v, float) for v in d.values())


def test_saturation_is_seen_by_pid_and_mcs():
    cfg = dataclasses.replace(mcs_pid(), pid=PidConfig(kp_v_per_v=8.0, ki_per_s=50.0))
    law = DisplacementLaw(cfg, DT)
    for _ in range(100):
        law.step(1.0, 0.0)                  # 1 m demand: saturated high all along
    assert law.diagnostics()["saturated"] == 1.0
    assert law.pid.integral_v == 0.0        # clamped
    assert law.mcs._kri == 0.0 and law.mcs._ki == 0.0   # frozen from the second cycle on


def test_default_config_is_valid_and_bad_values_name_the_key():
    check_defaults(ControlConfig)
    cfg = ControlConfig()
    assert cfg.pid.kp_v_per_v == 8.0 and cfg.transducer_gain_v_per_m == 100.0
    for data, key in [({"law": "magic"}, "law"),
                      ({"output_limit_v": 12.0}, "output_limit_v"),
                      ({"pid": {"kp_v_per_v": -1.0}}, "pid.kp_v_per_v"),
                      ({"mcs": {"alpha_per_v2_s": 0.0}}, "mcs.alpha_per_v2_s"),
                      ({"mcs": {"model_order": 2, "model_frequency_hz": 30.0, "velocity_weight_s": 1e-3}},
                       "mcs.velocity_weight_s"),
                      ({"law": "pid", "pid": {"kp_v_per_v": 0.0}}, "pid.kp_v_per_v")]:
        with pytest.raises(ConfigError) as info:
            from_mapping(ControlConfig, data, source="test.toml")
        assert info.value.key == key
        assert "test.toml" in str(info.value)


def test_rules_that_need_the_period_are_checked_at_construction_with_the_key():
    cfg = ControlConfig(pid=PidConfig(ki_per_s=10.0, anti_windup="back_calculation", tracking_time_s=1e-4))
    with pytest.raises(ConfigError) as info:
        DisplacementLaw(cfg, DT)
    assert info.value.key == "pid.tracking_time_s"
    with pytest.raises(ConfigError):
        DisplacementLaw(ControlConfig(), 0.0)


def test_config_round_trips_through_toml():
    import tomllib

    from rths_common.tomlconfig import dumps
    cfg = ControlConfig(law="pid", pid=PidConfig(ki_per_s=3.0, tracking_time_s=0.05),
                        mcs=dataclasses.replace(McsConfig(), beta_per_v2=2.0, model_order=2))
    assert from_mapping(ControlConfig, tomllib.loads(dumps(cfg))) == cfg
