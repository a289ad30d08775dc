"""Anchor compensators (polynomial, inverse, adaptive inverse, ATS, model-based) and helpers.

Toy plant: 12 ms first-order lag + 2 ms delay at 1 kHz, low-frequency delay 14.5 ms (derivation in
test_compensation_osi.py). Expected residual delays follow from each method's lead:
polynomial extrapolation by τ_c leaves 14.5 ms − τ_c; inverse compensation with α leads by
(α − 1)·dt (its first-order expansion, literature §3.2).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from controller.compensation import create, fit_three_pole_model, three_pole_frf
from controller.compensation._discrete import SosFilter, backward_difference_weights
from controller.compensation.model_based import ModelBasedFeedforward
from controller.compensation.polynomial import lagrange_extrapolation_coefficients
from controller.reports.metrics import nrms_error_pct as j2_percent
from controller.reports.metrics import tracking_delay_s
from rths_common.errors import ConfigError
from tests.kits.toy import ToyActuator, earthquake_like_target, simulate

DT_S = 1e-3
PLANT_DELAY_S = 0.003 + math.exp(-1 / 12) / (1 - math.exp(-1 / 12)) * DT_S  # 14.5 ms
STEADY = slice(10_000, None)


@pytest.fixture(scope="module")
def x_t() -> np.ndarray:
    return earthquake_like_target(DT_S, seed=0)


def _run(name, params, x_t, noise_m=5e-6):
    comp = create(name, DT_S, params)
    _, pos = simulate(comp, x_t, ToyActuator(DT_S, noise_m=noise_m, seed=3))
    return comp, j2_percent(pos[STEADY], x_t[STEADY]), tracking_delay_s(pos[STEADY], x_t[STEADY],
                                                                        DT_S)[0]


# ------------------------------------------------------------------ polynomial (Horiuchi)
@pytest.mark.parametrize("r", [0.5, 2.5, 14.0])
def test_lagrange_coefficients_match_the_closed_forms(r):
    np.testing.assert_allclose(lagrange_extrapolation_coefficients(1, r), [1 + r, -r])
    np.testing.assert_allclose(lagrange_extrapolation_coefficients(2, r),
                               [(r + 1) * (r + 2) / 2, -r * (r + 2), r * (r + 1) / 2])
    np.testing.assert_allclose(lagrange_extrapolation_coefficients(3, r),
                               [(r + 1) * (r + 2) * (r + 3) / 6, -r * (r + 2) * (r + 3) / 2,
                                r * (r + 1) * (r + 3) / 2, -r * (r + 1) * (r + 2) / 6])


@pytest.mark.parametrize("order", [1, 2, 3])
def test_polynomial_is_exact_for_polynomials_of_its_order(order):
    comp = create("polynomial", DT_S, {"delay_s": 0.005, "order": order, "spacing": 2})
    t = np.arange(200) * DT_S
    coeffs = [0.001, 0.3, -2.0, 15.0][: order + 1]
    x = sum(c * t ** k for k, c in enumerate(coeffs))
    out = [comp.step(float(v), 0.0) for v in x]
    expect = sum(c * (t + 0.005) ** k for k, c in enumerate(coeffs))
    np.testing.assert_allclose(out[10:], expect[10:], rtol=0, atol=1e-12)


@pytest.mark.parametrize("order", [1, 3])
def test_polynomial_with_the_nominal_delay_leaves_the_half_sample(x_t, order):
    _, j2, delay = _run("polynomial", {"delay_s": 0.014, "order": order}, x_t)
    assert delay == pytest.approx(PLANT_DELAY_S - 0.014, abs=0.3e-3)
    assert j2 < 1.5  # 100·ω·0.5 ms = 0.5 %, plus the extrapolation error


# ------------------------------------------------------------------ inverse (Chen & Ricles)
def test_inverse_formula():
    comp = create("inverse", DT_S, {"delay_s": 0.010})  # alpha = 10
    assert comp.step(1.0, 0.0) == pytest.approx(10.0)
    assert comp.step(1.5, 0.0) == pytest.approx(10 * 1.5 - 9 * 1.0)
    assert create("inverse", DT_S, {"delay_s": 0.0}).step(2.0, 0.0) == 2.0  # alpha clamped to 1


def test_inverse_leads_by_alpha_minus_one_steps(x_t):
    _, j2, delay = _run("inverse", {"delay_s": 0.014}, x_t)
    assert delay == pytest.approx(PLANT_DELAY_S - 0.013, abs=0.3e-3)
    assert j2 < 2.5  # 100·ω·1.5 ms = 1.4 %


def test_tracking_indicator_is_positive_for_lag():
    comp = create("adaptive_inverse", DT_S, {"kp_per_m2": 0.0})
    t = np.arange(2000) * DT_S
    w = 2 * np.pi * 1.5
    for a, b in zip(0.01 * np.sin(w * t), 0.01 * np.sin(w * (t - 0.01))):
        comp.step(float(a), float(b))
    # d(TI)/dt = ½ A² ω sin(ωτ) for x_t = A sin ωt, x_m = A sin ω(t − τ) (docstring derivation)
    expect = 0.5 * 0.01 ** 2 * w * math.sin(w * 0.01) * t[-1]
    assert comp.diagnostics()["tracking_indicator_m2"] == pytest.approx(expect, rel=0.02)


def test_adaptive_inverse_finds_the_plant_delay(x_t):
    # starts at 10 ms; converges where the lead (α − 1)·dt equals the plant delay: α = 15.5
    comp, j2, delay = _run("adaptive_inverse", {"delay_s": 0.010}, x_t)
    assert comp.diagnostics()["alpha"] == pytest.approx(PLANT_DELAY_S / DT_S + 1, abs=0.5)
    assert abs(delay) < 0.5e-3
    assert j2 < 1.0


def test_adaptive_inverse_rejects_initial_delay_above_bound():
    with pytest.raises(ConfigError, match="delay_s"):
        create("adaptive_inverse", DT_S, {"delay_s": 0.1, "delay_max_s": 0.05})


# ------------------------------------------------------------------ ATS (Chae et al.)
def test_ats_identifies_the_plant(x_t):
    comp, j2, delay = _run("ats", {}, x_t)
    diag = comp.diagnostics()
    assert diag["a0"] == pytest.approx(1.0, abs=0.02)  # unity DC gain plant
    assert diag["est_delay_s"] == pytest.approx(PLANT_DELAY_S, abs=0.5e-3)
    assert abs(delay) < 0.5e-3
    assert j2 < 1.0


def test_ats_rate_of_change_and_bounds_hold(x_t):
    comp = create("ats", DT_S, {"delay_s": 0.0})
    plant = ToyActuator(DT_S)
    a1 = []
    for v in x_t[:8000]:
        plant.advance(comp.step(float(v), plant.measure()))
        a1.append(comp.diagnostics()["a1_s"])
    a1 = np.array(a1)
    # MRC 0.05 s/s, per solve of 16 samples: 0.05*0.016 = 0.8 ms
    assert np.max(np.abs(np.diff(a1))) <= 0.05 * 16 * DT_S * (1 + 1e-9)
    assert np.all((a1 >= 0.0) & (a1 <= 0.08))


def test_ats_validates_filter_against_nyquist():
    with pytest.raises(ConfigError, match="filter_hz"):
        create("ats", DT_S, {"filter_hz": 600.0})
    with pytest.raises(ConfigError, match="a0_min"):
        create("ats", DT_S, {"a0_min": 1.2, "a0_max": 1.1})


# ------------------------------------------------------------------ model-based (Carrion & Spencer)
def _toy_frf(freq_hz):
    a = math.exp(-DT_S / 0.012)
    z = np.exp(2j * np.pi * freq_hz * DT_S)
    return (1 - a) * z ** -3 / (1 - a / z)


def test_fit_recovers_an_exact_three_pole_model():
    true = {"b0": 4.0e6, "a0": 4.0e6, "a1": 9.0e4, "a2": 400.0}
    f = np.linspace(0.2, 30.0, 60)
    s = 2j * np.pi * f
    g = true["b0"] / (s ** 3 + true["a2"] * s ** 2 + true["a1"] * s + true["a0"])
    fit = fit_three_pole_model(f, g)
    assert set(fit) == set(true)  # exactly the model_based parameters
    for key, value in true.items():
        assert fit[key] == pytest.approx(value, rel=1e-6)
    np.testing.assert_allclose(three_pole_frf(fit, f), g, rtol=1e-6)
    create("model_based", DT_S, fit)


def test_fit_rejects_bad_data():
    with pytest.raises(ConfigError):
        fit_three_pole_model([1.0], [1.0 + 0j])
    with pytest.raises(ConfigError):
        fit_three_pole_model([0.0, 1.0], [1.0, 1.0])


def test_model_based_with_a_fitted_model_tracks(x_t):
    f = np.linspace(0.1, 20.0, 100)
    g = _toy_frf(f)
    model = fit_three_pole_model(f, g)
    # the toy plant (one pole and a 3-sample delay) is not 3-pole, but the delay's phase at 20 Hz is
    # only 2π·20·3 ms = 0.4 rad, which two extra poles approximate to second order: expect < 1 %
    # relative error; its low-frequency delay a1/a0 must match 14.5 ms
    rel = np.sqrt(np.mean(np.abs(three_pole_frf(model, f) - g) ** 2 / np.abs(g) ** 2))
    assert rel < 0.01
    assert model["a1"] / model["a0"] == pytest.approx(PLANT_DELAY_S, abs=0.3e-3)
    comp = ModelBasedFeedforward.from_model(DT_S, model)
    _, pos = simulate(comp, x_t, ToyActuator(DT_S, noise_m=5e-6, seed=3))
    assert j2_percent(pos[STEADY], x_t[STEADY]) < 1.0
    assert abs(tracking_delay_s(pos[STEADY], x_t[STEADY], DT_S)[0]) < 0.5e-3


def test_model_based_default_is_a_14_5_ms_placeholder():
    p = create("model_based", DT_S, {}).params
    assert p.b0 == pytest.approx(p.a0)  # unity DC gain
    assert p.a1 / p.a0 == pytest.approx(0.0145, abs=0.1e-3)


def test_model_based_feedback_term():
    comp = create("model_based", DT_S, {"kp_fb": 2.0})
    for _ in range(10):
        out = comp.step(0.001, 0.0)
    # constant target: all derivatives zero after 5 samples, u = (a0/b0) x + k (x − x_m)
    assert out == pytest.approx(0.001 + 2.0 * 0.001, rel=1e-9)
    with pytest.raises(ConfigError, match="b0"):
        ModelBasedFeedforward.from_model(DT_S, {"a0": 1.0, "a1": 1.0, "a2": 1.0})


# ------------------------------------------------------------------ helpers
def test_sos_filter_matches_scipy():
    sos = signal.butter(6, 20.0, fs=1000.0, output="sos")
    x = np.random.default_rng(0).standard_normal(3000)
    filt = SosFilter(sos)
    ours = np.array([filt.step(float(v)) for v in x])
    np.testing.assert_allclose(ours, signal.sosfilt(sos, x), rtol=0, atol=1e-12)
    filt.reset()
    assert filt.step(0.0) == 0.0


@pytest.mark.parametrize("deriv,n", [(1, 3), (2, 4), (3, 5), (1, 2)])
def test_backward_differences_exact_on_polynomials(deriv, n):
    w = backward_difference_weights(deriv, n)
    h = 0.01
    for degree in range(n):
        x = [(-k * h) ** degree for k in range(n)]  # samples of t^degree at t = 0, −h, ...
        approx = sum(wk * xk for wk, xk in zip(w, x)) / h ** deriv
        exact = math.factorial(degree) if degree == deriv else 0.0
        assert approx == pytest.approx(exact, abs=1e-6)
