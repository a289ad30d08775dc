"""The hybrid driver: sub-step targets, ideal actuator vs reference, delay-induced instability."""
from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from controller.substructure import ground_motions as gm
from controller.substructure.hybrid import HybridSubstructure, substeps_for
from controller.substructure.models import Specimen, partition, sdof_instability_case_b, vrths_benchmark_case
from controller.substructure.reference import reference_response
from rths_common.errors import ConfigError


@pytest.fixture(scope="module")
def elcentro():
    return gm.load_motion("elcentro", pad_s=2.0)


def run_ideal(h: HybridSubstructure, *, spring_only: bool) -> np.ndarray:
    """Ideal actuator: the specimen sits exactly at each target. Its force at the end of each
    integration step is k_e x (+ c_e ẋ + m_e ẍ from backward differences of the targets at the
    integration step, what an ideal load cell on a realisable specimen motion would show)."""
    sp = h.model.specimen
    targets = np.zeros(h.n_substeps + 1)
    x1 = x2 = 0.0
    dt = h.dt_int_s
    s = 0
    while not h.done:
        for _ in range(h.n_sub):
            s += 1
            targets[s] = h.next_target_m()
        x = targets[s]
        f = sp.stiffness_n_per_m * x
        if not spring_only:
            f += sp.damping_n_s_per_m * (x - x1) / dt + sp.mass_kg * (x - 2 * x1 + x2) / dt ** 2
        x2, x1 = x1, x
        h.complete_step(f)
    return targets


def spring_specimen_frame():
    """Benchmark frame with a pure-spring specimen (m_e = c_e = 0) at floor 1."""
    full = vrths_benchmark_case(1).full
    return partition(full, Specimen(dof=0, mass_kg=0.0, stiffness_n_per_m=1.19e6, damping_ratio=0.0))


@pytest.mark.parametrize("integrator", ["cr", "central_difference"])
def test_ideal_spring_specimen_equals_monolithic_integration(elcentro, integrator):
    """With an exact spring force the hybrid loop *is* the integrator on the complete structure:
    agreement to rounding (1e-9 of the peak); the remaining difference to the reference is then
    pure integrator error, second order: ≤ 1e-3 of the peak at 1 ms (first-mode relative period
    error (ω1Δt)²/12 ≈ 4e-5 over the ~1/ζ = 20 rad memory of the response ≈ 1e-3) and about 4x
    smaller at 0.5 ms."""
    p = spring_specimen_frame()
    errs = []
    for dt in (0.001, 0.0005):
        h = HybridSubstructure(p, elcentro, dt_ctrl_s=dt, integrator=integrator)
        run_ideal(h, spring_only=True)
        mono = HybridSubstructure(partition(p.full, Specimen(0, 0.0, 0.0, 0.0)), elcentro,
                                  dt_ctrl_s=dt, integrator=integrator)
        while not mono.done:
            mono.next_target_m()
            mono.complete_step(0.0)
        peak = np.abs(mono.disp_m).max()
        assert np.max(np.abs(h.disp_m - mono.disp_m)) < 1e-9 * peak
        ref = reference_response(p, h.ground_acc_m_per_s2, h.dt_int_s)
        errs.append(np.max(np.abs(h.disp_m - ref.disp_m)) / np.abs(ref.disp_m).max())
    assert errs[0] < 1e-3
    assert 3.0 < errs[0] / errs[1] < 5.0


def test_ideal_benchmark_specimen_reproduces_reference_with_substeps(elcentro):
    """Benchmark partition (specimen with mass and dashpot), 1 kHz control, 1 and 4 sub-steps.

    Error budget: integrator ≤ 1e-3 (above) at 1 ms, ≈ 16x at 4 ms; the backward-difference
    specimen velocity/acceleration lag by Δt/2..Δt, an error force ≈ (c_e ω1 + m_e ω1²)·ω1Δt/k_e
    ≈ 0.015·0.023 ≈ 3e-4 of the specimen force at 1 ms. Bounds: 0.5 % (1 ms), 2 % (4 ms) of the
    peak floor displacement. The interpolated targets against the exact floor-1 history at the
    control rate: J2-type NRMS ≤ 0.5 % / 2 % likewise.
    """
    p = vrths_benchmark_case(1)
    for n_sub, bound in ((1, 0.005), (4, 0.02)):
        h = HybridSubstructure(p, elcentro, dt_ctrl_s=0.001, n_sub=n_sub, integrator="cr")
        targets = run_ideal(h, spring_only=False)
        ref = reference_response(p, h.ground_acc_m_per_s2, h.dt_int_s, n_sub=n_sub)
        err = np.max(np.abs(h.disp_m - ref.disp_m[::n_sub]), axis=0) / np.abs(ref.disp_m).max(axis=0)
        assert np.all(err < bound)
        nrms = np.std(targets - ref.disp_m[:, 0]) / np.std(ref.disp_m[:, 0])
        assert nrms < bound
        assert np.abs(h.specimen_force_n - ref.specimen_force_n[::n_sub]).max() < \
            bound * np.abs(ref.specimen_force_n).max()


def test_substep_targets_interpolate_linearly():
    p = vrths_benchmark_case(1)
    mot = gm.GroundMotion(np.sin(np.linspace(0, 20, 201)), 0.01)
    h = HybridSubstructure(p, mot, dt_ctrl_s=0.0025, n_sub=4)
    assert h.n_steps == 200 and h.n_substeps == 800
    for _ in range(3):          # a few steps with some force
        for _ in range(4):
            h.next_target_m()
        h.complete_step(1000.0)
    x0 = h.disp_m[h.step_index, 0]
    x1 = float(h.predicted_disp_m[0])
    assert x1 != x0
    got = [h.next_target_m() for _ in range(4)]
    np.testing.assert_allclose(got, [x0 + j / 4 * (x1 - x0) for j in (1, 2, 3, 4)], rtol=1e-14)
    assert h.awaiting_force and h.sub_index == 16
    assert h.target_m(14) == pytest.approx(got[1])
    with pytest.raises(IndexError):
        h.target_m(17)
    with pytest.raises(RuntimeError, match="complete_step"):
        h.next_target_m()
    h.complete_step(0.0)
    with pytest.raises(RuntimeError, match="after 0 of 4"):
        h.complete_step(0.0)


def test_reset_repeats_and_end_of_record():
    p = vrths_benchmark_case(1)
    mot = gm.GroundMotion(np.array([0.0, 1.0, -1.0, 0.5, 0.0]), 0.01)
    h = HybridSubstructure(p, mot, dt_ctrl_s=0.01)
    runs = []
    for _ in range(2):
        h.reset()
        out = []
        while not h.done:
            out.append(h.next_target_m())
            h.complete_step(1e5 * out[-1])
        runs.append(out)
    assert len(runs[0]) == 4 and runs[0] == runs[1]
    with pytest.raises(RuntimeError, match="ended"):
        h.next_target_m()


def test_integration_step_must_be_a_multiple_of_the_control_period():
    assert substeps_for(0.004, 0.001) == 4
    with pytest.raises(ConfigError, match="integer multiple"):
        substeps_for(0.0015, 0.001)


def test_central_difference_refused_beyond_its_limit():
    p = vrths_benchmark_case(1)
    with pytest.raises(ConfigError, match="2/omega_max"):
        HybridSubstructure(p, gm.GroundMotion(np.zeros(10), 0.01), dt_ctrl_s=0.01,
                           integrator="central_difference")


def _dde_root(m, c, kn, ke, tau, guess):
    """Newton on m s² + c s + k_n + k_e e^{−sτ} = 0 (the delayed loop's characteristic equation)."""
    s = guess
    for _ in range(60):
        e = cmath.exp(-s * tau)
        s -= (m * s * s + c * s + kn + ke * e) / (2 * m * s + c - tau * ke * e)
    return s


def test_case_b_with_14ms_delay_grows_at_the_predicted_rate():
    """Literature §6 case B: the specimen force measured 14 ms late makes the loop unstable.

    Predictions (pure numbers): the delay-damping rule ζ_eq = ζ − αωτ/2 = −0.046 gives
    σ = −ζ_eq ω = 0.867 1/s; it is first order in ωτ = 0.26, so it holds to O((ωτ)²) ≈ 7 %. The
    exact root of m s² + c s + k_n + k_e e^{−sτ} = 0 is σ = 0.838 1/s. The loop here is that DDE
    discretised by CR at 1 ms (frequency error (ωΔt)²/12 ≈ 3e-5) with an exact 14-sample delay,
    and the envelope is fitted from sampled peaks of a 3 Hz motion at 1 kHz (peak error
    ≈ (ωΔt)²/8 ≈ 4e-5): the fitted σ must match the exact root within 1 %.
    """
    p = sdof_instability_case_b()
    m = p.full.mass_kg[0, 0]
    c = p.full.damping_n_s_per_m[0, 0]
    ke = p.specimen.stiffness_n_per_m
    kn = p.numerical.stiffness_n_per_m[0, 0]
    w = math.sqrt((kn + ke) / m)
    alpha, zeta, tau = ke / (kn + ke), c / (2 * m * w), 0.014
    assert w / (2 * math.pi) == pytest.approx(3.0) and alpha == pytest.approx(0.5)
    assert zeta == pytest.approx(0.02)
    sigma_rule = -(zeta - alpha * w * tau / 2) * w
    sigma_exact = _dde_root(m, c, kn, ke, tau, complex(sigma_rule, w)).real

    dt, n_delay = 0.001, 14
    pulse = np.zeros(8001)
    pulse[:51] = 0.5 * np.sin(np.pi * np.arange(51) / 50)     # a short ground pulse, then free
    h = HybridSubstructure(p, gm.GroundMotion(pulse, dt), dt_ctrl_s=dt, integrator="cr")
    delay_line = np.zeros(n_delay)
    i = 0
    while not h.done:
        x = h.next_target_m()
        force = ke * delay_line[i % n_delay]       # the force of the displacement 14 ms ago
        delay_line[i % n_delay] = x
        i += 1
        h.complete_step(force)
    x = np.abs(h.disp_m[:, 0])
    t = h.time_s
    peaks = np.flatnonzero((x[1:-1] >= x[:-2]) & (x[1:-1] > x[2:])) + 1
    sel = peaks[(t[peaks] > 2.0) & (t[peaks] < 7.9)]
    sigma_fit = np.polyfit(t[sel], np.log(x[sel]), 1)[0]
    assert sigma_fit == pytest.approx(sigma_exact, rel=0.01)
    assert sigma_fit == pytest.approx(sigma_rule, rel=0.07)
    assert math.exp(sigma_fit) == pytest.approx(2.3, abs=0.1)     # "about 2.3 per second"
    assert 0.80 < sigma_fit < 0.90


def test_case_b_without_delay_decays():
    """Same loop with the force measured on time: ζ = 0.02, σ = −ζω = −0.377 1/s (CR adds no
    numerical damping, so within 1 %)."""
    p = sdof_instability_case_b()
    ke = p.specimen.stiffness_n_per_m
    pulse = np.zeros(6001)
    pulse[:51] = 0.5 * np.sin(np.pi * np.arange(51) / 50)
    h = HybridSubstructure(p, gm.GroundMotion(pulse, 0.001), dt_ctrl_s=0.001)
    while not h.done:
        h.complete_step(ke * h.next_target_m())
    x = np.abs(h.disp_m[:, 0])
    t = h.time_s
    peaks = np.flatnonzero((x[1:-1] >= x[:-2]) & (x[1:-1] > x[2:])) + 1
    sel = peaks[t[peaks] > 1.0]
    sigma = np.polyfit(t[sel], np.log(x[sel]), 1)[0]
    assert sigma == pytest.approx(-0.02 * 2 * math.pi * 3.0, rel=0.01)


def test_from_config_and_aligned_reference():
    from controller.substructure.models import StructureConfig
    from rths_common.tomlconfig import from_mapping

    cfg = from_mapping(StructureConfig, {"preset": "vrths_case1", "integrator": "cr",
                                         "integration_step_s": 0.002}, source="t.toml")
    mot = gm.load_motion("elcentro")
    h = HybridSubstructure.from_config(cfg, mot, dt_ctrl_s=0.001)
    assert h.n_sub == 2 and h.dt_int_s == pytest.approx(0.002)
    ref = h.reference()
    assert ref.time_s.size == h.n_substeps + 1
    np.testing.assert_allclose(ref.time_s[::2], h.time_s)
    with pytest.raises(ConfigError, match="integer multiple"):
        HybridSubstructure.from_config(cfg, mot, dt_ctrl_s=0.0015)
