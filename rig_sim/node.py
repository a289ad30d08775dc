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
* clocks: *realtime* integrates the physics against the wall clock (command held between frames);
  *lockstep* advances one controller period per valid command, so a run is deterministic: the
  command's ``cycle_count`` is the controller's clock tick, and a command whose tick is more than one
  ahead of the previous one (the controller missed deadlines: a stall) advances that many periods,
  with the valve hold and the watchdog acting inside the gap in rig time. A repeated or smaller tick
  (idle heartbeats repeat theirs, a new session starts at 0) counts as one period. In lockstep every
  rig-side timer (fault delays, status and hydraulics cadence, bus-load windows) runs on rig time; the
  wall-clock ``lockstep_timeout_s`` is a second watchdog for a controller that vanished.

The plant is any object with ``reset()``, ``advance(valve_v, duration_s)``, ``sample()``,
``set_supply_pressure_pa(p)`` and ``dt_s`` (internal step) (see :mod:`rig_sim.plant`).
See ``docs/rig_node.md`` for the state machine, the timers and what each fault looks like on the wire.
"""
from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import can

from rths_common.errors import ConfigError
from rths_common.link import codec
from rths_common.link.values import CommandMode, ControlRequest, Fault, RigState
from rths_common.link.wire import frame_bits
from rig_sim.faults import FaultPlan
from rig_sim.gaps import GapHandling
from rig_sim.states import (ARMED, F_COMMAND_E2E, F_FORCE, F_INTERNAL, F_LOCKSTEP, F_SENSOR, F_STOP,  # noqa: F401
                            F_STROKE, F_SUPPLY, F_WATCHDOG, FAULT, OFF, RUNNING)

log = logging.getLogger(__name__)

STATE_NAMES = {int(s): s.name for s in RigState}
REQ_NONE, REQ_ARM, REQ_RUN, REQ_HOLD, REQ_STOP, REQ_RESET = (
    int(r) for r in (ControlRequest.NONE, ControlRequest.ARM, ControlRequest.RUN, ControlRequest.HOLD,
                     ControlRequest.STOP, ControlRequest.RESET_FAULTS))
MODE_ACTIVE = int(CommandMode.ACTIVE)
FAULTS = {  # first_fault code -> status bit signal
    F_WATCHDOG: "fault_watchdog", F_STROKE: "fault_stroke", F_FORCE: "fault_force", F_SUPPLY: "fault_supply",
    F_COMMAND_E2E: "fault_command_e2e", F_SENSOR: "fault_sensor", F_STOP: "fault_stop_request",
    F_INTERNAL: "fault_internal", F_LOCKSTEP: "fault_watchdog",
}
FAULT_NAMES = {int(f): f.name for f in Fault}
BAD_COMMAND_CLASSES = frozenset((codec.CRC_ERROR, codec.WRONG_LENGTH, codec.OUT_OF_RANGE,
                                 codec.COUNTER_REPEAT))
_STATUS_BITS = tuple(sorted(set(FAULTS.values())))
_NS = 1_000_000_000
_FRAME_BITS = tuple(frame_bits(n) for n in range(65))  # by data length (classical and FD lengths)


@dataclass(frozen=True)
class NodeSettings:
    """How the node runs (from the CLI and the rig configuration's [safety] table).

    Validated here (a :class:`ConfigError` naming the setting), so that a bad value stops the program
    before any bus is opened.
    """

    clock: str = "realtime"                 # "realtime" | "lockstep"
    period_s: float = 1e-3                  # controller period: lockstep step, hydraulics cadence
    watchdog_timeout_s: float = 0.005
    lockstep_timeout_s: float = 1.0         # wall-clock watchdog in lockstep mode (inf: off)
    status_period_s: float = 0.1
    hydraulics_every: int = 10
    stroke_limit_m: float = 0.095
    force_limit_n: float = 40e3
    min_supply_pressure_pa: float = 15e6
    wire_bitrate: int | None = None         # emulate CAN wire time at this bitrate (None: off)
    max_catch_up_s: float = 0.2             # realtime: a longer stall is skipped, not integrated
    #                                         (lockstep: the longest tick gap integrated)
    valve_hold_s: float = 0.0               # no valid command this long while RUNNING -> valve null (0: off)
    command_error_budget: float = 10.0      # leaky bucket: +1 per bad command frame, -0.1 per good

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, text: str, got: Any) -> None:
            if not ok:
                raise ConfigError(f"expected {key} {text}, got {got!r}", source="rig node settings", key=key)

        need(self.clock in ("realtime", "lockstep"), "clock", "'realtime' or 'lockstep'", self.clock)
        need(0 < self.period_s <= 1.0, "period_s", "in (0, 1] s (rate >= 1 Hz)", self.period_s)
        need(0 < self.watchdog_timeout_s <= 10.0, "watchdog_timeout_s", "in (0, 10] s", self.watchdog_timeout_s)
        need(self.lockstep_timeout_s > 0, "lockstep_timeout_s", "> 0 s (inf: off)", self.lockstep_timeout_s)
        need(self.status_period_s > 0, "status_period_s", "> 0 s", self.status_period_s)
        need(isinstance(self.hydraulics_every, int) and self.hydraulics_every >= 1, "hydraulics_every",
             "an integer >= 1", self.hydraulics_every)
        need(self.stroke_limit_m > 0, "stroke_limit_m", "> 0 m", self.stroke_limit_m)
        need(self.force_limit_n > 0, "force_limit_n", "> 0 N", self.force_limit_n)
        need(self.min_supply_pressure_pa >= 0, "min_supply_pressure_pa", ">= 0 Pa", self.min_supply_pressure_pa)
        need(self.wire_bitrate is None or 1_000 <= self.wire_bitrate <= 10_000_000, "wire_bitrate",
             "in 1000..10000000 bit/s", self.wire_bitrate)
        need(self.max_catch_up_s > 0, "max_catch_up_s", "> 0 s", self.max_catch_up_s)
        need(self.command_error_budget >= 0, "command_error_budget", ">= 0", self.command_error_budget)
        need(self.valve_hold_s == 0 or self.period_s < self.valve_hold_s <= 10.0, "valve_hold_s",
             f"0 (off) or in ({self.period_s:g}, 10] s (longer than one command period)", self.valve_hold_s)


@dataclass
class NodeReport:
    """What the node did (written by ``rig-sim run --report``, read by tests and benchmarks).

    ``sim_time_s / wall_time_s`` is the real-time factor (1 when the rig keeps up); ``catch_up_clipped``
    counts stalls longer than ``max_catch_up_s`` whose excess time was skipped rather than integrated;
    ``max_lag_s`` is the largest lag of the physics behind the wall clock found at a wake-up (real
    time) and ``max_lag_at_s`` the rig time when it happened, ``cpu_time_s`` the process CPU time
    spent in :meth:`RigNode.run`.
    ``bus_load`` is the emulated wire's load over the whole run, ``bus_load_peak_1s`` the highest over
    a whole one-second window (both ``None`` without ``wire_bitrate``); ``bus_load_1s`` the load of
    each whole window (the last hour at most). ``watchdog_silence_s`` is the
    command silence the watchdog measured when it tripped. ``valve_current_a`` / ``spool_norm`` are the
    valve's state at exit (0 at null). ``valve_holds`` counts the times the valve hold nulled a held
    command, ``valve_holds_waived`` (real time) the silences it let pass because the next command's
    tick showed a late delivery, not a controller stall; ``tick_gaps`` the lockstep commands that advanced more than one period, ``max_tick_gap``
    the largest such gap in periods.
    """

    state: str = "OFF"
    first_fault: str = "NONE"
    clock: str = "realtime"
    commands_valid: int = 0
    commands_rejected: int = 0
    feedback_sent: int = 0
    hydraulics_sent: int = 0
    status_sent: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    catch_up_clipped: int = 0
    max_lag_s: float = 0.0
    max_lag_at_s: float = 0.0
    cpu_time_s: float | None = None
    bus_load: float | None = None
    bus_load_peak_1s: float | None = None
    bus_load_1s: list[float] = field(default_factory=list)
    watchdog_silence_s: float | None = None
    valve_current_a: float = 0.0
    spool_norm: float = 0.0
    faults_injected: dict[str, int] = field(default_factory=dict)
    valve_holds: int = 0
    valve_holds_waived: int = 0
    tick_gaps: int = 0
    max_tick_gap: int = 0
    link: dict[str, Any] = field(default_factory=dict)
    transitions: list[tuple[float, str, str]] = field(default_factory=list)


class RigNode(GapHandling):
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
        # Frame timestamps (python-can: epoch seconds, set by the transport on receipt or send) are
        # mapped onto the wall clock only when that clock is the real one (tests inject a fake one).
        self._stamps = clock_ns is time.perf_counter_ns
        self._epoch_minus_wall_ns = time.time_ns() - time.perf_counter_ns()
        self._last_arrival_ns = 0
        self._wire = bool(settings.wire_bitrate) and not self._lockstep  # emulated wire time (real time)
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
        self._on_wire: deque[tuple[int, can.Message]] = deque()  # (end of transmission, frame)
        self._seq = itertools.count()
        self._wire_free_ns = 0
        self._bits_total = 0
        self._win_index = 0
        self._win_bits = 0
        self._win_peak_bits: int | None = None
        self._win_history: deque[int] = deque(maxlen=3600)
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

        A rig process that was descheduled for a few ms finds several commands queued. A real rig
        would have applied each when it arrived, so the physics is integrated up to each command's
        arrival (its transport timestamp) and not up to the moment this process woke up: a stall of
        the simulator is not a stall of the simulated hydraulics. The answers still leave late, as
        they would from a late node. Without a usable timestamp (none, in the future, older than
        ``max_catch_up_s``, or before the previous frame's) the frame counts as arriving now.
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
            for _, msg in self._on_wire:
                self._send(msg)
            for _, _, msg in sorted(self._outbox, key=lambda item: item[:2]):
                self._send(msg)
        except Exception:  # noqa: BLE001 - on the way out a dead bus must not hide the report
            pass
        self._outbox.clear()
        self._on_wire.clear()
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
        if self._on_wire:
            due.append(self._on_wire[0][0])
        if self.state in (ARMED, RUNNING) and self._last_cmd_ns is not None:
            due.append(self._last_cmd_ns + int(self.s.watchdog_timeout_s * _NS) + 1)
            if self._hold_waiting:  # the valve hold's verdict by deadline
                due.append(self._last_cmd_ns + self._hyd_period_ns)
        return min(due)

    def _silent_hydraulics_due_ns(self) -> int | None:
        """Real time, rig not OFF: when the next RIG_Hydraulics is due on the rig's own clock.

        While commands come, hydraulics are counted in commands (every ``hydraulics_every``); once
        the controller has been silent for a hydraulics period (it died, stalled, or the rig faulted
        and it stopped), they go on every period, so the valve's way to null stays on the wire."""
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
        """Integrate up to the wall clock ``now_ns`` (command held between frames).

        Valve hold: the integration stops at the hold instant until it is known whether the silence
        was the controller's (the next command's tick jumped: it missed deadlines) or only a late
        delivery (consecutive ticks: a loaded bus or hub, or this process itself descheduled, both of
        which a real rig on a real bus does not have); ``hold_verdict`` is that answer. No command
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
            self._control(int(rx.values["control_request"]), now_ns)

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

    def _control(self, request: int, now_ns: int) -> None:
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
            self.valve_v = 0.0  # every transition starts from null; RUNNING takes the next command

    # ------------------------------------------------------------------ frames out
    def _send_feedback(self, echo: int) -> None:
        smp = self.plant.sample()
        disp = smp.disp_m
        t = self.sim_time_s
        fault = None
        if self.faults:
            if self.faults.sensor(t, "stuck_sensor"):
                if self._stuck_disp is None:
                    self._stuck_disp = disp
                    self.faults.injected["stuck_sensor"] += 1
                disp = self._stuck_disp
            else:
                self._stuck_disp = None
            noisy = self.faults.sensor(t, "noisy_sensor")
            if noisy:
                disp += self.faults.gauss(noisy.noise_m)
            fault = self.faults.frame_fault(t)
        values = {"command_counter_echo": echo, "disp_m": _clip(disp, 0.5), "force_n": _clip(smp.force_n, 5e5)}
        if fault is not None and fault.kind == "freeze_counter":
            if self._frozen_counter is None:
                self._frozen_counter = self.link.last_tx_counter("RIG_Feedback")
            msg = self.link.encode("RIG_Feedback", values, counter=self._frozen_counter)
        else:
            self._frozen_counter = None
            msg = self.link.encode("RIG_Feedback", values)
        self.report.feedback_sent += 1
        now = self._sched_ns()
        if fault is None or fault.kind == "freeze_counter":
            self._emit(msg, now)
        elif fault.kind == "drop":
            return
        elif fault.kind == "delay":
            self._emit(msg, now + int(round(fault.delay_s * _NS)))
        elif fault.kind == "duplicate":
            self._emit(msg, now)
            self._emit(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                                   is_extended_id=False), now)
        elif fault.kind == "corrupt":
            data = bytearray(msg.data)
            idx, mask = self.faults.corrupt_index(len(data))
            data[idx] ^= mask
            self._emit(can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                                   is_extended_id=False), now)

    def _send_hydraulics(self) -> None:
        smp = self.plant.sample()
        self._emit(self.link.encode("RIG_Hydraulics", {
            "p_a_pa": _clamp(smp.p_a_pa, 0.0, 32.766e6), "p_b_pa": _clamp(smp.p_b_pa, 0.0, 32.766e6),
            "supply_pa": _clamp(smp.supply_pa, 0.0, 40.95e6),
            "valve_current_a": _clamp(smp.current_a, -0.02048, 0.02047)}), self._sched_ns())
        self.report.hydraulics_sent += 1
        if not self._lockstep:
            self._next_hyd_ns = self._now_ns() + self._hyd_period_ns

    def _status(self, now_ns: int) -> None:
        # lockstep: the 10 Hz status is counted in commands (rig time), see _command
        if self._status_dirty or (not self._lockstep and now_ns >= self._next_status_ns):
            self._send_status()

    def _send_status(self) -> None:
        values = {"rig_state": self.state, "first_fault": self.first_fault,
                  "rx_error_count": min(4095, sum(self.link.stats.errors.values())
                                        - self.link.stats.classes[codec.NOT_FOR_US]),
                  "rig_time_s": _clamp(self.sim_time_s, 0.0, 16777.215)}
        for sig in _STATUS_BITS:
            values[sig] = 0
        for code in self.fault_bits:
            values[FAULTS[code]] = 1
        self._emit(self.link.encode("RIG_Status", values), self._sched_ns())
        self.report.status_sent += 1
        self._status_dirty = False
        if not self._lockstep:
            self._next_status_ns = self._now_ns() + self._status_period_ns

    def _emit(self, msg: can.Message, due_ns: int) -> None:
        """Queue ``msg`` for ``due_ns`` (timer time base) and send what is due.

        Frames of one CAN ID leave in the order they were queued (a CAN controller sends one ID's
        frames first in, first out): a frame is never due before the one queued ahead of it, so a
        held-back (``delay``) frame holds back the frames behind it instead of being overtaken.
        """
        arb = msg.arbitration_id
        due_ns = max(due_ns, self._fifo_due.get(arb, due_ns))
        self._fifo_due[arb] = due_ns
        if not self._outbox and not self._wire and due_ns <= self._sched_ns():
            self._send(msg)  # nothing held back and no wire: what the queue would do at once
            return
        heapq.heappush(self._outbox, (due_ns, next(self._seq), msg))
        self._flush()

    def _flush(self) -> None:
        """Send every frame that is due; with wire emulation, each when the wire has carried it."""
        if not self._outbox and not self._on_wire:
            return
        now = self._sched_ns()
        wire = self._wire
        while self._outbox and self._outbox[0][0] <= now:
            due, _, msg = heapq.heappop(self._outbox)
            if wire:  # it starts when the (emulated) wire is free and is received one frame time later
                start = max(due, self._wire_free_ns)
                self._wire_free_ns = start + frame_bits(len(msg.data)) * _NS // self.s.wire_bitrate
                self._on_wire.append((self._wire_free_ns, msg))
            else:
                self._send(msg)
        while self._on_wire and self._on_wire[0][0] <= now:
            self._send(self._on_wire.popleft()[1])

    def _send(self, msg: can.Message) -> None:
        self._count_bits(len(msg.data))
        try:
            self.bus.send(msg)
        except can.CanError as err:
            log.warning("bus send failed: %s", err)

    def _count_bits(self, dlc: int) -> None:
        """Wire bits, total and per whole second of the timer time base (for the peak load)."""
        bits = _FRAME_BITS[dlc] if 0 <= dlc <= 64 else frame_bits(dlc)
        self._bits_total += bits
        t_ns = self._rig_ns if self._lockstep else self._now_ns() - self._wall0_ns
        index = t_ns // _NS
        if index != self._win_index:  # a window is complete: windows are aligned to the rig's start
            self._win_peak_bits = max(self._win_peak_bits or 0, self._win_bits)
            self._win_history.append(self._win_bits)
            self._win_index = index
            self._win_bits = 0
        self._win_bits += bits

    def _fill_report(self, now_ns: int) -> None:
        r = self.report
        r.state = STATE_NAMES[self.state]
        r.first_fault = FAULT_NAMES[self.first_fault]
        r.sim_time_s = self.sim_time_s
        r.wall_time_s = (now_ns - self._wall0_ns) * 1e-9
        if self.s.wire_bitrate:
            span_s = self._rig_ns * 1e-9 if self._lockstep else r.wall_time_s
            if span_s > 0:
                r.bus_load = self._bits_total / span_s / self.s.wire_bitrate
            if self._win_peak_bits:
                r.bus_load_peak_1s = self._win_peak_bits / self.s.wire_bitrate
            r.bus_load_1s = [bits / self.s.wire_bitrate for bits in self._win_history]
        smp = self.plant.sample()
        r.valve_current_a = float(smp.current_a)
        r.spool_norm = float(smp.spool_norm)
        r.faults_injected = {k: v for k, v in self.faults.injected.items() if v}
        r.link = self.link.stats.as_dict()


def _clip(value: float, limit: float) -> float:
    if not math.isfinite(value):
        return 0.0
    return max(-limit, min(limit, value))


def _clamp(value: float, lo: float, hi: float) -> float:
    if not math.isfinite(value):
        return lo
    return max(lo, min(hi, value))
