"""`rths run` refuses bad input before anything moves: clear error, exit 2, no run folder, no bus."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from controller.config.testdef import load_test
from rths_common.errors import ConfigError
from tests.conftest import REPO, program

GOOD = (REPO / "tests" / "files" / "sine_1hz_10mm.toml").read_text()


def _run(tmp_path: Path, text: str, *extra: str) -> subprocess.CompletedProcess:
    test = tmp_path / "test.toml"
    test.write_text(text)
    # an interface that would need a running rig: if validation let it through, it would hang/fail later
    return subprocess.run(program("rths") + ["run", str(test), "--interface", "hub", "--hub-port", "1",
                                             "--out", str(tmp_path / "runs"), *extra],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("text,expect", [
    (GOOD.replace("[target]", "[target"), "malformed TOML"),
    (GOOD.replace("amplitude_m = 0.010", "amplitude = 0.010"), "did you mean 'amplitude_m'"),
    (GOOD + "\n[control.pid]\nkp_v_per_v = -3\n", "control.pid.kp_v_per_v"),
    (GOOD.replace("rate_hz = 1000", "rate_hz = 1000\nbitrate_bit_per_s = 125000"), "bus load"),
    (GOOD.replace('name = "none"', 'name = "magic"'), "registered:"),
    (GOOD.replace("[safety]", "[safety]\nmax_disp_m = 0"), "max_disp_m"),
])
def test_bad_test_file_is_refused(tmp_path, text, expect):
    out = _run(tmp_path, text)
    assert out.returncode == 2, out.stderr
    assert expect in out.stderr
    assert "test.toml" in out.stderr or "compensat" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "runs").exists(), "a run folder was created for a refused test"


def test_bus_load_message_names_the_numbers(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text(GOOD.replace("rate_hz = 1000", "rate_hz = 2000\nbitrate_bit_per_s = 500000"))
    with pytest.raises(ConfigError) as err:
        load_test(p)
    # 2 kHz: (2 x 2000 + 200 + 10) frames/s x 135 bit = 568 kbit/s = 114 % of 500 kbit/s
    assert "114%" in str(err.value) and "80%" in str(err.value)


def test_cli_overrides_beat_the_file(tmp_path, monkeypatch):
    p = tmp_path / "t.toml"
    p.write_text(GOOD)
    monkeypatch.setenv("RTHS_RATE_HZ", "500")
    assert load_test(p).test.rate_hz == 500.0
    assert load_test(p, {"test.rate_hz": 2000.0}).test.rate_hz == 2000.0


def test_missing_test_file(tmp_path):
    out = subprocess.run(program("rths") + ["run", str(tmp_path / "nope.toml")], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "nope.toml" in out.stderr and "not found" in out.stderr
