"""Run report: synthetic run folders written with RunFolder, read back into report.html.

The synthetic run is a 2 Hz, 10 mm sine tracked by an "actuator" that is the target delayed by
``delay_cycles`` (plus 10 µm noise), so the numbers the report computes itself have closed forms:
J1 = delay and J2 = 100·2·sin(ωτ/2) (the error of a delayed sine is a sine of that relative amplitude).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.reports.report import build_comparison_report, build_report, load_run
from controller.runtime.telemetry import RunFolder

DT_S = 1e-3
FREQ_HZ = 2.0
AMP_M = 0.010
N_CYCLES = 3000
RAMP_CYCLES = 200
STATE = {"RAMP_IN": 2, "RUNNING": 3, "RAMP_OUT": 4, "DONE": 5, "ABORT": 6}
COMP_COLUMNS = ("comp_delta_u_m", "comp_healthy", "comp_gain")
LAW_COLUMNS = ("law_u_pid_v", "law_u_mcs_v", "law_K", "law_K_vel", "law_K_R", "law_saturated")
IMG = "data:image/png;base64,"
# figures of one tracking run with compensator and control-law columns: target vs measured, tracking
# error, phase plane, actuator response, timing, compensator, control
N_TRACKING_FIGS = 7
N_HYBRID_FIGS = 3  # floors in time, floors in frequency, coupling force


def _states(n: int, abort_at: int | None) -> np.ndarray:
    s = np.full(n, STATE["RUNNING"], dtype=np.int8)
    s[:RAMP_CYCLES] = STATE["RAMP_IN"]
    s[n - RAMP_CYCLES:] = STATE["RAMP_OUT"]
    s[-1] = STATE["DONE"]
    if abort_at is not None:
        s[abort_at:] = STATE["ABORT"]
    return s


def make_run(path: Path, *, delay_cycles: int = 12, finish: bool = True, hybrid: bool = False,
             abort_at: int | None = None, j2_pct: float = 2.468, seed: int = 1) -> Path:
    rng = np.random.default_rng(seed)
    rf = RunFolder(path, COMP_COLUMNS + LAW_COLUMNS, chunk_cycles=500)
    rf.write_text("config.toml", '[test]\nkind = "%s"\nname = "synthetic %s"\nrate_hz = 1000.0\n'
                  '[compensation]\nname = "osi"\n' % ("hybrid" if hybrid else "tracking", path.name))
    rf.write_json("run.json", {"start_time": 1_797_000_000.0, "bus": "virtual"})
    t = np.arange(N_CYCLES) * DT_S
    w = 2 * math.pi * FREQ_HZ
    target = AMP_M * np.sin(w * t)
    measured = AMP_M * np.sin(w * (t - delay_cycles * DT_S)) + 10e-6 * rng.standard_normal(N_CYCLES)
    state = _states(N_CYCLES, abort_at)
    du = AMP_M * (np.sin(w * (t + delay_cycles * DT_S)) - np.sin(w * t))
    lateness = np.abs(rng.standard_t(3, N_CYCLES)) * 5.0
    # events as the loop writes them (ControlLoop._event: kind "state" with state/previous)
    rf.event("state", state="RAMP_IN", previous="ARMED", cycle=0)
    rf.event("state", state="RUNNING", previous="RAMP_IN", cycle=RAMP_CYCLES)
    rf.event("indication", reason="tracking_warn", detail="|e| > 2 mm", cycle=400)
    for i in range(N_CYCLES):
        r = rf.telemetry.row()
        r["cycle"], r["t_s"], r["state"] = i, t[i], state[i]
        r["target_m"], r["command_m"], r["measured_m"] = target[i], target[i] + du[i], measured[i]
        r["force_n"] = 1.2e6 * measured[i]
        r["valve_v"] = float(np.clip(800.0 * (target[i] + du[i] - measured[i]), -10, 10))
        r["feedback_age_s"], r["feedback_new"] = 1e-3, 1
        r["period_us"] = 1000.0 + rng.normal(0, 8.0)
        r["lateness_us"], r["compute_us"] = lateness[i], 40.0 + abs(rng.normal(0, 5.0))
        r["rig_state"] = 3
        r["comp_delta_u_m"], r["comp_healthy"], r["comp_gain"] = du[i], float(i > 500), min(1.0, i / 800)
        r["law_u_pid_v"], r["law_u_mcs_v"] = 0.7 * r["valve_v"], 0.3 * r["valve_v"]
        r["law_K"], r["law_K_vel"], r["law_K_R"] = 1 + i / N_CYCLES, 0.01, 1 - 0.5 * i / N_CYCLES
        r["law_saturated"] = float(abs(r["valve_v"]) >= 10)
        rf.frame(t[i], _Msg(0x100, bytearray(8)), rx=False)
        rf.frame(t[i] + 3e-4, _Msg(0x180, bytearray(8)), rx=True)
    if abort_at is not None:
        rf.event("state", state="ABORT", previous="RUNNING", reason="tracking_error",
                 detail="expected |e| <= 10 mm", cycle=abort_at)
        rf.event("rig_state", rig_state="FAULT", first_fault="WATCHDOG", cycle=abort_at + 30)
    if hybrid:
        _write_substructure(path, rng)
    if finish:
        metrics = {
            "test": f"synthetic {path.name}", "kind": "hybrid" if hybrid else "tracking",
            "tracking": {"J1_ms": 12.03, "J1_at_search_limit": False, "J2_pct": j2_pct, "J3_pct": 16.2,
                         "loop_area": 0.075, "loop_area_m2": -2.1e-5, "loop_delay_ms": 11.9,
                         "noise_floor_pct": 0.317},
            "timing": {"period_error_us": {"p50": 5.1, "p99": 21.0, "p999": 30.2, "max": 44.0},
                       "lateness_us": {"p50": 3.9, "p99": 31.0, "p999": 70.0, "max": 120.0},
                       "compute_us": {"p50": 40.1, "p99": 55.0, "max": 61.0},
                       "missed_cycles": 0, "cycles": N_CYCLES},
            "frames": {"sent": N_CYCLES, "received": N_CYCLES, "classes": {"ok": N_CYCLES, "crc": 0}},
            "faults": [] if abort_at is None else [{"reason": "tracking_error", "cycle": abort_at}],
            "final_state": "DONE" if abort_at is None else "ABORT",
            "abort_reason": None if abort_at is None else "tracking_error",
        }
        if hybrid:
            metrics["rths"] = {f"J{k}_pct": 1.0 + k / 10 for k in range(2, 10)} | {"J1_ms": 12.03}
        rf.write_json("metrics.json", metrics)
    rf.close()
    return path


class _Msg:
    def __init__(self, arbitration_id: int, data: bytearray):  # as python-can's Message.data
        self.arbitration_id, self.data = arbitration_id, data


def _write_substructure(path: Path, rng) -> None:
    t = np.arange(0, N_CYCLES * DT_S, 0.005)
    modes = np.array([3.6, 16.0, 38.1])
    floors_ref = np.column_stack([(k + 1) * 3e-3 * np.sin(2 * math.pi * modes[0] * t) +
                                  2e-4 * np.sin(2 * math.pi * modes[1] * t) for k in range(3)])
    floors = floors_ref * 1.03 + 2e-5 * rng.standard_normal(floors_ref.shape)
    np.savez(path / "substructure.npz", t_s=t, floors_m=floors, reference_floors_m=floors_ref,
             reference_force_n=1.19e6 * floors_ref[:, 0], measured_force_n=1.19e6 * floors[:, 0])


def _n_images(html: str) -> int:
    return html.count(IMG)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run folders and their reports, each built once for the module (figures cost ~0.3 s each)."""
    base = tmp_path_factory.mktemp("runs")
    out = {"done": make_run(base / "done"),
           "hybrid": make_run(base / "hybrid", hybrid=True, delay_cycles=0, j2_pct=0.912),
           "killed": make_run(base / "killed", finish=False)}
    tel = out["killed"] / "telemetry.bin"
    raw = tel.read_bytes()
    itemsize = json.loads((out["killed"] / "telemetry.schema.json").read_text())["itemsize"]
    assert len(raw) == N_CYCLES * itemsize
    tel.write_bytes(raw[: len(raw) - itemsize // 2])  # killed mid-record
    html = {name: build_report(path).read_text() for name, path in out.items()}
    return out, html


def test_report_of_a_finished_run(runs):
    paths, reports = runs
    html = reports["done"]
    assert (paths["done"] / "report.html").read_text() == html
    assert _n_images(html) == N_TRACKING_FIGS
    assert len(list((paths["done"] / "plots").glob("*.png"))) == N_TRACKING_FIGS
    assert "2.468" in html and "noise floor 0.317 %" in html  # J2 with its noise floor beside it
    assert ">DONE<" in html
    assert "run did not finish" not in html
    assert "synthetic done" in html and "2026-12-11" in html  # name and date (start_time 1.797e9 s)
    assert "tracking_warn" in html  # the indication event is listed
    assert "<script" not in html and 'src="http' not in html  # self-contained


def test_png_is_readable_size(runs):
    # dpi 110 and a 10-inch-wide figure: 1100 px, enough for labels to be legible
    png = (runs[0]["done"] / "plots" / "target_vs_measured.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert int.from_bytes(png[16:20], "big") == 1100


def test_hybrid_report_has_floor_figures(runs):
    html = runs[1]["hybrid"]
    assert _n_images(html) == N_TRACKING_FIGS + N_HYBRID_FIGS
    assert "0.912" in html and "Hybrid test" in html and "J9" in html


def test_killed_run_with_cut_telemetry(runs):
    paths, reports = runs
    html = reports["killed"]
    data = load_run(paths["killed"])
    assert data.telemetry.size == N_CYCLES - 1
    assert not data.finished
    assert "run did not finish" in html
    assert "partial record" in html
    assert _n_images(html) == N_TRACKING_FIGS
    # computed from the telemetry: delayed sine, J1 = τ, J2 = 100·2 sin(ωτ/2). The RUNNING window is
    # 2.6 s = 5.2 periods, not whole periods: the std of the error sine is off by < 3 % from that
    # (0.2 of a period out of 5.2); sub-sample J1 of a noise-free delay is exact to well under 0.5 ms.
    tr = data.metrics["tracking"]
    tau = 12 * DT_S
    assert tr["J1_ms"] == pytest.approx(1e3 * tau, abs=0.5)
    assert tr["J2_pct"] == pytest.approx(200 * math.sin(math.pi * FREQ_HZ * tau), rel=0.03)
    assert f"{tr['J2_pct']:.4g}" in html
    assert data.metrics["final_state"] == "RAMP_OUT"  # the state of the last complete record
    frames = data.metrics["frames"]  # the runner's counters, rebuilt from frames.bin by the link's classifier
    assert frames["sent"]["RTHS_Control"] == sum(frames["sent"].values()) == N_CYCLES  # 0x100
    assert frames["received"] == frames["classes"]["unknown_id"] == N_CYCLES  # 0x180 is no frame of the DBC
    assert data.metrics["timing"]["cycles"] == N_CYCLES - 1


def test_aborted_hybrid_run_without_npz(tmp_path):
    # a hybrid run killed before it wrote substructure.npz: floor figures are skipped, not failed
    run = make_run(tmp_path / "aborted", abort_at=1500)
    meta = json.loads((run / "metrics.json").read_text())
    meta["kind"] = "hybrid"
    (run / "metrics.json").write_text(json.dumps(meta))
    html = build_report(run).read_text()
    assert _n_images(html) == N_TRACKING_FIGS
    assert "failed" not in html
    assert ">ABORT<" in html
    assert "(abort reason: tracking_error)" in html  # in the verdict, beside what it means
    assert 'class="bad"' in html  # fault row highlighted


def test_killed_aborted_run_lists_its_faults(tmp_path):
    # killed after an abort (no metrics.json): the faults come from the events the loop wrote
    run = make_run(tmp_path / "killed_abort", abort_at=1500, finish=False)
    data = load_run(run)
    faults = data.metrics["faults"]
    assert [(f["kind"], f.get("state"), f.get("rig_state")) for f in faults] == [
        ("state", "ABORT", None), ("rig_state", None, "FAULT")]
    assert data.metrics["abort_reason"] == "tracking_error"
    html = build_report(run).read_text()
    assert "No faults." not in html
    assert "WATCHDOG" in html


def test_empty_folder_still_reports(tmp_path):
    run = tmp_path / "empty"
    run.mkdir()
    html = build_report(run).read_text()
    assert "run did not finish" in html and "no telemetry" in html
    assert _n_images(html) == 0


def test_comparison_report(runs, tmp_path):
    with_comp = make_run(tmp_path / "with", delay_cycles=0, j2_pct=0.555)
    out = build_comparison_report([runs[0]["done"], with_comp], ["without compensation", "with compensation"],
                                  tmp_path / "cmp.html")
    html = out.read_text()
    assert _n_images(html) == 3  # phase plane, target vs measured, tracking error (overlays)
    assert "2.468" in html and "0.555" in html
    assert "without compensation" in html and "with compensation" in html


def test_comparison_of_hybrid_runs_overlays_floors(runs, tmp_path):
    out = build_comparison_report([runs[0]["hybrid"], runs[0]["hybrid"]], ["a", "b"], tmp_path / "h.html")
    assert _n_images(out.read_text()) == 3 + N_HYBRID_FIGS


def test_comparison_needs_one_label_per_run(runs, tmp_path):
    with pytest.raises(ValueError, match="one label per run"):
        build_comparison_report([runs[0]["done"]], ["a", "b"], tmp_path / "x.html")


def test_thinning_keeps_the_peak():
    # a 1-sample spike in a 10^6-sample record must survive the min/max thinning of long runs
    from controller.reports.plot_kit import MAX_POINTS, thin

    t = np.arange(1_000_000) * DT_S
    y = np.zeros_like(t)
    y[654_321] = 5.0
    y[123_457] = -3.0
    tt, yy = thin(t, y)
    assert yy.size <= MAX_POINTS
    assert yy.max() == 5.0 and yy.min() == -3.0
    assert np.all(np.diff(tt) >= 0)  # still a time series


def test_setup_line_names_the_loop_options_and_the_given_compensator_parameters(tmp_path):
    from controller.reports.html_parts import setup_line as _setup_line
    from controller.reports.report import load_run

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.toml").write_text(
        '[test]\nkind = "hybrid"\nrate_hz = 1000.0\n[control]\nlaw = "pid"\n[control.delta_p]\nenabled = true\n'
        '[compensation]\nname = "osi"\n[compensation.params]\nk_lag = 10\nvelocity_notch_hz = 96.0\n')
    line = _setup_line(load_run(run_dir))
    assert "control pid with delta-P compensation" in line
    assert "compensation osi (k_lag 10, velocity_notch_hz 96)" in line
    (run_dir / "config.toml").write_text('[control]\nlaw = "pid"\n[compensation]\nname = "none"\n')
    line = _setup_line(load_run(run_dir))
    assert "delta-P" not in line and "compensation none" in line and "(" not in line
