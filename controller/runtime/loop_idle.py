"""The loop's cycles that carry no test: null-command heartbeats until the rig answers, arming, the dry
run of ``rths check``, and the endings (DONE, or ABORT with its graded stop) that release the rig.

A mixin of :class:`controller.runtime.loop.ControlLoop` (it uses the loop's bus, link, clocks and
state), kept apart from the test's own cycle, which is in ``loop.py``.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from typing import TYPE_CHECKING, Any, Callable

from controller.runtime import safety as sf
from controller.runtime.rig_values import (
    FAULT_NAMES,
    REQ_ARM,
    REQ_HOLD,
    REQ_RESET,
    REQ_RUN,
    REQ_STOP,
    RIG_ARMED,
    RIG_FAULT,
    RIG_OFF,
    RIG_RUNNING,
    RIG_STATE_NAMES,
)
from controller.runtime.session import crc_hint
from controller.runtime.timing import DeadlineClock
from rths_common.link import codec

if TYPE_CHECKING:
    from controller.config.testdef import TestConfig
    from controller.control.law import DisplacementLaw
    from controller.runtime.session import ControllerSession
    from controller.runtime.telemetry import RunFolder

log = logging.getLogger("controller.runtime.loop")  # the loop's log: quiet_runs and users filter it

# Lockstep wait for the reply to a null command (idle, arming, release after the end or an abort).
# Short: a rig that is not there yet, or is gone, must not hold up the next heartbeat. The test's own
# wait (feedback_timeout_s * 200, 20 s at the defaults) would hold a controller started before its rig,
# and every null command of _release after the rig died. A missed reply here only skips to the next one.
NULL_ECHO_TIMEOUT_S = 0.1


class IdlePhases:
    """Heartbeats, arming, dry run and the endings (mixed into ControlLoop)."""

    if TYPE_CHECKING:  # what this mixin uses of ControlLoop (set and defined there)
        cfg: TestConfig
        link: codec.Link
        law: DisplacementLaw
        dt_s: float
        lockstep: bool
        stop: threading.Event | None
        reset_rig: bool
        state: str
        fb_disp_m: float
        fb_force_n: float
        fb_ns: int | None
        rig_state: int
        rig_first_fault: int
        rig_status_ns: int | None
        fb_new: bool
        cycle: int
        safety: sf.SafetyMonitor
        run: RunFolder
        hydraulics: dict[str, float]
        session: ControllerSession

        def _send(self, name: str, values: dict[str, Any]) -> None: ...
        def _drain(self) -> None: ...
        def _set_state(self, state: str, **why: Any) -> None: ...
        def _event(self, kind: str, **fields: Any) -> None: ...
        def _one_cycle(self, state: str, j: int, fixed_target: float | None) -> sf.Verdict | None: ...
        def _cycle_io(self, valve_v: float, active: bool, echo_timeout_s: float | None = None) -> None: ...

    def dry_run(self, duration_s: float) -> dict[str, Any]:
        """Check the whole chain without arming the rig: null commands only (the valve stays at null
        whatever the rig's state), for ``duration_s``; returns what was seen."""
        t0 = time.monotonic()
        verdict = self._idle_cycles(lambda: self.fb_ns is not None and self.rig_status_ns is not None
                                    or self.session.owned_by_other,
                                    self.cfg.safety.arm_timeout_s, None, "answer (no RIG_Feedback/RIG_Status)")
        refused = self.session.check_before_arm(RIG_STATE_NAMES.get(self.rig_state, str(self.rig_state)))
        if verdict is None and self.session.owned_by_other and refused is not None:
            verdict = sf.Verdict(sf.STOP, *refused)  # an owned rig answers nobody's heartbeat
        answered_s = time.monotonic() - t0
        sent_before = self.link.stats.sent["RTHS_Command"]
        fb_before = self.link.stats.per_message["RIG_Feedback"][codec.VALID]
        if verdict is None:
            end = time.monotonic() + duration_s
            self._idle_cycles(lambda: time.monotonic() >= end, duration_s + 5.0, None, "keep answering")
        sent = self.link.stats.sent["RTHS_Command"] - sent_before
        fb = self.link.stats.per_message["RIG_Feedback"][codec.VALID] - fb_before
        return {"ok": verdict is None and fb >= 0.99 * sent and self.rig_state != RIG_FAULT,
                "problem": verdict.detail if verdict else None,
                "rig_answered_after_s": answered_s if verdict is None else None,
                "rig_state": RIG_STATE_NAMES.get(self.rig_state, str(self.rig_state)),
                "rig_first_fault": FAULT_NAMES.get(self.rig_first_fault),
                "commands_sent": sent, "feedback_valid": fb,
                "measured_disp_m": self.fb_disp_m, "measured_force_n": self.fb_force_n,
                "hydraulics": dict(self.hydraulics), "frames": self.link.stats.as_dict()}

    def _idle_cycles(self, until: Callable[[], bool], timeout_s: float, request: int | None,
                     what: str) -> sf.Verdict | None:
        """Send null commands each period (the rig watchdog's heartbeat) until ``until()``."""
        clock = DeadlineClock(self.dt_s)
        clock.start()
        deadline = time.monotonic() + timeout_s
        last_req = 0.0
        while not until():
            if self.stop is not None and self.stop.is_set():
                return sf.Verdict(sf.STOP, "interrupted", f"operator interrupt while {what}")
            if time.monotonic() > deadline:
                return sf.Verdict(sf.STOP, "rig_not_ready",
                                  f"rig did not {what} within {timeout_s:g} s (rig state "
                                  f"{RIG_STATE_NAMES.get(self.rig_state, self.rig_state)})" + crc_hint(self.link))
            if request is not None and time.monotonic() - last_req > 0.05:
                self._send("RTHS_Control", self.session.control(request))
                last_req = time.monotonic()
            if not self.lockstep:
                self._drain()
            self._cycle_io(0.0, active=False, echo_timeout_s=NULL_ECHO_TIMEOUT_S)
            if not self.lockstep:
                clock.wait()
            if self.rig_state == RIG_FAULT and request != REQ_RESET and not (request is None and self.reset_rig):
                return sf.Verdict(sf.STOP, "rig_fault",
                                  f"rig is in FAULT ({FAULT_NAMES.get(self.rig_first_fault)}) "
                                  f"while {what}; reset the rig first (rths run --reset-rig)")
        return None

    def _answered(self) -> bool:
        """The rig's status and session are known, and it answers (or belongs to another session)."""
        return self.rig_status_ns is not None and self.session.seen and (
            self.fb_ns is not None or self.session.owned_by_other)

    def _connect_and_arm(self) -> sf.Verdict | None:
        t = self.cfg.safety.arm_timeout_s
        v = self._idle_cycles(self._answered, t, None, "answer (no RIG_Feedback/RIG_Status/RIG_Session)")
        if v is not None:
            return v
        if self.rig_state == RIG_FAULT and self.reset_rig:
            v = self._idle_cycles(lambda: self.rig_state == RIG_OFF and not self.session.owned_by_other, t,
                                  REQ_RESET, "reset its fault")
            if v is not None:
                return v
        refused = self.session.check_before_arm(RIG_STATE_NAMES.get(self.rig_state, str(self.rig_state)))
        if refused is not None and self.rig_state != RIG_FAULT:  # FAULT: the reset advice below
            return sf.Verdict(sf.STOP, *refused)
        if self.rig_state == RIG_RUNNING:  # left running by someone else: bring it to ARMED first
            v = self._idle_cycles(lambda: self.rig_state == RIG_ARMED, t, REQ_HOLD, "hold")
            if v is not None:
                return v
        if self.rig_state == RIG_OFF:
            v = self._idle_cycles(lambda: self.rig_state == RIG_ARMED, t, REQ_ARM, "arm")
            if v is not None:
                return v
        self._set_state(sf.ARMED)
        return self._idle_cycles(lambda: self.rig_state == RIG_RUNNING, t, REQ_RUN, "start running")

    def _ramp_out_unrecorded(self, from_m: float, home_m: float, n: int) -> sf.Verdict:
        """The run folder stopped taking writes (disk full, I/O error): ramp out to the start position
        as at the end of a test, under the same checks, then stop with ``write_error``; the folder keeps
        what was written before (the files are appended chunk by chunk)."""
        err = self.run.write_error
        why = getattr(err, "strerror", None) or str(err)
        log.error("cannot write the run folder %s (%s): ramping out", self.run.path, why)
        self._set_state(sf.RAMP_OUT, reason="write_error")
        for j in range(n):
            target = from_m + (home_m - from_m) * (0.5 - 0.5 * math.cos(math.pi * (j + 1) / n))
            verdict = self._one_cycle(sf.RAMP_OUT, j, target)
            if verdict is not None:
                return verdict
        return sf.Verdict(sf.STOP, "write_error",
                          f"cannot write the run folder {self.run.path} ({why}) at cycle {self.cycle}: ramped "
                          f"out to the start position; the folder keeps the {self.run.telemetry.total} "
                          f"telemetry rows written before")

    def _finish(self) -> None:
        self._set_state(sf.DONE)
        self._release(REQ_HOLD)
        self._release(REQ_STOP)

    def _abort(self, verdict: sf.Verdict) -> None:
        log.error("ABORT: %s", verdict.detail or verdict.reason)
        self._set_state(sf.ABORT, reason=verdict.reason, detail=verdict.detail)
        alive = self.fb_ns is not None and (time.perf_counter_ns() - self.fb_ns) * 1e-9 < 0.05
        if alive and verdict.reason not in ("rig_fault", "feedback_timeout", "non_finite") \
                and math.isfinite(self.fb_disp_m):
            self._hold(self.fb_disp_m)
        self._release(REQ_HOLD)
        self._release(REQ_STOP)

    def _hold(self, hold_at_m: float) -> None:
        """Graded stop: hold ``hold_at_m`` under closed-loop control for ``hold_s``, then valve null.

        Every cycle of the hold goes through the same safety checks as the test's own cycles (feedback
        fresh and in time, finite, displacement and force limits, the E2E error rate, the rig's state,
        and the hold's own tracking: the measured position against the position held). Any STOP
        verdict cuts to valve null at once: the abort may have been caused by the measurement itself
        (a force limit, a corrupted stream), and a closed loop on a bad measurement is what must not go on.
        """
        clock = DeadlineClock(self.dt_s)
        clock.start()
        for _ in range(int(round(self.cfg.safety.hold_s / self.dt_s))):
            if not self.lockstep:
                self._drain()
                clock.wait()
            x, f_n = self.fb_disp_m, self.fb_force_n
            fresh = self.fb_new or self.lockstep  # lockstep: the reply to the last command, waited for
            self.fb_new = False
            age_s = 0.0 if self.lockstep or self.fb_ns is None else (time.perf_counter_ns() - self.fb_ns) * 1e-9
            valve = self.law.step(hold_at_m, x, f_n) if math.isfinite(x) else 0.0
            verdict = self.safety.check(
                cycle=self.cycle, feedback_new=fresh, feedback_age_s=age_s, measured_m=x, force_n=f_n,
                target_m=hold_at_m, command_m=hold_at_m, valve_v=valve, late=False, tracking=True,
                rig_fault=FAULT_NAMES.get(self.rig_first_fault, "?") if self.rig_state == RIG_FAULT else None)
            if verdict is not None and verdict.level == sf.STOP:
                log.error("abort hold cut to valve null: %s", verdict.detail)
                self._event("hold_cut", reason=verdict.reason, detail=verdict.detail)
                return
            self._cycle_io(valve, active=True)
            if self.lockstep and not self.fb_new:
                self._event("hold_cut", reason="feedback_timeout", detail="no reply in lockstep during the hold")
                return

    def _release(self, request: int) -> None:
        """Valve null and a rig request, a few periods of null commands so the rig sees both."""
        clock = DeadlineClock(self.dt_s)
        clock.start()
        for i in range(20):
            if i % 5 == 0:
                self._send("RTHS_Control", self.session.control(request))
            if not self.lockstep:
                self._drain()
            try:
                self._cycle_io(0.0, active=False, echo_timeout_s=NULL_ECHO_TIMEOUT_S)
            except Exception:  # noqa: BLE001 - a dead bus must not stop the shutdown sequence
                break
            if not self.lockstep:
                clock.wait()
