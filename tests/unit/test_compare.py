"""rths compare: scenario loading, compensator specs, scenario targets, windowed metrics, the verdict."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.commands import compare as cmp
from controller.commands.demo import scenario_dir
from controller.config import scenario_targets as st
from rths_common.errors import ConfigError

SCENARIOS = sorted(p.name for p in scenario_dir().glob("compare_*.toml"))


def test_the_required_scenarios_are_shipped():
    # issue 5: SDOF 1-3 Hz under El Centro, a multi-sine, a chirp, a stiffness step, a Bouc-Wen specimen
    for name in ("compare_sdof1hz_elcentro.toml", "compare_sdof2hz_elcentro.toml", "compare_sdof3hz_elcentro.toml",
                 "compare_multisine.toml", "compare_chirp.toml", "compare_stiffness_step.toml",
                 "compare_bouc_wen.toml"):
        assert name in SCENARIOS


@pytest.mark.parametrize("name", SCENARIOS)
def test_shipped_scenarios_load_and_their_rigs_exist(name):
    from rig_sim.config import load_rig_config

    sc = cmp.load_scenario(scenario_dir() / name)
    channel = sc.rig_channel()
    if channel not in ("default", "benchmark"):
        load_rig_config(channel)  # a shipped rig file must load strictly
    assert sc.rig_noise_rms_m() == pytest.approx(5e-6)  # every shipped rig keeps the default LVDT chain


def test_rig_files_have_the_specimens_they_claim():
    from rig_sim.config import load_rig_config

    step = load_rig_config(scenario_dir() / "rig_stiffness_step.toml").specimen
    assert step.kind == "stiffness_step" and step.step_stiffness_n_per_m != step.stiffness_n_per_m
    # the scenario's event time is the rig's step time less the 1 s ramp-in before RUNNING
    sc = cmp.load_scenario(scenario_dir() / "compare_stiffness_step.toml")
    assert sc.compare.event_s == pytest.approx(step.step_time_s - 1.0)
    assert load_rig_config(scenario_dir() / "rig_bouc_wen.toml").specimen.kind == "bouc_wen"


def _write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_unknown_compare_key_is_an_error_naming_it(tmp_path):
    p = _write(tmp_path, '[compare]\nrgi = "default"\n[target]\nkind = "sine"\n')
    with pytest.raises(ConfigError, match="rgi"):
        cmp.load_scenario(p)


def test_compensation_table_is_refused(tmp_path):
    p = _write(tmp_path, '[target]\nkind = "sine"\n[compensation]\nname = "osi"\n')
    with pytest.raises(ConfigError, match="compensation"):
        cmp.load_scenario(p)


def test_both_targets_are_refused_and_a_target_is_required(tmp_path):
    p = _write(tmp_path, '[compare.target]\nkind = "sdof_record"\n[target]\nkind = "sine"\n')
    with pytest.raises(ConfigError, match="compare.target"):
        cmp.load_scenario(p)
    with pytest.raises(ConfigError, match="target"):
        cmp.load_scenario(_write(tmp_path, '[compare]\nrig = "default"\n'))


def test_bad_scenario_target_kind_lists_the_allowed(tmp_path):
    p = _write(tmp_path, '[compare.target]\nkind = "sdof"\n')
    with pytest.raises(ConfigError, match="sdof_record"):
        cmp.load_scenario(p)


def test_compensator_specs():
    s = cmp.parse_compensator_spec("osi:n_u=3:lambda=0.96")
    assert s.name == "osi" and dict(s.params) == {"n_u": 3, "lambda": 0.96} and s.title == "osi:n_u=3:lambda=0.96"
    assert cmp.parse_compensator_spec("ats").params == ()
    with pytest.raises(ConfigError, match="registered"):
        cmp.parse_compensator_spec("osii")
    names = [s.name for s in cmp.default_specs()]
    assert names[0] == "none" and "osi" in names and "ats" in names


def test_anchor_params_give_the_delay_to_delay_anchors_and_the_model_to_model_based():
    ident = {"delay_s_at_target": 0.0142, "model_based_params": {"b0": 1.0, "a0": 1.0, "a1": 0.1, "a2": 10.0}}
    for name in ("polynomial", "inverse", "adaptive_inverse", "ats"):
        assert cmp.anchor_params(name, ident) == {"delay_s": 0.0142}
    assert cmp.anchor_params("model_based", ident) == ident["model_based_params"]
    assert cmp.anchor_params("osi", ident) == {}  # the seed starts from theta = 0, no K identified
    # seed Eq. 3 for the identification delay: the largest lag in the target's band (D = ceil(lag/dt))
    assert cmp.anchor_params("osi", {**ident, "osi_k_lag": 15, "max_delay_s_at_target": 0.0146}) == {"lag_s": 0.0146}
    assert cmp.anchor_params("osi", {**ident, "osi_k_lag": 15}) == {"id_delay": 15}
    assert cmp.anchor_params("none", ident) == {}
    assert cmp.anchor_params("polynomial", None) == {}


def test_sdof_response_matches_the_closed_form_step_response():
    # x'' + 2 zeta w x' + w^2 x = -a (constant): x = -a/w^2 (1 - e^{-zeta w t}(cos wd t + zeta/sqrt(1-zeta^2) sin wd t))
    f, zeta, a, dt = 2.0, 0.05, 1.0, 1e-3
    w = 2 * math.pi * f
    wd = w * math.sqrt(1 - zeta ** 2)
    t = np.arange(3001) * dt
    acc = np.full(t.size, a)
    x = st.sdof_response_m(acc, dt, f, zeta)
    exact = -a / w ** 2 * (1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                                        * np.sin(wd * t)))
    # the first-order-hold solution is exact for a piecewise-linear input; but the input jumps from
    # rest at t=0 (x(0) = 0 with a = 1 held from t = 0): exact up to rounding
    assert np.max(np.abs(x - exact)) < 1e-9 * a / w ** 2 * 1e3


def test_sdof_record_target_has_its_peak_starts_at_rest_and_rings_at_its_frequency():
    cfg = st.SdofRecordTarget(frequency_hz=2.0, damping_ratio=0.05, peak_m=0.015, taper_s=1.0)
    dt = 1e-3
    x = st.sdof_record_samples(cfg, dt)
    assert np.max(np.abs(x)) <= 0.015 + 1e-12
    assert np.max(np.abs(x)) > 0.9 * 0.015  # the taper (1 s) does not touch El Centro's peak at ~2-5 s
    assert x[0] == 0.0 and x[-1] == 0.0
    assert abs(x.size - 1 - round(31.18 / dt)) <= 1  # the whole record (1559 points at 0.02 s)
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(x.size, dt)
    # a 5 % damped oscillator filters the record around f_n (half-power band ±zeta f_n = ±0.1 Hz);
    # the record's own spectrum shifts the peak, so allow ±25 %
    assert 1.5 < f[np.argmax(spec)] < 2.5


def test_sdof_record_target_options_are_checked():
    with pytest.raises(ConfigError, match="peak_m"):
        st.scenario_target_from_mapping({"kind": "sdof_record", "peak_m": 0.5})
    short = st.sdof_record_samples(st.SdofRecordTarget(max_duration_s=5.0, pad_s=1.0, taper_s=0.5), 1e-3)
    assert short.size == 6001


def test_window_j2_is_the_windowed_nrms_error():
    t = np.arange(20000) * 1e-3
    x = np.sin(2 * np.pi * t)
    m = x.copy()
    m[t >= 10] += 0.02 * np.sin(2 * np.pi * 7 * t[t >= 10])  # sigma ratio 0.02 exactly (same rms factor)
    assert cmp.window_j2_pct(x, m, t, 0.0, 10.0) == pytest.approx(0.0, abs=1e-9)
    assert cmp.window_j2_pct(x, m, t, 10.0, math.inf) == pytest.approx(2.0, rel=1e-3)
    assert math.isnan(cmp.window_j2_pct(x, m, t, 50.0, 60.0))


def test_target_weighted_delay_picks_the_delay_at_the_target_frequency():
    bands = [{"freq_hz": f, "delay_ms": 10.0 + 2.0 * f, "coherence": 0.99} for f in (0.5, 1, 2, 4, 8)]
    bands.append({"freq_hz": 3.0, "delay_ms": 500.0, "coherence": 0.2})  # untrusted band: ignored
    dt = 1e-3
    t = np.arange(60000) * dt
    x = np.sin(2 * np.pi * 2.0 * t)
    # a pure 2 Hz target: the delay at 2 Hz, 14 ms (Welch leakage spreads the weight by ~1 bin)
    assert cmp._target_weighted_delay_s(bands, x, dt) == pytest.approx(0.014, rel=0.02)


def test_band_max_delay_is_the_largest_lag_inside_the_target_band():
    bands = [{"freq_hz": f, "delay_ms": 10.0 + 2.0 * f, "coherence": 0.99} for f in (0.5, 1, 2, 4, 8)]
    dt = 1e-3
    t = np.arange(60000) * dt
    x = np.sin(2 * np.pi * 1.0 * t) + 0.5 * np.sin(2 * np.pi * 2.0 * t)
    # the band holding the power is ~1-2 Hz: the largest lag there is ~14 ms (at 2 Hz), not 26 ms at 8 Hz
    assert 0.0135 <= cmp._target_band_max_delay_s(bands, x, dt) <= 0.0145


def test_replay_step_time_is_finite_and_positive():
    x = np.sin(np.linspace(0, 20, 2000)) * 0.01
    r = cmp.replay_step_time_us("osi", {}, 1e-3, x, x)
    assert 0 < r["p50"] <= r["p99"] <= r["max"]


def _rows(**j2):
    return [{"compensator": k, "name": k.split(":")[0], "J2_pct": v} for k, v in j2.items()]


def test_verdict_says_when_an_anchor_beats_osi():
    text = cmp.verdict_text(_rows(none=15.0, osi=1.0, ats=0.8))
    assert "an anchor beats OSI" in text and "ats 0.80" in text
    text = cmp.verdict_text(_rows(none=15.0, osi=0.5, ats=0.8, polynomial=2.0))
    assert "OSI (osi) beats every anchor" in text


def test_markdown_table_has_one_line_per_compensator():
    rows = []
    for name, j2 in (("none", 15.0), ("osi", 1.0)):
        rows.append({"compensator": name, "name": name, "J1_ms": 1.0, "J2_pct": j2, "J2_pct_min": j2,
                     "J2_pct_max": j2, "J3_pct": 2.0, "loop_area": 0.01, "loop_compute_us_p50": 100.0,
                     "step_us_p50": 1.0, "step_us_p99": 2.0, "all_done": True, "J2_noise_floor_pct": 0.2})
    md = cmp.compare_markdown({"rows": rows, "scenario": "x.toml", "rig": "default", "law": "pid",
                               "clock": "lockstep", "rate_hz": 1000.0, "seeds": [0], "identified": None})
    lines = md.splitlines()
    assert lines[0].startswith("| compensator | J1 ms | J2 %")
    assert sum(1 for line in lines if line.startswith("| osi |") or line.startswith("| none |")) == 2
    assert "noise floor" in md and "lowest J2: osi" in md
