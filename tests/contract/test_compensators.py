"""Contract suite: every registered compensator, through the same interface and the same checks.

Input policy under test (docs/compensators.md): a non-finite target is replaced by the last finite
one, a non-finite measurement by the last finite one (adaptation skips it), and the command is
always finite.
"""
from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from controller.compensation import REGISTRY, Compensator, create, describe, help_text
from rths_common.errors import ConfigError
from tests.kits.toy import ToyActuator, earthquake_like_target, simulate

DT_S = 1e-3
NAMES = sorted(REGISTRY)


@pytest.fixture(scope="module")
def target() -> np.ndarray:
    return earthquake_like_target(DT_S, duration_s=6.0, seed=3)


def test_registry_holds_the_required_compensators():
    assert {"none", "osi", "polynomial", "inverse", "adaptive_inverse", "ats",
            "model_based"} <= set(REGISTRY)
    for name, cls in REGISTRY.items():
        assert issubclass(cls, Compensator) and cls.name == name


@pytest.mark.parametrize("name", NAMES)
def test_reset_reproduces_the_output_sequence_exactly(name, target):
    comp = create(name, DT_S, {})
    first, _ = simulate(comp, target, ToyActuator(DT_S, noise_m=1e-5, seed=1))
    diag_first = comp.diagnostics()
    comp.reset()
    second, _ = simulate(comp, target, ToyActuator(DT_S, noise_m=1e-5, seed=1))
    assert np.array_equal(first, second)
    assert comp.diagnostics() == diag_first


@pytest.mark.parametrize("name", NAMES)
def test_diagnostics_have_a_fixed_set_of_finite_keys(name, target):
    comp = create(name, DT_S, {})
    keys = tuple(comp.diagnostics())
    assert keys == comp.DIAGNOSTIC_KEYS
    assert {"delta_u_m", "healthy"} <= set(keys)
    plant = ToyActuator(DT_S, noise_m=1e-5)
    for x in target[:3000]:
        plant.advance(comp.step(float(x), plant.measure()))
        diag = comp.diagnostics()
        assert tuple(diag) == keys
    assert all(isinstance(v, float) and math.isfinite(v) for v in diag.values())


@pytest.mark.parametrize("name", NAMES)
def test_realistic_input_gives_a_command_close_to_the_target(name, target):
    # For a 1.5 Hz target the lead needed for a 14.5 ms lag is |Δu| ≈ ωτ|x| ≈ 0.14|x|. Allow 3x
    # (transients, amplitude correction): |u_ctrl| <= 1.5 max|x_t| and |Δu| <= 0.5 max|x_t|.
    comp = create(name, DT_S, {})
    cmd, _ = simulate(comp, target, ToyActuator(DT_S, noise_m=5e-6))
    peak = np.max(np.abs(target))
    assert np.all(np.isfinite(cmd))
    assert np.max(np.abs(cmd)) <= 1.5 * peak
    assert np.max(np.abs(cmd - target)) <= 0.5 * peak


@pytest.mark.parametrize("name", NAMES)
def test_bounded_input_gives_bounded_output(name):
    # Random bounded target and measurement (±20 mm, white: the worst case for derivative-based
    # compensators). Each compensator is, at any instant, a finite-memory map with bounded
    # coefficients (FIR with clipped adaptive parameters, or OSI with |Δu| bounded), so the output
    # peak of a bounded i.i.d. input saturates within a few hundred samples; an unstable map would
    # grow without bound. So the peak over the second 10 000 samples may exceed the first's only by
    # sampling luck of the extremes (a few %), not by 10 %.
    rng = np.random.default_rng(5)
    n = 20_000
    x_t = rng.uniform(-0.02, 0.02, n)
    x_m = rng.uniform(-0.02, 0.02, n)
    comp = create(name, DT_S, {})
    out = np.array([comp.step(float(a), float(b)) for a, b in zip(x_t, x_m)])
    assert np.all(np.isfinite(out))
    first, second = np.max(np.abs(out[: n // 2])), np.max(np.abs(out[n // 2:]))
    assert second <= 1.1 * first


def _inputs(kind: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * DT_S
    smooth = 0.01 * np.sin(2 * np.pi * 1.5 * t)
    if kind == "zero":
        return np.zeros(n), np.zeros(n)
    if kind == "step":
        x = np.where(t >= 0.5, 0.01, 0.0)
        return x, np.where(t >= 0.515, 0.01, 0.0)
    if kind == "noisy":
        return smooth + 1e-4 * rng.standard_normal(n), smooth + 1e-4 * rng.standard_normal(n)
    if kind == "nan_measured":
        m = smooth.copy()
        m[1000:1100] = np.nan
        m[2000] = np.inf
        m[2500:] = np.nan  # the sensor is gone for good
        return smooth, m
    if kind == "nan_target":
        x = smooth.copy()
        x[1500:1520] = np.nan
        return x, smooth
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["zero", "step", "noisy", "nan_measured", "nan_target"])
@pytest.mark.parametrize("name", NAMES)
def test_nothing_non_finite_leaves(name, kind):
    rng = np.random.default_rng(11)
    x_t, x_m = _inputs(kind, 4000, rng)
    comp = create(name, DT_S, {})
    out = np.array([comp.step(float(a), float(b)) for a, b in zip(x_t, x_m)])
    assert np.all(np.isfinite(out))
    assert all(math.isfinite(v) for v in comp.diagnostics().values())
    if kind == "zero":
        assert np.all(out == 0.0)  # initial rest stays at rest
    if kind == "nan_measured" and name == "none":
        assert np.array_equal(out, x_t)


@pytest.mark.parametrize("name", NAMES)
def test_constant_memory_per_step(name, target):
    comp = create(name, DT_S, {})
    plant = ToyActuator(DT_S, noise_m=1e-5)
    x = np.tile(target, 4)[:22_000]
    for v in x[:2000]:  # warm up (lazy caches, first updates)
        plant.advance(comp.step(float(v), plant.measure()))
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for v in x[2000:]:
            plant.advance(comp.step(float(v), plant.measure()))
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # 20k steps: a growing list of floats would add >= 20k*8 B = 160 kB; allow 4 kB of noise
    assert after - before < 4096


@pytest.mark.parametrize("name", NAMES)
def test_unknown_parameter_lists_the_allowed_ones(name):
    with pytest.raises(ConfigError) as info:
        create(name, DT_S, {"no_such_param_m": 1.0})
    allowed = [row["key"] for row in describe(name)]
    for key in allowed:
        assert key in str(info.value)


@pytest.mark.parametrize("name", NAMES)
def test_describe_lists_defaults_that_construct(name):
    rows = describe(name)
    params = {row["key"]: row["default"] for row in rows}
    create(name, DT_S, params)  # the listed defaults are valid
    assert all(row["doc"] for row in rows)
    assert name in help_text()


def test_unknown_name_lists_the_registered_ones():
    with pytest.raises(ConfigError) as info:
        create("smith_predictor", DT_S, {})
    for name in NAMES:
        assert name in str(info.value)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("dt_s", [0.0, -1e-3, float("nan"), float("inf")])
def test_bad_dt_is_a_config_error(name, dt_s):
    with pytest.raises(ConfigError, match="dt_s"):
        create(name, dt_s, {})
