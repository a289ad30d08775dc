"""The rig simulator as a CAN node: clocks, rig state machine, watchdog, limits, faults, wire time.

What a real servo controller does, as seen from the CAN side:

* answers every ``RTHS_Command`` with a ``RIG_Feedback`` sampled at that instant (echoing the command's
  alive counter); sends ``RIG_Hydraulics`` every ``hydraulics_every`` commands and ``RIG_Status`` at
  10 Hz and on every change. In real time the status runs on the rig's own clock, and so do the
  hydraulics once the controller has been silent for a hydraulics period while the rig is not OFF (the
  wire shows the valve current going to null after a watchdog trip); in lockstep both are counted in
  commands (rig time);
* drives the valve only in RUNNING with ``command_mode = ACTIVE``; in every other state the valve is
  at null (a critically centred valve at null holds the piston);
* latches a FAULT (valve null) on: watchdog (no valid command for ``watchdog_timeout_s`` while ARMED or
  RUNNING), stroke limit, force limit, supply-pressure loss, a burst of corrupted command frames, an
  internal error; only ``RESET_FAULTS`` clears it (to OFF), then ``ARM`` again;
* valve hold (``valve_hold_s``, off by default here, 3 ms in the shipped rig file): no valid command
  for that long while RUNNING -> valve to null, the rig stays RUNNING and takes the next command (a CAN
  analog output module's output timeout). A stalled controller then leaves the piston where it was,
  instead of moving it on at the held command's velocity; the watchdog FAULT comes later;
* obeys only the session that armed it, with fresh ticks (:mod:`rig_sim.session`);
* clocks: *realtime* integrates the physics against the wall clock (command held between frames);
  *lockstep* advances one controller period per valid command, so a run is deterministic: a command
  whose ``cycle_count`` tick is more than one ahead of the previous one (a controller stall) advances
  that many periods, with the valve hold and the watchdog acting inside the gap in rig time. In
  lockstep every rig-side timer (fault delays, status and hydraulics cadence, bus-load windows) runs on
  rig time; the wall-clock ``lockstep_timeout_s`` is a second watchdog for a controller that vanished.

The plant is any object with ``reset()``, ``advance(valve_v, duration_s)``, ``sample()``,
``set_supply_pressure_pa(p)`` and ``dt_s`` (internal step) (see :mod:`rig_sim.plant`).
See ``docs/rig_node.md`` for the state machine, the timers and what each fault looks like on the wire.
"""
from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from typing import Any

import can

from rig_sim.faults import FaultPlan
from rig_sim.frames_out import FramesOut
from rig_sim.gaps import GapHandling
from rig_sim.node_settings import NodeReport, NodeSettings
from rig_sim.session import RigSession
from rig_sim.states import (  # noqa: F401
    ARMED,
    F_COMMAND_E2E,
    F_FORCE,
    F_INTERNAL,
    F_LOCKSTEP,
    F_SENSOR,
    F_STOP,
    F_STROKE,
    F_SUPPLY,
    F_WATCHDOG,
    FAULT,
    OFF,
    RUNNING,
)
from rig_sim.wire_time import BusLoadMeter, EmulatedWire
from rths_common.link import codec
from rths_common.link.values import CommandMode, ControlRequest, Fault, RigState

log = logging.getLogger(__name__)

STATE_NAMES = {int(s): s.name for s in RigState}
REQ_NONE, REQ_ARM, REQ_RUN, REQ_HOLD, REQ_STOP, REQ_RESET = (
    int(r) for r in (ControlRequest.NONE, ControlRequest.ARM, ControlRequest.RUN, ControlRequest.HOLD,
                     ControlRequest.STOP, ControlRequest.RESET_FAULTS))
MODE_ACTIVE = int(CommandMode.ACTIVE)
FAULT_NAMES = {int(f): f.name for f in Fault}
BAD_COMMAND_CLASSES = frozenset((codec.CRC_ERROR, codec.WRONG_LENGTH, codec.OUT_OF_RANGE,
                                 codec.COUNTER_REPEAT))
_NS = 1_000_000_000


class RigNode(GapHandling, FramesOut):
    """One rig on one bus. ``run()`` serves until ``stop`` is set; ``poll()`` serves one wake-up.

    Parameters
    ----------
    bus:
        Any python-can bus (the node never asks which interface it is).
    link:
        A :class:`rths_common.link.codec.Link` for node ``"RIG"``.
    plant:
        The physics (see the module docstring).
    settings:
        Clock, timers and limits.
    faults:
        What to inject (default: nothing).
    clock_ns:
        The wall clock, ``time.perf_counter_ns`` by default (tests inject a fake one).
    """

    def __init__(self, bus: can.BusABC, link: codec.Link, plant: Any, settings: NodeSettings,
                 faults: FaultPlan | None = None, *, clock_ns=time.perf_counter_ns):
        self.bus = bus
        self.link = link
        self.plant = plant
        self.s = settings
        self.faults = faults or FaultPlan()
        self._now_ns = clock_ns
        self._lockstep = settings.clock == "lockstep"
        # frame timestamps (epoch s) map onto the wall clock only if it is the real one (not a test's)
        self._stamps = clock_ns is time.perf_counter_ns
        self._epoch_minus_wall_ns = time.time_ns() - time.perf_counter_ns()
        self._last_arrival_ns = 0
        # emulated wire time (real time only: in lockstep the rig's time is the controller's)
        self._wire = EmulatedWire(settings.wire_bitrate) if settings.wire_bitrate and not self._lockstep else None
        self._load = BusLoadMeter()
        self._period_ns = int(round(settings.period_s * _NS))
        self._status_period_ns = int(round(settings.status_period_s * _NS))
        self._hyd_period_ns = settings.hydraulics_every * self._period_ns
        self._status_every = max(1, round(settings.status_period_s / settings.period_s))
        self.state = OFF
        self.first_fault = 0
        self.fault_bits: set[int] = set()
        self.valve_v = 0.0             # the command currently held
        self.sim_time_s = 0.0
        self._rig_ns = 0               # lockstep: rig time in integer ns (exact timer arithmetic)
        self._started = False
        self._t0_ns = clock_ns()       # rig time 0 on the wall clock (moves forward over a clipped stall)
        self._wall0_ns = self._t0_ns   # when the node started (does not move)
        self._last_cmd_ns: int | None = None  # wall clock of the last valid command (or of ARM)
        self._last_tick: int | None = None    # cycle_count of the last valid command
        self._hold_waiting = False             # real time: integration stopped at the valve hold instant
        self._hold_ns = int(round(settings.valve_hold_s * _NS))
        self._watchdog_ns = int(round(settings.watchdog_timeout_s * _NS))
        self._max_gap = max(1, int(settings.max_catch_up_s / settings.period_s))
        self.session = RigSession(link, self._max_gap, self._period_ns)  # who may drive it (session.py)
        self._next_status_ns = 0
        self._next_hyd_ns = 0
        self._status_dirty = True
        self._cmd_count = 0
        self._cmd_error_bucket = 0.0
        self._frozen_counter: int | None = None
        self._stuck_disp: float | None = None
        self._supply_lost = False
        self._outbox: list[tuple[int, int, can.Message]] = []  # (due, seq, frame): held back until due
        self._fifo_due: dict[int, int] = {}   # per CAN ID: due time of the newest frame queued
        self._seq = itertools.count()
        self.report = NodeReport(clock=settings.clock)

    # ------------------------------------------------------------------ main loop
    def start(self) -> None:
        """Start the clocks (rig time 0 now). Called by :meth:`run`, or by the first :meth:`poll`."""
        now = self._now_ns()
        self._t0_ns = now
        self._wall0_ns = now
        self._next_status_ns = now
        self._next_hyd_ns = now + self._hyd_period_ns
        self._started = True

    def run(self, stop: threading.Event, *, max_wait_s: float = 0.001) -> NodeReport:
        cpu0 = time.process_time()
        self.start()
        try:
            while not stop.is_set():
                self.poll(max_wait_s)
        finally:
            self.shutdown()
            self.report.cpu_time_s = time.process_time() - cpu0
        return self.report

    def poll(self, max_wait_s: float) -> None:
        """Wait at most ``max_wait_s`` for one frame, then serve it and every timer that is due."""
        if not self._started:
            self.start()
        now = self._now_ns()
        wait_s = max_wait_s
        if not self._lockstep:  # wake up for the next timer, not later
            due = self._next_due_ns()
            if due is not None:
                wait_s = min(wait_s, max(0.0, (due - now) * 1e-9))
        try:
            frame = self.bus.recv(timeout=wait_s)
        except can.CanError as err:  # a broken bus is fatal for the rig: valve null, FAULT
            log.error("bus receive failed: %s", err)
            self._fault(F_INTERNAL)
            frame = None
        now = self._now_ns()
        at = now if frame is None or self._lockstep else self._arrival_ns(frame, now)
        if not self._lockstep:
            self._advance_realtime(at)
        if frame is not None:
            self._count_bits(len(frame.data))
            self._handle(frame, at)
        self._watchdog(now)
        hyd_due = self._silent_hydraulics_due_ns()
        if hyd_due is not None and now >= hyd_due:
            self._send_hydraulics()
        self._status(now)
        self._flush()

    def _arrival_ns(self, frame: can.Message, now_ns: int) -> int:
        """When ``frame`` reached the rig, on the wall clock (real time).

        A descheduled rig process finds several commands queued; a real rig would have applied each
        when it arrived, so the physics is integrated up to each command's transport timestamp (a stall
        of the simulator is not one of the hydraulics; the answers still leave late). Without a usable
        timestamp (none, in the future, older than ``max_catch_up_s``, or before the previous one's)
        the frame counts as arriving now.
        """
        if not self._stamps or not frame.timestamp:
            return now_ns
        at = int(frame.timestamp * 1e9) - self._epoch_minus_wall_ns
        if at > now_ns or now_ns - at > self.s.max_catch_up_s * _NS or at < self._last_arrival_ns:
            return now_ns
        self._last_arrival_ns = at
        return at

    def shutdown(self) -> None:
        """Valve to null, a last status, final figures."""
        self.valve_v = 0.0
        if self.state != FAULT:
            self._set_state(OFF, "shutdown")
        now = self._now_ns()
        try:
            self._send_status()
            for msg in self._wire.drain() if self._wire is not None else ():
                self._send(msg)
            for _, _, msg in sorted(self._outbox, key=lambda item: item[:2]):
                self._send(msg)
        except Exception:  # noqa: BLE001 - on the way out a dead bus must not hide the report
            pass
        self._outbox.clear()
        self._fill_report(now)

    def _sched_ns(self) -> int:
        """The time base of the rig's timers: wall clock in real time, rig time in lockstep."""
        return self._rig_ns if self._lockstep else self._now_ns()

    def _next_due_ns(self) -> int | None:
        due = [self._next_status_ns]
        hyd_due = self._silent_hydraulics_due_ns()
        if hyd_due is not None:
            due.append(hyd_due)
        if self._outbox:
            due.append(self._outbox[0][0])
        done_ns = self._wire.next_done_ns() if self._wire is not None else None
        if done_ns is not None:
            due.append(done_ns)
        if self.state in (ARMED, RUNNING) and self._last_cmd_ns is not None:
            due.append(self._last_cmd_ns + int(self.s.watchdog_timeout_s * _NS) + 1)
            if self._hold_waiting:  # the valve hold's verdict by deadline
                due.append(self._last_cmd_ns + self._hyd_period_ns)
        return min(due)

    def _silent_hydraulics_due_ns(self) -> int | None:
        """Real time, rig not OFF: when the next RIG_Hydraulics is due on the rig's own clock.

        While commands come, hydraulics are counted in commands; once the controller has been silent for
        a hydraulics period they go on every period, so the valve's way to null stays on the wire."""
        if self._lockstep or self.state == OFF:
            return None
        last_cmd = self._last_cmd_ns if self._last_cmd_ns is not None else self._t0_ns
        return max(self._next_hyd_ns, last_cmd + self._hyd_period_ns)

    # ------------------------------------------------------------------ physics
    def _held_valve(self) -> float:
        return self.valve_v if self.state == RUNNING else 0.0

    def _advance(self, duration_s: float) -> None:
        if duration_s <= 0:
            return
        try:
            self.plant.advance(self._held_valve(), duration_s)
        except Exception as err:  # noqa: BLE001 - a numerical blow-up is a rig fault, not a crash
            log.error("plant failed: %s", err)
            self._fault(F_INTERNAL)
            return
        # lockstep: rig time is counted in integer ns (no drift of fault and timer instants)
        self.sim_time_s = self._rig_ns / _NS if self._lockstep else self.sim_time_s + duration_s
        self._supply_fault_injection()
        self._limits()

    def _advance_realtime(self, now_ns: int, hold_verdict: bool | None = None) -> None:
        """Integrate up to the wall clock ``now_ns`` (command held between frames). Valve hold: the
        integration stops at the hold instant until it is known whether the silence
        was the controller's (the next command's tick jumped) or only a late delivery (consecutive
        ticks: a loaded hub, or this process descheduled); ``hold_verdict`` is that answer. No command
        by the time the plant is next observed (the silent-hydraulics period) counts as a stall.
        Nobody sees the plant in between, so deciding late changes no frame already sent."""
        dt_int = self.plant.dt_s
        behind = (now_ns - self._t0_ns) * 1e-9 - self.sim_time_s
        if behind < dt_int:
            return
        if behind > self.report.max_lag_s and not self._hold_waiting:
            self.report.max_lag_s = behind
            self.report.max_lag_at_s = self.sim_time_s
        if behind > self.s.max_catch_up_s:  # stalled (e.g. SIGSTOP): jump, do not spiral
            self.report.catch_up_clipped += 1
            self._t0_ns += int((behind - self.s.max_catch_up_s) * 1e9)
            behind = self.s.max_catch_up_s
        duration = math.floor(behind / dt_int) * dt_int
        hold_at = self._hold_due_s()
        if hold_at is None:
            self._hold_waiting = False
        elif hold_at < self.sim_time_s + duration:
            # the valve hold ends inside this interval: held command up to it, then the verdict
            first = max(0.0, math.floor((hold_at - self.sim_time_s) / dt_int) * dt_int)
            self._advance(first)
            duration -= first
            if hold_verdict is None:
                if now_ns < self._last_cmd_ns + self._hyd_period_ns:
                    self._hold_waiting = True
                    return
                hold_verdict = True
            self._hold_waiting = False
            if hold_verdict:
                self._null_held_valve()
            else:
                self.report.valve_holds_waived += 1
        self._advance(duration)

    def _supply_fault_injection(self) -> None:
        if not self._supply_lost and self.faults.sensor(self.sim_time_s, "supply_loss"):
            self._supply_lost = True
            self.faults.injected["supply_loss"] += 1
            log.warning("fault injection: supply pressure lost at t = %.3f s", self.sim_time_s)
            self.plant.set_supply_pressure_pa(0.0)  # the plant floors it at return pressure

    def _limits(self) -> None:
        if self.state == FAULT:
            return
        smp = self.plant.sample()
        if not (math.isfinite(smp.true_disp_m) and math.isfinite(smp.force_n)):
            self._fault(F_INTERNAL)
        elif abs(smp.true_disp_m) > self.s.stroke_limit_m:
            self._fault(F_STROKE)
        elif abs(smp.force_n) > self.s.force_limit_n:
            self._fault(F_FORCE)
        elif smp.supply_pa < self.s.min_supply_pressure_pa and self.state in (ARMED, RUNNING):
            self._fault(F_SUPPLY)

    # ------------------------------------------------------------------ frames in
    def _handle(self, frame: can.Message, now_ns: int) -> None:
        if not self.session.admit(frame, self.state, now_ns):  # another session's, a replay, a stale tick
            return
        rx = self.link.classify(frame, now_ns)
        if rx.name == "RTHS_Command":
            if rx.kind in BAD_COMMAND_CLASSES:
                self.report.commands_rejected += 1
                self._cmd_error_bucket += 1.0
                if self._cmd_error_bucket > self.s.command_error_budget:
                    self._fault(F_COMMAND_E2E)
            elif rx.usable:
                self._cmd_error_bucket = max(0.0, self._cmd_error_bucket - 0.1)
                self._command(rx.values, rx.counter, now_ns)
        elif rx.name == "RTHS_Control" and rx.usable:
            self._control(rx.values, now_ns)

    def _command(self, values: dict[str, float], counter: int, now_ns: int) -> None:
        gap = self._tick_gap(int(values["cycle_count"]))
        if self._hold_waiting:  # real time: the valve hold waited for this tick (see _advance_realtime)
            self._advance_realtime(now_ns, hold_verdict=gap > 1)
        self._last_cmd_ns = now_ns
        self._cmd_count += 1
        self.report.commands_valid += 1
        if self._lockstep:
            if gap == 1:
                self._rig_ns += self._period_ns
                self._advance(self.s.period_s)  # the physics between the previous command and this one
            else:  # the controller missed gap - 1 deadlines: the rig ran on without commands
                self._advance_gap(gap)
            self._flush()  # frames held back in rig time (delay faults) that are due by now
        self._send_feedback(counter)
        if self._cmd_count % self.s.hydraulics_every == 0:
            self._send_hydraulics()
        if self._lockstep and self._cmd_count % self._status_every == 0:
            self._status_dirty = True
        active = int(values["command_mode"]) == MODE_ACTIVE
        self.valve_v = float(values["valve_cmd_v"]) if active and self.state == RUNNING else 0.0

    def _control(self, values: dict[str, float], now_ns: int) -> None:
        request = int(values["control_request"])
        if request == REQ_RESET:
            if self.state == FAULT:
                self.first_fault = 0
                self.fault_bits.clear()
                self._cmd_error_bucket = 0.0
                self._set_state(OFF, "reset")
        elif self.state == FAULT:
            return  # re-arm only after an explicit reset
        elif request == REQ_ARM and self.state == OFF:
            self._last_cmd_ns = now_ns  # the watchdog starts counting at ARM
            self.session.bind(int(values["session_id"]))
            self._set_state(ARMED, "arm")
        elif request == REQ_RUN and self.state == ARMED:
            self._set_state(RUNNING, "run")
        elif request == REQ_HOLD and self.state == RUNNING:
            self._set_state(ARMED, "hold")
        elif request == REQ_STOP and self.state in (ARMED, RUNNING):
            self._set_state(OFF, "stop")

    # ------------------------------------------------------------------ safety
    def _watchdog(self, now_ns: int) -> None:
        if self.state not in (ARMED, RUNNING):
            return
        if self._last_cmd_ns is None:
            self._last_cmd_ns = now_ns
            return
        silent_s = (now_ns - self._last_cmd_ns) * 1e-9
        timeout_s, code = ((self.s.lockstep_timeout_s, F_LOCKSTEP) if self._lockstep
                           else (self.s.watchdog_timeout_s, F_WATCHDOG))
        if silent_s > timeout_s:
            self.report.watchdog_silence_s = silent_s
            self._fault(code)

    def _fault(self, code: int) -> None:
        if code not in self.fault_bits:
            self.fault_bits.add(code)
            self._status_dirty = True
        if self.first_fault == 0:
            self.first_fault = code
            log.warning("rig FAULT: %s at rig time %.4f s", FAULT_NAMES[code], self.sim_time_s)
        self.valve_v = 0.0
        if self.state != FAULT:
            self._set_state(FAULT, FAULT_NAMES[code])

    def _set_state(self, state: int, why: str) -> None:
        if state != self.state:
            self.report.transitions.append((self.sim_time_s, STATE_NAMES[state], why))
            log.info("rig %s -> %s (%s)", STATE_NAMES[self.state], STATE_NAMES[state], why)
            self.state = state
            self._status_dirty = True
            if state == OFF:
                self.session.release()
            self.valve_v = 0.0  # every transition starts from null; RUNNING takes the next command

    def _fill_report(self, now_ns: int) -> None:
        r = self.report
        r.state = STATE_NAMES[self.state]
        r.first_fault = FAULT_NAMES[self.first_fault]
        r.sim_time_s = self.sim_time_s
        r.wall_time_s = (now_ns - self._wall0_ns) * 1e-9
        if self.s.wire_bitrate:
            span_s = self._rig_ns * 1e-9 if self._lockstep else r.wall_time_s
            r.bus_load, r.bus_load_peak_1s, r.bus_load_1s = self._load.loads(span_s, self.s.wire_bitrate)
        smp = self.plant.sample()
        r.valve_current_a = float(smp.current_a)
        r.spool_norm = float(smp.spool_norm)
        r.faults_injected = {k: v for k, v in self.faults.injected.items() if v}
        r.link = self.link.stats.as_dict()
        r.session_refusals = dict(self.session.refusals)
