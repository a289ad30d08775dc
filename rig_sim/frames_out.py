"""What the rig node sends: feedback (with the injected sensor and frame faults), hydraulics, status,
each through one queue that keeps a CAN ID's frames in order, the emulated wire and the bus-load count.

A mixin of :class:`rig_sim.node.RigNode` (it uses the node's plant, link, faults, clocks and report),
kept apart because it is one job: turning the rig's state into frames on the bus.
"""
from __future__ import annotations

import heapq
import itertools
import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can

if TYPE_CHECKING:
    from rig_sim.faults import FaultPlan
    from rig_sim.node_settings import NodeReport, NodeSettings
    from rig_sim.session import RigSession
    from rig_sim.wire_time import BusLoadMeter, EmulatedWire
from rig_sim.states import (
    F_COMMAND_E2E,
    F_FORCE,
    F_INTERNAL,
    F_LOCKSTEP,
    F_SENSOR,
    F_STOP,
    F_STROKE,
    F_SUPPLY,
    F_WATCHDOG,
)
from rths_common.link import codec

log = logging.getLogger(__name__)

FAULTS = {  # first_fault code -> status bit signal
    F_WATCHDOG: "fault_watchdog", F_STROKE: "fault_stroke", F_FORCE: "fault_force", F_SUPPLY: "fault_supply",
    F_COMMAND_E2E: "fault_command_e2e", F_SENSOR: "fault_sensor", F_STOP: "fault_stop_request",
    F_INTERNAL: "fault_internal", F_LOCKSTEP: "fault_watchdog",
}
STATUS_BITS = tuple(sorted(set(FAULTS.values())))
_NS = 1_000_000_000


class FramesOut:
    """Frames out (mixed into RigNode)."""

    if TYPE_CHECKING:  # what this mixin uses of RigNode (set and defined there)
        bus: can.BusABC
        link: codec.Link
        plant: Any
        s: NodeSettings
        faults: FaultPlan
        report: NodeReport
        session: RigSession
        state: int
        first_fault: int
        fault_bits: set[int]
        sim_time_s: float
        _now_ns: Callable[[], int]
        _lockstep: bool
        _rig_ns: int
        _wall0_ns: int
        _wire: EmulatedWire | None
        _load: BusLoadMeter
        _status_period_ns: int
        _hyd_period_ns: int
        _next_status_ns: int
        _next_hyd_ns: int
        _status_dirty: bool
        _frozen_counter: int | None
        _stuck_disp: float | None
        _outbox: list[tuple[int, int, can.Message]]
        _fifo_due: dict[int, int]
        _seq: itertools.count[int]

        def _sched_ns(self) -> int: ...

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
        if self._status_dirty or self.session.news or (not self._lockstep and now_ns >= self._next_status_ns):
            self._send_status()

    def _send_status(self) -> None:
        values = {"rig_state": self.state, "first_fault": self.first_fault,
                  "rx_error_count": min(4095, sum(self.link.stats.errors.values())
                                        - self.link.stats.classes[codec.NOT_FOR_US]),
                  "rig_time_s": _clamp(self.sim_time_s, 0.0, 16777.215)}
        for sig in STATUS_BITS:
            values[sig] = 0
        for code in self.fault_bits:
            values[FAULTS[code]] = 1
        self._emit(self.link.encode("RIG_Status", values), self._sched_ns())
        self._emit(self.link.encode("RIG_Session", self.session.values()), self._sched_ns())
        self.session.news = False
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
        if not self._outbox and self._wire is None and due_ns <= self._sched_ns():
            self._send(msg)  # nothing held back and no wire: what the queue would do at once
            return
        heapq.heappush(self._outbox, (due_ns, next(self._seq), msg))
        self._flush()

    def _flush(self) -> None:
        """Send every frame that is due; with wire emulation, each when the wire has carried it."""
        wire = self._wire
        if not self._outbox and not wire:
            return
        now = self._sched_ns()
        while self._outbox and self._outbox[0][0] <= now:
            due, _, msg = heapq.heappop(self._outbox)
            if wire is not None:  # it starts when the wire is free and is received one frame time later
                wire.put(msg, due)
            else:
                self._send(msg)
        if wire:
            for msg in wire.done(now):
                self._send(msg)

    def _send(self, msg: can.Message) -> None:
        self._count_bits(len(msg.data))
        try:
            self.bus.send(msg)
        except can.CanError as err:
            log.warning("bus send failed: %s", err)

    def _count_bits(self, dlc: int) -> None:
        """Wire bits, on the timer time base since the rig's start (windows aligned to it)."""
        self._load.count(dlc, self._rig_ns if self._lockstep else self._now_ns() - self._wall0_ns)


def _clip(value: float, limit: float) -> float:
    if not math.isfinite(value):
        return 0.0
    return max(-limit, min(limit, value))


def _clamp(value: float, lo: float, hi: float) -> float:
    if not math.isfinite(value):
        return lo
    return max(lo, min(hi, value))
