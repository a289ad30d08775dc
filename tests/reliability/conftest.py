"""Helpers of the reliability suite: the two programs as OS processes on a private hub, run folders,
rig reports and the long/short switch.

Order of a two-process run here: the controller starts first (it sends null commands until a rig
answers, waiting up to ``arm_timeout_s``), then the rig. Rig time 0 is then within a few cycles of the
controller's first contact, so a fault planned at rig time ``t`` lands ~``t - 0.4`` s into RUNNING
(0.1 s to arm + the 0.3 s ramp of ``files/hybrid_short.toml``), whatever the start-up time of the
Python processes on a loaded machine.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from controller.runtime.telemetry import read_events, read_frames, read_telemetry
from tests.conftest import REPO, program, track

FILES = Path(__file__).resolve().parent / "files"
HYBRID = FILES / "hybrid_short.toml"
TRACKING = REPO / "tests" / "files" / "sine_1hz_10mm.toml"
# Not about the feedback-timeout detector: ride through scheduler stalls of this shared 2-core machine
# (see RELAXED in tests/integration/test_controller_run.py).
# The backstop age and the rig's watchdog likewise: hub stalls of 20-100 ms were seen under load 4.
# The tracking limit too (10 mm in the test file, 50 mm here; the displacement limit stays 80 mm): a
# stall of 10-15 ms at the record's peak velocity moves the piston off the target by about the
# response's own size, and these tests are about other detectors. A tracking-error abort is never
# counted as the machine's (environmental_abort); the tracking detector has tests of its own.
RELAXED = ("--set", "safety.feedback_timeout_cycles=50", "--set", "safety.feedback_timeout_s=0.5",
           "--set", "safety.max_tracking_error_m=0.05")
RIG_RELAXED = ("--watchdog", "0.2")
# The rig at SCHED_FIFO on the first CPU (the controller takes the last): other engineers' jobs on this
# 2-core machine (load 4) otherwise delay its replies in ~30 % of the cycles, which destabilized the
# MCS + PID hybrid loop before any fault was injected (docs/reliability.md, finding 5).
RIG_RT = ("--rt",)
# The controller waits for the rig, which starts after it (module docstring).
PATIENT = ("--set", "safety.arm_timeout_s=60")


@pytest.fixture
def long_form(request) -> bool:
    return bool(request.config.getoption("--long"))


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> None:
    """End a process we started (SIGCONT first in case it is stopped), SIGKILL if it will not go."""
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGCONT)
        proc.send_signal(sig)
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@dataclass
class Run:
    """The outcome of one two-process run."""

    run_dir: Path
    metrics: dict | None
    rig: dict | None
    ctl_rc: int | None
    ctl_stderr: str
    rig_stderr: str

    def telemetry(self) -> np.ndarray:
        return read_telemetry(self.run_dir)

    def events(self) -> list[dict]:
        return read_events(self.run_dir)

    def frames(self) -> np.ndarray:
        return read_frames(self.run_dir)


def _start(name: str, args: list[str], stderr_path: Path) -> subprocess.Popen:
    """One of our programs with stdout piped and stderr to a file (a long or noisy run must never block
    on a full stderr pipe)."""
    with open(stderr_path, "w") as err:
        return track(subprocess.Popen(program(name) + args, stdout=subprocess.PIPE, stderr=err, text=True,
                                      env=dict(os.environ)))


def start_controller(test: Path, out: Path, *extra: str) -> subprocess.Popen:
    return _start("rths", ["run", str(test), "--interface", "hub", "--out", str(out), "--json", "--no-report",
                           *PATIENT, *extra], out.parent / "rths.stderr")


def wait_run_dir(out: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> Path:
    """The run folder of the controller writing into ``out``, once its run.json exists."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        dirs = [p for p in out.iterdir() if p.is_dir() and (p / "run.json").exists()] if out.exists() else []
        if dirs:
            return dirs[0]
        if proc.poll() is not None:
            raise AssertionError(f"controller exited early ({proc.returncode}): "
                                 f"{(out.parent / 'rths.stderr').read_text()}")
        time.sleep(0.05)
    raise AssertionError("no run folder in time")


def start_rig(report: Path, *extra: str) -> subprocess.Popen:
    proc = _start("rig-sim", ["run", "--interface", "hub", "--quiet", "--report", str(report), *RIG_RT, *extra],
                  report.parent / "rig.stderr")
    _wait_ready(proc, report.parent / "rig.stderr")
    return proc


def _wait_ready(proc: subprocess.Popen, stderr_path: Path, timeout_s: float = 60.0) -> None:
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"rig-sim exited early ({proc.returncode}): {stderr_path.read_text()}")
        if sel.select(timeout=0.1) and "ready" in proc.stdout.readline():
            return
    raise AssertionError("no 'ready' line from rig-sim in time")


def rig_report(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def environmental_abort(run: "Run", before_s: float | None = None) -> bool:
    """Whether ``run`` was stopped by the machine (a stall) rather than by what the test injected:
    the production classifier (``machine_caused_abort``: a stall detector, the rig's watchdog) says
    so, before rig time ``before_s`` (when the injected fault starts; None: at any time). A tracking
    error is never the machine's: it is how a loop that lost control ends, which a retry would hide."""
    from controller.runtime.safety import machine_caused_abort

    m = run.metrics or {}
    if m.get("final_state") != "ABORT" or not machine_caused_abort(m):
        return False
    if before_s is None:
        return True
    try:
        first_rx = float(run.frames()[run.frames()["rx"] == 1]["t_s"][0])
        abort_t = next(e["t_s"] for e in run.events() if e["kind"] == "state" and e.get("state") == "ABORT")
    except (IndexError, StopIteration):
        return True
    return abort_t - first_rx < before_s


def two_process_run(tmp_path: Path, *, test: Path = HYBRID, ctl_args: tuple[str, ...] = RELAXED,
                    rig_args: tuple[str, ...] = (), timeout_s: float = 120.0, during=None,
                    retry_if=None, attempts: int = 2, settle_s: float = 0.0, rig_first: bool = False) -> Run:
    """Controller, then rig; wait for the controller to end; stop the rig (SIGTERM) and read both.

    ``during(ctl, rig, run_dir)`` runs while the test is going (e.g. a flooder or a signal).
    ``rig_first``: start the rig before the controller (the rig then sees every frame the controller
    sends; fault times are then less predictable).
    ``settle_s``: wait this long after the controller ended before stopping the rig.
    ``retry_if(run)``: run again (up to ``attempts`` in all) if it says the machine spoiled the run;
    every attempt's folder is kept, the last one is returned.
    """
    for attempt in range(attempts):
        run = _two_process_run(tmp_path / f"attempt{attempt}", test=test, ctl_args=ctl_args,
                               rig_args=rig_args, timeout_s=timeout_s, during=during, settle_s=settle_s,
                               rig_first=rig_first)
        if retry_if is None or not retry_if(run):
            break
        print(f"attempt {attempt}: spoiled by the machine ({(run.metrics or {}).get('abort_detail')}), "
              f"running again")
    return run


def _two_process_run(tmp_path: Path, *, test: Path, ctl_args: tuple[str, ...], rig_args: tuple[str, ...],
                     timeout_s: float, during, settle_s: float = 0.0, rig_first: bool = False) -> Run:
    out = tmp_path / "runs"
    out.mkdir(parents=True)
    report = tmp_path / "rig.json"
    rig = start_rig(report, *rig_args) if rig_first else None
    ctl = start_controller(test, out, *ctl_args)
    try:
        run_dir = wait_run_dir(out, ctl)
        if rig is None:
            rig = start_rig(report, *rig_args)
        if during is not None:
            during(ctl, rig, run_dir)
        stdout, _ = ctl.communicate(timeout=timeout_s)
        if settle_s > 0:
            time.sleep(settle_s)
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()
        if rig is not None:
            stop_process(rig)
    stderr = (tmp_path / "rths.stderr").read_text()
    rig_err = (tmp_path / "rig.stderr").read_text() if (tmp_path / "rig.stderr").exists() else ""
    metrics = json.loads(stdout) if stdout and stdout.strip() else None
    return Run(run_dir, metrics, rig_report(report), ctl.returncode, stderr, rig_err)


def assert_folder_intact(run: Run, *, complete: bool = True) -> np.ndarray:
    """Telemetry readable with consecutive cycles, events parse, frames readable, metrics.json there
    (``complete``) and consistent with the telemetry."""
    d = run.run_dir
    assert (d / "config.toml").exists() and (d / "run.json").exists()
    tel = run.telemetry()
    m0 = json.loads((d / "metrics.json").read_text()) if (d / "metrics.json").exists() else {}
    # rows are written from RAMP_IN on: a test stopped while arming has none, and says so
    assert len(tel) > 0 or (m0.get("final_state") == "ABORT" and m0.get("cycles") == 0)
    assert np.array_equal(tel["cycle"], np.arange(len(tel))), "telemetry rows are not consecutive cycles"
    events = run.events()
    assert any(e["kind"] == "state" for e in events)
    frames = run.frames()
    assert len(frames) > 0
    if complete:
        m = json.loads((d / "metrics.json").read_text())
        assert m["cycles"] == len(tel)
        assert m["final_state"] in ("DONE", "ABORT")
        if m["final_state"] == "ABORT":
            assert any(e["kind"] == "state" and e.get("state") == "ABORT" and e.get("reason") == m["abort_reason"]
                       for e in events), "the abort reason is not in events.jsonl"
        # every received frame is in frames.bin and in exactly one class
        assert int(np.sum(frames["rx"] == 1)) == m["frames"]["received"] == sum(m["frames"]["classes"].values())
    return tel


def assert_valve_null(rig: dict) -> None:
    """The rig ended with its valve at null: state OFF or FAULT, coil current ~0 (< 1 % of i_max = 10 mA;
    after a null command the U/I converter's 0.2 ms lag decays to << 1 uA within a millisecond)."""
    assert rig is not None, "no rig report"
    assert rig["state"] in ("OFF", "FAULT"), rig["state"]
    assert abs(rig["valve_current_a"]) < 1e-4, rig["valve_current_a"]
    assert abs(rig["spool_norm"]) < 0.01, rig["spool_norm"]


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None
