"""What the rig node does when the commands stop: the valve hold and lockstep tick gaps.

A mixin of :class:`rig_sim.node.RigNode` (it uses the node's state, clocks and report), kept apart
because it is one job: a controller that stalls sends nothing for a while, then resumes.

* **valve hold** (``valve_hold_s``): no valid command for that long while RUNNING -> valve to null,
  the rig stays RUNNING (a CAN analog output module's output timeout). In real time the node first
  waits for the next command's tick to tell a controller stall from a late delivery (see
  ``RigNode._advance_realtime``);
* **tick gaps** (lockstep): the command's ``cycle_count`` is the controller's clock tick; a command
  whose tick is more than one ahead of the previous one advances that many periods, with the valve
  hold and the watchdog at their instants of rig time inside the gap.

docs/rig_node.md ("Valve hold", "Lockstep tick gaps") and docs/ride_through.md.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from rig_sim.states import ARMED, F_WATCHDOG, RUNNING
from rths_common.link.session import TICK_MODULO

_NS = 1_000_000_000


class GapHandling:
    """Valve hold and tick gaps (mixed into RigNode)."""

    if TYPE_CHECKING:  # what this mixin uses of RigNode (set and defined there)
        from rig_sim.node_settings import NodeReport

        report: NodeReport
        state: int
        valve_v: float
        _lockstep: bool
        _rig_ns: int
        _t0_ns: int
        _period_ns: int
        _hold_ns: int
        _watchdog_ns: int
        _max_gap: int
        _last_cmd_ns: int | None
        _last_tick: int | None

        def _fault(self, code: int) -> None: ...
        def _advance(self, duration_s: float) -> None: ...

    def _hold_due_s(self) -> float | None:
        """Real time: the rig time at which the valve hold nulls the held command (None: not pending)."""
        if not self._hold_ns or self.state != RUNNING or self.valve_v == 0.0 or self._last_cmd_ns is None:
            return None
        return (self._last_cmd_ns + self._hold_ns - self._t0_ns) * 1e-9

    def _null_held_valve(self) -> None:
        """No command for ``valve_hold_s``: valve to null, still RUNNING (the next command drives it)."""
        if self.valve_v != 0.0:
            self.valve_v = 0.0
            self.report.valve_holds += 1

    def _tick_gap(self, tick: int) -> int:
        """Controller periods since the last valid command, from its ``cycle_count``.

        One, unless the tick moved on by more (the controller missed deadlines); a repeated tick or one
        behind (modulo 2**16; only outside a session, rig_sim/session.py refuses them within one) is one
        period; in lockstep the gap is clipped at ``max_catch_up_s`` (a bogus counter must not make the
        rig integrate for hours)."""
        last, self._last_tick = self._last_tick, tick
        if last is None:
            return 1
        gap = (tick - last) % TICK_MODULO
        if gap == 0 or gap >= TICK_MODULO // 2:
            return 1
        if gap > self._max_gap and self._lockstep:
            self.report.catch_up_clipped += 1
            gap = self._max_gap
        return gap

    def _advance_gap(self, gap: int) -> None:
        """Lockstep: ``gap`` (> 1) periods since the last command, with the valve hold and the
        watchdog acting at their instants of rig time inside the gap."""
        self.report.tick_gaps += 1
        self.report.max_tick_gap = max(self.report.max_tick_gap, gap)
        start = self._rig_ns
        end = start + gap * self._period_ns
        while self._rig_ns < end:  # one piece per event (a FAULT has none left: the rest at null)
            hold_at = start + self._hold_ns if (self._hold_ns and self.state == RUNNING
                                                and self.valve_v != 0.0) else None
            trip_at = start + self._watchdog_ns if self.state in (ARMED, RUNNING) else None
            stop = end
            for t in (hold_at, trip_at):  # strictly inside: a silence equal to a timeout is within it
                if t is not None and self._rig_ns < t < stop:
                    stop = t
            self._rig_ns, duration_ns = stop, stop - self._rig_ns
            self._advance(duration_ns / _NS)
            if stop == hold_at:
                self._null_held_valve()
            if stop == trip_at and stop < end:
                self.report.watchdog_silence_s = self._watchdog_ns / _NS
                self._fault(F_WATCHDOG)
