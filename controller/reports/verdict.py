"""The verdict a report leads with: each case's final state and why, whether its figures are valid,
what the machine check said, and what to do next.

Pure logic over a loaded :class:`~controller.reports.run_folder.RunData` (no I/O). The abort reasons
are the safety monitor's (:mod:`controller.runtime.safety`); which of them the machine caused is its
:func:`~controller.runtime.safety.machine_caused_abort`, the classifier behind every "run it again".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.reports.run_folder import RunData
from controller.runtime.safety import STATES, machine_caused_abort

__all__ = ["CaseVerdict", "case_verdict", "machine_line", "overall_line", "REASONS"]

RUNNING_CODE = STATES.index("RUNNING")
MACHINE_NEXT = ("the machine caused it, not the test: run it again on a quieter machine (close other "
                "programs; `rths check` says whether this one holds the rate)")

#: abort reason -> (why, what to do next)
REASONS: dict[str, tuple[str, str]] = {
    "interrupted": ("stopped by the operator (Ctrl-C or the monitor's STOP), through the graded ramp-out",
                    "run it again to its end for figures of the whole test"),
    "feedback_timeout": ("the rig's feedback stopped arriving in time", MACHINE_NEXT),
    "overrun_streak": ("the loop missed its deadline too many cycles in a row", MACHINE_NEXT),
    "rig_not_ready": ("the rig did not become ready (not running, or armed by another session)",
                      "start the rig (`rig-sim run`) or release it from the other session, then run again"),
    "rig_fault": ("the rig reported FAULT", "see the rig's fault in the events; remove its cause (limits, "
                  "supply pressure, sensor) and reset the rig before running again"),
    "tracking_error": ("the tracking error passed the test's limit: the actuator no longer followed the "
                       "target (a diverging test, or a target it cannot reach)",
                       "check the compensation and loop gains or lower the target; a compensated case that "
                       "diverges is a compensator problem (docs/osi.md)"),
    "non_finite": ("a value in the loop became NaN or infinite",
                   "a diverged model or a bug: keep the run folder and report it"),
    "displacement_limit": ("the measured displacement passed the test's limit",
                           "lower the target amplitude, or check the specimen and the limits in the test file"),
    "force_limit": ("the measured force passed the test's limit",
                    "lower the target amplitude, or check the specimen and the limits in the test file"),
    "e2e_error_rate": ("too many CAN frames failed their end-to-end checks (CRC, counter)",
                       "check the bus (cabling, termination, bitrate) or the fault injection of the rig"),
}


@dataclass(frozen=True)
class CaseVerdict:
    state: str          # DONE, ABORT, or "killed" (no metrics.json)
    why: str
    figures: str        # "valid", "partial" or "none"
    figures_text: str
    next_step: str

    @property
    def ok(self) -> bool:
        return self.state == "DONE" and self.figures == "valid"


def _running_s(run: RunData) -> float:
    state = run.column("state")
    if state is not None:
        return float(np.count_nonzero(state == RUNNING_CODE)) * run.dt_s
    cycles = run.metrics.get("running_cycles")
    return float(cycles) * run.dt_s if isinstance(cycles, (int, float)) else 0.0


def _planned_s(run: RunData) -> float | None:
    target = run.config.get("target") or {}
    d = target.get("duration_s")
    return float(d) if isinstance(d, (int, float)) else None


def _figures(run: RunData, complete: bool) -> tuple[str, str]:
    ran_s = _running_s(run)
    if ran_s <= 0.0:
        return "none", "none: the test stopped before RUNNING, so there is nothing to score"
    rths = run.metrics.get("rths") or {}
    frac = rths.get("completed_fraction")
    if isinstance(frac, (int, float)) and frac < 1.0:
        complete = False
    if complete:
        return "valid", f"valid: J values over the whole test ({ran_s:.1f} s of RUNNING)"
    planned = _planned_s(run)
    of = (f" of the record's integration steps ({100 * frac:.0f} %)" if isinstance(frac, (int, float))
          else f" of {planned:.1f} s" if planned else "")
    return "partial", (f"partial: the J values cover only the {ran_s:.1f} s that ran{of}; they are not "
                       "the test's figures")


def case_verdict(run: RunData) -> CaseVerdict:
    """The verdict on one run folder (finished, aborted, or killed)."""
    m = run.metrics
    if not run.finished:
        figures, text = _figures(run, complete=False)
        if figures == "partial":
            text += " (rebuilt from the telemetry that was written)"
        return CaseVerdict("killed", "the run was killed or crashed: metrics.json was never written", figures,
                           text, "find why the process ended (its terminal, events.jsonl), then run again")
    state = run.final_state
    reason = m.get("abort_reason")
    if state == "DONE":
        figures, text = _figures(run, complete=True)
        tracking = m.get("tracking") or {}
        j2, floor = tracking.get("J2_pct"), tracking.get("J2_noise_floor_pct")
        nxt = "nothing to fix in the run: judge the result by J2" + (
            f" ({j2:.2f} %)" if isinstance(j2, (int, float)) else "") + (
            f" beside its noise floor ({floor:.2f} %)" if isinstance(floor, (int, float)) else "")
        return CaseVerdict(state, "ran to the end of its target", figures, text, nxt)
    why, nxt = REASONS.get(str(reason), (f"aborted: {reason}", "see the abort detail and the events below"))
    detail = str(m.get("abort_detail") or "")
    first_fault = m.get("rig_first_fault")
    if reason == "rig_fault" and first_fault:
        if str(first_fault) not in detail:
            why += f" ({first_fault})"
        if machine_caused_abort(m):
            nxt = MACHINE_NEXT
    if reason in REASONS:
        why += f" (abort reason: {reason}" + (f": {detail})" if detail else ")")
    elif detail:
        why += f" — {detail}"
    figures, text = _figures(run, complete=False)
    return CaseVerdict(str(state), why, figures, text, nxt)


def machine_line(run: RunData | None) -> str:
    """What the machine check said (run.json ``machine.verdict``), or why there was none."""
    if run is None:
        return "machine check: none recorded"
    verdict = (run.run_info.get("machine") or {}).get("verdict") or {}
    clock = str((run.config.get("test") or {}).get("clock") or run.metrics.get("clock") or "")
    if verdict:
        reasons = verdict.get("reasons") or []
        return f"machine check: {verdict.get('headline', '?')}" + (": " + "; ".join(reasons) if reasons else "")
    if clock == "lockstep":
        return ("machine check: not needed (lockstep clock: the loop waits for the rig, no deadline can be "
                "missed; its timing figures are not real-time figures)")
    return "machine check: not run (`rths check` measures this machine)"


def overall_line(verdicts: list[CaseVerdict]) -> str:
    done = sum(v.state == "DONE" for v in verdicts)
    valid = sum(v.figures == "valid" for v in verdicts)
    n = len(verdicts)
    if n == 1:
        v = verdicts[0]
        return f"{v.state}: " + ("every J value below covers the whole test" if v.ok else v.figures_text)
    if done == n and valid == n:
        return f"{n} of {n} DONE: every J value below covers the whole test"
    return (f"{done} of {n} DONE, figures valid for {valid} of {n}: the cases below that are not DONE have "
            "partial or no figures")
