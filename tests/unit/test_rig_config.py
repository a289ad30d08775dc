"""Rig configuration: shipped files load, non-physical values are refused with key, file and range."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rig_sim.components.cylinder import CylinderParams
from rig_sim.components.servo_valve import ServoValveParams
from rig_sim.components.specimen import SpecimenParams
from rig_sim.components.transducer import LoadCellParams, TransducerParams
from rig_sim.components.ui_converter import UIConverterParams
from rig_sim.config import (
    BenchmarkParams,
    ProfileParams,
    RigConfig,
    SafetyParams,
    SimParams,
    benchmark_rig_config,
    default_rig_config,
    load_rig_config,
    max_internal_step_s,
    shipped_rig_paths,
)
from rig_sim.derived import derived_figures
from rig_sim.plant import build_plant
from rths_common import tomlconfig
from rths_common.errors import ConfigError

DEFAULT_TOML = Path(__file__).resolve().parents[2] / "rig_sim" / "data" / "default_rig.toml"


def test_every_shipped_toml_loads_and_builds_a_plant():
    paths = shipped_rig_paths()
    assert {p.name for p in paths} >= {"default_rig.toml", "benchmark_rig.toml"}
    for path in paths:
        cfg = load_rig_config(path)
        plant = build_plant(cfg)
        plant.advance(0.5, 1e-3)
        assert plant.sample().time_s == pytest.approx(1e-3)


def test_default_file_matches_the_documented_parameter_set():
    cfg = default_rig_config()
    # the file and the code defaults are the same rig (literature §5.2 set)
    assert dataclasses.replace(cfg, profile=ProfileParams()) == RigConfig()
    assert cfg.cylinder.supply_pressure_pa == 21e6 and cfg.cylinder.bulk_modulus_pa == 1e9
    assert cfg.cylinder.piston_area_m2 == 2e-3 and cfg.cylinder.moving_mass_kg == 80.0
    assert cfg.servo_valve.rated_flow_m3_per_s == pytest.approx(63e-3 / 60)
    assert cfg.specimen.mass_kg == 29.13 and cfg.specimen.stiffness_n_per_m == 1.19e6
    assert benchmark_rig_config().profile.kind == "benchmark"


@pytest.mark.parametrize("cls", [ProfileParams, UIConverterParams, ServoValveParams, CylinderParams,
                                 SpecimenParams, TransducerParams, LoadCellParams, BenchmarkParams,
                                 SafetyParams, SimParams, RigConfig])
def test_defaults_pass_their_own_checks(cls):
    tomlconfig.check_defaults(cls)


def _write(tmp_path, old: str, new: str) -> Path:
    text = DEFAULT_TOML.read_text()
    assert old in text, old
    path = tmp_path / "rig.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old, new, key, expect", [
    ("moving_mass_kg = 80.0", "moving_mass_kg = -80.0", "cylinder.moving_mass_kg", "> 0"),
    ("piston_area_m2 = 2.0e-3", "piston_area_m2 = 0.0", "cylinder.piston_area_m2", "> 0"),
    ("dead_volume_a_m3 = 1.0e-4", "dead_volume_a_m3 = 0.0", "cylinder.dead_volume_a_m3", "> 0"),
    ("supply_pressure_pa = 21.0e6", "supply_pressure_pa = 0.2e6", "cylinder.supply_pressure_pa",
     "return_pressure_pa"),
    ("stroke_limit_m = 0.09", "stroke_limit_m = 0.15", "safety.stroke_limit_m", "stroke_m/2 = 0.1"),
    ("min_supply_pressure_pa = 15.0e6", "min_supply_pressure_pa = 25.0e6", "safety.min_supply_pressure_pa",
     "2.1e+07"),
    ("internal_step_s = 1.0e-4", "internal_step_s = 1.0e-3", "sim.internal_step_s", "internal_step_s <="),
    ('kind = "linear"', 'kind = "rubber"', "specimen.kind", "'bouc_wen'"),
    ("damping_ratio = 0.7", "damping_ratio = -0.7", "servo_valve.damping_ratio", "> 0.05"),
    ("filter_order = 1", "filter_order = 3", "transducer.filter_order", "1, 2"),
    ("moving_mass_kg = 80.0", 'moving_mass_kg = "80"', "cylinder.moving_mass_kg", "expected a number"),
])
def test_nonphysical_values_are_refused_with_key_file_and_range(tmp_path, old, new, key, expect):
    path = _write(tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        load_rig_config(path)
    err = info.value
    assert err.key == key
    assert err.source == str(path)
    assert expect in err.message
    assert key in str(err) and str(path) in str(err)


def test_key_without_unit_suffix_is_refused(tmp_path):
    path = _write(tmp_path, "moving_mass_kg = 80.0", "mass = 80")
    with pytest.raises(ConfigError) as info:
        load_rig_config(path)
    assert info.value.key == "cylinder.mass" and "moving_mass_kg" in info.value.message  # allowed keys
    path = _write(tmp_path, "mass_kg = 29.13", "mass = 29.13")
    with pytest.raises(ConfigError, match="did you mean 'mass_kg'"):
        load_rig_config(path)


def test_step_limit_names_its_cause():
    cfg = RigConfig()
    dt_max, why = max_internal_step_s(cfg)
    assert cfg.sim.internal_step_s <= dt_max < 1e-3
    stiff = dataclasses.replace(cfg, cylinder=dataclasses.replace(cfg.cylinder, coulomb_velocity_m_per_s=1e-6))
    dt_max, why = max_internal_step_s(stiff)
    assert "friction" in why and dt_max < 1e-4
    with pytest.raises(ConfigError) as info:
        stiff.validate()
    assert info.value.key == "sim.internal_step_s"


def test_overrides_and_round_trip(tmp_path):
    cfg = load_rig_config(DEFAULT_TOML, overrides={"specimen.kind": "bouc_wen", "sim.seed": 4})
    assert cfg.specimen.kind == "bouc_wen" and cfg.sim.seed == 4
    out = tmp_path / "resolved.toml"
    out.write_text(tomlconfig.dumps(cfg))
    assert load_rig_config(out) == cfg
    bench = benchmark_rig_config()
    out.write_text(tomlconfig.dumps(dataclasses.replace(
        bench, benchmark=dataclasses.replace(bench.benchmark, perturbation_seed=3))))
    assert load_rig_config(out).benchmark.perturbation_seed == 3


def test_derived_figures_of_default_rig():
    d = derived_figures(default_rig_config())
    # 4βA²/V_t = 4e9·4e-6/6e-4 = 2.667e7 N/m; m = 80 + 29.13 kg → √((2.667e7+1.19e6)/109.13)/2π
    assert d["hydraulic_natural_frequency_hz"] == pytest.approx(80.41, abs=0.01)
    assert d["max_force_n"] == pytest.approx(2e-3 * 20.7e6)
    assert d["max_velocity_m_per_s"] == pytest.approx(0.9028, abs=1e-3)
    assert d["valve_bandwidth_hz"] == 120.0
    assert 100.0 < d["valve_chain_bandwidth_hz"] < 120.0  # the U/I lag takes a few degrees
    assert 12e-3 < d["p_loop_lag_estimate_s"] < 16e-3
    bench = derived_figures(benchmark_rig_config())
    assert bench["dc_gain"] == pytest.approx(1.0075, abs=1e-4)
    assert bench["delay_at_1_hz_s"] == pytest.approx(25.0e-3, abs=0.1e-3)
