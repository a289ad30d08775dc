"""engine = "opensees" through the whole controller in lockstep against the simulated rig (issue 16).

The proof of equality: the vRTHS partition written as an OpenSees model script reproduces the native
model's lockstep run, J4-J9 within 0.1 percentage point (the issue's criterion). The native run is
the shipped demo case (CR integrator), the OpenSees one integrates with CentralDifference: what is
left between them is the two explicit schemes and the two reference solutions (exact vs OpenSees'
Newmark), both far below 0.1 pp at 1 ms (docs/opensees.md has the full-record figures).
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from controller.commands.demo import scenario_path
from controller.commands.runner import run_test
from controller.config.testdef import load_test
from rths_common.link import bus as busmod

pytest.importorskip("openseespy.opensees", reason="the optional extra [opensees] is not installed")

pytestmark = pytest.mark.integration

# the strong part of El Centro and some free vibration: ~12 s of lockstep per run
SHORT = {"output.report": False, "output.can_log": "none", "test.clock": "lockstep",
         "hybrid.duration_s": 10.0, "hybrid.pad_s": 2.0}


def _rigsim(channel: str):
    import dataclasses

    return dataclasses.replace(busmod.resolve("rigsim", channel), extra=(("rate_hz", 1000.0),))


def _metrics(path: Path, tmp_path: Path, name: str) -> dict:
    cfg = load_test(path, dict(SHORT))
    run_dir = tmp_path / name
    run_test(cfg, bus_spec=_rigsim("default"), out_dir=None, base_dir=path.parent,
             realtime_privileges=False, run_dir=run_dir)
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["final_state"] == "DONE", m.get("abort_reason")
    return m["rths"]


def test_opensees_vrths_partition_reproduces_the_native_lockstep_run(tmp_path):
    native = _metrics(scenario_path("hybrid_vrths_elcentro.toml"), tmp_path, "native")
    opensees = _metrics(scenario_path("hybrid_vrths_elcentro_opensees.toml"), tmp_path, "opensees")
    assert opensees["completed_fraction"] == 1.0 and opensees["bad_forces"] == 0
    assert native["peak_reference_floor1_m"] > 5e-3  # the strong motion is in the comparison
    for key in ("J4_pct", "J5_pct", "J6_pct", "J7_pct", "J8_pct", "J9_pct"):
        assert abs(opensees[key] - native[key]) < 0.1, (key, opensees[key], native[key])


def test_yielding_frame_from_opensees_runs_in_lockstep_against_its_opensees_reference(tmp_path):
    """The shipped nonlinear case (Steel02 storeys, 100 % El Centro; 10 s of it here): the hybrid test
    yields as its OpenSees reference does and J4-J9 stay within 5 %: the tracking error (J2 ~1.5 %)
    enters the structure through the specimen, a third of storey 1's stiffness.

    Yielding, not an elastic response: the same frame kept elastic peaks at 2.55 yield drifts in storey
    1 (3.19 mm against 1.25 mm, the script's STOREY_K/STOREY_FY with Fy raised to 1e9); the yielding
    frame reaches about 6, so more than 4 can only come from the storeys' hysteresis."""
    import numpy as np

    path = scenario_path("hybrid_steel02_elcentro_opensees.toml")
    m = _metrics(path, tmp_path, "steel02")
    for key in ("J4_pct", "J5_pct", "J6_pct", "J7_pct", "J8_pct", "J9_pct"):
        assert m[key] < 5.0, (key, m[key])
    z = np.load(tmp_path / "steel02" / "substructure.npz")
    yield_drift_m = 5.0e3 / 4.0e6  # storey 1 of opensees/steel02_frame.py
    assert np.max(np.abs(z["reference_floors_m"][:, 0])) > 4 * yield_drift_m
    assert np.max(np.abs(z["floors_m"][:, 0])) > 4 * yield_drift_m
