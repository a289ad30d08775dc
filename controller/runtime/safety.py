"""The controller's safety state machine and its detectors (pure logic: no clock, no I/O).

States::

    IDLE -> ARMED -> RAMP_IN -> RUNNING -> RAMP_OUT -> DONE
       any fault -> ABORT (hold position, then valve null, then rig OFF), with the reason recorded

Detectors return a graded verdict, as lab controllers do: *indicate* (logged and counted, the test
goes on), *stop* (ABORT). Isolated misses (one late cycle, one lost frame) are ridden through; runs of
them are not.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # an annotation only: the classifier below is imported by light modules (demo)
    from controller.config.testdef import SafetySection

IDLE, ARMED, RAMP_IN, RUNNING, RAMP_OUT, DONE, ABORT = (
    "IDLE", "ARMED", "RAMP_IN", "RUNNING", "RAMP_OUT", "DONE", "ABORT")
STATES = (IDLE, ARMED, RAMP_IN, RUNNING, RAMP_OUT, DONE, ABORT)
STATE_CODE = {s: i for i, s in enumerate(STATES)}
INDICATE, STOP = "indicate", "stop"
# Aborts that say nothing about the test itself: the machine stalled a process (no feedback in time, a
# run of missed deadlines, a rig that did not answer at start), or the rig's watchdog saw the commands
# stop. The rig's limits (stroke, force, supply) are test outcomes, and so is every instability abort.
MACHINE_ABORT_REASONS = frozenset(("feedback_timeout", "overrun_streak", "rig_not_ready"))
MACHINE_RIG_FAULTS = frozenset(("WATCHDOG", "LOCKSTEP_TIMEOUT"))


def machine_caused_abort(run: Mapping[str, Any]) -> bool:
    """Whether a run (``metrics.json``'s ``abort_reason`` and ``rig_first_fault``) was aborted by the
    machine rather than by the test: the one classifier behind every "run it again" decision."""
    reason = run.get("abort_reason")
    if reason == "rig_fault":
        return run.get("rig_first_fault") in MACHINE_RIG_FAULTS
    return reason in MACHINE_ABORT_REASONS


@dataclass
class Verdict:
    level: str
    reason: str
    detail: str


@dataclass
class SafetyMonitor:
    """Per-cycle checks. Call :meth:`check` once per cycle with what the loop knows."""

    cfg: SafetySection
    dt_s: float
    indications: dict[str, int] = field(default_factory=dict)
    _window: list[int] = field(default_factory=list)
    _win_pos: int = 0
    _win_bad: int = 0
    _win_n: int = 0
    _late_streak: int = 0
    _fb_missing: int = 0

    def __post_init__(self) -> None:
        self._window = [0] * self.cfg.e2e_window_frames

    def note_frame(self, bad: bool) -> None:
        """Account one feedback frame (bad = CRC error, repeat, wrong length, out of range)."""
        w = self._window
        old = w[self._win_pos]
        w[self._win_pos] = 1 if bad else 0
        self._win_bad += w[self._win_pos] - old
        self._win_pos = (self._win_pos + 1) % len(w)
        self._win_n = min(self._win_n + 1, len(w))

    @property
    def e2e_error_rate(self) -> float:
        return self._win_bad / self._win_n if self._win_n else 0.0

    def check(self, *, cycle: int, feedback_new: bool, feedback_age_s: float, measured_m: float, force_n: float,
              target_m: float, command_m: float, valve_v: float, late: bool, tracking: bool,
              rig_fault: str | None) -> Verdict | None:
        """The most severe verdict of this cycle (None if all is well)."""
        c = self.cfg
        if rig_fault:
            return Verdict(STOP, "rig_fault", f"rig reports FAULT ({rig_fault}) at cycle {cycle}")
        # Counted in executed cycles, not wall time: a controller that was itself descheduled finds the
        # queued feedback when it resumes, whereas a dead rig leaves every following cycle empty.
        self._fb_missing = 0 if feedback_new else self._fb_missing + 1
        if self._fb_missing >= c.feedback_timeout_cycles:
            return Verdict(STOP, "feedback_timeout",
                           f"no new feedback for {self._fb_missing} cycles, limit {c.feedback_timeout_cycles} "
                           f"(cycle {cycle})")
        if feedback_age_s > c.feedback_timeout_s:
            return Verdict(STOP, "feedback_timeout",
                           f"expected feedback age <= {c.feedback_timeout_s * 1e3:g} ms, got "
                           f"{feedback_age_s * 1e3:.1f} ms (cycle {cycle})")
        isfinite = math.isfinite
        if not (isfinite(measured_m) and isfinite(force_n) and isfinite(target_m) and isfinite(command_m)
                and isfinite(valve_v)):
            for name, value in (("measured displacement", measured_m), ("measured force", force_n),
                                ("target", target_m), ("command", command_m), ("valve voltage", valve_v)):
                if not isfinite(value):
                    return Verdict(STOP, "non_finite", f"{name} is {value} at cycle {cycle}")
        if abs(measured_m) > c.max_disp_m:
            return Verdict(STOP, "displacement_limit",
                           f"expected |disp_m| <= {c.max_disp_m:g}, got {measured_m:.6g} (cycle {cycle})")
        if abs(force_n) > c.max_force_n:
            return Verdict(STOP, "force_limit",
                           f"expected |force_n| <= {c.max_force_n:g}, got {force_n:.6g} (cycle {cycle})")
        rate = self._win_bad / self._win_n if self._win_n else 0.0  # e2e_error_rate
        if self._win_n >= min(50, len(self._window)) and rate > c.e2e_stop_rate:
            return Verdict(STOP, "e2e_error_rate",
                           f"expected feedback error rate <= {c.e2e_stop_rate:.1%}, got {rate:.1%} over the "
                           f"last {self._win_n} frames (cycle {cycle})")
        self._late_streak = self._late_streak + 1 if late else 0
        if self._late_streak >= c.overrun_streak:
            return Verdict(STOP, "overrun_streak",
                           f"{self._late_streak} consecutive late cycles, limit {c.overrun_streak} "
                           f"(cycle {cycle})")
        err = abs(target_m - measured_m)
        if tracking and err > c.max_tracking_error_m:
            return Verdict(STOP, "tracking_error",
                           f"expected |target - measured| <= {c.max_tracking_error_m:g} m, got {err:.6g} "
                           f"(cycle {cycle})")
        if tracking and err > c.tracking_warn_m:
            return self._indicate("tracking_warn", f"tracking error {err * 1e3:.2f} mm at cycle {cycle}")
        if rate > c.e2e_warn_rate:
            return self._indicate("e2e_warn", f"feedback error rate {rate:.1%} at cycle {cycle}")
        if late:
            return self._indicate("late_cycle", f"late cycle {cycle}")
        return None

    def _indicate(self, reason: str, detail: str) -> Verdict:
        self.indications[reason] = self.indications.get(reason, 0) + 1
        return Verdict(INDICATE, reason, detail)
