"""The rig node's logic, in-process: state machine, watchdog, limits, timers, wire time, faults.

Two harnesses, both fast and deterministic:

* a fake bus on a fake wall clock (``recv`` with nothing to deliver advances the clock by its timeout),
  for the real-time clock: every instant below is exact, no sleeping;
* the python-can ``rigsim`` interface (the node in-process on the lockstep clock), for what a
  controller-side ``Link`` sees of each injected fault.
"""
from __future__ import annotations

import math
import random
import time
from collections import deque

import can
import pytest

from controller.runtime.session import ControllerSession
from rig_sim import frames_out
from rig_sim import node as rn
from rig_sim.config import default_rig_config
from rig_sim.faults import FaultPlan, parse_fault
from rig_sim.node import NodeSettings, RigNode
from rig_sim.plant import PlantSample, build_plant
from rths_common.errors import ConfigError
from rths_common.link import codec
from rths_common.link.codec import Link
from rths_common.link.session import TICK_MODULO
from rths_common.link.wire import frame_bits
from tests.kits.wire_session import note_rig_session

MS = 1_000_000
CFG = default_rig_config()
NOISE_M = CFG.transducer.noise_rms_m


class Clock:
    def __init__(self) -> None:
        self.t_ns = 1_000 * MS

    def __call__(self) -> int:
        return self.t_ns


class FakeBus(can.BusABC):
    """Frames in ``inbox`` arrive at once; an empty ``recv(timeout)`` lets the fake clock run."""

    def __init__(self, clock: Clock):
        self.clock = clock
        self.inbox: deque = deque()
        self.sent: list[tuple[int, can.Message]] = []
        self.channel_info = "fake"
        super().__init__(channel="fake")

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.t_ns, msg))

    def recv(self, timeout=None):
        if self.inbox:
            return self.inbox.popleft()
        self.clock.t_ns += int(round((timeout or 0.0) * 1e9))
        return None

    def _recv_internal(self, timeout):  # pragma: no cover - recv is overridden
        return None, False

    def __del__(self):  # nothing to release; python-can would warn about a bus never shut down
        self.shutdown()


class FakePlant:
    """Records the valve command it is driven with; its sample is whatever the test sets."""

    dt_s = 1e-4

    def __init__(self) -> None:
        self.valves: list[float] = []
        self.disp_m = 0.0
        self.force_n = 0.0
        self.supply_pa = 21e6

    def reset(self) -> None:
        pass

    def advance(self, valve_v: float, duration_s: float) -> None:
        self.valves.append(valve_v)

    def set_supply_pressure_pa(self, p: float) -> None:
        self.supply_pa = p

    def sample(self) -> PlantSample:
        return PlantSample(self.disp_m, self.force_n, self.disp_m, 0.0, 10e6, 10e6, self.supply_pa,
                           0.0, 0.0, 0.0)


class Harness:
    """A controller-side Link talking to a RigNode on the fake bus and clock."""

    def __init__(self, plant=None, faults=(), seed=0, **settings):
        self.clock = Clock()
        self.bus = FakeBus(self.clock)
        self.ctrl = Link("RTHS")
        self.plant = plant if plant is not None else build_plant(CFG, seed=seed)
        s = dict(watchdog_timeout_s=0.02, stroke_limit_m=0.09, force_limit_n=40e3)
        s.update(settings)
        self.node = RigNode(self.bus, Link("RIG"), self.plant, NodeSettings(**s),
                            FaultPlan([parse_fault(f) for f in faults], seed=seed), clock_ns=self.clock)
        self.node.start()
        self.node.poll(0.0)  # the first status and RIG_Session (the challenge the ARM must echo)
        self.session = ControllerSession(self.ctrl.db)
        self.k = 0

    def control(self, request: int) -> None:
        note_rig_session(self.session, self.ctrl, (m for _, m in self.bus.sent))
        self.bus.inbox.append(self.ctrl.encode("RTHS_Control", self.session.control(request)))
        self.node.poll(0.0)

    def command(self, volts: float = 0.0, active: bool = True) -> None:
        self.bus.inbox.append(self.ctrl.encode("RTHS_Command", {
            "command_mode": int(active), "valve_cmd_v": volts, "cycle_count": self.k % TICK_MODULO,
            "session_id": self.session.tag}))
        self.k += 1
        self.node.poll(0.0)

    def idle(self, seconds: float, step_s: float = 1e-3) -> None:
        end = self.clock.t_ns + int(round(seconds * 1e9))
        while self.clock.t_ns < end:
            self.node.poll(min(step_s, (end - self.clock.t_ns) * 1e-9))

    def stream(self, seconds: float, volts: float = 0.0, active: bool = True) -> None:
        """One command per ms of fake time, the node polled in between."""
        for _ in range(int(round(seconds * 1000))):
            self.command(volts, active)
            self.idle(1e-3)

    def received(self, name: str | None = None) -> list[tuple[int, codec.Received]]:
        out = []
        for t, msg in self.bus.sent:
            rx = self.ctrl.classify(msg, t)
            if name is None or rx.name == name:
                out.append((t, rx))
        note_rig_session(self.session, self.ctrl, (m for _, m in self.bus.sent))
        self.bus.sent.clear()
        return out

    def states(self) -> list[int]:
        return [int(rx.values["rig_state"]) for _, rx in self.received("RIG_Status")]


# ------------------------------------------------------------------ state machine
def test_state_machine_follows_rths_control_and_reports_each_change():
    h = Harness()
    h.received()
    h.control(rn.REQ_RUN)     # RUN from OFF: ignored
    assert h.node.state == rn.OFF
    for req, want in ((rn.REQ_ARM, rn.ARMED), (rn.REQ_RUN, rn.RUNNING), (rn.REQ_HOLD, rn.ARMED),
                      (rn.REQ_RUN, rn.RUNNING), (rn.REQ_STOP, rn.OFF)):
        h.command(0.0, active=False)  # keep the watchdog fed
        h.control(req)
        assert h.node.state == want
        assert h.states()[-1] == want  # RIG_Status on every change, in the same wake-up
    assert [t[1] for t in h.node.report.transitions] == ["ARMED", "RUNNING", "ARMED", "RUNNING", "OFF"]


def test_valve_is_driven_only_in_running_with_active_mode():
    plant = FakePlant()
    h = Harness(plant=plant)
    h.command(5.0)                      # OFF
    h.control(rn.REQ_ARM)
    h.command(5.0)                      # ARMED
    h.idle(0.002)
    assert set(plant.valves) == {0.0}
    h.control(rn.REQ_RUN)
    h.idle(0.002)
    assert set(plant.valves) == {0.0}   # RUNNING starts from null, not from a stale command
    h.command(5.0, active=False)        # NULL mode
    h.idle(0.002)
    assert set(plant.valves) == {0.0}
    h.command(2.5)
    h.idle(0.002)
    assert plant.valves[-1] == pytest.approx(2.5, abs=1e-3)  # int16 quantization, 0.3 mV
    h.control(rn.REQ_HOLD)
    h.idle(0.002)
    assert plant.valves[-1] == 0.0


# ------------------------------------------------------------------ watchdog
def test_watchdog_trips_after_timeout_nulls_valve_and_latches():
    h = Harness(watchdog_timeout_s=0.02)
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)
    h.stream(0.05, volts=1.0)
    t_last = h.node._last_cmd_ns
    h.received()
    h.idle(0.05, step_s=1e-3)
    assert h.node.state == rn.FAULT and h.node.first_fault == rn.F_WATCHDOG
    frames = h.received("RIG_Status")
    t_fault = next(t for t, rx in frames if rx.values["rig_state"] == rn.FAULT)
    # the node sleeps exactly until the watchdog deadline: FAULT 20 ms (+1 ns) after the last command
    assert 0.02 < (t_fault - t_last) * 1e-9 <= 0.02 + 1e-6
    assert h.node.report.watchdog_silence_s == pytest.approx(0.02, abs=1e-6)
    # the valve coil current is at null well inside one period (U/I lag 0.2 ms)
    assert abs(h.plant.sample().current_a) < 1e-7
    # latched: ARM is refused until RESET_FAULTS, then the rig is OFF and can be armed again
    h.control(rn.REQ_ARM)
    assert h.node.state == rn.FAULT
    h.control(rn.REQ_RESET)
    assert h.node.state == rn.OFF and h.node.first_fault == 0
    h.control(rn.REQ_ARM)
    assert h.node.state == rn.ARMED


def test_watchdog_counts_from_arm_and_is_off_when_off():
    h = Harness(watchdog_timeout_s=0.02)
    h.idle(0.2)
    assert h.node.state == rn.OFF  # no commands while OFF is fine
    h.control(rn.REQ_ARM)
    h.idle(0.019)
    assert h.node.state == rn.ARMED
    h.idle(0.002)
    assert h.node.state == rn.FAULT and h.node.first_fault == rn.F_WATCHDOG


def test_lockstep_watchdog_is_a_wall_clock_timeout():
    h = Harness(clock="lockstep", lockstep_timeout_s=0.5)
    h.control(rn.REQ_ARM)
    h.command(0.0)
    h.idle(0.4)
    assert h.node.state == rn.ARMED  # 20 ms of silence mean nothing in lockstep
    h.idle(0.2)
    assert h.node.state == rn.FAULT and h.node.first_fault == rn.F_LOCKSTEP


# ------------------------------------------------------------------ limits and bad commands
@pytest.mark.parametrize("disp_m,force_n,supply_pa,code", [
    (0.0905, 0.0, 21e6, rn.F_STROKE), (-0.1, 0.0, 21e6, rn.F_STROKE), (0.0, 40.1e3, 21e6, rn.F_FORCE),
    (0.0, 0.0, 14e6, rn.F_SUPPLY), (math.nan, 0.0, 21e6, rn.F_INTERNAL)])
def test_limits_fault_with_their_code(disp_m, force_n, supply_pa, code):
    plant = FakePlant()
    h = Harness(plant=plant)
    h.control(rn.REQ_ARM)
    h.command(0.0)
    h.idle(0.002)
    assert h.node.state == rn.ARMED
    plant.disp_m, plant.force_n, plant.supply_pa = disp_m, force_n, supply_pa
    h.idle(0.002)
    assert h.node.state == rn.FAULT and h.node.first_fault == code
    status = h.received("RIG_Status")[-1][1].values
    assert status["first_fault"] == code and status[frames_out.FAULTS[code]] == 1


def test_a_burst_of_corrupted_commands_faults_but_isolated_ones_do_not():
    h = Harness()
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)

    def bad_command():
        msg = h.ctrl.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": 1.0, "cycle_count": 0,
                                             "session_id": h.session.tag})
        data = bytearray(msg.data)
        data[4] ^= 0x10
        h.bus.inbox.append(can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                                       is_extended_id=False))
        h.node.poll(0.0)

    for _ in range(20):  # 1 bad in 10: the leaky bucket (+1 bad, -0.1 good) stays near empty
        bad_command()
        for _ in range(10):
            h.command(0.0)
    assert h.node.state == rn.RUNNING and h.node.report.commands_rejected == 20
    for _ in range(11):  # budget 10
        bad_command()
    assert h.node.state == rn.FAULT and h.node.first_fault == rn.F_COMMAND_E2E


def test_no_frame_crashes_the_node():
    h = Harness()
    rng = random.Random(7)
    ids = [0x100, 0x110, 0x120, 0x130, 0x140, 0x7FF, 0x0, 0x1FFFFFFF]
    for _ in range(3000):
        n = rng.randrange(0, 9)
        arb = rng.choice(ids)
        msg = can.Message(arbitration_id=arb, is_extended_id=arb > 0x7FF,
                          data=bytes(rng.randrange(256) for _ in range(n)),
                          is_remote_frame=rng.random() < 0.02)
        h.bus.inbox.append(msg)
        h.node.poll(0.0)
    assert h.node.link.stats.received_total == 3000
    assert h.node.state in (rn.OFF, rn.ARMED, rn.RUNNING, rn.FAULT)


# ------------------------------------------------------------------ timers and clocks
def test_realtime_status_10_hz_and_hydraulics_every_10_commands_then_on_the_rig_clock():
    h = Harness()
    h.received()
    h.idle(1.0)  # OFF, nobody talking: the rig still reports its status at 10 Hz
    frames = h.received()
    assert sum(rx.name == "RIG_Status" for _, rx in frames) in (10, 11)
    assert sum(rx.name == "RIG_Hydraulics" for _, rx in frames) == 0
    assert h.node.sim_time_s == pytest.approx(1.0, abs=1e-4)  # one internal step
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)
    h.received()
    h.stream(0.5, volts=0.5)  # commands: a hydraulics frame answers every 10th one
    frames = h.received()
    kinds = [rx.name for _, rx in frames if rx.name in ("RIG_Feedback", "RIG_Hydraulics")]
    hyd_after = [i for i, k in enumerate(kinds) if k == "RIG_Hydraulics"]
    assert len(hyd_after) == 50 and all(kinds[i - 1] == "RIG_Feedback" for i in hyd_after)
    assert all(kinds[i - 10:i].count("RIG_Feedback") == 10 for i in hyd_after[1:])
    h.idle(0.5)  # the controller went silent: watchdog FAULT, hydraulics go on every 10 ms
    assert h.node.state == rn.FAULT
    hyd = [(t, rx.values["valve_current_a"]) for t, rx in h.received("RIG_Hydraulics")]
    assert len(hyd) in (49, 50, 51)
    assert all(abs(i) < 1e-5 for t, i in hyd[2:])  # null within one U/I lag (0.2 ms) of the FAULT


def test_short_stall_is_integrated_long_one_clipped():
    h = Harness()
    limit_s = h.node.s.max_catch_up_s
    h.idle(0.01)
    h.clock.t_ns += int(0.5 * limit_s * 1e9)  # a VM hiccup: the physics catches up on it
    h.idle(0.01)
    assert h.node.report.catch_up_clipped == 0
    assert h.node.sim_time_s == pytest.approx(0.02 + 0.5 * limit_s, abs=2e-4)
    h.clock.t_ns += int(3 * limit_s * 1e9)    # stopped (SIGSTOP): only max_catch_up_s is integrated
    h.idle(0.01)
    r = h.node.report
    assert r.catch_up_clipped == 1 and r.max_lag_s == pytest.approx(3 * limit_s, abs=2e-3)
    assert h.node.sim_time_s == pytest.approx(0.03 + 1.5 * limit_s, abs=2e-4)
    assert r.wall_time_s == 0.0  # filled at shutdown
    h.node.shutdown()
    assert h.node.report.wall_time_s == pytest.approx(0.03 + 3.5 * limit_s, abs=2e-4)


def test_wire_time_emulation_delays_frames_by_their_length_and_queues_them():
    bitrate = 500_000
    frame_ns = frame_bits(8) * 1_000_000_000 // bitrate  # 270 us
    h = Harness(wire_bitrate=bitrate)
    h.idle(0.0105)  # so that the next hydraulics frame is due 9.5 ms later: away from this command
    h.received()
    t_cmd = h.clock.t_ns
    h.command(0.0, active=False)
    h.idle(0.002, step_s=1e-5)
    (t_fb, _), = h.received("RIG_Feedback")
    assert t_fb - t_cmd == pytest.approx(frame_ns, abs=10_000)  # 10 us: the poll step of this test
    # two frames due at the same instant: the second leaves one frame time after the first
    h.node._emit(h.node.link.encode("RIG_Status", {"rig_state": 0, "first_fault": 0, "rx_error_count": 0,
                                                    "rig_time_s": 0.0, **{s: 0 for s in frames_out.STATUS_BITS}}),
                 h.clock.t_ns)
    h.node._emit(h.node.link.encode("RIG_Hydraulics", {"p_a_pa": 0, "p_b_pa": 0, "supply_pa": 0,
                                                       "valve_current_a": 0}), h.clock.t_ns)
    h.idle(0.002, step_s=1e-5)
    (t1, _), (t2, _) = h.received()[:2]
    assert t2 - t1 == pytest.approx(frame_ns, abs=10_000)


def test_bus_load_at_1_khz_and_500_kbit():
    h = Harness(wire_bitrate=500_000)
    h.stream(3.2)
    h.node.shutdown()
    # per second: 1000 commands + 1000 feedback + 100 hydraulics + 10 status + 10 session, 135 bit each
    expected = (2000 + 100 + 10 + 10) * 135 / 500e3
    # +-2 frames per window (status on change at ARM, and window-edge alignment of the 10 Hz timers)
    assert h.node.report.bus_load_peak_1s == pytest.approx(expected, abs=2 * 135 / 500e3)


def test_lockstep_timers_run_on_rig_time():
    """delay=5 ms at 1 kHz holds each feedback for exactly 5 commands, however fast they come."""
    h = Harness(clock="lockstep", faults=["delay:delay=0.005"])
    h.received()
    echoes = []
    for k in range(30):
        msg = h.ctrl.encode("RTHS_Command", {"command_mode": 0, "valve_cmd_v": 0.0, "cycle_count": k,
                                             "session_id": 0})
        h.bus.inbox.append(msg)
        h.node.poll(0.0)
        fb = h.received("RIG_Feedback")
        echoes.append([int(rx.values["command_counter_echo"]) for _, rx in fb])
    assert echoes[:5] == [[]] * 5
    assert all(e == [(k - 5) % 16] for k, e in enumerate(echoes) if k >= 5), echoes
    assert h.node.sim_time_s == 0.03  # integer-ns rig time: no drift


def test_shutdown_nulls_valve_and_sends_off():
    h = Harness()
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)
    h.command(3.0)
    h.received()
    h.node.shutdown()
    assert h.node.valve_v == 0.0
    assert h.states()[-1] == rn.OFF and h.node.report.state == "OFF"


@pytest.mark.parametrize("kw", [dict(clock="fast"), dict(watchdog_timeout_s=0.0), dict(period_s=-1e-3),
                                dict(wire_bitrate=0), dict(hydraulics_every=0)])
def test_settings_are_validated_with_the_key_named(kw):
    with pytest.raises(ConfigError) as err:
        NodeSettings(**kw)
    assert next(iter(kw)) in str(err.value)


class _TimedPlant(FakePlant):
    """Records (valve, duration) of every advance."""

    def __init__(self) -> None:
        super().__init__()
        self.advances: list[tuple[float, float]] = []

    def advance(self, valve_v: float, duration_s: float) -> None:
        self.advances.append((valve_v, duration_s))


def test_realtime_physics_follows_command_arrival_not_the_rigs_wake_up():
    """A rig process that wakes late finds commands queued; the physics between them is integrated
    up to each command's transport timestamp, with the command that was in force then."""
    ctrl = Link("RTHS")
    bus = FakeBus(Clock())  # its clock is not used: the node runs on the real wall clock here
    plant = _TimedPlant()
    node = RigNode(bus, Link("RIG"), plant, NodeSettings(watchdog_timeout_s=1.0))
    node.start()
    node.state = rn.RUNNING
    t0 = time.time()
    # two commands that arrived 30 ms and 20 ms after the node started, handled only now (60 ms)
    while time.time() < t0 + 0.06:
        pass
    for i, (volts, at_s) in enumerate(((2.0, 0.03), (-3.0, 0.02 + 0.03))):
        msg = ctrl.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": volts, "cycle_count": i,
                                           "session_id": 0})  # no owner: the node was put in RUNNING
        msg.timestamp = t0 + at_s
        bus.inbox.append(msg)
    node.poll(0.0)
    node.poll(0.0)
    node.poll(0.0)
    held = {0: 0.0, 2: 0.0, -3: 0.0}
    for valve, dur in plant.advances:
        held[round(valve)] += dur  # the command arrives quantised (0.3 mV/LSB)
    # 0 V until the first arrival (30 ms), 2 V for the 20 ms until the second, then -3 V; the
    # tolerance is the plant's internal step (the node integrates whole steps) plus the timestamp's
    # float resolution
    assert held[0] == pytest.approx(0.03, abs=2e-4)
    assert held[2] == pytest.approx(0.02, abs=2e-4)
