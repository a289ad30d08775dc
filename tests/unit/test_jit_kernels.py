"""The compiled kernels (rths_common/jit.py) against the numpy code they replace.

Both paths compute the same equations; they differ only in the order of the sums inside dot
products (OpenBLAS sums in SIMD lanes, the kernels in index order), i.e. by float64 rounding. In the
CR step that stays at a few ulps (tolerance 1e-12 relative). OSI's recursive least squares carries
each rounding difference forward through P, amplified by its conditioning: over 12 s the two paths
drift apart by ~4e-14 m. The OSI tolerance is therefore physical: 1 nm on Δu (the rig's transducer
resolves 1 µm under 5 µm noise) and 1e-9 relative on θ and P figures. Any wrong index, sign or
factor in a kernel moves Δu by micrometres to millimetres within a second, so each fails them.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.compensation.osi import OnlineSystemIdentification
from controller.substructure.integrators import ChenRicles
from controller.substructure.models import LinearModel
from rths_common import jit

pytestmark = pytest.mark.skipif(not jit.available(), reason="numba not installed or RTHS_JIT=0: nothing compiled")

DT_S = 1e-3
DEMO_OSI = dict(k_lag=2, id_delay=15, p0=100.0, velocity_notch_hz=94.0)


def _lagged_actuator(n: int, seed: int, lag_steps: int = 14) -> tuple[np.ndarray, np.ndarray]:
    """A target (two sines + a sweep, 10 mm) and an actuator that follows it ``lag_steps`` late with
    a gain error and 5 µm noise: what OSI identifies in a real test."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT_S
    target = 0.01 * np.sin(2 * np.pi * 1.1 * t) + 0.003 * np.sin(2 * np.pi * 4.7 * t + 0.3) \
        + 0.002 * np.sin(2 * np.pi * (0.5 + 0.8 * t) * t)
    lagged = np.concatenate([np.zeros(lag_steps), target[:-lag_steps]])
    return target, 0.97 * lagged + rng.normal(0.0, 5e-6, n)


def _run_osi(comp: OnlineSystemIdentification, target: np.ndarray, measured: np.ndarray,
             missing: set[int]) -> tuple[np.ndarray, list[dict]]:
    out = np.empty(len(target))
    diags = []
    for i, (u, m) in enumerate(zip(target, measured)):
        out[i] = comp.step(float(u), math.nan if i in missing else float(m))
        if i % 97 == 0:
            diags.append(comp.diagnostics())
    return out, diags


# the demo's "OSI as published" case: K = D = 15, the plain (unnormalized) RLS, no gate
AS_PUBLISHED = dict(k_lag=15, id_delay=15, normalize=False, gate_vel_m_per_s=0.0, gate_disp_m=0.0)


@pytest.mark.parametrize("params", [DEMO_OSI, dict(k_lag=16), dict(k_lag=4, n_u=3, forgetting_factor=0.96),
                                    AS_PUBLISHED], ids=["demo", "seed-default", "short", "as-published"])
def test_osi_compiled_equals_numpy(params):
    n = 12_000
    target, measured = _lagged_actuator(n, seed=3)
    missing = set(range(5000, 5012)) | {7001}  # a feedback gap and a single NaN: the skip logic
    fast = OnlineSystemIdentification(DT_S, **params)
    with jit.off():
        ref = OnlineSystemIdentification(DT_S, **params)
    assert fast._k_update is not None and ref._k_update is None
    out_fast, d_fast = _run_osi(fast, target, measured, missing)
    out_ref, d_ref = _run_osi(ref, target, measured, missing)
    du_fast, du_ref = out_fast - target, out_ref - target
    peak = np.max(np.abs(du_ref))
    assert peak > 1e-4, "the case must engage the compensation"
    assert np.max(np.abs(du_fast - du_ref)) <= 1e-9
    for a, b in zip(d_fast, d_ref):
        for key in ("updates", "gated", "fallbacks", "healthy", "nan_inputs"):
            assert a[key] == b[key], key
        for key in ("theta_norm", "cov_trace", "est_delay_s", "delta_u_m", "gain"):
            assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-15), key


def test_osi_compiled_fallback_and_restart_match_numpy():
    """A measurement that stops following (the actuator sticks): the health monitor falls back,
    ramps the gain down and restarts identification on both paths at the same samples."""
    n = 9000
    target, measured = _lagged_actuator(n, seed=5)
    measured[4000:] = measured[4000]  # stuck actuator
    fast = OnlineSystemIdentification(DT_S, **DEMO_OSI)
    with jit.off():
        ref = OnlineSystemIdentification(DT_S, **DEMO_OSI)
    out_fast, d_fast = _run_osi(fast, target, measured, set())
    out_ref, d_ref = _run_osi(ref, target, measured, set())
    assert d_ref[-1]["fallbacks"] >= 1
    assert [d["fallbacks"] for d in d_fast] == [d["fallbacks"] for d in d_ref]
    assert [d["healthy"] for d in d_fast] == [d["healthy"] for d in d_ref]
    assert np.max(np.abs(out_fast - out_ref)) <= 1e-9


def _frame() -> LinearModel:
    m = np.diag([1000.0, 1000.0, 1000.0])
    k = 1.0e6 * np.array([[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 1.0]])
    c = 0.002 * k + 0.1 * m
    return LinearModel(mass_kg=m, damping_n_s_per_m=c, stiffness_n_per_m=k)


@pytest.mark.parametrize("start", ["rest", "deflected"])
def test_cr_compiled_equals_numpy(start):
    model = _frame()
    rng = np.random.default_rng(11)
    forces = rng.normal(0.0, 2.0e3, (5000, 3))
    fast = ChenRicles(model, DT_S)
    with jit.off():
        ref = ChenRicles(model, DT_S)
    assert fast._kernel is not None and ref._kernel is None
    if start == "deflected":  # the first step's velocity correction (a_0 != 0)
        for integ in (fast, ref):
            integ.reset(disp_m=[0.01, 0.02, 0.025], vel_m_per_s=[0.0, 0.1, 0.0])
    peak = 0.0
    for f in forces:
        fast.complete_step(f.copy())
        ref.complete_step(f.copy())
        peak = max(peak, float(np.max(np.abs(ref.disp_m))))
        for name in ("disp_m", "vel_m_per_s", "acc_m_per_s2", "disp_next_m"):
            a, b = getattr(fast, name), getattr(ref, name)
            scale = float(np.max(np.abs(b))) or 1.0
            assert np.max(np.abs(a - b)) <= 1e-12 * scale, name
    assert peak > 1e-3


def test_cr_kernel_takes_lists_and_integer_forces():
    integ = ChenRicles(_frame(), DT_S)
    with jit.off():
        ref = ChenRicles(_frame(), DT_S)
    integ.complete_step([100, 0, -50])
    ref.complete_step(np.array([100.0, 0.0, -50.0]))
    np.testing.assert_allclose(integ.disp_next_m, ref.disp_next_m, rtol=1e-13, atol=0)


def test_status_names_the_path():
    assert jit.status().startswith("compiled (numba ")
