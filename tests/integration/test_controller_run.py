"""`rths run` against `rig-sim run` as two OS processes over the loopback hub: tracking, fault reactions
and run-folder integrity (issue 4)."""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from controller.config.testdef import SafetySection
from controller.runtime.safety import STATE_CODE
from controller.runtime.telemetry import read_events, read_telemetry
from tests.conftest import (
    REPO,
    EndedBeforeRunning,
    program,
    run_metrics,
    start,
    wait_ready,
    wait_running,
)

pytestmark = pytest.mark.integration

SINE = REPO / "tests" / "files" / "sine_1hz_10mm.toml"
# The default feedback timeout (4 cycles: a killed rig is caught within 5) is meant for a dedicated
# PC. On a shared test machine the hub or the rig process can be descheduled for several ms, so tests
# that are not about that detector relax it (so does the README's example file, SINE);
# test_rig_killed_mid_run sets the default back.
RELAXED = ("--set", "safety.feedback_timeout_cycles=50")


def _run(tmp_path: Path, *extra: str, timeout_s: float = 120) -> tuple[subprocess.CompletedProcess, Path, dict]:
    out = subprocess.run(program("rths") + ["run", str(SINE), "--interface", "hub", "--out", str(tmp_path),
                                             "--json", "--no-report", *RELAXED, *extra],
                         capture_output=True, text=True, timeout=timeout_s)
    assert out.returncode in (0, 1), out.stderr
    metrics = json.loads(out.stdout)
    return out, Path(metrics["run_dir"]), metrics


def _rig(*extra: str) -> subprocess.Popen:
    # a 0.2 s rig watchdog: none of these tests is about the watchdog (it has tests of its own), and a
    # VM stall of > 20 ms (the default) latched the rig in FAULT in CI and spoiled runs
    proc = start("rig-sim", "run", "--interface", "hub", "--quiet", "--watchdog", "0.2", *extra)
    wait_ready(proc)
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _assert_folder_readable(run_dir: Path) -> np.ndarray:
    tel = read_telemetry(run_dir)
    assert len(tel) > 0
    assert (run_dir / "config.toml").exists() and (run_dir / "run.json").exists()
    assert read_events(run_dir)
    return tel


def test_pid_shows_rig_lag_and_mcs_lowers_error(hub_port, tmp_path):
    """PID alone: J1 is the rig's 12-16 ms lag (paper's rig, DESIGN §4). MCS + PID lowers J2."""
    rig = _rig()
    try:
        _, dir_pid, m_pid = _run(tmp_path, "--set", 'control.law="pid"')
        _, dir_mcs, m_mcs = _run(tmp_path, "--set", 'control.law="mcs_pid"')
    finally:
        _stop(rig)
    assert m_pid["final_state"] == "DONE" and m_mcs["final_state"] == "DONE"
    assert 12.0 <= m_pid["tracking"]["J1_ms"] <= 16.0
    assert m_mcs["tracking"]["J2_pct"] < m_pid["tracking"]["J2_pct"]
    for d in (dir_pid, dir_mcs):
        assert (d / "can.blf").stat().st_size > 0
        assert (d / "metrics.json").exists()


def _running(tmp_path: Path, ctl_args: tuple[str, ...], then_s: float, rig_args: tuple[str, ...] = (),
             attempts: int = 2):
    """Rig, then a controller on SINE, until it has been RUNNING for ``then_s``: (rig, ctl, out_dir).
    A controller that the machine stopped before that (``machine_caused_abort``: a stall detector or
    the rig's watchdog) is started again in a folder of its own; any other early end fails the test. ``{out}`` in
    ``rig_args`` is the attempt's folder."""
    for attempt in range(attempts):
        out = tmp_path / f"attempt{attempt}"
        rig = _rig(*(a.replace("{out}", str(out)) for a in rig_args))
        ctl = start("rths", "run", str(SINE), "--interface", "hub", "--out", str(out), "--json", "--no-report",
                    *ctl_args)
        try:
            wait_running(ctl, out, then_s=then_s)
            if ctl.poll() is not None:
                raise EndedBeforeRunning(f"controller ended ({ctl.returncode}) within {then_s} s of RUNNING",
                                         run_metrics(out))
            return rig, ctl, out
        except EndedBeforeRunning as err:
            _stop(rig)
            if attempt + 1 == attempts or not err.machine_caused:
                raise
            print(f"attempt {attempt}: stopped by the machine before the test's action ({err.reason}), again")
    raise AssertionError("unreachable")


def test_rig_killed_mid_run_aborts_within_the_feedback_timeout(hub_port, tmp_path):
    # The detector fires n cycles after the last feedback of a dead rig. n = 15, not the default 4: over
    # the hub, 4 empty cycles in a row came from the machine alone in all 3 attempts of a CI run at load
    # ~3 (RAMP_IN, before the kill); 15 rides through stalls of up to 14 ms and tests the same line.
    n = 15
    assert n > SafetySection().feedback_timeout_cycles
    rig, ctl, _ = _running(tmp_path, ("--set", f"safety.feedback_timeout_cycles={n}"), then_s=0.5, attempts=3)
    try:
        rig.kill()
        rig.wait()
        out, err = ctl.communicate(timeout=60)
    finally:
        _stop(rig)
        if ctl.poll() is None:
            ctl.kill()
    metrics = json.loads(out)
    assert metrics["final_state"] == "ABORT" and metrics["abort_reason"] == "feedback_timeout", err
    tel = _assert_folder_readable(Path(metrics["run_dir"]))
    last_fb = int(np.flatnonzero(tel["feedback_new"] == 1)[-1])
    abort_rows = np.flatnonzero(tel["state"] == STATE_CODE["ABORT"])
    first_abort = int(abort_rows[0]) if abort_rows.size else len(tel)
    assert first_abort - last_fb <= n + 1, f"aborted {first_abort - last_fb} cycles after the last feedback"


def test_displacement_limit_aborts_with_that_reason(hub_port, tmp_path):
    rig = _rig()
    try:
        _, run_dir, metrics = _run(tmp_path, "--set", "safety.max_disp_m=0.005")
    finally:
        _stop(rig)
    assert metrics["final_state"] == "ABORT"
    assert metrics["abort_reason"] == "displacement_limit"
    tel = _assert_folder_readable(run_dir)
    # the limit tripped on the way to 10 mm: the last measured values are just past 5 mm
    assert np.nanmax(np.abs(tel["measured_m"])) < 0.008


def test_controller_stalled_trips_rig_watchdog_and_aborts_after_sigcont(hub_port, tmp_path):
    # the watchdog under test: the rig's default 20 ms (the last --watchdog wins over _rig's 0.2 s)
    # Before the SIGSTOP a rig fault can only be that 20 ms watchdog tripping on a machine stall: then
    # the run starts again.
    rig, ctl, out_dir = _running(tmp_path, RELAXED, then_s=1.5,
                                 rig_args=("--report", "{out}/rig.json", "--watchdog", "0.02"))
    try:
        ctl.send_signal(signal.SIGSTOP)
        time.sleep(0.3)  # >> the rig's 20 ms watchdog
        ctl.send_signal(signal.SIGCONT)
        out, err = ctl.communicate(timeout=60)
    finally:
        if ctl.poll() is None:
            ctl.kill()
        _stop(rig)
    metrics = json.loads(out)
    assert metrics["final_state"] == "ABORT"
    assert metrics["abort_reason"] in ("rig_fault", "feedback_timeout", "overrun_streak"), metrics
    assert metrics["rig_first_fault"] == "WATCHDOG" or metrics["abort_reason"] == "rig_fault", metrics
    rig_report = json.loads((out_dir / "rig.json").read_text())
    assert rig_report["first_fault"] == "WATCHDOG"
    _assert_folder_readable(Path(metrics["run_dir"]))


@pytest.mark.parametrize("rate,expect_done", [(0.01, True), (0.20, False)])
def test_corrupted_feedback_counted_or_aborts(hub_port, tmp_path, rate, expect_done):
    rig = _rig("--fault", f"corrupt:rate={rate}", "--seed", "3")
    try:
        _, run_dir, metrics = _run(tmp_path)
    finally:
        _stop(rig)
    crc = metrics["frames"]["classes"]["crc_error"]
    assert crc > 0
    if expect_done:
        assert metrics["final_state"] == "DONE", metrics.get("abort_detail")
        n = metrics["frames"]["classes"]["valid"] + crc
        # the corrupted share of feedback frames is about the injected rate (binomial, n ~ 10^4)
        assert 0.5 * rate < crc / n < 2.0 * rate
    else:
        assert metrics["final_state"] == "ABORT" and metrics["abort_reason"] == "e2e_error_rate"
    _assert_folder_readable(run_dir)


def test_sigkill_leaves_telemetry_up_to_one_second_before(hub_port, tmp_path):
    rig, ctl, out = _running(tmp_path, RELAXED, then_s=2.5)
    try:
        t_kill = time.time()
        ctl.kill()
        ctl.wait()
    finally:
        _stop(rig)
    run_dir = next(p for p in out.iterdir() if p.is_dir())
    tel = read_telemetry(run_dir)
    events = read_events(run_dir)
    # At most one chunk (1000 rows) is lost. The rows the loop had run at the kill are at most those of
    # the last event written before it plus one per ms since (deadlines are absolute: a deadline the
    # machine made the loop skip is no row, and the loop writes a "stall" event for it, so under load
    # the bound stays tight; from the RUNNING event alone a loaded run seemed to have lost 1,356 rows).
    # The margin: the kill signal's own delay.
    last = max((e for e in events if e["wall_time"] <= t_kill), key=lambda e: e["wall_time"])
    rows_at_kill_max = last["cycle"] + (t_kill - last["wall_time"]) * 1000.0
    assert any(e["kind"] == "state" and e.get("state") == "RUNNING" for e in events)
    assert len(tel) >= rows_at_kill_max - 1000 - 50, (len(tel), rows_at_kill_max, last)
    assert not (run_dir / "metrics.json").exists()


def test_report_rebuilds_a_killed_run(hub_port, tmp_path):
    rig, ctl, out_dir = _running(tmp_path, RELAXED, then_s=1.5)
    try:
        ctl.kill()
        ctl.wait()
    finally:
        _stop(rig)
    run_dir = next(p for p in out_dir.iterdir() if p.is_dir())
    out = subprocess.run(program("rths") + ["report", str(run_dir)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    html = (run_dir / "report.html").read_text()
    assert "run did not finish" in html
    # the runner's metrics, rebuilt from the folder: its last state (events are written as they happen)
    # and the classes of the frames that reached frames.bin (written in chunks: a kill loses the last)
    from controller.reports.report import load_run

    metrics = load_run(run_dir).metrics
    assert metrics["final_state"] == "RUNNING" and metrics["faults"] == []
    assert metrics["frames"]["classes"]["valid"] > 0
