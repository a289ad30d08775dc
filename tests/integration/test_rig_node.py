"""`rig-sim run` as a CAN node, proved at the wire level: two or three OS processes on the loopback hub.

The commanding side is a deliberately small script (``COMMANDER`` below, run with ``python -c``) that
arms the rig through RTHS_Control, streams RTHS_Command at 1 kHz and can be SIGKILLed. The test process
itself listens on the hub as a third client (python-can ``remote``), so what is asserted is what was on
the wire, timed by one clock.
"""
from __future__ import annotations

import json
import math
import os
import selectors
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rig_sim.config import default_rig_config
from rths_common.link import hub
from rths_common.link.codec import CRC_ERROR, Link
from rths_common.link.wire import frame_bits
from tests.conftest import REPO, start, wait_ready

pytestmark = pytest.mark.integration

RATE_HZ = 1000.0
PERIOD_S = 1.0 / RATE_HZ
SAFETY = default_rig_config().safety
# Tests that are not about the watchdog relax it: on a shared 2-core machine the commanding script
# is sometimes descheduled for more than the default 20 ms (seen at load average 5-6).
RELAXED_WATCHDOG = ("--watchdog", "0.5")

# A minimal controller: ARM, RUN (each repeated every 50 ms until RIG_Status confirms, as the DBC says
# for RTHS_Control), then RTHS_Command at 1 kHz on absolute deadlines. "stream": command_mode ACTIVE
# with valve = A sin(2 pi f t) for SECONDS (<= 0: until killed), while ARMED already NULL commands
# (the rig's watchdog counts from ARM). "lockstep": send one command, wait for its echo, repeat; print
# the feedback payloads as JSON. A rig that faults is not argued with: the script keeps streaming.
COMMANDER = r'''
import json, math, os, sys, time
from rths_common.link import hub
from controller.runtime.session import ControllerSession
from rths_common.link.codec import Link
from rths_common.realtime import enter_realtime

# at the controller's real-time priority where permitted (as `rths run` is): a normal-priority
# script was descheduled past the rig's 100 ms watchdog under load, and the watchdog test then saw
# a FAULT before the last command
enter_realtime(role="controller")

mode, seconds, amp_v, freq_hz = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
bus = hub.connect(int(os.environ["RTHS_HUB_PORT"]))
link = Link("RTHS")
session = ControllerSession(link.db)  # the session rules (docs/protocol.md "Sessions")
period = 1e-3
state = [None]
k = [0]

def drain(until):
    while True:
        left = until - time.perf_counter()
        frame = bus.recv(timeout=max(0.0, left))
        if frame is None:
            return
        rx = link.classify(frame, time.perf_counter_ns())
        if rx.name == "RIG_Status" and rx.usable:
            state[0] = int(rx.values["rig_state"])
        if rx.name == "RIG_Session" and rx.usable:
            session.note(rx.values)
        if left <= 0:
            return

def command(active, volts):
    bus.send(link.encode("RTHS_Command", {"command_mode": int(active), "valve_cmd_v": volts,
                                           "cycle_count": session.tick(k[0]), "session_id": session.tag}))
    k[0] += 1

def request(req, want, stream):
    deadline = time.perf_counter() + 10.0
    nxt = time.perf_counter()
    last = -1.0
    while state[0] not in (want, 3) and time.perf_counter() < deadline:
        if time.perf_counter() - last > 0.05:
            bus.send(link.encode("RTHS_Control", session.control(req)))
            last = time.perf_counter()
        if stream:
            command(False, 0.0)
        nxt += period
        drain(nxt)

lockstep = mode == "lockstep"
request(1, 1, not lockstep)
request(2, 2, not lockstep)
print("streaming", state[0], flush=True)
if lockstep:
    payloads = []
    for i in range(int(seconds / period)):
        v = amp_v * math.sin(2 * math.pi * freq_hz * i * period)
        msg = link.encode("RTHS_Command", {"command_mode": 1, "cycle_count": session.tick(k[0] + i),
                                           "valve_cmd_v": v, "session_id": session.tag})
        bus.send(msg)
        echo = msg.data[1] & 0x0F
        deadline = time.perf_counter() + 2.0
        while True:
            frame = bus.recv(timeout=max(0.0, deadline - time.perf_counter()))
            if frame is None:
                sys.exit(f"no feedback for command {i}")
            rx = link.classify(frame, time.perf_counter_ns())
            if rx.name == "RIG_Feedback" and rx.usable and int(rx.values["command_counter_echo"]) == echo:
                payloads.append(bytes(frame.data).hex())
                break
    print(json.dumps(payloads), flush=True)
else:
    t0 = nxt = time.perf_counter()
    while seconds <= 0 or nxt - t0 < seconds:
        command(True, amp_v * math.sin(2 * math.pi * freq_hz * (nxt - t0)))
        nxt += period  # absolute deadlines: after a stall the missed commands go out in a burst
        drain(nxt)
bus.send(link.encode("RTHS_Control", session.control(4)))
time.sleep(0.05)
bus.shutdown()
'''


def _commander(mode: str, seconds: float, amp_v: float = 1.0, freq_hz: float = 10.0) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-c", COMMANDER, mode, str(seconds), str(amp_v), str(freq_hz)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)


def _wait_line(proc: subprocess.Popen, word: str, timeout_s: float = 30.0) -> str:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sel.select(timeout=0.1):
            line = proc.stdout.readline()
            if word in line:
                return line
            if not line and proc.poll() is not None:
                break
    err = proc.stderr.read() if proc.poll() is not None else ""
    raise AssertionError(f"no {word!r} line from the commander: {err}")


def _rig(*extra: str) -> subprocess.Popen:
    proc = start("rig-sim", "run", "--interface", "hub", "--quiet", *extra)
    wait_ready(proc)
    return proc


def _stop(proc: subprocess.Popen | None, sig: int = signal.SIGTERM) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class Listener:
    """A third hub client that timestamps every frame on arrival (one clock for all of them)."""

    def __init__(self, port: int):
        self.bus = hub.connect(port)
        self.frames: list[tuple[int, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.frames.append((time.perf_counter_ns(), msg))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.bus.shutdown()

    def decoded(self) -> list[tuple[float, str, int, dict | None, str]]:
        """(t_s, message name, alive counter, values or None, frame class) per frame, in arrival order."""
        link = Link("RTHS")
        cmd_id = link.frame_id("RTHS_Command")
        out = []
        for t_ns, msg in self.frames:
            counter = msg.data[1] & 0x0F if len(msg.data) > 1 else -1
            if msg.arbitration_id == cmd_id:
                out.append((t_ns * 1e-9, "RTHS_Command", counter, None, "command"))
                continue
            rx = link.classify(msg, t_ns)
            out.append((t_ns * 1e-9, rx.name or "?", counter, rx.values, rx.kind))
        return out


def _cmd_to_feedback_latency_s(frames) -> np.ndarray:
    """Per feedback: its arrival minus the arrival of the command it echoes, both at the listener.

    The command reaches the listener and the rig at about the same time (the hub fans it out), so this
    is the rig's answer time plus one more hub pass: the same path a RIG_Status takes."""
    last_cmd: dict[int, float] = {}
    out = []
    for t, name, counter, values, _kind in frames:
        if name == "RTHS_Command":
            last_cmd[counter] = t
        elif name == "RIG_Feedback" and values is not None:
            t_cmd = last_cmd.get(int(values["command_counter_echo"]))
            if t_cmd is not None:
                out.append(t - t_cmd)
    return np.asarray(out)


def test_controller_killed_rig_nulls_valve_and_faults_within_watchdog_plus_3_periods(hub_port, tmp_path):
    report_path = tmp_path / "rig.json"
    rig = cmd = listener = None
    try:
        rig = _rig("--report", str(report_path))
        listener = Listener(hub_port)
        cmd = _commander("stream", 0, amp_v=1.0, freq_hz=10.0)
        assert "streaming 2" in _wait_line(cmd, "streaming")
        time.sleep(0.5)  # 500 ACTIVE commands: the valve current swings +-1 mA
        cmd.kill()       # SIGKILL: no STOP, no last word
        cmd.wait(timeout=10)
        time.sleep(0.3)  # >> watchdog: FAULT, then hydraulics frames at null
        listener.close()
        listener_frames = listener.decoded()
        listener = None
        _stop(rig)
        assert rig.returncode == 0, rig.stderr.read()
    finally:
        for p in (cmd, rig):
            _stop(p, signal.SIGKILL if p is cmd else signal.SIGTERM)
        if listener is not None:
            listener.close()
    frames = listener_frames
    report = json.loads(report_path.read_text())
    assert report["first_fault"] == "WATCHDOG" and report["state"] == "FAULT", report
    assert [t[1] for t in report["transitions"]] == ["ARMED", "RUNNING", "FAULT"], report["transitions"]

    t_last_cmd = max(t for t, name, *_ in frames if name == "RTHS_Command")
    faults = [(t, v) for t, name, _, v, _ in frames if name == "RIG_Status" and v and v["rig_state"] == 3]
    assert faults, "no RIG_Status with rig_state FAULT on the wire"
    t_fault, status = faults[0]
    assert status["first_fault"] == 1 and status["fault_watchdog"] == 1, status
    # The allowance for the hub is measured in this test on the same path: command seen by the
    # listener -> rig -> status/feedback seen by the listener. The largest such latency of the
    # streaming phase bounds the hub's share of t_fault - t_last_cmd.
    latency = _cmd_to_feedback_latency_s(frames)
    assert latency.size > 400, latency.size
    allowance_s = float(latency.max())
    budget_s = SAFETY.watchdog_timeout_s + 3 * PERIOD_S
    silence_s = t_fault - t_last_cmd
    print(f"last command -> FAULT status {silence_s * 1e3:.2f} ms at the listener (budget "
          f"{budget_s * 1e3:.1f} ms + hub allowance {allowance_s * 1e3:.2f} ms; median command -> "
          f"feedback {np.median(latency) * 1e3:.2f} ms); rig-measured silence "
          f"{report['watchdog_silence_s'] * 1e3:.2f} ms")
    # Never early: the rig's own measure of the silence (its clock, no hub in it). At the listener the
    # last command can itself arrive late (seen: 94.1 ms against 100 - 3.1 ms in a CI run), so the
    # listener's figure bounds only the late side.
    assert report["watchdog_silence_s"] >= SAFETY.watchdog_timeout_s, report["watchdog_silence_s"]
    assert silence_s <= budget_s + allowance_s, (silence_s, budget_s, allowance_s)
    # the rig's own measure of the silence when it tripped (no hub in it)
    assert SAFETY.watchdog_timeout_s < report["watchdog_silence_s"] <= budget_s, report["watchdog_silence_s"]

    # Valve current on the wire: it was driven (1 V -> 1 mA at 1 mA/V) and is at null once the
    # rig has faulted: the U/I lag is 0.2 ms, so 3 ms after the FAULT it is below one LSB (1e-5 A).
    hyd = [(t, v["valve_current_a"]) for t, name, _, v, _ in frames if name == "RIG_Hydraulics" and v]
    before = [abs(i) for t, i in hyd if t < t_last_cmd]
    after = [abs(i) for t, i in hyd if t > t_fault + 3 * PERIOD_S]
    assert max(before) > 0.5e-3, max(before)
    assert len(after) >= 10 and max(after) <= 1e-5, after[:5]
    assert abs(report["valve_current_a"]) < 1e-6 and abs(report["spool_norm"]) < 1e-3


def test_faults_over_the_hub_corrupt_counted_and_supply_loss_faults(hub_port, tmp_path):
    """corrupt at 5 % and a supply loss, as another process sees them on the wire."""
    report_path = tmp_path / "rig.json"
    rig = cmd = listener = None
    try:
        rig = _rig(*RELAXED_WATCHDOG, "--report", str(report_path), "--seed", "5",
                   "--fault", "corrupt:rate=0.05", "--fault", "supply_loss:at=3")
        listener = Listener(hub_port)
        cmd = _commander("stream", 0, amp_v=0.2)
        _wait_line(cmd, "streaming")
        status_id = Link("RTHS").frame_id("RIG_Status")
        deadline = time.monotonic() + 15  # the supply is lost at rig time 3 s
        while time.monotonic() < deadline and not any(
                m.arbitration_id == status_id and (m.data[2] & 0x0F) == 4 for _, m in listener.frames[-200:]):
            time.sleep(0.05)
        time.sleep(0.1)
        cmd.kill()
        cmd.wait(timeout=10)
        # commands still in flight are answered after the commander died: stop the rig first, then let
        # the listener take the last frames, so that it sees everything the rig sent
        _stop(rig)
        time.sleep(0.5)
        listener.close()
        frames = listener.decoded()
        listener = None
    finally:
        _stop(cmd, signal.SIGKILL)
        _stop(rig)
        if listener is not None:
            listener.close()
    report = json.loads(report_path.read_text())
    fb = [kind for _, name, _, _, kind in frames if name == "RIG_Feedback"]
    crc = fb.count(CRC_ERROR)
    # the hub loses nothing: every corrupted frame the rig sent is a CRC error here, and only those
    assert crc == report["faults_injected"]["corrupt"] > 0
    n = report["feedback_sent"]
    # binomial: 5 sigma around 5 % of n frames
    assert abs(crc - 0.05 * n) <= 5 * math.sqrt(n * 0.05 * 0.95), (crc, n)
    supply = [(t, v["supply_pa"]) for t, name, _, v, _ in frames if name == "RIG_Hydraulics" and v]
    assert supply[0][1] == pytest.approx(default_rig_config().cylinder.supply_pressure_pa, abs=1e4)
    assert supply[-1][1] <= SAFETY.min_supply_pressure_pa and supply[-1][1] == 0.0
    faults = [v for _, name, _, v, _ in frames if name == "RIG_Status" and v and v["rig_state"] == 3]
    assert faults and faults[0]["first_fault"] == 4 and faults[0]["fault_supply"] == 1, faults[:1]
    assert report["first_fault"] == "SUPPLY_LOSS"


def test_lockstep_over_the_hub_is_bit_reproducible(hub_port):
    """Same seed, same command sequence: identical feedback payloads, frame for frame."""
    runs = []
    for _ in range(2):
        rig = cmd = None
        try:
            rig = _rig("--clock", "lockstep", "--seed", "11")
            cmd = _commander("lockstep", 0.3, amp_v=1.0, freq_hz=5.0)
            out, err = cmd.communicate(timeout=60)
            assert cmd.returncode == 0, err
        finally:
            _stop(cmd, signal.SIGKILL)
            _stop(rig)
        runs.append(json.loads(out.strip().splitlines()[-1]))
    assert len(runs[0]) == 300
    assert runs[0] == runs[1]
    # and the payload is not trivially constant (the valve moved the piston, noise is in it)
    assert len(set(runs[0])) > 250


@pytest.mark.slow
def test_realtime_keeps_up_with_the_wall_clock(hub_port, tmp_path):
    """12 s at 1 kHz: rig time tracks wall time (timing figures go to docs/benchmarks.md)."""
    report_path = tmp_path / "rig.json"
    rig = cmd = None
    try:
        rig = _rig(*RELAXED_WATCHDOG, "--report", str(report_path))
        cmd = _commander("stream", 12.0, amp_v=0.5, freq_hz=2.0)
        assert cmd.wait(timeout=60) == 0, cmd.stderr.read()
        _stop(rig)
    finally:
        _stop(cmd, signal.SIGKILL)
        _stop(rig)
    r = json.loads(report_path.read_text())
    assert r["state"] == "OFF" and r["first_fault"] == "NONE", r["transitions"]
    assert r["commands_valid"] >= 11_000 and r["feedback_sent"] == r["commands_valid"]
    # physics-irrelevant bound: 5 % of the run skipped would be a rig that cannot keep up
    assert r["sim_time_s"] / r["wall_time_s"] >= 0.95, r
    assert r["catch_up_clipped"] <= 3, r  # a stall > 50 ms now and then on a shared machine


def test_wire_time_emulation_reports_the_bus_load(hub_port, tmp_path):
    """--wire-bitrate 500000 at 1 kHz: command + feedback every ms, hydraulics at 100 Hz, status 10 Hz."""
    report_path = tmp_path / "rig.json"
    rig = cmd = None
    try:
        rig = _rig(*RELAXED_WATCHDOG, "--report", str(report_path), "--wire-bitrate", "500000")
        cmd = _commander("stream", 5.5, amp_v=0.2)
        assert cmd.wait(timeout=60) == 0, cmd.stderr.read()
        _stop(rig)
    finally:
        _stop(cmd, signal.SIGKILL)
        _stop(rig)
    r = json.loads(report_path.read_text())
    expected = (2 * RATE_HZ + RATE_HZ / 10 + 10) * frame_bits(8) / 500e3  # 0.5697
    # The rig counts a frame when it handles it, so a stall of either process on this shared VM moves
    # frames from one 1-s window to the next (seen: 0.48, 1.06, 0.76 around a stall), and the last,
    # partial window of the run is not reported. The sum over the reported windows is immune to the
    # moves: it is the bits of the 5.5 s stream (5500 commands at absolute deadlines, each answered,
    # hydraulics every 10th) minus at most the one unreported window, plus the 10 Hz status of idle
    # seconds (10 x 135 bit / 500 kbit/s = 0.0027 per second). A wrong frame length or bitrate in the
    # emulation would be off by far more than that window.
    windows = r["bus_load_1s"]
    stream_s = 5.5
    seconds_of_stream = float(np.sum(windows)) / expected
    assert stream_s - 1.05 <= seconds_of_stream <= stream_s + 0.0027 / expected * len(windows) + 0.05, windows
    # on a quiet machine the full windows inside the stream read the computed load exactly
    full = [w for w in windows if abs(w - expected) < 0.02]
    assert full or max(windows) > expected, windows
    # the whole-run figure includes the idle seconds around the stream, so it is lower
    assert 0 < r["bus_load"] < r["bus_load_peak_1s"]


def test_bad_config_exits_2_and_starts_nothing(hub_port, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[cylinder]\nsupply_pressure_pa = 0.2e6\nreturn_pressure_pa = 0.3e6\n")
    proc = start("rig-sim", "run", "--interface", "hub", "--config", str(bad))
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert "ready" not in out and "Traceback" not in err
    assert "cylinder.supply_pressure_pa" in err and str(bad) in err and "return_pressure_pa" in err
    assert not hub.port_open(hub_port)  # the hub was never started
