"""Offline tools: valve step, closed-loop FRF (stepped sine and chirp), plots."""
from __future__ import annotations

import numpy as np
import pytest

from rig_sim.config import RigConfig, default_rig_config
from rig_sim.offline import closed_loop_frf, frf_rows, plot_frf, plot_step, run_p_loop, step_summary, valve_step
from rths_common import tomlconfig
from rths_common.delay import tracking_delay_s


@pytest.fixture(scope="module")
def cfg() -> RigConfig:
    return default_rig_config()


def test_valve_step_summary_and_plot(cfg, tmp_path):
    r = valve_step(cfg, 1.0, 0.05)
    s = step_summary(r)
    tau = cfg.ui_converter.time_constant_s
    assert s["current_final_a"] == pytest.approx(1e-3, rel=1e-6)
    # first sample at or after 63.2 % of a first-order lag is t = τ (to one internal step)
    assert s["current_63pct_time_s"] == pytest.approx(tau, abs=cfg.sim.internal_step_s)
    assert s["spool_final_norm"] == pytest.approx(0.1, rel=1e-3)
    assert r.time_s[0] < 0 and np.all(r.valve_v[r.time_s <= 0] == 0.0)
    path = plot_step(r, tmp_path / "step.png")
    assert path.stat().st_size > 10_000 and path.read_bytes()[:4] == b"\x89PNG"


def test_frf_rows_and_plot(cfg, tmp_path):
    r = closed_loop_frf(cfg, 8.0, [2.0], amplitude_m=1e-3)
    rows = frf_rows(r)
    assert rows[0].keys() >= {"freq_hz", "amplitude_ratio", "phase_deg", "delay_ms"}
    assert rows[0]["delay_ms"] == pytest.approx(r.delay_xcorr_s[0] * 1e3)
    path = plot_frf(r, tmp_path / "frf.png")
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_chirp_frf_agrees_with_stepped_sine_mid_band(cfg):
    sine = closed_loop_frf(cfg, 8.0, [5.0], amplitude_m=2e-3)
    chirp = closed_loop_frf(cfg, 8.0, [5.0], chirp=(1.0, 20.0, 12.0), amplitude_m=2e-3)
    # Welch H1 from a 12 s linear chirp: bias from leakage and the sweep rate is ~1 % mid-band
    assert chirp.amplitude_ratio[0] == pytest.approx(sine.amplitude_ratio[0], rel=0.03)
    assert chirp.phase_deg[0] == pytest.approx(sine.phase_deg[0], abs=1.5)
    assert 8e-3 < chirp.overall_delay_xcorr_s < 16e-3


def test_p_loop_lag_follows_velocity_gain(cfg):
    """τ ≈ 1/K_vel (literature §5.2: Kp 10 → 12 ms, Kp 6 → 19 ms); higher Kp, shorter lag."""
    from rig_sim.derived import derived_figures

    lags = []
    for kp in (6.0, 10.0):
        r = closed_loop_frf(cfg, kp, [1.0], amplitude_m=2e-3)
        est = derived_figures(cfg, kp_v_per_v=kp)["p_loop_lag_estimate_s"]
        # 1/K_vel is the DC limit; at 1 Hz the in-loop lags add < 1 ms
        assert r.delay_xcorr_s[0] == pytest.approx(est, abs=1.0e-3)
        lags.append(r.delay_xcorr_s[0])
    assert lags[0] > lags[1]


def test_bouc_wen_specimen_under_p_loop(cfg):
    data = tomlconfig.to_mapping(cfg)
    tomlconfig.set_dotted(data, "specimen.kind", "bouc_wen")
    bw = tomlconfig.from_mapping(RigConfig, data)
    t = np.arange(3000) * 1e-3
    target = 8e-3 * np.sin(2 * np.pi * 1.0 * t)  # 4 × the yield displacement
    y, u = run_p_loop(bw, 8.0, target)
    assert np.all(np.isfinite(y)) and np.max(np.abs(u)) <= 10.0
    d, _ = tracking_delay_s(y[1000:], target[1000:], 1e-3)
    # a yielding specimen takes less load pressure than the elastic one: lag stays near 1/K_vel
    assert 12e-3 < d < 16e-3
    assert np.std(y[1000:] - np.interp(t[1000:] - d, t, target)) < 0.02 * 8e-3
