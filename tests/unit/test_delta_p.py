"""Load-pressure (delta-P) compensation of the valve command (controller.control.law.DeltaPConfig).

The factor is checked against the physics it undoes: the rig simulator's own servo-valve orifice
model, so a change of either side that breaks the correspondence fails here.
"""
from __future__ import annotations

import math

import pytest

from controller.control.law import ControlConfig, DeltaPConfig, DisplacementLaw, delta_p_gain
from rig_sim.components.servo_valve import ServoValve
from rig_sim.config import default_rig_config
from rths_common.errors import ConfigError
from rths_common.tomlconfig import from_mapping

DT_S = 1e-3


def _steady_flow_m3_per_s(valve: ServoValve, spool: float, p_load_pa: float, p_s: float, p_r: float) -> float:
    """Load flow of the valve at a fixed spool opening and load pressure p_A − p_B = p_load."""
    p_a = 0.5 * (p_s + p_r + p_load_pa)  # symmetric chambers: p_A + p_B = p_s + p_r
    p_b = 0.5 * (p_s + p_r - p_load_pa)
    q_a, q_b = valve.flows(spool, p_a, p_b, p_s, p_r)
    return 0.5 * (q_a - q_b)


@pytest.mark.parametrize("force_n", [-18e3, -6e3, 6e3, 18e3])
@pytest.mark.parametrize("spool", [0.3, -0.3])
def test_gain_restores_the_unloaded_flow_of_the_rig_valve(force_n, spool):
    rig = default_rig_config()
    cyl = rig.cylinder
    valve = ServoValve(rig.servo_valve, 1e-4)
    p_s, p_r, area = cyl.supply_pressure_pa, cyl.return_pressure_pa, cyl.piston_area_m2
    cfg = DeltaPConfig(enabled=True, piston_area_m2=area, supply_pressure_pa=p_s, return_pressure_pa=p_r)
    q0 = _steady_flow_m3_per_s(valve, spool, 0.0, p_s, p_r)
    q = _steady_flow_m3_per_s(valve, spool, force_n / area, p_s, p_r)
    # the valve's flow gain under load, times the compensation factor, is the unloaded gain; the
    # rig's orifice law is regularized below its transition pressure and leaks a little at null,
    # so equality to 0.5 % (both far from the transition at these land drops)
    assert q / q0 * delta_p_gain(spool, force_n, cfg) == pytest.approx(1.0, rel=5e-3)


def test_gain_direction_and_floor():
    cfg = DeltaPConfig(enabled=True, piston_area_m2=2e-3, supply_pressure_pa=21e6, return_pressure_pa=0.3e6)
    dps = 20.7e6
    # extending (u > 0) against a compressive load: less flow per volt, so the command is raised
    assert delta_p_gain(1.0, 18e3, cfg) == pytest.approx(1.0 / math.sqrt(1.0 - 9e6 / dps))
    assert delta_p_gain(-1.0, 18e3, cfg) == pytest.approx(1.0 / math.sqrt(1.0 + 9e6 / dps))
    assert delta_p_gain(1.0, 0.0, cfg) == 1.0
    # beyond the stall force the ratio is floored: amplification at most 1/sqrt(min_ratio)
    assert delta_p_gain(1.0, 60e3, cfg) == pytest.approx(1.0 / math.sqrt(cfg.min_ratio))
    flipped = DeltaPConfig(enabled=True, force_sign=-1)
    assert delta_p_gain(1.0, -18e3, flipped) == pytest.approx(delta_p_gain(1.0, 18e3, DeltaPConfig(enabled=True)))


def test_law_applies_the_factor_after_the_pid_and_saturates():
    on = DisplacementLaw(ControlConfig(law="pid", delta_p=DeltaPConfig(enabled=True)), DT_S)
    off = DisplacementLaw(ControlConfig(law="pid"), DT_S)
    u_off = off.step(0.001, 0.0, 18e3)  # 8 V/V * 0.1 V = 0.8 V
    u_on = on.step(0.001, 0.0, 18e3)
    assert u_off == pytest.approx(0.8)
    assert u_on == pytest.approx(0.8 * delta_p_gain(0.8, 18e3, on.config.delta_p))
    assert on.diagnostics()["dp_gain"] == pytest.approx(u_on / u_off)
    assert off.diagnostics()["dp_gain"] == 1.0
    # a non-finite force switches the factor off for the cycle, nothing non-finite reaches the valve
    assert on.step(0.001, 0.0, math.nan) == pytest.approx(0.8)
    # the output limit holds after the factor
    assert on.step(0.02, 0.0, 18e3) == 10.0


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="delta_p.enabled"):
        from_mapping(ControlConfig, {"law": "direct", "delta_p": {"enabled": True}}, source="t.toml",
                     prefix="control")
    with pytest.raises(ConfigError, match="supply_pressure_pa"):
        from_mapping(ControlConfig, {"delta_p": {"enabled": True, "supply_pressure_pa": 1e5,
                                                 "return_pressure_pa": 2e5}}, source="t.toml", prefix="control")
    with pytest.raises(ConfigError, match="force_sign"):
        from_mapping(ControlConfig, {"delta_p": {"force_sign": 2}}, source="t.toml", prefix="control")
