"""Explicit integrators against exact solutions: spectral properties, order, stability limits."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from controller.substructure.integrators import CentralDifference, ChenRicles, make_integrator, max_frequency_rad_s
from controller.substructure.models import LinearModel, vrths_benchmark_case
from rths_common.errors import ConfigError

M_KG, F_HZ = 1000.0, 3.0
W = 2 * math.pi * F_HZ
K = M_KG * W * W


def sdof(zeta: float = 0.0) -> LinearModel:
    return LinearModel([[M_KG]], [[2 * zeta * M_KG * W]], [[K]])


def run_free(integ, n_steps: int, x0, v0=None) -> np.ndarray:
    integ.reset(disp_m=x0, vel_m_per_s=v0)
    zero = np.zeros(integ.n_dof)
    out = np.empty((n_steps + 1, integ.n_dof))
    for i in range(n_steps + 1):
        integ.complete_step(zero)
        out[i] = integ.disp_m
    return out


@pytest.mark.parametrize("cls, cos_theta", [
    # CR = trapezoidal rule for linear systems: cos θ = (1 − Ω²/4)/(1 + Ω²/4)
    (ChenRicles, lambda o: (1 - o * o / 4) / (1 + o * o / 4)),
    # central difference: cos θ = 1 − Ω²/2
    (CentralDifference, lambda o: 1 - o * o / 2),
])
def test_undamped_sdof_has_the_methods_exact_discrete_frequency(cls, cos_theta):
    """Free vibration obeys x_{n+1} − 2 cos θ x_n + x_{n−1} = 0 with the method's θ(Ω = ωΔt).

    This is exact for the linear recurrence, so the residual is rounding only (1e-12 of the
    amplitude). θ distinguishes the methods: CR's period is longer, CD's shorter than 2π/ω.
    """
    dt = 0.01
    x = run_free(cls(sdof(), dt), 400, [1.0])[:, 0]
    c = cos_theta(W * dt)
    resid = x[2:] - 2 * c * x[1:-1] + x[:-2]
    assert np.max(np.abs(resid)) < 1e-12
    assert np.max(np.abs(x)) < 1.0 + 0.05          # non-dissipative, no growth (amplitude ~1)
    assert np.max(np.abs(x[-100:])) > 0.95


def forced_exact(t, zeta, f0, w_f):
    """Closed-form response of m ẍ + c ẋ + k x = f0 sin(w_f t) from rest."""
    h = 1.0 / (K - M_KG * w_f ** 2 + 1j * 2 * zeta * M_KG * W * w_f)
    xp = np.imag(f0 * h * np.exp(1j * w_f * t))
    vp0 = np.imag(f0 * h * 1j * w_f)
    xp0 = np.imag(f0 * h)
    wd = W * math.sqrt(1 - zeta ** 2)
    a = -xp0
    b = (-vp0 + zeta * W * a) / wd
    return xp + np.exp(-zeta * W * t) * (a * np.cos(wd * t) + b * np.sin(wd * t))


def forced_error(cls, dt, t_end=2.0, zeta=0.05, f0=1000.0, w_f=2 * math.pi * 2.0) -> float:
    integ = cls(sdof(zeta), dt)
    n = int(round(t_end / dt))
    x = np.empty(n + 1)
    f = np.empty(1)
    for i in range(n + 1):
        f[0] = f0 * math.sin(w_f * i * dt)
        integ.complete_step(f)
        x[i] = integ.disp_m[0]
    t = np.arange(n + 1) * dt
    exact = forced_exact(t, zeta, f0, w_f)
    return float(np.max(np.abs(x - exact)) / np.max(np.abs(exact)))


@pytest.mark.parametrize("cls", [ChenRicles, CentralDifference])
def test_forced_damped_sdof_second_order(cls):
    """Both methods are second order: halving Δt divides the error by ≈ 4.

    The error is C Δt² (1 + O(Δt²)); at ωΔt ≤ 0.04 the O(Δt²) correction is < 1 %, so the ratio
    lies in [3.6, 4.4] with margin for the slowly varying constant. Absolute size: relative phase
    error (ωΔt)²/12 or /24 ≈ 1e-4 at 2 ms, times the ~2π·3·2 rad travelled: about 1e-2 at most.
    """
    e1 = forced_error(cls, 0.002)
    e2 = forced_error(cls, 0.001)
    assert 3.6 < e1 / e2 < 4.4
    assert e1 < 1e-2


@pytest.mark.parametrize("cls", [ChenRicles, CentralDifference])
def test_mdof_free_vibration_against_matrix_exponential(cls):
    """3-storey benchmark frame from an initial deflection, against expm(A t) z0 (exact).

    The error is dominated by the third mode (38 Hz): relative phase error ≈ (ω3Δt)²/12·ω3 t;
    second order is checked by the error ratio when halving Δt (within [3.4, 4.6]).
    """
    model = vrths_benchmark_case(1).full
    x0 = np.array([1e-3, 2e-3, 3e-3])
    n = model.n_dof
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    m_inv = np.linalg.inv(model.mass_kg)
    a[n:, :n] = -m_inv @ model.stiffness_n_per_m
    a[n:, n:] = -m_inv @ model.damping_n_s_per_m
    errs = []
    for dt in (0.0005, 0.00025):
        steps = int(round(0.25 / dt))
        num = run_free(cls(model, dt), steps, x0)
        phi = scipy.linalg.expm(a * dt)
        z = np.concatenate([x0, np.zeros(n)])
        exact = np.empty((steps + 1, n))
        for i in range(steps + 1):
            exact[i] = z[:n]
            z = phi @ z
        errs.append(np.max(np.abs(num - exact)) / np.max(np.abs(exact)))
    assert 3.4 < errs[0] / errs[1] < 4.6
    assert errs[1] < 5e-3


def test_cr_stable_beyond_the_central_difference_limit():
    model = vrths_benchmark_case(1).full
    w_max = max_frequency_rad_s(model.mass_kg, model.stiffness_n_per_m)
    assert w_max / (2 * math.pi) == pytest.approx(38.09, abs=0.01)   # literature §1.4
    dt = 3.0 / w_max                                                  # 1.5x the CD limit
    with pytest.raises(ConfigError) as info:
        CentralDifference(model, dt)
    msg = str(info.value)
    assert "2/omega_max" in msg and f"{2 / w_max * 1e3:.4g} ms" in msg
    CentralDifference(model, 0.99 * 2 / w_max)                        # just inside: accepted
    # CR: undamped copy (worst case, no physical damping to hide growth), 2000 steps.
    undamped = LinearModel(model.mass_kg, np.zeros((3, 3)), model.stiffness_n_per_m)
    x = run_free(ChenRicles(undamped, dt), 2000, [1e-3, -2e-3, 3e-3])
    # CR conserves the discrete energy of a linear undamped system: bounded by the initial
    # energy, |x|_K <= |x0|_K  ->  max |x_i| <= |x0|_K / sqrt(lambda_min(K)).
    kk = model.stiffness_n_per_m
    x0 = np.array([1e-3, -2e-3, 3e-3])
    bound = math.sqrt(x0 @ kk @ x0 / np.linalg.eigvalsh(kk).min())
    assert np.max(np.abs(x)) <= bound * (1 + 1e-9)
    assert np.max(np.abs(x[-200:])) > 0.1 * np.max(np.abs(x0))       # not damped away either


def test_reset_returns_to_rest_and_repeats():
    model = vrths_benchmark_case(1).full
    for name in ("cr", "central_difference"):
        integ = make_integrator(name, model, 0.001)
        f = np.array([100.0, -50.0, 20.0])
        hist = []
        for _ in range(2):
            integ.reset()
            assert np.all(integ.disp_next_m == 0)
            run = []
            for i in range(50):
                integ.complete_step(f * math.sin(0.1 * i))
                run.append(integ.disp_next_m.copy())
            hist.append(np.array(run))
        np.testing.assert_array_equal(hist[0], hist[1])


def test_next_displacement_does_not_depend_on_the_next_force():
    """RTHS contract: x_{i+1} is fixed before the force at x_{i+1} is measured."""
    model = vrths_benchmark_case(1).full
    for name in ("cr", "central_difference"):
        a = make_integrator(name, model, 0.001)
        b = make_integrator(name, model, 0.001)
        for i in range(10):
            f = np.full(3, 100.0 * i)
            a.complete_step(f)
            b.complete_step(f)
        np.testing.assert_array_equal(a.disp_next_m, b.disp_next_m)
        a.complete_step(np.full(3, 1e4))
        b.complete_step(np.full(3, -1e4))
        np.testing.assert_array_equal(a.disp_m, b.disp_m)          # the step just completed
        assert not np.allclose(a.disp_next_m, b.disp_next_m)     # the force acts from here on


def test_unknown_integrator_and_bad_step():
    with pytest.raises(ConfigError, match="'cr'"):
        make_integrator("newmark", sdof(), 0.001)
    with pytest.raises(ConfigError, match="dt_s > 0"):
        ChenRicles(sdof(), 0.0)
