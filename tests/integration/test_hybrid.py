"""Hybrid tests through the whole controller (loop, codec, safety) against the simulated rig.

Lockstep runs use the in-process ``rigsim`` interface (deterministic, faster than real time);
``rths demo`` runs ``rig-sim`` as its own process on the embedded default bus (real time, slow).
"""
from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from controller.cli import main
from controller.commands.demo import run_demo, scenario_path
from controller.commands.runner import run_test
from controller.config.testdef import load_test
from controller.runtime.telemetry import read_telemetry
from rths_common.link import bus as busmod
from tests.conftest import program

pytestmark = pytest.mark.integration

DT_S = 1e-3
CASE_B = scenario_path("sdof_case_b_instability.toml")
CASE_B_RIG = scenario_path("rig_sdof_case_b.toml")
OUTPUTS = {"output.report": False, "output.can_log": "none", "test.clock": "lockstep"}


def _rigsim(channel: str | Path):
    import dataclasses

    return dataclasses.replace(busmod.resolve("rigsim", str(channel)), extra=(("rate_hz", 1000.0),))


def _run(path: Path, channel, tmp_path: Path, name: str, **overrides):
    cfg = load_test(path, {**OUTPUTS, **overrides})
    return run_test(cfg, bus_spec=_rigsim(channel), out_dir=None, base_dir=path.parent,
                    realtime_privileges=False, run_dir=tmp_path / name)


def _running(run_dir: Path) -> np.ndarray:
    tel = read_telemetry(run_dir)
    return tel[tel["state"] == 3]  # RUNNING


def _growth_rate_per_s(x: np.ndarray, t0_s: float, t1_s: float) -> float:
    """Slope of log|peak| over the local maxima of |x| between t0 and t1 (free vibration)."""
    t = np.arange(x.size) * DT_S
    a = np.abs(x)
    peaks = np.flatnonzero((a[1:-1] > a[:-2]) & (a[1:-1] >= a[2:])) + 1
    peaks = peaks[(t[peaks] >= t0_s) & (t[peaks] <= t1_s)]
    assert peaks.size >= 8, f"only {peaks.size} peaks between {t0_s} and {t1_s} s"
    return float(np.polyfit(t[peaks], np.log(a[peaks]), 1)[0])


def test_case_b_uncompensated_grows_at_the_lag_rate_until_the_tracking_limit(tmp_path):
    """Literature §6 case B on the rig: 12–16 ms of lag against a 4.2 ms critical delay.

    Prediction from the run's own measured delay τ = J1 (first-order energy rule):
    ζ_eq = ζ − α ω τ / 2 and σ = −ζ_eq ω (ζ 0.02, α 0.5, ω = 2π·3 Hz). Tolerance 35 %: the rule is
    first order in ωτ ≈ 0.2, and the rig's lag is not a pure delay (its gain below 1 at 3 Hz
    softens the specimen's share).
    """
    run_dir, metrics = _run(CASE_B, CASE_B_RIG, tmp_path, "none", **{"compensation.name": "none"})
    assert metrics["final_state"] == "ABORT"
    assert metrics["abort_reason"] in ("tracking_error", "disp_limit", "max_disp", "rig_fault"), metrics
    tau_s = metrics["rths"]["J1_ms"] * 1e-3
    w = 2 * math.pi * 3.0
    sigma_pred = -(0.02 - 0.5 * w * tau_s / 2) * w
    assert sigma_pred > 0.3  # the rig's lag puts case B well past its critical delay
    rows = _running(run_dir)
    t_abort = rows.size * DT_S
    assert t_abort < 12.0  # aborted before the end of the 15 s record
    sigma = _growth_rate_per_s(rows["target_m"], 3.5, t_abort - 0.2)
    assert sigma == pytest.approx(sigma_pred, rel=0.35)


def test_case_b_with_osi_completes_and_decays(tmp_path):
    """The same test with the seed's OSI compensation: DONE, and the free vibration dies out.

    With the lag removed the structure's own damping remains: σ = −ζω = −0.38 1/s; any residual
    delay below the 4.2 ms critical one still gives σ < 0.
    """
    run_dir, metrics = _run(CASE_B, CASE_B_RIG, tmp_path, "osi", **{"compensation.name": "osi"})
    assert metrics["final_state"] == "DONE", metrics.get("abort_detail")
    assert abs(metrics["rths"]["J1_ms"]) < 4.2
    sigma = _growth_rate_per_s(_running(run_dir)["target_m"], 4.0, 10.0)
    assert sigma < 0.0


@pytest.mark.slow
def test_lockstep_hybrid_runs_a_40_s_record_to_the_end(tmp_path):
    """A 40 s record (30 s of El Centro + 10 s free vibration), full computation with OSI, to DONE.

    How much faster than real time this runs is a benchmark, not an assert (a shared machine's speed
    varies by a factor of two within a day): ``python tools/bench_lockstep.py``, docs/benchmarks.md.
    """
    path = scenario_path("hybrid_vrths_elcentro.toml")
    run_dir, metrics = _run(path, "default", tmp_path, "speed", **{"hybrid.duration_s": 30.0,
                                                                   "hybrid.pad_s": 10.0})
    assert metrics["final_state"] == "DONE"
    assert metrics["cycles"] * DT_S > 40.0
    assert metrics["rths"]["completed_fraction"] == 1.0


def _write_test(tmp_path: Path, hybrid: str) -> Path:
    p = tmp_path / "t.toml"
    p.write_text(f'[test]\nkind = "hybrid"\nclock = "lockstep"\n\n[hybrid]\n{hybrid}\n')
    return p


@pytest.mark.parametrize("content, line", [("0 0\n0.01 0.1\n0.02 abc\n", 3),
                                           ("0 0\n0.01 nan\n0.02 0.1\n", 2),
                                           ("0 0\n0.02 0.1\n0.01 0.1\n", 3)])
def test_rths_run_refuses_a_bad_record_before_anything_moves(tmp_path, capsys, content, line):
    (tmp_path / "rec.txt").write_text(content)
    test = _write_test(tmp_path, 'record = "rec.txt"')
    out = tmp_path / "runs"
    code = main(["run", str(test), "-i", "rigsim", "-c", "default", "--bus-option", "rate_hz=1000",
                 "--out", str(out), "--no-rt"])
    assert code == 2
    err = capsys.readouterr().err
    assert f"rec.txt, line {line}" in err
    assert not out.exists()  # no run folder: the bus was never opened


def test_rths_run_refuses_an_unstable_integration_step(tmp_path, capsys):
    # central difference on the benchmark partition: limit 8.31 ms (docs/substructure.md)
    test = _write_test(tmp_path, 'integrator = "central_difference"\nn_sub = 10')
    out = tmp_path / "runs"
    code = main(["run", str(test), "-i", "rigsim", "-c", "default", "--bus-option", "rate_hz=1000",
                 "--out", str(out), "--no-rt"])
    assert code == 2
    err = capsys.readouterr().err
    assert "hybrid.n_sub" in err and "unstable" in err
    assert not out.exists()


def test_demo_in_process_writes_the_three_runs_and_the_comparison(tmp_path):
    """The demo's pipeline on the in-process rig, with a short record (the full demo is slow)."""
    lines: list[str] = []
    result = run_demo(tmp_path / "demo", spec=_rigsim("default"), say=lines.append,
                      overrides={"hybrid.duration_s": 4.0, "hybrid.pad_s": 1.0, "output.can_log": "none"})
    assert [c["compensator"] for c in result.cases] == ["none", "osi", "osi"]
    assert [c["label"] for c in result.cases] == ["uncompensated", "OSI as published",
                                                  "OSI + identification delay (ours)"]
    for c in result.cases:
        assert (Path(c["run_dir"]) / "metrics.json").exists()
        assert (Path(c["run_dir"]) / "substructure.npz").exists()
        assert all(c["J"][k] is not None for k in ("J1_ms", "J2_pct", "J4_pct", "J6_pct", "J9_pct"))
    assert result.report is not None and result.report.exists()
    html = result.report.read_text()
    assert "OSI as published" in html and "What differs between the cases" in html
    assert "osi.k_lag" in html and "osi.normalize" in html  # the settings that differ, named


@pytest.mark.slow
def test_rths_demo_real_time_end_to_end(tmp_path, hub_port):
    """`rths demo`: rig-sim as a process on the embedded default bus, the three cases, report, no leftovers."""
    out = tmp_path / "demo"
    # --force: this tests the demo's pipeline; the machine check's verdict has its own tests
    proc = subprocess.run(program("rths") + ["demo", "--out", str(out), "--json", "--no-rt", "--force"],
                          capture_output=True, text=True, timeout=300)
    result = json.loads(proc.stdout)
    assert Path(result["report"]).exists()
    assert len(result["cases"]) == 3
    aborted = [c for c in result["cases"] if c["final_state"] != "DONE"]
    # exit 0 only if every case ended DONE; else 1, and each aborted case named with its reason (issue 14)
    assert proc.returncode == (1 if aborted else 0), proc.stderr[-3000:]
    for c in result["cases"]:
        assert (Path(c["run_dir"]) / "metrics.json").exists()
    for c in aborted:  # an aborted case must say why, in the printout and report
        assert c["abort_reason"] and f"case {c['label']!r} aborted ({c['abort_reason']}" in proc.stderr
    assert "rig simulator stopped" in proc.stderr
    assert result["rig_pids"]
    for pid in result["rig_pids"]:  # every rig process it started has gone
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    # the hub_port fixture asserts that the hub has gone


def test_benchmark_rig_file_serves_the_seeded_perturbed_plant(tmp_path):
    import can

    from controller.commands.benchmark import perturbed_rig_toml

    path = tmp_path / "rig.toml"
    path.write_text(perturbed_rig_toml(7))
    bus = can.Bus(interface="rigsim", channel=str(path), rate_hz=1000.0)
    try:
        cfg = bus.rig_config
        assert cfg.profile.kind == "benchmark"
        assert cfg.benchmark.perturbation_seed == 7
        assert cfg.safety.force_limit_n == 8900.0  # the benchmark's actuator limit
    finally:
        bus.shutdown()


@pytest.mark.slow
def test_benchmark_nominal_none_is_unstable_and_osi_beats_the_sample_controller():
    """Literature §1.6: the uncompensated 25 ms plant is unstable; the sample PI + lead controller
    reaches J1 4.6 ms and J2 10.1 %. OSI with its registered defaults must stay under both, and
    within 1 pp of the noise floor (DESIGN §9)."""
    from controller.commands.benchmark import run_benchmark

    result = run_benchmark(compensators=["none", "osi"])
    rows = {r["compensator"]: r for r in result["rows"]}
    assert rows["none"]["final_state"] == "ABORT"
    assert rows["none"]["J1_ms"] > 20.0  # the plant's ~25 ms delay, measured uncapped
    osi = rows["osi"]
    assert osi["final_state"] == "DONE"
    assert abs(osi["J1_ms"]) < 4.6 and osi["J2_pct"] < 10.1
    # DESIGN §9: with the defaults, J2 within 1 percentage point of the noise floor
    assert osi["J2_noise_floor_pct"] < osi["J2_pct"] <= osi["J2_noise_floor_pct"] + 1.0
    assert abs(osi["J1_ms"]) <= 0.5
