"""``rig-sim`` command line, in-process: describe, check-config, step, frf, and errors before anything
starts."""
from __future__ import annotations

import json
import math

import pytest

from rig_sim import cli
from rig_sim.config import BENCHMARK_RIG_PATH, DEFAULT_RIG_PATH, default_rig_config
from rig_sim.derived import derived_figures
from rths_common.link import bus as busmod


@pytest.fixture
def no_bus(monkeypatch):
    """Fail the test if the program gets as far as opening a bus."""
    def refuse(*_a, **_k):
        raise AssertionError("a bus was opened although the input was bad")

    monkeypatch.setattr(busmod, "open_bus", refuse)


def test_describe_json_has_the_derived_figures(capsys):
    assert cli.main(["describe", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    want = derived_figures(default_rig_config())
    for key in ("hydraulic_natural_frequency_hz", "max_velocity_m_per_s", "max_force_n"):
        assert got[key] == pytest.approx(want[key]) and got[key] > 0
    cyl = default_rig_config().cylinder
    # max force is A (p_s - p_r): 2e-3 m2 x 20.7 MPa = 41.4 kN
    assert got["max_force_n"] == pytest.approx(cyl.piston_area_m2 * (cyl.supply_pressure_pa
                                                                    - cyl.return_pressure_pa))


def test_describe_text_and_benchmark_profile(capsys):
    assert cli.main(["describe"]) == 0
    out = capsys.readouterr().out
    assert "hydraulic_natural_frequency_hz" in out and "max_force_n" in out
    assert cli.main(["describe", "--json", "--config", str(BENCHMARK_RIG_PATH)]) == 0
    got = json.loads(capsys.readouterr().out)
    assert all(math.isfinite(v) for v in got.values() if isinstance(v, float))


@pytest.mark.parametrize("path", [DEFAULT_RIG_PATH, BENCHMARK_RIG_PATH])
def test_check_config_accepts_the_shipped_rigs(capsys, path):
    assert cli.main(["check-config", str(path)]) == 0
    assert "OK" in capsys.readouterr().out


BAD = {
    # name: (TOML text, key that must be named, words of the allowed range / keys)
    "unknown_key": ("[cylinder]\nbore_m = 0.05\n", "cylinder.bore_m", ["allowed here", "piston_area_m2"]),
    "missing_unit": ("[specimen]\nmass = 80\n", "specimen.mass", ["did you mean 'mass_kg'"]),
    "negative_mass": ("[cylinder]\nmoving_mass_kg = -80\n", "cylinder.moving_mass_kg", ["> 0", "kg", "-80"]),
    "zero_area": ("[cylinder]\npiston_area_m2 = 0\n", "cylinder.piston_area_m2", ["> 0", "m2"]),
    "supply_below_return": ("[cylinder]\nsupply_pressure_pa = 2e5\nreturn_pressure_pa = 3e5\n",
                            "cylinder.supply_pressure_pa", ["return_pressure_pa", "400000"]),
    "unknown_table": ("[valve]\nrated_flow_m3_per_s = 1e-3\n", "valve", ["servo_valve"]),
    "wrong_type": ("[sim]\ninternal_step_s = \"fast\"\n", "sim.internal_step_s", ["expected a number"]),
    "malformed": ("[cylinder\n", None, ["malformed TOML"]),
}


@pytest.mark.parametrize("name", list(BAD))
@pytest.mark.parametrize("command", ["check-config", "run"])
def test_bad_config_names_key_file_and_range_and_exits_2(tmp_path, capsys, no_bus, name, command):
    text, key, words = BAD[name]
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    argv = ["check-config", str(path)] if command == "check-config" else ["run", "--config", str(path)]
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert "ready" not in captured.out
    err = captured.err
    assert err.startswith("rig-sim: error: ") and "Traceback" not in err
    assert str(path) in err
    if key:
        assert f"'{key}'" in err
    for w in words:
        assert w in err, err


@pytest.mark.parametrize("argv,words", [
    (["--fault", "melt"], ["unknown fault kind 'melt'", "supply_loss"]),
    (["--fault", "corrupt:rate=2"], ["0 < rate <= 1", "corrupt.rate"]),
    (["--fault", "drop:every=3"], ["key=value", "rate"]),
    (["--fault", "drop:noise=0.1"], ["noise does not apply to drop", "at, duration, rate"]),
    (["--fault", "supply_loss:at=1,duration=2"], ["duration does not apply to supply_loss"]),
    (["--watchdog", "0"], ["--watchdog", "(0, 10]"]),
    (["--rate", "0"], ["--rate", "> 0"]),
    (["--wire-bitrate", "-5"], ["--wire-bitrate", "1000..10000000"]),
    (["--duration", "-1"], ["--duration", "> 0"]),
])
def test_bad_run_options_exit_2_before_the_bus(capsys, no_bus, argv, words):
    assert cli.main(["run", *argv]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err


def test_bad_faults_file_names_the_file(tmp_path, capsys, no_bus):
    path = tmp_path / "faults.toml"
    path.write_text('[[faults]]\nkind = "drop"\nrate_per_s = 3\n')
    assert cli.main(["run", "--faults-file", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "rate_per_s" in err and "allowed" in err


def test_run_on_a_virtual_bus_writes_the_report(tmp_path, capsys, keep_signal_handlers):
    report = tmp_path / "rig.json"
    assert cli.main(["run", "-i", "virtual", "-c", "rig-cli-test", "--quiet", "--duration", "0.3",
                     "--report", str(report)]) == 0
    assert "ready" in capsys.readouterr().out
    r = json.loads(report.read_text())
    assert r["state"] == "OFF" and r["first_fault"] == "NONE" and r["clock"] == "realtime"
    for key in ("sim_time_s", "wall_time_s", "realtime_factor", "catch_up_clipped", "frames",
                "transitions", "valve_current_a", "bus_load_peak_1s", "watchdog_silence_s"):
        assert key in r
    assert r["wall_time_s"] == pytest.approx(0.3, abs=0.2)


def test_step_prints_summary_and_saves_plot(tmp_path, capsys):
    assert cli.main(["step", "--volts", "0.5", "--duration", "0.05", "--out", str(tmp_path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    # U/I converter 1 mA/V: the coil current settles at 0.5 mA
    assert got["current_final_a"] == pytest.approx(0.5e-3, rel=1e-3)
    assert (tmp_path / "valve_step.png").stat().st_size > 1000


def test_frf_prints_rows_and_saves_plot(tmp_path, capsys):
    assert cli.main(["frf", "--freqs", "1,10", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "delay ms" in out and "plot:" in out
    assert (tmp_path / "closed_loop_frf.png").stat().st_size > 1000
    assert cli.main(["frf", "--freqs", "1", "--out", str(tmp_path), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    # DESIGN §4: the default rig lags 14-15 ms at Kp = 8 V/V (seed's rig: 12-16 ms)
    assert 12.0 <= row["delay_ms"] <= 16.0
