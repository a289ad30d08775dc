"""Sessions across processes (issue 14): `rig-sim run` on the loopback hub obeys only the controller
that armed it; a second `rths run` is told whose rig it is and exits non-zero; python-can's own
`can.player` replaying a run's log neither arms nor moves an idle rig; a controller whose DBC layout
differs from the rig's is refused before it arms, with both versions named."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest

from rths_common.link.codec import default_dbc_path, load_database
from rths_common.link.hub import url
from rths_common.link.session import protocol_version
from tests.conftest import program
from tests.integration.test_controller_run import SINE, _rig, _running, _stop

pytestmark = pytest.mark.integration

# What these tests prove is who may drive the rig, not timing: the detectors a loaded machine trips
# are relaxed. A CI run beside other jobs (load 12) stopped a run for 53 ms with no new feedback (a
# 50-cycle timeout then ended it, the rig was free, and the second controller found no owner), a
# replayed log through the hub delayed the live run's feedback past the 100 ms age limit, and a
# 160 ms stop reached the 10 mm tracking limit of this 10 mm sine; the 80 mm displacement limit stays.
RELAXED = ("--set", "safety.feedback_timeout_cycles=400", "--set", "safety.feedback_timeout_s=0.5",
           "--set", "safety.max_tracking_error_m=0.05")


def _controller(out: Path, *extra: str, timeout_s: float = 120) -> tuple[subprocess.CompletedProcess, dict]:
    proc = subprocess.run(program("rths") + ["run", str(SINE), "--interface", "hub", "--out", str(out), "--json",
                                             "--no-report", *RELAXED, *extra],
                          capture_output=True, text=True, timeout=timeout_s)
    return proc, json.loads(proc.stdout) if proc.stdout.strip().startswith("{") else {}


def test_a_second_controller_is_refused_and_the_first_run_ends_done(hub_port, tmp_path):
    # the first test lasts 40 s: the second controller's start-up (2-6 s here quiet, over 20 s at load
    # 12) ends inside it; a
    # 2 s rig watchdog: a loaded machine stopped the first controller for 226 ms once (a 0.2 s watchdog
    # then faulted the rig, and the second controller was told that instead)
    rig, first, out_a = _running(tmp_path, (*RELAXED, "--set", "target.duration_s=40"), then_s=0.3,
                                 rig_args=("--report", "{out}/rig.json", "--watchdog", "2.0"))
    try:
        second, m_b = _controller(tmp_path / "second")
        out, _ = first.communicate(timeout=120)
    finally:
        _stop(rig)
    assert second.returncode != 0
    assert m_b["final_state"] == "ABORT" and m_b["abort_reason"] == "rig_owned", m_b
    assert "rig owned by session 0x" in m_b["abort_detail"]
    assert m_b["cycles"] == 0  # it never started a test cycle
    m_a = json.loads(out)
    assert first.returncode == 0 and m_a["final_state"] == "DONE", m_a
    report = json.loads((out_a / "rig.json").read_text())
    refused = report["session_refusals"]
    assert refused["foreign_session"] > 0   # the second's heartbeats and its HOLD/STOP on the way out
    assert refused["stale_tick"] == refused["tick_jump"] == 0  # the first run's own stream: all fresh


def _controller_frames(path: Path) -> list[can.Message]:
    with can.BLFReader(str(path)) as reader:
        return [m for m in reader if not m.is_rx]


def test_a_replayed_log_never_arms_or_moves_the_rig(hub_port, tmp_path):
    rig = _rig()
    try:
        done, m = _controller(tmp_path / "run")
    finally:
        _stop(rig)
    assert m.get("final_state") == "DONE", done.stderr[-2000:]
    blf = Path(m["run_dir"]) / "can.blf"
    db = load_database()
    sent = _controller_frames(blf)
    cmd, ctl = db.get_message_by_name("RTHS_Command"), db.get_message_by_name("RTHS_Control")
    commands = [cmd.decode(bytes(f.data)) for f in sent if f.arbitration_id == cmd.frame_id]
    controls = [ctl.decode(bytes(f.data), decode_choices=False) for f in sent if f.arbitration_id == ctl.frame_id]
    in_session = sum(1 for c in commands if c["session_id"] != 0)
    arms = sum(1 for c in controls if c["control_request"] == 1)
    assert in_session > 8000 and arms >= 1

    report_path = tmp_path / "replay_rig.json"
    rig = _rig("--report", str(report_path))
    try:  # python-can's own player, every frame of the log (both directions) at its recorded pace
        play = subprocess.run([sys.executable, "-m", "can.player", "-i", "remote", "-c", url(hub_port), str(blf)],
                              capture_output=True, text=True, timeout=120)
    finally:
        _stop(rig)
    assert play.returncode == 0, play.stderr[-2000:]
    report = json.loads(report_path.read_text())
    assert not [t for t in report["transitions"] if t[1] in ("ARMED", "RUNNING")], report["transitions"]
    assert report["state"] == "OFF" and report["first_fault"] == "NONE"
    refused = report["session_refusals"]
    assert refused["stale_challenge"] == arms  # every ARM of the log: the challenge of another rig
    # each command of the recorded session and each RUN/HOLD/STOP, at its first frame
    assert refused["no_session"] == in_session + len(controls) - arms
    assert report["commands_valid"] == len(commands) - in_session  # only the log's null heartbeats
    assert report["valve_current_a"] == 0.0


def test_a_log_replayed_beside_a_live_run_is_refused_and_the_run_ends_done(hub_port, tmp_path):
    rig = _rig()
    try:
        done, m = _controller(tmp_path / "earlier")
    finally:
        _stop(rig)
    assert m.get("final_state") == "DONE", done.stderr[-2000:]
    # the earlier controller's frames only (what would drive a rig; a replayed rig log beside a live run
    # feeds the live controller, which the sessions do not cover: docs/protocol.md "Sessions")
    sent = _controller_frames(Path(m["run_dir"]) / "can.blf")
    blf = tmp_path / "controller_only.blf"
    with can.BLFWriter(str(blf)) as writer:
        for frame in sent:
            writer.on_message_received(frame)
    rig, live, out = _running(tmp_path, (*RELAXED, "--set", "target.duration_s=20"), then_s=0.3,
                              rig_args=("--report", "{out}/rig.json", "--watchdog", "2.0"))
    try:  # the earlier controller's frames, at their pace, onto the bus of the live run
        play = subprocess.run([sys.executable, "-m", "can.player", "-i", "remote", "-c", url(hub_port), str(blf)],
                              capture_output=True, text=True, timeout=120)
        stdout, _ = live.communicate(timeout=120)
    finally:
        _stop(rig)
    assert play.returncode == 0, play.stderr[-2000:]
    metrics = json.loads(stdout)
    assert live.returncode == 0 and metrics["final_state"] == "DONE", metrics.get("abort_detail")
    report = json.loads((out / "rig.json").read_text())
    refused = report["session_refusals"]
    # every command and control of the replay (the live run's 20 s outlast its ~10 s), at its first frame
    assert refused["foreign_session"] == len(sent)
    assert refused["stale_tick"] == refused["tick_jump"] == 0      # the live session's own stream
    assert report["frames"]["classes"]["counter_repeat"] == 0      # the replay left its counters alone


def test_a_controller_with_another_dbc_layout_is_refused_before_arming(hub_port, tmp_path):
    text = default_dbc_path().read_text()
    old = "SG_ disp_m : 16|24@1- (1E-007,0)"
    assert old in text
    changed = tmp_path / "x10.dbc"
    changed.write_text(text.replace(old, "SG_ disp_m : 16|24@1- (1E-006,0)"))
    rig = _rig("--dbc", str(changed))
    try:
        proc, m = _controller(tmp_path / "run")
    finally:
        _stop(rig)
    assert proc.returncode != 0 and m["abort_reason"] == "protocol_mismatch", (m, proc.stderr[-2000:])
    ours, theirs = protocol_version(load_database()), protocol_version(load_database(changed))
    assert f"0x{ours:04x}" in m["abort_detail"] and f"0x{theirs:04x}" in m["abort_detail"]
