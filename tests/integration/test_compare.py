"""rths compare on the rig simulator (issue 5): the bake-off tool, OSI's robustness against the
uncompensated loop, its health fallback over the rig, re-convergence after a plant change, and one
real-time comparison over the loopback hub.

The in-process rig (``rigsim``, lockstep) is deterministic: a seed fixes the transducer noise, so
every number here is reproducible. Short targets keep the CI form small; the full robustness matrix
(every shipped scenario x 5 seeds x 3 settings) is marked slow.
"""
from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from controller.commands import compare as cmp
from controller.commands.demo import scenario_dir
from controller.runtime.safety import RUNNING, STATE_CODE
from controller.runtime.telemetry import read_telemetry
from tests.conftest import program

pytestmark = pytest.mark.integration

#: three (k_lag, n_u, lambda) settings in the seed's ranges (docs/benchmarks.md "Robustness"): the
#: seed's own, and the short update interval with the identification delay of this rig's 14.5 ms lag
OSI_SETTINGS = ("osi:k_lag=16:id_delay=16:n_u=6:lambda=0.98", "osi:k_lag=2:id_delay=15:n_u=6:lambda=0.98",
                "osi:k_lag=2:id_delay=15:n_u=3:lambda=0.96")

SHORT_SDOF = """
[compare]
rig = "{rig}"
tuning = "{tuning}"
sweep_duration_s = 10.0
{extra}
[compare.target]
kind = "sdof_record"
frequency_hz = 2.0
peak_m = {peak}
max_duration_s = {duration}
taper_s = 1.0

[test]
kind = "tracking"
name = "short SDOF 2 Hz"
clock = "lockstep"

[control]
law = "pid"
"""


def _scenario(tmp_path: Path, *, rig: str = "default", tuning: str = "defaults", duration: float = 8.0,
              extra: str = "", peak_m: float = 0.015) -> cmp.Scenario:
    p = tmp_path / "scenario.toml"
    p.write_text(SHORT_SDOF.format(rig=rig, tuning=tuning, duration=duration, extra=extra, peak=peak_m))
    return cmp.load_scenario(p)


def _by_name(result):
    return {r["compensator"]: r for r in result["rows"]}


def test_compare_runs_every_spec_keeps_folders_and_tunes_the_anchors(tmp_path):
    sc = _scenario(tmp_path, tuning="sweep", duration=6.0)
    specs = [cmp.parse_compensator_spec(s) for s in ("none", "osi", "polynomial:order=1")]
    res = cmp.run_compare(sc, specs=specs, out_dir=tmp_path / "out")
    rows = _by_name(res)
    assert list(rows) == ["none", "osi", "polynomial:order=1"]
    # DESIGN §4: the default rig under its P loop (Kp 8 V/V) lags 14-15 ms; the sweep must find a
    # delay in the 12-16 ms the seed's rig had at the target's 2 Hz
    delay_ms = res["identified"]["delay_ms_at_target"]
    assert 12.0 <= delay_ms <= 16.0
    assert rows["polynomial:order=1"]["params"]["delay_s"] == pytest.approx(delay_ms * 1e-3)
    assert rows["polynomial:order=1"]["params"]["order"] == 1  # the spec wins, the delay is added
    # OSI is told only what seed Eq. 3 asks: the largest lag in the target's band, which its
    # identification delay D = ceil(lag/dt) covers
    assert "delay_s" not in rows["osi"]["params"] and "k_lag" not in rows["osi"]["params"]
    lag_s = rows["osi"]["params"]["lag_s"]
    assert lag_s == pytest.approx(res["identified"]["max_delay_ms_at_target"] * 1e-3)
    assert (res["identified"]["osi_k_lag"] - 1) * 1e-3 < lag_s <= res["identified"]["osi_k_lag"] * 1e-3
    for r in rows.values():
        assert r["all_done"]
        assert (Path(r["runs"][0]["run_dir"]) / "metrics.json").exists()
    # uncompensated: J2 ~ 2 pi f tau = 2 pi * 2 Hz * 14.5 ms = 18 %; J1 = the lag
    assert 12.0 <= rows["none"]["J1_ms"] <= 16.0
    assert rows["none"]["J2_pct"] > 10.0
    assert rows["osi"]["J2_pct"] < 0.2 * rows["none"]["J2_pct"]
    assert abs(rows["osi"]["J1_ms"]) < 1.0
    saved = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert [r["compensator"] for r in saved["rows"]] == list(rows)
    assert (tmp_path / "out" / "compare.md").read_text().startswith("| compensator |")
    for p in res["plots"]:
        assert Path(p).stat().st_size > 0
    assert len(res["plots"]) == 3


def _osi_never_worse(tmp_path: Path, scenarios: list[cmp.Scenario], seeds: list[int]) -> list[tuple]:
    bad = []
    specs = [cmp.parse_compensator_spec(s) for s in ("none", *OSI_SETTINGS)]
    for k, sc in enumerate(scenarios):
        res = cmp.run_compare(sc, specs=specs, seeds=seeds, out_dir=tmp_path / f"s{k}", tuning="defaults",
                              plots=False)
        rows = _by_name(res)
        for seed_i, seed in enumerate(seeds):
            j2_none = rows["none"]["runs"][seed_i]["J2_pct"]
            for s in OSI_SETTINGS:
                run = rows[s]["runs"][seed_i]
                assert run["final_state"] == "DONE", (sc.path, s, seed)
                if not run["J2_pct"] <= j2_none:
                    bad.append((sc.name, s, seed, run["J2_pct"], j2_none))
    return bad


def test_osi_never_ends_worse_than_uncompensated_ci(tmp_path):
    """CI form: a short El Centro SDOF and a short chirp to 10 Hz, seed 0, the three settings."""
    sdof = _scenario(tmp_path, duration=8.0)
    chirp = tmp_path / "chirp.toml"
    chirp.write_text('[compare]\ntuning = "defaults"\n[test]\nname = "chirp"\nclock = "lockstep"\n'
                     '[target]\nkind = "chirp"\namplitude_m = 0.003\nf0_hz = 0.1\nf1_hz = 10.0\n'
                     'duration_s = 10.0\nmethod = "log"\ntaper_s = 1.0\n[control]\nlaw = "pid"\n')
    assert _osi_never_worse(tmp_path, [sdof, cmp.load_scenario(chirp)], [0]) == []  # ~40 s


@pytest.mark.slow
@pytest.mark.timeout(3600)  # 140 runs of 30-40 s records: 20-35 min on the shared 2-core machine
def test_osi_never_ends_worse_than_uncompensated_full(tmp_path, request):
    """Every shipped compare scenario x 5 noise seeds x 3 settings (docs/benchmarks.md table).

    Runs with ``pytest --long`` only (the CI form is the test above)."""
    if not request.config.getoption("--long"):
        pytest.skip("the full matrix (140 runs, 20-35 min) runs with --long; CI runs the _ci form")
    scenarios = [cmp.load_scenario(p) for p in sorted(scenario_dir().glob("compare_*.toml"))]
    assert _osi_never_worse(tmp_path, scenarios, [0, 1, 2, 3, 4]) == []


def test_forced_divergence_over_the_rig_hands_over_to_the_fallback(tmp_path):
    """Settings that make the identification diverge (lambda 0.5, P(0) = 1e8 on every group, no trace
    limit): the health monitor must fall back, re-engage at most max_reengage = 3 times, then stay
    off with delta_u exactly 0 while the test runs on (uncompensated) to DONE."""
    sc = _scenario(tmp_path, duration=12.0)
    wild = "osi:lambda=0.5:p0=1e8:p0_ar_ratio=1.0:trace_max=1e12"
    res = cmp.run_compare(sc, specs=[cmp.parse_compensator_spec(s) for s in ("none", wild)],
                          out_dir=tmp_path / "out", plots=False)
    rows = _by_name(res)
    r = rows[wild]
    assert r["all_done"]
    tel = read_telemetry(Path(r["runs"][0]["run_dir"]))
    run = tel[tel["state"] == STATE_CODE[RUNNING]]
    falls = run["comp_fallbacks"]
    assert falls[-1] == 4  # 1 + 3 re-engagements
    i_last = int(np.flatnonzero(np.diff(falls))[-1]) + 1
    ramp = int(0.1 / 1e-3)  # fallback_ramp_s = 0.1 s: then delta_u is exactly 0 for good
    assert np.all(run["comp_delta_u_m"][i_last + ramp:] == 0.0)
    assert run["comp_healthy"][-1] == 0.0
    # the bound on delta_u held throughout: |du| <= 2 K dt peak|v| (du_vel_factor 2, K dt = 16 ms)
    v = np.abs(np.diff(run["target_m"])) / 1e-3
    assert np.max(np.abs(run["comp_delta_u_m"])) <= 2 * 0.016 * v.max() * 1.001
    # once off, the loop is the uncompensated one: over the last 2 s its error is the none run's
    # (same lag; 10 % for the different history)
    t = np.arange(len(run)) * 1e-3
    tel0 = read_telemetry(Path(rows["none"]["runs"][0]["run_dir"]))
    run0 = tel0[tel0["state"] == STATE_CODE[RUNNING]]
    tail = t >= t[-1] - 2.0
    e_wild = np.std(run["measured_m"][tail] - run["target_m"][tail])
    e_none = np.std(run0["measured_m"][tail[: len(run0)]] - run0["target_m"][tail[: len(run0)]])
    assert e_wild == pytest.approx(e_none, rel=0.1)


def test_osi_reconverges_after_a_specimen_stiffness_step(tmp_path):
    """Specimen stiffness 1.19e6 -> 2.5e6 N/m at RUNNING time 6 s (rig time 7 s). Re-converged means:
    from 2 s after the step on, OSI tracks as well as it does on a rig that had 2.5e6 N/m all along
    (same target, same noise seed: only the identification history differs), with no fallback."""
    text = (scenario_dir() / "rig_stiffness_step.toml").read_text()
    step_rig = tmp_path / "rig_step.toml"
    step_rig.write_text(text.replace("step_time_s = 17.0", "step_time_s = 7.0"))
    const_rig = tmp_path / "rig_const.toml"
    const_rig.write_text(text.replace('kind = "stiffness_step"', 'kind = "linear"')
                         .replace("stiffness_n_per_m = 1.19e6", "stiffness_n_per_m = 2.5e6"))
    specs = [cmp.parse_compensator_spec(s) for s in ("none", "osi")]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    # 10 mm peak: 25 kN on the stiffer specimen, inside the controller's 30 kN force limit
    kw = {"duration": 16.0, "extra": "event_s = 6.0", "peak_m": 0.010}
    step = cmp.run_compare(_scenario(tmp_path / "a", rig=str(step_rig), **kw), specs=specs,
                           out_dir=tmp_path / "out_step", plots=False)
    const = cmp.run_compare(_scenario(tmp_path / "b", rig=str(const_rig), **kw), specs=specs[1:],
                            out_dir=tmp_path / "out_const", plots=False)
    osi, none = _by_name(step)["osi"], _by_name(step)["none"]
    ref = _by_name(const)["osi"]
    assert osi["all_done"] and osi["fallbacks"] == 0
    # uncompensated, the step is felt: the lag grows (J2 ~ 2 pi f tau rises after the step)
    assert none["J2_after_event_pct"] > none["J2_before_event_pct"]
    # while re-converging the error stays far below the uncompensated one ...
    assert osi["J2_after_event_pct"] < 0.2 * none["J2_after_event_pct"]
    # ... and afterwards it is that of a compensator that never saw a change (20 %: one
    # forgetting memory, 1/(1 - 0.98) updates = 0.8 s, is far shorter than the 8 s compared)
    assert osi["J2_steady_after_event_pct"] <= 1.2 * ref["J2_steady_after_event_pct"]


def test_realtime_compare_over_the_hub(hub_port, tmp_path):
    """--realtime: one rig-sim process per run on the loopback hub, the table on stdout as JSON."""
    scen = tmp_path / "rt.toml"
    scen.write_text('[compare]\ntuning = "defaults"\n[test]\nname = "rt sine"\n'
                    '[target]\nkind = "sine"\namplitude_m = 0.005\nfrequency_hz = 1.0\nduration_s = 4.0\n'
                    'taper_s = 0.5\n[control]\nlaw = "pid"\n')
    out = subprocess.run(program("rths") + ["compare", str(scen), "--realtime", "--interface", "hub",
                                             # real time as by default (controller, rig, hub): with
                                             # --no-rt both runs aborted at load 4.7 here, on main too
                                             "--compensators", "none,osi", "--no-plots", "--json",
                                             "--out", str(tmp_path / "out"),
                                             # a shared test machine stalls: this test is about the
                                             # tool, not timing (tests/integration/test_controller_run.py)
                                             "--set", "safety.feedback_timeout_cycles=50",
                                             "--set", "safety.overrun_streak=1000"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = {r["compensator"]: r for r in json.loads(out.stdout)}
    assert set(rows) == {"none", "osi"}
    assert all(r["all_done"] for r in rows.values())
    for r in rows.values():
        run = r["runs"][0]
        cfg = (Path(run["run_dir"]) / "config.toml").read_text()
        assert 'clock = "realtime"' in cfg
    # a 1 Hz sine under the 14-15 ms lag: J1 in the rig's 12-16 ms; OSI removes most of it
    assert 12.0 <= rows["none"]["J1_ms"] <= 16.0
    assert math.isfinite(rows["osi"]["J2_pct"]) and rows["osi"]["J2_pct"] < rows["none"]["J2_pct"]
