"""The hybrid test's target source: config, records, time alignment, delay-induced growth, OSI.

Everything offline (no bus): the source is driven the way the loop drives it (target_m(k), then
feedback(k, measured, force)) with an ideal or a purely delayed actuator.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.compensation import create
from controller.config.hybrid_source import HybridConfig, HybridSource, build_hybrid_source, hybrid_config_from_mapping
from controller.config.testdef import TestConfig as _TestConfig
from rths_common.errors import ConfigError, RecordError
from rths_common.tomlconfig import check_defaults, from_mapping

DT_S = 1e-3


def _test_cfg(hybrid: dict, rate_hz: float = 1000.0) -> _TestConfig:
    return from_mapping(_TestConfig, {"test": {"kind": "hybrid", "rate_hz": rate_hz}, "hybrid": hybrid},
                        source="test.toml")


CASE_B = {"structure": {"preset": "sdof_case_b"}, "record": "elcentro", "scale": 0.05, "duration_s": 3.0,
          "pad_s": 9.0}


def _drive(source: HybridSource, actuator, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run the source like the loop: target, actuator, feedback; returns (target, measured)."""
    n = source.n_cycles if n is None else n
    k_e = source.sub.model.specimen.stiffness_n_per_m
    target = np.zeros(n)
    measured = np.zeros(n)
    for k in range(n):
        x_t = source.target_m(k)
        x_m = actuator(k, x_t)
        target[k] = x_t
        measured[k] = x_m
        source.feedback(k, x_m, k_e * x_m)  # spring specimen: the force is k_e x_m
    return target, measured


def _running(target: np.ndarray, measured: np.ndarray) -> np.ndarray:
    rows = np.zeros(target.size, dtype=[("target_m", float), ("measured_m", float)])
    rows["target_m"] = target
    rows["measured_m"] = measured
    return rows


def _growth_rate_per_s(x: np.ndarray, t0_s: float, t1_s: float) -> float:
    """Least-squares slope of log|peak| over the local maxima of |x| in [t0, t1] (free vibration)."""
    t = np.arange(x.size) * DT_S
    a = np.abs(x)
    peaks = np.flatnonzero((a[1:-1] > a[:-2]) & (a[1:-1] >= a[2:])) + 1
    peaks = peaks[(t[peaks] >= t0_s) & (t[peaks] <= t1_s)]
    assert peaks.size >= 10
    return float(np.polyfit(t[peaks], np.log(a[peaks]), 1)[0])


# ----------------------------------------------------------------------------------- configuration

def test_defaults_are_valid():
    check_defaults(HybridConfig)


def test_unknown_key_is_named_with_a_suggestion():
    with pytest.raises(ConfigError, match=r"hybrid\.scal.*did you mean 'scale'"):
        hybrid_config_from_mapping({"scal": 0.4}, source="t.toml")


def test_integrator_belongs_to_hybrid_not_structure():
    with pytest.raises(ConfigError, match=r"hybrid\.structure\.integrator.*hybrid\.integrator"):
        hybrid_config_from_mapping({"structure": {"preset": "vrths_case1", "integrator": "cr"}})


def test_central_difference_beyond_its_limit_is_refused_before_anything_moves():
    # docs/substructure.md: the hybrid limit for the benchmark partition is 2/omega_max = 8.31 ms,
    # so 9 control periods of 1 ms are refused and 8 are accepted
    cfg = _test_cfg({"integrator": "central_difference", "n_sub": 9, "duration_s": 1.0, "pad_s": 0.0})
    with pytest.raises(ConfigError, match=r"hybrid\.n_sub.*unstable.*8\.3\d* ms") as err:
        build_hybrid_source(cfg, None)
    assert err.value.key == "hybrid.n_sub"
    ok = build_hybrid_source(_test_cfg({"integrator": "central_difference", "n_sub": 8, "duration_s": 1.0,
                                        "pad_s": 0.0}), None)
    assert ok.sub.dt_int_s == pytest.approx(8e-3)


@pytest.mark.parametrize("content, line, what", [
    ("0 0\n0.01 0.1\n0.02 abc\n", 3, "abc"),
    ("0 0\n0.01 nan\n0.02 0.1\n", 2, "finite"),
    ("0 0\n0.01 0.1\n0.005 0.1\n0.02 0\n", 3, "increase"),
])
def test_bad_record_names_file_and_line(tmp_path, content, line, what):
    (tmp_path / "rec.txt").write_text(content)
    cfg = _test_cfg({"record": "rec.txt"})
    with pytest.raises(RecordError, match=rf"rec\.txt, line {line}: .*{what}"):
        build_hybrid_source(cfg, tmp_path)


def test_missing_record_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"hybrid\.record.*not found"):
        build_hybrid_source(_test_cfg({"record": "nope.AT2"}), tmp_path)


def test_duration_and_pad_set_the_number_of_cycles():
    src = build_hybrid_source(_test_cfg(CASE_B), None)
    # El Centro starts at 0.02 s (rest at 0): 3 s of record + 9 s of zeros at 1 ms
    assert src.n_cycles == pytest.approx(12_000, abs=2)


# ----------------------------------------------------------------------------------- the loop contract

def test_target_is_repeatable_for_the_same_cycle_and_ordered():
    src = build_hybrid_source(_test_cfg(CASE_B), None)
    a = src.target_m(0)
    assert src.target_m(0) == a  # the loop peeks at cycle 0 for its ramp-in
    src.feedback(0, a, 0.0)
    src.target_m(1)
    with pytest.raises(RuntimeError, match="in order"):
        src.target_m(3)


def test_ideal_actuator_reproduces_the_reference():
    """x_m = x_t and the exact spring force: the hybrid test is the complete structure.

    The only difference left is CR's period error, (ω Δt)²/12 = 3e-5 at 3 Hz and 1 ms, i.e. a phase
    drift of 3e-5·ω·t ≈ 4e-3 rad after 12 s: J4 must be well below 1 %. A one-cycle misalignment of
    the reference would show as ω Δt ≈ 1.9 % (σ of x(t) − x(t − Δt) over σ(x)), so 1 % separates them.
    """
    src = build_hybrid_source(_test_cfg(CASE_B), None)
    target, measured = _drive(src, lambda k, x_t: x_t)
    m = src.metrics(_running(target, measured))
    assert m["J2_pct"] == 0.0 and abs(m["J1_ms"]) < 1e-6
    assert m["J4_pct"] < 1.0 and m["J5_pct"] < 1.0
    assert m["floor_nrms_pct"][0] < 1.0
    assert "J6_pct" not in m  # a single floor: J6..J9 do not apply and are left out
    assert m["completed_fraction"] == 1.0


def test_delayed_force_grows_at_the_delay_differential_rate():
    """A pure 14 ms delay in the loop: σ = +0.838 1/s (exact DDE root, literature §6 case B)."""
    src = build_hybrid_source(_test_cfg(CASE_B), None)
    d = 14
    hist = np.zeros(src.n_cycles)

    def delayed(k, x_t):
        hist[k] = x_t
        return hist[k - d] if k >= d else 0.0

    target, _ = _drive(src, delayed)
    sigma = _growth_rate_per_s(target, 4.0, 11.5)
    # 5 %: peak picking on a 1 ms grid at 3 Hz (amplitude error < (πfΔt)²/2 = 4e-5) and the
    # decaying non-dominant roots; the rule ζ_eq = ζ − αωτ/2 would give 0.867 (+3.5 %)
    assert sigma == pytest.approx(0.838, rel=0.05)


def test_osi_stabilizes_the_delayed_case_b():
    """The same 14 ms delay with the seed's OSI compensator (defaults): the free vibration decays."""
    src = build_hybrid_source(_test_cfg(CASE_B), None)
    comp = create("osi", DT_S)
    d = 14
    cmd = np.zeros(src.n_cycles)

    def actuator(k, x_t):
        x_m = cmd[k - d] if k >= d else 0.0
        cmd[k] = comp.step(x_t, x_m)
        return x_m

    target, measured = _drive(src, actuator)
    sigma = _growth_rate_per_s(target, 4.0, 11.5)
    m = src.metrics(_running(target, measured))
    # uncompensated σ = +0.84 1/s; the structure's own decay is −ζω = −0.38 1/s
    assert sigma < 0.0, f"sigma {sigma:+.3f} 1/s, J1 {m['J1_ms']:.2f} ms, J2 {m['J2_pct']:.2f} %"
    assert abs(m["J1_ms"]) < 2.0  # ≤ 2 ms residual keeps ζ_eq > 0 (literature §6)


def test_save_writes_the_arrays_the_report_reads(tmp_path):
    src = build_hybrid_source(_test_cfg(CASE_B), None)
    _drive(src, lambda k, x_t: x_t, n=2000)  # an aborted run: 2 s of 12
    path = src.save(tmp_path)
    with np.load(path) as z:
        names = set(z.files)
        assert {"t_s", "floors_m", "reference_floors_m", "reference_force_n", "measured_force_n"} <= names
        n = z["t_s"].size
        assert n == src.sub.step_index + 1 == 2001
        assert z["floors_m"].shape == z["reference_floors_m"].shape == (n, 1)
        assert z["measured_force_n"].shape == z["reference_force_n"].shape == (n,)
        # ideal actuator, spring specimen: measured force = k_e x, equal to the reference force
        k_e = src.sub.model.specimen.stiffness_n_per_m
        peak = np.max(np.abs(z["reference_force_n"]))
        assert np.max(np.abs(z["measured_force_n"] - z["reference_force_n"])) < 0.01 * peak
        assert np.allclose(z["measured_force_n"], k_e * z["floors_m"][:, 0], rtol=0, atol=1e-9 * peak)
    m = src.metrics(_running(*_drive(build_hybrid_source(_test_cfg(CASE_B), None), lambda k, x: x, n=2000)))
    assert m["completed_fraction"] == pytest.approx(2000 / 12000, rel=1e-3)


def test_non_finite_force_is_replaced_and_counted():
    src = build_hybrid_source(_test_cfg(CASE_B), None)
    for k in range(5):
        x = src.target_m(k)
        src.feedback(k, x, math.nan if k == 3 else 1.0)
    assert src.bad_forces == 1
    assert np.all(np.isfinite(src.sub.disp_m))
