"""Benchmark criteria J1–J9, loop area, noise floor and FEI on signals with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.reports import metrics

FS = 1000.0
DT = 1 / FS


def structural_signal(t, delay_s=0.0):
    """A band-limited displacement like a building response (1–6 Hz), analytic so that a delayed
    copy is exact (no interpolation), with a smooth Hann-type envelope."""
    tt = t - delay_s
    env = np.where((tt > 0) & (tt < 20), np.sin(np.pi * np.clip(tt, 0, 20) / 20) ** 2, 0.0)
    x = (np.sin(2 * np.pi * 1.3 * tt) + 0.6 * np.sin(2 * np.pi * 3.6 * tt + 0.4)
         + 0.3 * np.sin(2 * np.pi * 5.9 * tt + 1.1))
    return 0.01 * env * x


T = np.arange(0, 22, DT)


@pytest.mark.parametrize("delay_ms", [14.3, 3.7, 0.4, 25.05, 60.0, -2.6])
def test_j1_recovers_a_pure_delay_to_0p1ms(delay_ms):
    """Parabolic refinement of the correlation peak: for a signal whose correlation near its peak
    is cos-like with a 1.3–6 Hz content, the parabola's bias is O((ω·dt)²) of a sample, far below
    0.1 ms; delays beyond the benchmark's 12 ms cap and leads (negative) are reported as such."""
    x_t = structural_signal(T)
    x_m = structural_signal(T, delay_ms / 1e3)
    j = metrics.tracking_metrics(x_t, x_m, DT)
    assert j["J1_ms"] == pytest.approx(delay_ms, abs=0.1)
    assert not j["J1_at_search_limit"]


def test_j1_reports_the_search_limit():
    x_t = structural_signal(T)
    x_m = structural_signal(T, 0.08)
    delay, at_limit = metrics.tracking_delay_s(x_m, x_t, DT, max_delay_s=0.05)
    assert at_limit and delay == pytest.approx(0.05)


def test_j2_j3_of_a_scaled_signal():
    """x_m = 0.9 x_t: the error is −0.1 x_t, so J2 = J3 = 10 % exactly."""
    x_t = structural_signal(T)
    j = metrics.tracking_metrics(x_t, 0.9 * x_t, DT)
    assert j["J2_pct"] == pytest.approx(10.0, rel=1e-12)
    assert j["J3_pct"] == pytest.approx(10.0, rel=1e-12)
    assert j["J1_ms"] == pytest.approx(0.0, abs=1e-6)
    assert j["loop_area"] == pytest.approx(0.0, abs=1e-9)    # in phase: no loop


def test_j2_of_a_delayed_sine_matches_the_formula():
    """x_m(t) = x_t(t − τ) for a sine: σ(e)/σ(x_t) = 2 sin(ωτ/2) (whole cycles)."""
    f, tau = 2.0, 0.014
    t = np.arange(0, 10, DT)
    x_t = np.sin(2 * np.pi * f * t)
    x_m = np.sin(2 * np.pi * f * (t - tau))
    expected = 100 * 2 * math.sin(math.pi * f * tau)
    assert metrics.nrms_error_pct(x_m, x_t) == pytest.approx(expected, rel=1e-6)


def test_loop_area_of_a_lagging_sine():
    """Per cycle ∮ x_m dx_t = −π X² sin φ; normalized = sin φ; energy delay = sin(ωτ)/ω.
    Trapezoidal error over 1 kHz samples of a 2 Hz sine is O((ωdt)²) ≈ 1.6e-4 relative."""
    f, tau, amp = 2.0, 0.014, 0.01
    w = 2 * np.pi * f
    t = np.arange(0, 5 + DT / 2, DT)        # 10 whole cycles
    x_t = amp * np.sin(w * t)
    x_m = amp * np.sin(w * (t - tau))
    loop = metrics.loop_area(x_m, x_t, DT)
    assert loop["area_m2"] == pytest.approx(-10 * np.pi * amp ** 2 * math.sin(w * tau), rel=1e-3)
    assert loop["normalized"] == pytest.approx(math.sin(w * tau), rel=1e-3)
    assert loop["delay_ms"] == pytest.approx(1e3 * math.sin(w * tau) / w, rel=1e-3)
    lead = metrics.loop_area(amp * np.sin(w * (t + tau)), x_t, DT)
    assert lead["normalized"] == pytest.approx(-math.sin(w * tau), rel=1e-3)


def test_noise_floor():
    x_t = np.sin(np.linspace(0, 20 * np.pi, 20001))     # σ = 1/√2
    assert metrics.j2_noise_floor_pct(1.6e-5, 0.01 * x_t) == pytest.approx(
        100 * 1.6e-5 / (0.01 / math.sqrt(2)), rel=1e-3)
    # and it is what J2 reads for a perfect actuator plus that noise (≈ 1/√N statistical scatter)
    rng = np.random.default_rng(1)
    x_m = 0.01 * x_t + rng.normal(0, 1.6e-5, x_t.size)
    assert metrics.nrms_error_pct(x_m, 0.01 * x_t) == pytest.approx(
        metrics.j2_noise_floor_pct(1.6e-5, 0.01 * x_t), rel=0.03)


def test_fei_of_a_delayed_scaled_sine():
    f, tau = 2.0, 0.010
    t = np.arange(0, 10, DT)                  # whole cycles: one FFT bin, no leakage
    x_t = np.sin(2 * np.pi * f * t)
    x_m = 0.8 * np.sin(2 * np.pi * f * (t - tau))
    r = metrics.fei(x_m, x_t, DT)
    assert r["amplitude"] == pytest.approx(0.8, rel=1e-9)
    assert r["f_eq_hz"] == pytest.approx(2.0, rel=1e-9)
    assert r["delay_ms"] == pytest.approx(10.0, rel=1e-6)


def test_rths_metrics_j4_to_j9():
    """Floors with known scalings: num = ref·(1 + ε_i) -> NRMS = peak = 100 ε_i."""
    ref = np.stack([structural_signal(T), 1.6 * structural_signal(T), 2 * structural_signal(T)], 1)
    num = ref * np.array([1.01, 1.02, 0.97])
    x_t = num[:, 0]
    x_m = 0.95 * x_t
    j = metrics.rths_metrics(x_t, x_m, DT, ref_floor1_m=ref[:, 0], num_disp_m=num, ref_disp_m=ref)
    assert j["J2_pct"] == pytest.approx(5.0)
    # J4: x_m = 0.95·1.01 ref1 -> 4.05 %
    assert j["J4_pct"] == pytest.approx(100 * abs(0.95 * 1.01 - 1), rel=1e-9)
    assert j["J5_pct"] == pytest.approx(100 * abs(0.95 * 1.01 - 1), rel=1e-9)
    assert j["J6_pct"] == pytest.approx(2.0) and j["J8_pct"] == pytest.approx(2.0)
    assert j["J7_pct"] == pytest.approx(3.0) and j["J9_pct"] == pytest.approx(3.0)
    assert j["floor_nrms_pct"] == pytest.approx([1.0, 2.0, 3.0])
    sdof = metrics.rths_metrics(x_t, x_m, DT, ref_floor1_m=ref[:, 0], num_disp_m=num[:, 0],
                                ref_disp_m=ref[:, 0])
    assert sdof["J6_pct"] is None and sdof["J9_pct"] is None


def test_degenerate_and_mismatched_input():
    z = np.zeros(100)
    assert math.isnan(metrics.nrms_error_pct(z, z))
    with pytest.raises(ValueError, match="equal length"):
        metrics.nrms_error_pct(np.zeros(3), np.zeros(4))
