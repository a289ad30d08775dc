"""`rths sweep` identifies the closed loop: on the default rig under the P loop the delay at low
frequency is the rig's 12-16 ms (DESIGN §4, literature §5.2) and the amplitude ratio is ~1."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from controller.commands.sweep import frequency_response
from tests.conftest import program

pytestmark = pytest.mark.integration


def test_frequency_response_of_a_known_delay():
    """A pure 14 ms delay of a chirp: |H| = 1 and delay = 14 ms in every band (to the band's resolution)."""
    dt = 1e-3
    t = np.arange(0, 40, dt)
    f0, f1, T = 0.5, 10.0, 40.0
    k = np.log(f1 / f0)
    x = np.sin(2 * np.pi * f0 * T / k * np.expm1(k * t / T))
    y = np.concatenate([np.zeros(14), x[:-14]])
    rows = frequency_response(x, y, dt, f0, f1)
    for r in rows:
        if r["coherence"] > 0.95 and 1.0 <= r["freq_hz"] <= 8.0:
            assert r["amplitude_ratio"] == pytest.approx(1.0, abs=0.03)
            assert r["delay_ms"] == pytest.approx(14.0, abs=0.3)


def test_sweep_on_the_default_rig(tmp_path):
    out = subprocess.run(program("rths") + [
        "sweep", "-i", "rigsim", "-c", "default", "--bus-option", "rate_hz=1000", "--clock", "lockstep",
        "--duration", "20", "--f0", "0.5", "--f1", "10", "--set", 'control.law="pid"', "--set",
        "output.report=false", "--out", str(tmp_path), "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    low = [r for r in res["bands"] if 0.8 <= r["freq_hz"] <= 2.0]
    assert low
    for r in low:
        assert 12.0 <= r["delay_ms"] <= 16.0
        assert 0.95 <= r["amplitude_ratio"] <= 1.05
    assert res["model_based_params"] is not None
    assert (tmp_path.glob("*/model_based.toml").__next__()).exists()
