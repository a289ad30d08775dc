"""OSI's kernels (controller/compensation/_osi_kernels.py) run as plain Python against osi.py's numpy code.

tests/unit/test_jit_kernels.py checks the compiled kernels against the numpy code, and skips where
nothing is compiled (``RTHS_JIT=0``, no numba). This test runs the same kernel source uncompiled, so
it runs everywhere, and a mutation tool that mutates the Python source (docs/mutation.md) sees each
kernel line tested. The kernels sum in index order, the numpy code through OpenBLAS; the tolerance is
the one test_jit_kernels.py derives: 1 nm on Δu and 1e-9 relative on the diagnostics.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.compensation.osi import OnlineSystemIdentification
from rths_common import jit

DT_S = 1e-3
N_CYCLES = 4000  # the gate opens at ~0.3 s, the fit settles within 2 s; pure-Python kernels are slow
# (Σa, Σb) -> τ = Σb·K·dt / (1 + Σa) at K 2, dt 1 ms; 0 where 1 + Σa vanishes, |θ| overflows, or τ does
LEAD_CASES = [((0.5, 2.0), 4e-3 / 1.5), ((-1.0, 2.0), 0.0), ((0.0, 1e308), 0.0), ((-1.0 + 1e-5, 5e306), 0.0)]
LEAD_IDS = ["defined", "den-zero", "overflow", "lead-overflow"]


def _case(n: int, seed: int, lag_steps: int = 14) -> tuple[np.ndarray, np.ndarray]:
    """A 10 mm two-sine target and an actuator 14 ms late with a 3 % gain error and 5 µm noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT_S
    target = 0.01 * np.sin(2 * np.pi * 1.1 * t) + 0.003 * np.sin(2 * np.pi * 4.7 * t + 0.3)
    lagged = np.concatenate([np.zeros(lag_steps), target[:-lag_steps]])
    return target, 0.97 * lagged + rng.normal(0.0, 5e-6, n)


def _run(comp: OnlineSystemIdentification, target, measured, missing) -> tuple[np.ndarray, list[dict]]:
    out = np.empty(len(target))
    diags = []
    for i, (u, m) in enumerate(zip(target, measured)):
        out[i] = comp.step(float(u), math.nan if i in missing else float(m))
        if i % 97 == 0:
            diags.append(comp.diagnostics())
    return out, diags


@pytest.mark.parametrize("params", [dict(k_lag=2, id_delay=15, p0=100.0, velocity_notch_hz=94.0),
                                    dict(k_lag=15, id_delay=15, normalize=False, gate_vel_m_per_s=0.0,
                                         gate_disp_m=0.0),
                                    dict(k_lag=1, id_delay=15)],
                         ids=["demo", "as-published", "k1"])
def test_python_kernels_equal_numpy(params, monkeypatch):
    target, measured = _case(N_CYCLES, seed=3)
    missing = set(range(2500, 2512)) | {3001}          # a feedback gap and a single NaN
    with jit.off():
        ref = OnlineSystemIdentification(DT_S, **params)
    monkeypatch.setattr(jit, "kernel", lambda py_func, signature: py_func)
    py = OnlineSystemIdentification(DT_S, **params)
    assert py._k_update is not None and ref._k_update is None
    out_py, d_py = _run(py, target, measured, missing)
    out_ref, d_ref = _run(ref, target, measured, missing)
    du_ref = out_ref - target
    assert np.max(np.abs(du_ref)) > 1e-4, "the case must engage the compensation"
    assert np.max(np.abs(out_py - out_ref)) <= 1e-9
    assert np.array_equal(py._P, py._P.T)                # kept exactly symmetric, as the numpy path keeps it
    for a, b in zip(d_py, d_ref):
        for key in ("updates", "gated", "fallbacks", "healthy", "nan_inputs"):
            assert a[key] == b[key], key
        for key in ("theta_norm", "cov_trace", "est_delay_s", "delta_u_m", "gain"):
            assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-15), key


@pytest.mark.parametrize("case", ["held", "tiny"])
def test_python_kernels_hold_each_excitation_gate(case, monkeypatch):
    """The kernel's copy of the excitation gates (test_osi_equations.py holds the numpy one): a target
    held at 5 mm with the actuator 10 % short (no velocity, but a 0.5 mm error in the window) and a
    0.1 mm, 5 Hz sine (velocity above the gate, amplitude below) identify nothing."""
    monkeypatch.setattr(jit, "kernel", lambda py_func, signature: py_func)
    t = np.arange(3000) * DT_S
    target = np.full(t.size, 5e-3) if case == "held" else 1e-4 * np.sin(2 * np.pi * 5.0 * t)
    comp = OnlineSystemIdentification(DT_S)
    assert comp._k_update is not None
    for x in target:
        comp.step(float(x), float(x) * 0.9)
    assert comp.diagnostics()["updates"] == 0.0 and comp.diagnostics()["gated"] == 1.0


@pytest.mark.parametrize("theta_ab, want", LEAD_CASES, ids=LEAD_IDS)
def test_the_kernel_figures_give_the_identified_lead_and_zero_where_undefined(theta_ab, want):
    """τ = Σb·K·dt / (1 + Σa) (docs/osi.md, diagnostics); 0 where 1 + Σa vanishes or τ overflows, so that
    telemetry never holds a non-finite lead. Two groups of (a, b, c), K 2, dt 1 ms."""
    from controller.compensation import _osi_kernels as kern

    a, b = theta_ab
    theta = np.array([a / 2, b / 2, 0.3, a / 2, b / 2, -0.1])
    P = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    with np.errstate(over="ignore"):                    # |θ|² overflows in the last case: inf is its norm
        norm, tr, delay = kern.figures(theta, P, 2, 2, DT_S)
        assert norm == pytest.approx(float(np.linalg.norm(theta)), rel=1e-15)
    assert tr == 21.0
    assert isinstance(delay, float) and delay == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("theta_ab, want", LEAD_CASES, ids=LEAD_IDS)
def test_the_numpy_lead_is_the_same_formula(theta_ab, want):
    """osi.py's own estimated_delay_s (RTHS_JIT=0, no numba) against the same cases as the kernel's."""
    with jit.off():
        comp = OnlineSystemIdentification(DT_S, k_lag=2, n_u=2)
    a, b = theta_ab
    comp._theta[:] = [[a / 2, b / 2, 0.3], [a / 2, b / 2, -0.1]]
    assert comp.estimated_delay_s() == pytest.approx(want, rel=1e-12)
