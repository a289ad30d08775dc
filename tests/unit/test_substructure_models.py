"""Shear-building models, damping, partition, shipped cases and the structure config."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from controller.substructure.models import (
    LinearModel,
    Specimen,
    StructureConfig,
    build_model,
    modal_damping,
    natural_frequencies_hz,
    partition,
    rayleigh_damping,
    sdof_instability_case_b,
    shear_stiffness,
    vrths_benchmark_case,
)
from rths_common.errors import ConfigError
from rths_common.tomlconfig import check_defaults, from_mapping


def modal_ratios(m, c, k):
    w2, phi = scipy.linalg.eigh(k, m)
    return np.diag(phi.T @ c @ phi) / (2 * np.sqrt(w2))


@pytest.mark.parametrize("case, hz, zeta, mass", [
    (1, (3.61, 16.00, 38.09), 0.05, 1000.0),     # literature §1.4
    (2, (3.44, 15.25, 36.31), 0.04, 1100.0),
    (3, (3.17, 14.03, 33.40), 0.03, 1300.0),
    (4, (3.61, 16.00, 38.09), 0.03, 1000.0),
])
def test_benchmark_cases(case, hz, zeta, mass):
    p = vrths_benchmark_case(case)
    np.testing.assert_allclose(natural_frequencies_hz(p.full.mass_kg, p.full.stiffness_n_per_m),
                               hz, atol=0.006)
    np.testing.assert_allclose(modal_ratios(p.full.mass_kg, p.full.damping_n_s_per_m,
                                            p.full.stiffness_n_per_m), zeta, rtol=1e-10)
    assert p.full.mass_kg[0, 0] == mass
    assert p.specimen.dof == 0
    assert p.specimen.damping_n_s_per_m == pytest.approx(114.2, abs=0.05)   # §1.2
    # MN = M − ME etc. at DOF 1 only
    np.testing.assert_allclose(p.full.mass_kg - p.numerical.mass_kg, np.diag([29.13, 0, 0]))
    np.testing.assert_allclose(p.full.stiffness_n_per_m - p.numerical.stiffness_n_per_m,
                               np.diag([1.19e6, 0, 0]))
    np.testing.assert_allclose(p.full.damping_n_s_per_m - p.numerical.damping_n_s_per_m,
                               np.diag([p.specimen.damping_n_s_per_m, 0, 0]), atol=1e-9)


def test_case_b():
    p = sdof_instability_case_b()
    k = p.full.stiffness_n_per_m[0, 0]
    assert math.sqrt(k / 1000.0) / (2 * math.pi) == pytest.approx(3.0)
    assert p.specimen.stiffness_n_per_m / k == pytest.approx(0.5)
    assert p.full.damping_n_s_per_m[0, 0] / (2 * 1000.0 * 2 * math.pi * 3.0) == pytest.approx(0.02)
    assert p.specimen.mass_kg == 0 and p.specimen.damping_n_s_per_m == 0


def test_shear_stiffness_and_rayleigh():
    k = shear_stiffness([3.0, 2.0, 1.0])
    np.testing.assert_array_equal(k, [[5, -2, 0], [-2, 3, -1], [0, -1, 1]])
    m = np.eye(3)
    c = rayleigh_damping(m, k, (1, 3), (0.02, 0.05))
    z = modal_ratios(m, c, k)
    assert z[0] == pytest.approx(0.02) and z[2] == pytest.approx(0.05)
    assert 0.0 < z[1] < 0.05          # Rayleigh: in between for the middle mode
    np.testing.assert_allclose(modal_ratios(m, modal_damping(m, k, 0.03), k), 0.03)


def test_invalid_models_refused():
    with pytest.raises(ConfigError, match="positive definite mass"):
        LinearModel([[0.0]], [[0.0]], [[1.0]])
    with pytest.raises(ConfigError, match="symmetric"):
        LinearModel(np.eye(2), np.zeros((2, 2)), [[1.0, 2.0], [0.0, 1.0]])
    full = vrths_benchmark_case(1).full
    with pytest.raises(ConfigError, match="invalid"):
        partition(full, Specimen(dof=0, mass_kg=2000.0, stiffness_n_per_m=1.0, damping_ratio=0.0))
    with pytest.raises(ConfigError, match="dof"):
        partition(full, Specimen(dof=3, mass_kg=1.0, stiffness_n_per_m=1.0, damping_ratio=0.0))


def test_structure_config_presets_and_custom():
    check_defaults(StructureConfig)
    assert build_model(StructureConfig()).name == "vrths_case1"
    cfg = from_mapping(StructureConfig, {
        "preset": "custom", "masses_kg": [1000, 1000], "storey_stiffnesses_n_per_m": [2e6, 1e6],
        "damping": "rayleigh", "rayleigh_modes": [1, 2], "rayleigh_ratios": [0.02, 0.02],
        "specimen": {"dof": 2, "mass_kg": 10, "stiffness_n_per_m": 2e5, "damping_ratio": 0.01},
        "integrator": "central_difference", "integration_step_s": 0.002}, source="t.toml")
    p = build_model(cfg)
    assert p.n_dof == 2 and p.specimen.dof == 1
    np.testing.assert_allclose(modal_ratios(p.full.mass_kg, p.full.damping_n_s_per_m,
                                            p.full.stiffness_n_per_m), 0.02)
    full_k = from_mapping(StructureConfig, {"preset": "custom", "masses_kg": [1.0],
                                            "stiffness_n_per_m": [[4.0]], "specimen": {"mass_kg": 0.1,
                                            "stiffness_n_per_m": 1.0}}, source="t.toml")
    assert build_model(full_k).numerical.stiffness_n_per_m[0, 0] == pytest.approx(3.0)


@pytest.mark.parametrize("data, key, words", [
    ({"preset": "custom"}, "masses_kg", "needs masses_kg"),
    ({"preset": "vrths_case1", "masses_kg": [1.0]}, "masses_kg", "only with preset"),
    ({"preset": "custom", "masses_kg": [1.0, 2.0], "storey_stiffnesses_n_per_m": [1.0]},
     "storey_stiffnesses_n_per_m", "expected 2"),
    ({"preset": "custom", "masses_kg": [1.0], "storey_stiffnesses_n_per_m": [1.0],
      "specimen": {"dof": 2}}, "specimen.dof", "<= 1"),
    ({"preset": "custom", "masses_kg": [1.0], "storey_stiffnesses_n_per_m": [1.0],
      "specimen": {"mass_kg": 5.0}}, "specimen", "invalid"),
    ({"integrator": "rk4"}, "integrator", "'cr'"),
    ({"preset": "custom", "masses_kg": [1.0], "storey_stiffness_n_per_m": [1.0]},
     "storey_stiffness_n_per_m", "did you mean"),
])
def test_structure_config_errors_name_the_key(data, key, words):
    with pytest.raises(ConfigError) as info:
        from_mapping(StructureConfig, data, source="test.toml")
    assert info.value.key == key and "test.toml" in str(info.value) and words in str(info.value)
