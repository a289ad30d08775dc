"""OSI's equations and each safeguard on its own: every row of docs/osi.md's equation map and
safeguard table has a test here that fails when the line is broken (tools/mutation_check.py breaks
them one by one and lists which test caught each).

Toy actuator and target as in test_compensation_osi.py (first-order lag 12 ms + 2 ms delay, 1 kHz;
1.5 Hz SDOF response to synthetic ground motion, 20 mm peak).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.compensation import create
from tests.kits.toy import ToyActuator, earthquake_like_target

DT_S = 1e-3


@pytest.fixture(scope="module")
def targets() -> dict[int, np.ndarray]:
    return {seed: earthquake_like_target(DT_S, seed=seed) for seed in (0, 1)}


def _reference_osi(x_t, plant, *, K, D, n_u, lam, p0, ratio, A, floor_m, normalize, trace_max, du_max):
    """docs/osi.md's equations written out plainly (no ring buffer, no kernels): Eqs. 1-7, the
    regression target y = Δu(n−D) + e(n) with φ(n−D), the normalized RLS step with P kept
    symmetric, P(0) split, the trace ratchet, the absolute bound on Δu (the history holds the
    applied Δu). Gates, the relative bound and the health monitor are left out (the caller switches
    them off)."""
    n = len(x_t)
    npar = 3 * n_u
    theta, theta_prev = np.zeros(npar), np.zeros(npar)
    P = np.diag([p0 * (1.0 if j % 3 == 1 else ratio) for j in range(npar)])
    du, v, e = np.zeros(n), np.zeros(n), np.zeros(n)
    out = np.zeros(n)

    def phi_at(m):  # φ(m): rows i = n_u..1 of [−Δu, v·K·dt, e]/A at m − iK (zero before the start)
        rows = []
        for i in range(n_u, 0, -1):
            j = m - i * K
            rows += [-du[j] / A, v[j] * K * DT_S / A, e[j] / A] if j >= 0 else [0.0, 0.0, 0.0]
        return np.array(rows)

    for k in range(n):
        e[k] = x_t[k] - plant(out, k)
        v[k] = (x_t[k] - x_t[k - 1]) / DT_S if k > 0 else 0.0
        jj = k % K
        if jj == 0 and k > 0:
            theta_prev = theta.copy()
            ph = phi_at(k - D)
            y = ((du[k - D] if k - D >= 0 else 0.0) + e[k]) / A
            s = math.sqrt(float(np.sum(ph[1::3] ** 2)) + (floor_m / A) ** 2) if normalize else 1.0
            ph, y = ph / s, y / s
            g = P @ ph / (lam + ph @ P @ ph)
            theta = theta + g * (y - ph @ theta)
            tr_old = float(np.trace(P))
            P = (P - np.outer(g, ph @ P)) / lam
            P = 0.5 * (P + P.T)
            tr = float(np.trace(P))
            if tr > trace_max and tr > tr_old:  # ratchet: no growth above max(limit, lowest so far)
                P *= max(trace_max, tr_old) / tr
        blend = theta_prev + (theta - theta_prev) * ((jj + 1) / K if k > 0 else 0.0)  # Eq. 4
        du[k] = min(max(A * float(phi_at(k) @ blend), -du_max), du_max)  # Eq. 5, bounded
        out[k] = x_t[k] + du[k]  # Eq. 1
    return out


@pytest.mark.parametrize("normalize, du_max_m", [(True, 10.0), (False, 10.0), (True, 1.2e-3)],
                         ids=["normalized", "plain", "bounded"])
def test_the_equations_of_docs_osi_md_are_what_runs(targets, normalize, du_max_m):
    # an actuator that gives 0.95 × the command 10 samples late (+ 20 µm noise) on the toy target,
    # every safeguard that is not in the reference switched off (gates, bounds, health monitor): the
    # compensator's command must be the plainly written equations' to rounding (1 pm; the rounding
    # of the two orders of summation, carried through P, stays near 1e-13 m). K 2, D 10 (D != K, so
    # the pairing at n − D is seen), n_u 3, λ 0.98; "bounded": |Δu| <= 1.2 mm binds (peak 1.6 mm).
    n = 3000
    x_t = targets[0][:n]
    noise = 2e-5 * np.random.default_rng(4).standard_normal(n)

    def plant(cmd, k):  # measured displacement at sample k from the commands before it
        return (0.95 * cmd[k - 10] if k >= 10 else 0.0) + noise[k]

    params = dict(k_lag=2, id_delay=10, n_u=3, forgetting_factor=0.98, p0=1e4, p0_ar_ratio=1e-6,
                  normalize=normalize, norm_floor_m=1e-4, trace_max=20.0, gate_vel_m_per_s=0.0,
                  gate_disp_m=0.0, du_vel_factor=1e6, du_max_m=du_max_m, health_ratio=1e6, theta_max=1e300,
                  initial_lead=False)  # the seed's theta(0) = 0, as the reference (the lead start: its own test)
    comp = create("osi", DT_S, params)
    got = np.zeros(n)
    for k in range(n):
        got[k] = comp.step(float(x_t[k]), plant(got, k))
    ref = _reference_osi(x_t, plant, K=2, D=10, n_u=3, lam=0.98, p0=1e4, ratio=1e-6, A=1e-3,
                         floor_m=1e-4, normalize=normalize, trace_max=20.0, du_max=du_max_m)
    assert comp.diagnostics()["updates"] == (n - 1) // 2
    assert np.max(np.abs(ref - x_t)) > 1e-3  # the identification moved the command by > 1 mm
    if du_max_m < 1.0:
        assert np.sum(np.abs(ref - x_t) >= du_max_m) > 10  # the bound acted
    np.testing.assert_allclose(got - x_t, ref - x_t, rtol=0, atol=1e-12)


def test_each_excitation_gate_holds_on_its_own():
    # velocity gate: a target held at 5 mm (above the 0.254 mm amplitude gate) has no velocity;
    # amplitude gate: a 0.1 mm, 5 Hz sine (peak velocity 3.1 mm/s, above the 1 mm/s velocity gate)
    # stays below 0.254 mm. Neither may identify anything.
    t = np.arange(4000) * DT_S
    for target in (np.full(t.size, 5e-3), 1e-4 * np.sin(2 * np.pi * 5.0 * t)):
        comp = create("osi", DT_S, {})
        for x in target:
            comp.step(float(x), float(x) * 0.9)
        assert comp.diagnostics()["updates"] == 0.0 and comp.diagnostics()["gated"] == 1.0


def test_theta_above_theta_max_falls_back(targets):
    comp = create("osi", DT_S, {"theta_max": 1e-3})
    plant = ToyActuator(DT_S)
    healthy = []
    for target in targets[0][:4000]:
        plant.advance(comp.step(float(target), plant.measure()))
        healthy.append(comp.diagnostics()["healthy"])
    assert comp.diagnostics()["fallbacks"] >= 1 and 0.0 in healthy


def test_a_missing_sample_pauses_identification_for_every_window_that_contains_it(targets):
    # a NaN at sample i: no update may use it, i.e. none until i + D + n_u*K + 1 (the oldest sample
    # of a regressor window then is past i); then updates resume
    comp = create("osi", DT_S, {"k_lag": 4, "id_delay": 10, "n_u": 3})
    plant = ToyActuator(DT_S)
    updates = []
    for i, target in enumerate(targets[0][:6000]):
        measured = float("nan") if i == 4000 else plant.measure()
        plant.advance(comp.step(float(target), measured))
        updates.append(comp.diagnostics()["updates"])
    pause = 10 + 3 * 4 + 1
    assert updates[4000 + pause - 1] == updates[3999]
    assert updates[4000 + pause + 8] > updates[3999]


def test_covariance_stays_exactly_symmetric(targets):
    comp = create("osi", DT_S, {})
    plant = ToyActuator(DT_S, noise_m=5e-6)
    for target in targets[0][:8000]:
        plant.advance(comp.step(float(target), plant.measure()))
    assert comp.diagnostics()["updates"] > 3000
    assert np.array_equal(comp._P, comp._P.T)


def test_fallback_ramps_the_gain_down_linearly(targets):
    # stuck transducer: at the first rms fallback the gain goes 1 -> 0 in fallback_ramp_s (0.1 s),
    # dt/0.1 s per sub-step, not at once
    x_t = targets[1]
    comp = create("osi", DT_S, {})
    plant = ToyActuator(DT_S)
    frozen, gains, healthy = None, [], []
    for i, target in enumerate(x_t[:12_000]):
        if i == 10_000:
            frozen = plant.measure()
        u = comp.step(float(target), plant.measure() if frozen is None else frozen)
        plant.advance(u)
        d = comp.diagnostics()
        gains.append(d["gain"])
        healthy.append(d["healthy"])
    k = int(np.flatnonzero(np.asarray(healthy) == 0.0)[0])  # the sub-step that fell back, gain still 1
    ramp = np.asarray(gains[k:k + 101])
    np.testing.assert_allclose(ramp, 1.0 - DT_S / 0.1 * np.arange(101), atol=1e-9)
    assert gains[k + 100] == 0.0


def test_the_history_holds_the_applied_delta_u_through_ramps(targets):
    # docs/osi.md: the Δu in φ and in the target y is the applied one (after the bound and the
    # fallback/re-engage ramps), so that y = Δu(n−D) + e(n) stays the compensation that would have
    # been right. Stuck transducer at 10 s: the gain ramps down and, 1 s later, up again; at every
    # sub-step the stored −Δu row must be the command's Δu (out − u_c), to rounding.
    x_t = targets[1][:14_000]
    comp = create("osi", DT_S, {})
    plant = ToyActuator(DT_S)
    frozen = None
    ramping = 0
    A = comp.params.disp_scale_m
    for i, target in enumerate(x_t):
        if i == 10_000:
            frozen = plant.measure()
        u = comp.step(float(target), plant.measure() if frozen is None else frozen)
        plant.advance(u)
        stored = -A * comp._hist[(comp._n - 1) % comp._L + comp._L, 0]
        assert stored == pytest.approx(u - float(target), abs=1e-15)  # u − u_c rounds at ~1e-18 m
        ramping += 0.0 < comp.diagnostics()["gain"] < 1.0
    assert comp.diagnostics()["fallbacks"] >= 2 and ramping >= 150  # both ramps happened


def test_a_non_finite_model_output_is_dropped_at_once(targets):
    # docs/osi.md "no non-finite output": a non-finite Δu from the model is replaced by 0 and the
    # compensator falls back at once (θ, P reset); nothing non-finite reaches the command or the
    # history that the next regressors are built from
    comp = create("osi", DT_S, {})
    plant = ToyActuator(DT_S)
    for target in targets[0][:3001]:
        plant.advance(comp.step(float(target), plant.measure()))
    assert comp.diagnostics()["fallbacks"] == 0.0 and comp.diagnostics()["updates"] > 0
    assert comp._n % comp.params.k_lag != 0  # the next sub-step is no update (which would reset the blend)
    comp._theta_blend[:] = np.inf  # what an overflow in the blend would leave
    x = float(targets[0][3001])
    u = comp.step(x, plant.measure())
    assert u == x  # Δu = 0 exactly, not the ramp
    d = comp.diagnostics()
    assert d["fallbacks"] == 1.0 and d["healthy"] == 0.0 and d["gain"] == 0.0
    assert np.all(np.isfinite(comp._hist)) and np.all(np.isfinite(comp._theta_blend))


@pytest.mark.parametrize("given", [None, 0, 7])
def test_the_stale_feedback_limit_reaches_the_loop_as_configured(given):
    """The loop asks the compensator how many repeated samples to pass as they are (docs/osi.md,
    stale feedback); OSI answers its parameter, 2 by default."""
    comp = create("osi", DT_S) if given is None else create("osi", DT_S, {"stale_cycles_passed": given})
    got = comp.stale_cycles_passed()
    assert type(got) is int and got == (2 if given is None else given)


@pytest.mark.parametrize("reengage_s", [1.0, 0.5])
def test_a_fallback_lasts_reengage_s_and_reengagements_stop_at_max_reengage(targets, reengage_s):
    """docs/osi.md, fallback: after a fallback the compensator stays uncompensated for reengage_s (within
    a cycle), then restarts identification, at most max_reengage (3) times. theta_max 1e-3 makes every
    identified θ a fallback."""
    comp = create("osi", DT_S, {"theta_max": 1e-3, "reengage_s": reengage_s})
    plant = ToyActuator(DT_S)
    healthy = []
    for target in targets[0][:8000]:
        plant.advance(comp.step(float(target), plant.measure()))
        healthy.append(comp.diagnostics()["healthy"])
    change = np.diff(np.array(healthy))
    falls, rises = np.nonzero(change < 0)[0], np.nonzero(change > 0)[0]
    assert len(rises) == 3 and len(falls) == 4
    gaps = rises - falls[:3]
    steps = round(reengage_s / DT_S)
    assert np.all((gaps >= steps) & (gaps <= steps + 1)), gaps


@pytest.mark.parametrize("cutoff_hz", [20.0, 60.0])
def test_the_velocity_low_pass_is_the_butterworth_of_its_parameter(cutoff_hz):
    """velocity_filter_hz (docs/osi.md: the optional low-pass on v) builds scipy's 2nd-order Butterworth
    at that cutoff for the compensator's dt_s: its response to noise equals scipy's to 1e-12."""
    from scipy import signal

    comp = create("osi", DT_S, {"velocity_filter_hz": cutoff_hz})
    x = np.random.default_rng(4).normal(0.0, 1.0, 2000)
    got = np.array([comp._vfilt.step(float(v)) for v in x])
    want = signal.sosfilt(signal.butter(2, cutoff_hz, fs=1.0 / DT_S, output="sos"), x)
    assert np.max(np.abs(got - want)) <= 1e-12


@pytest.mark.parametrize("K, D", [(2, 15), (16, 16), (1, 27)])
def test_initial_lead_starts_as_the_lead_of_the_identification_delay(K, D):
    # a ramp at 10 mm/s with the amplitude gate closed (no update ever): with initial_lead the command
    # leads the target by D*dt*v once the regressor holds n_u velocities; with the seed's theta(0) = 0
    # the command is the target
    v = 0.01
    target = v * np.arange(200) * DT_S
    for lead in (True, False):
        comp = create("osi", DT_S, {"k_lag": K, "id_delay": D, "initial_lead": lead, "gate_disp_m": 1.0})
        du = np.array([comp.step(float(x), float(x)) - float(x) for x in target])
        assert comp.diagnostics()["updates"] == 0.0
        settled = du[6 * K + 2:]
        expected = D * DT_S * v if lead else 0.0
        assert np.allclose(settled, expected, rtol=1e-9, atol=1e-15), (lead, settled[:3])
        assert comp.diagnostics()["est_delay_s"] == pytest.approx(D * DT_S if lead else 0.0, rel=1e-12)
