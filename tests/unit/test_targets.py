"""Tracking targets: exact amplitude, frequency and duration; chirp frequency law; tapers; file records."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.config.targets import (
    TARGET_KINDS,
    ChirpTarget,
    FileTarget,
    MultiSineTarget,
    RampTarget,
    SineTarget,
    apply_taper,
    chirp_frequency_hz,
    chirp_phase_rad,
    file_samples,
    generate,
    parse_displacement_text,
    read_displacement_file,
    target_from_mapping,
)
from rths_common.errors import ConfigError, RecordError
from rths_common.tomlconfig import check_defaults

DT = 1e-3


def dominant_frequency_hz(x, dt):
    """Frequency of the largest DFT bin, refined by the phase-free parabola on log magnitudes."""
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    k = int(np.argmax(spec[1:])) + 1
    a, b, c = np.log(spec[k - 1:k + 2])
    return (k + 0.5 * (a - c) / (a - 2 * b + c)) / (x.size * dt)


@pytest.mark.parametrize("cls", [c for c in TARGET_KINDS.values() if c is not FileTarget])
def test_defaults_are_valid(cls):
    check_defaults(cls)


def test_sine_amplitude_frequency_phase_and_duration_are_exact():
    cfg = SineTarget(amplitude_m=0.012, frequency_hz=2.5, phase_rad=0.3, offset_m=0.001, duration_s=4.0)
    x = generate(cfg, DT)
    assert x.size == 4001                                     # t = 0 … 4 s inclusive
    t = np.arange(x.size) * DT
    np.testing.assert_allclose(x, 0.001 + 0.012 * np.sin(2 * np.pi * 2.5 * t + 0.3), atol=1e-15)
    # an independent look: peak and frequency from the samples (10 whole periods; the sampled peak
    # can miss the true one by at most A (1 − cos(π f T)) = 3.7e-7 m)
    assert x.max() - 0.001 == pytest.approx(0.012, abs=0.012 * (1 - math.cos(math.pi * 2.5 * DT)))
    assert dominant_frequency_hz(x[:-1] - 0.001, DT) == pytest.approx(2.5, abs=0.01)


def test_duration_rounds_to_whole_samples():
    assert generate(SineTarget(duration_s=1.0), 1e-3).size == 1001
    assert generate(SineTarget(duration_s=1.0), 1 / 1024).size == 1025


def test_multisine_is_the_sum_of_its_components():
    cfg = MultiSineTarget(amplitudes_m=(0.01, 0.004), frequencies_hz=(1.0, 3.3), phases_rad=(0.0, 1.0),
                          duration_s=2.0)
    x = generate(cfg, DT)
    t = np.arange(x.size) * DT
    np.testing.assert_allclose(x, 0.01 * np.sin(2 * np.pi * t) + 0.004 * np.sin(2 * np.pi * 3.3 * t + 1.0),
                               atol=1e-15)


def test_multisine_lists_must_match():
    with pytest.raises(ConfigError) as info:
        target_from_mapping({"kind": "multisine", "amplitudes_m": [0.01, 0.02], "frequencies_hz": [1.0]},
                            source="t.toml")
    assert info.value.key == "target.frequencies_hz"


@pytest.mark.parametrize("method", ["linear", "log"])
def test_chirp_instantaneous_frequency_follows_its_law(method):
    cfg = ChirpTarget(amplitude_m=0.005, f0_hz=0.5, f1_hz=8.0, duration_s=20.0, method=method)
    x = generate(cfg, DT)
    t = np.arange(x.size) * DT
    # θ'(t)/(2π) must be f(t): central differences of the phase (error ~ θ''' T²/24, tiny at 1 kHz)
    theta = chirp_phase_rad(cfg, t)
    f_num = np.gradient(theta, DT)[1:-1] / (2 * np.pi)
    np.testing.assert_allclose(f_num, chirp_frequency_hz(cfg, t)[1:-1], rtol=1e-6)
    f = chirp_frequency_hz(cfg, np.array([0.0, 10.0, 20.0]))
    mid = 4.25 if method == "linear" else 2.0               # arithmetic vs geometric mean of 0.5 and 8
    np.testing.assert_allclose(f, [0.5, mid, 8.0], rtol=1e-12)
    # and from the samples: zero crossings per second near t = 10 s give 2 f(10)
    w = (t > 9.0) & (t < 11.0)
    crossings = np.count_nonzero(np.diff(np.signbit(x[w])))
    assert crossings / 2.0 / 2.0 == pytest.approx(mid, rel=0.1)  # f varies by ±20 % over the window
    assert np.max(np.abs(x)) <= 0.005


def test_ramp_rate_hold_and_return():
    cfg = RampTarget(amplitude_m=-0.01, rate_m_per_s=0.005, hold_s=1.0)
    x = generate(cfg, DT)
    assert cfg.duration_s == pytest.approx(5.0)
    assert x.size == 5001 and x[0] == 0.0 and x[-1] == pytest.approx(0.0, abs=1e-15)
    assert x.min() == pytest.approx(-0.01)
    np.testing.assert_allclose(np.diff(x[:1999]) / DT, -0.005, rtol=1e-9)    # ramp speed exact
    assert np.all(x[2000:3001] == -0.01)                                     # hold of 1 s
    one_way = generate(RampTarget(amplitude_m=0.01, rate_m_per_s=0.005, hold_s=1.0, return_to_zero=False), DT)
    assert one_way.size == 3001 and one_way[-1] == 0.01


def test_taper_starts_and_ends_at_rest():
    cfg = SineTarget(amplitude_m=0.01, frequency_hz=1.0, phase_rad=math.pi / 2, duration_s=5.0, taper_s=1.0)
    x = generate(cfg, DT)
    assert x[0] == 0.0 and x[-1] == pytest.approx(0.0, abs=1e-18)
    # w = ½(1 − cos(π τ/τ_t)) has w'(0) = 0: the first step is second order in T, x_1 ≈ A π² T²/(4 τ_t²)
    assert abs(x[1]) <= 0.01 * (math.pi * DT) ** 2 / 4 * 1.01
    t = np.arange(x.size) * DT
    middle = (t >= 1.0) & (t <= 4.0)
    np.testing.assert_allclose(x[middle], 0.01 * np.cos(2 * np.pi * t[middle]), atol=1e-15)
    y = apply_taper(np.ones(11), 0.1, 0.5)
    np.testing.assert_allclose(y[:6], 0.5 * (1 - np.cos(np.pi * np.arange(6) / 5)))


def test_taper_longer_than_half_the_signal_is_rejected():
    with pytest.raises(ConfigError) as info:
        target_from_mapping({"kind": "sine", "duration_s": 1.0, "taper_s": 0.6})
    assert info.value.key == "target.taper_s"


def test_unknown_kind_names_the_allowed_kinds():
    with pytest.raises(ConfigError, match="'sine'") as info:
        target_from_mapping({"kind": "square"}, source="t.toml")
    assert info.value.key == "target.kind"


@pytest.mark.parametrize("kind", [{"name": "sine"}, ["sine"], None])
def test_a_kind_that_is_no_name_is_a_config_error(kind):
    # (a table cannot be looked up among the kinds: it must not surface as a TypeError)
    with pytest.raises(ConfigError, match="expected kind one of") as info:
        target_from_mapping({"kind": kind}, source="t.toml")
    assert info.value.key == "target.kind"


# ----------------------------------------------------------------------------- records

RECORD = """# time_s, disp_m
time_s, disp_m
0.00, 0.000
0.01, 0.001

0.02; 0.004
0.03\t0.009
"""


def test_parse_record_with_comments_header_and_mixed_separators():
    t, d = parse_displacement_text(RECORD)
    np.testing.assert_allclose(t, [0.0, 0.01, 0.02, 0.03])
    np.testing.assert_allclose(d, [0.0, 0.001, 0.004, 0.009])


def test_record_resampled_linearly_to_the_control_rate():
    cfg = FileTarget(path="unused", scale=2.0)
    x = file_samples(cfg, 0.005, record=parse_displacement_text(RECORD))
    np.testing.assert_allclose(x, 2 * np.array([0.0, 0.0005, 0.001, 0.0025, 0.004, 0.0065, 0.009]))


@pytest.mark.parametrize("text, line, what", [
    ("0 0\n0.1 x\n", 2, "two numbers"),
    ("0 0\n0.1 1 2\n", 2, "2 columns"),
    ("0 0\n0.1 1\n0.1 2\n", 3, "strictly increasing"),
    ("0 0\n0.2 1\n0.1 2\n", 3, "strictly increasing"),
    ("0 0\n0.1 nan\n", 2, "finite"),
    ("t d\nsecond header\n", 2, "two numbers"),
])
def test_bad_lines_name_source_and_line(text, line, what):
    with pytest.raises(RecordError, match=f"rec.csv, line {line}: .*{what}"):
        parse_displacement_text(text, source="rec.csv")


def test_too_short_record_is_an_error():
    with pytest.raises(RecordError, match="at least 2"):
        parse_displacement_text("# nothing\n0 0\n", source="rec.csv")


def test_read_file_relative_to_base_dir_and_missing_file(tmp_path):
    (tmp_path / "rec.csv").write_text(RECORD, encoding="utf-8")
    x = generate(FileTarget(path="rec.csv"), 0.01, base_dir=tmp_path)
    np.testing.assert_allclose(x, [0.0, 0.001, 0.004, 0.009])
    with pytest.raises(RecordError, match="missing.csv: file not found"):
        read_displacement_file(tmp_path / "missing.csv")
    (tmp_path / "bad.csv").write_text("0 0\n0.1 oops\n", encoding="utf-8")
    with pytest.raises(RecordError, match=r"bad.csv, line 2"):
        generate(FileTarget(path=str(tmp_path / "bad.csv")), 0.01)


@pytest.mark.parametrize("cfg", [MultiSineTarget(phases_rad=(0.1, 0.2)), ChirpTarget(method="log"),
                                 RampTarget(return_to_zero=False), FileTarget(path="a.csv", scale=0.4)])
def test_target_configs_round_trip_through_toml(cfg):
    import tomllib

    from rths_common.tomlconfig import dumps, to_mapping
    kind = next(k for k, c in TARGET_KINDS.items() if isinstance(cfg, c))
    table = tomllib.loads(dumps({"kind": kind, **to_mapping(cfg)}))
    assert target_from_mapping(table) == cfg
