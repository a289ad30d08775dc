"""OSI drops its compensation at once when an identification step goes non-finite (docs/osi.md,
safeguard table: "a non-finite θ/P drops it at once"; "no non-finite output").

Three ways a parameter update can go non-finite, each on the three code paths (the numpy code that
runs with ``RTHS_JIT=0``, the kernels' Python source, and the compiled kernels where numba is on):

* the regression equation itself (a residual that overflows: ε or the denominator non-finite),
* θ overflowing in θ += g·ε while P stays finite,
* P overflowing in P ← (P − g φᵀP)/λ while θ stays finite. The trace ratchet must not hide this:
  scaling an infinite trace back to trace_max leaves a finite trace and NaN in P.

"At once" is what a user sees: the gain is 0 in the very cycle of the update (Δu = 0, not the
0.1 s ramp that a finite |θ| above theta_max gets), and identification restarts from θ = 0, P(0).
States no input reaches in a normal test are made by hand, as in test_osi_equations.py.
"""
from __future__ import annotations

import numpy as np
import pytest

from controller.compensation.osi import OnlineSystemIdentification
from rths_common import jit
from tests.kits.toy import ToyActuator, earthquake_like_target

DT_S = 1e-3
BIG = 1.79e308  # finite; divided by λ = 0.98 it overflows


@pytest.fixture(params=["numpy", "kernels", "compiled"])
def make(request, monkeypatch):
    """A factory of compensators on one code path, restarting from the seed's theta(0) = 0 (the
    registered default restarts from the lead of D, initial_lead; what is checked here is that the
    restart happens at once, from the state the compensator was built to restart from)."""
    factory = _make(request, monkeypatch)
    return lambda **params: factory(**{"initial_lead": False, **params})


def _make(request, monkeypatch):
    if request.param == "numpy":
        def build(**params):
            with jit.off():
                comp = OnlineSystemIdentification(DT_S, **params)
            assert comp._k_update is None
            return comp
    elif request.param == "kernels":
        monkeypatch.setattr(jit, "kernel", lambda py_func, signature: py_func)

        def build(**params):
            return OnlineSystemIdentification(DT_S, **params)
    else:
        if not jit.available():
            pytest.skip("numba not installed or RTHS_JIT=0: nothing compiled")

        def build(**params):
            comp = OnlineSystemIdentification(DT_S, **params)
            assert comp._k_update is not None
            return comp
    return build


def _p0(comp: OnlineSystemIdentification) -> np.ndarray:
    p = comp.params
    return np.diag([p.p0 if j % 3 == 1 else p.p0 * p.p0_ar_ratio for j in range(comp._npar)])


def _assert_dropped_at_once(comp: OnlineSystemIdentification, fallbacks: float = 1.0) -> None:
    d = comp.diagnostics()
    assert d["healthy"] == 0.0 and d["fallbacks"] == fallbacks
    assert d["gain"] == 0.0, "fell back with the ramp, not at once"
    assert np.all(comp._theta == 0.0) and np.array_equal(comp._P, _p0(comp))  # identification restarted
    # and θ(n) of Eqs. (4)-(5), the blend, restarts at 0 and stays there until the next update
    assert np.all(comp._theta_blend == 0.0) and np.all(comp._dtheta == 0.0)


def _first_update_step() -> int:
    """Index of the toy-plant sample whose step makes the first parameter update (gates open)."""
    with jit.off():
        comp = OnlineSystemIdentification(DT_S)
    plant = ToyActuator(DT_S)
    for i, x in enumerate(earthquake_like_target(DT_S, seed=0)):
        plant.advance(comp.step(float(x), plant.measure()))
        if comp.diagnostics()["updates"] > 0:
            return i
    raise AssertionError("no update")


@pytest.mark.parametrize("measured_m, updated", [(-1e306, 0.0), (-1e304, 1.0)],
                         ids=["equation-overflows", "theta-overflows"])
def test_a_finite_but_absurd_measurement_that_overflows_an_update_drops_compensation_at_once(
        make, measured_m, updated):
    """A reading of -1e306 m (finite: the input guard passes it) makes y = e/A overflow, so ε is
    infinite and the update is refused; -1e304 m leaves ε finite, but g·ε overflows θ (P stays
    finite, it does not depend on ε). Both in the first update, where P = P(0) is largest."""
    first = _first_update_step()
    comp = make()
    plant = ToyActuator(DT_S)
    target = earthquake_like_target(DT_S, seed=0)
    for x in target[:first]:
        plant.advance(comp.step(float(x), plant.measure()))
    assert comp.diagnostics()["updates"] == 0.0 and comp._n % comp._K == 0
    with np.errstate(over="ignore", invalid="ignore"):
        u = comp.step(float(target[first]), measured_m)
    assert u == float(target[first])
    # counted as an update only where the equation was finite: the two cases take different branches
    assert comp.diagnostics()["updates"] == updated
    _assert_dropped_at_once(comp)


def test_a_covariance_that_overflows_drops_compensation_at_once(make):
    """λ = 1e-310 (the config accepts any 0 < λ <= 1) makes P/λ overflow at the first update while θ,
    computed with the old P, stays finite. Before the fix the ratchet scaled the infinite trace back
    to trace_max, P held NaN and the compensator went on for another update interval."""
    comp = make(forgetting_factor=1e-310)
    plant = ToyActuator(DT_S)
    for x in earthquake_like_target(DT_S, seed=0)[:3000]:
        before = comp.diagnostics()["updates"]
        with np.errstate(over="ignore", invalid="ignore"):
            plant.advance(comp.step(float(x), plant.measure()))
        if comp.diagnostics()["updates"] > before:
            break
    assert comp.diagnostics()["updates"] == 1.0
    _assert_dropped_at_once(comp)
    assert np.all(np.isfinite(comp._hist))


def _one_update(comp: OnlineSystemIdentification, *, phi, theta, P, e_m: float) -> None:
    """One parameter update of an n_u 1, K 1, D 1 compensator from a regressor, θ and P given by hand:
    φ(n−1) = ``phi`` (a scaled row [−Δu/A, v·K·dt/A, e/A], before the normalization by its velocity
    group), y = e(n)/A (the −Δu(n−1) entry is 0)."""
    assert comp._K == 1 and comp._D == 1 and comp._nu == 1
    pos = comp._L  # n = 0 is sample L of the doubled buffer; any n with n % K == 0 would do
    comp._hist[:] = 0.0
    comp._hist[pos - 2] = phi
    comp._theta.reshape(-1)[:] = theta
    comp._P[:] = P
    comp._peak_m = 0.01  # above the displacement gate
    with np.errstate(over="ignore", invalid="ignore"):
        comp._update(pos, e_m, comp._skip_until)


@pytest.mark.parametrize("where", ["diagonal", "off-diagonal"])
def test_one_entry_of_p_overflowing_drops_compensation_at_once(make, where):
    """φ excites only the velocity parameter, so an entry of P on the others is divided by λ and
    nothing else: BIG/0.98 = inf on the diagonal (trace infinite, ratcheted to a finite one) or off
    it (trace finite). θ stays finite."""
    comp = make(n_u=1, k_lag=1, id_delay=1)
    P = np.eye(3)
    if where == "diagonal":
        P[0, 0] = BIG
    else:
        P[0, 2] = P[2, 0] = BIG
    _one_update(comp, phi=[0.0, 1.0, 0.0], theta=[0.0, 0.5, 0.0], P=P, e_m=1e-3)
    _assert_dropped_at_once(comp)


def test_theta_overflowing_with_p_finite_drops_compensation_at_once(make):
    """g = Pφ/(λ + φᵀPφ) with P[0, 1] = 100: g ≈ (50, 0.5, 0); y = 1e307 (e = 1e304 m, A = 1 mm) makes
    θ[0] ≈ 5e308 = inf; the new P stays finite (P[0, 0] = 1e4 − 100²/1.98)."""
    comp = make(n_u=1, k_lag=1, id_delay=1)
    P = np.diag([1e4, 1.0, 1.0])
    P[0, 1] = P[1, 0] = 100.0
    _one_update(comp, phi=[0.0, 1.0, 0.0], theta=[0.0, 0.0, 0.0], P=P, e_m=1e304)
    _assert_dropped_at_once(comp)


def test_a_finite_theta_above_theta_max_ramps_instead(make):
    """The other branch: the same update with y small enough to keep θ finite but above theta_max
    falls back with the ramp (gain not yet 0, θ frozen at the last blend: zero here)."""
    comp = make(n_u=1, k_lag=1, id_delay=1, theta_max=1.0)
    P = np.diag([1e4, 1.0, 1.0])
    P[0, 1] = P[1, 0] = 100.0
    _one_update(comp, phi=[0.0, 1.0, 0.0], theta=[0.0, 0.0, 0.0], P=P, e_m=1e-3)
    d = comp.diagnostics()
    assert d["healthy"] == 0.0 and d["fallbacks"] == 1.0 and d["gain"] == 1.0  # the ramp starts next step
    assert np.all(comp._theta == 0.0) and not np.array_equal(comp._P, _p0(comp))  # no restart yet
