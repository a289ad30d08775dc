"""The machine probe: the loop's real per-cycle work at the test's rate for a few seconds, nothing moves.

:func:`run_probe` builds what a test's loop builds — the wire codec (:class:`~rths_common.link.codec.Link`),
the target source (the numerical substructure of a hybrid test), the configured compensator and
control law, the safety monitor, a run folder in a throwaway temporary directory — enters the same
real-time setup as the loop (:func:`rths_common.realtime.enter_realtime`), and runs, on a
:class:`~controller.runtime.timing.DeadlineClock`, one cycle per period as ``ControlLoop._one_cycle`` does:
classify a ``RIG_Feedback`` frame, target, compensate, control, safety checks, encode an
``RTHS_Command``, log both frames and one telemetry row. No bus is opened: feedback frames are
pre-encoded by a rig-side Link, the measurement comes from a first-order stand-in of the actuator,
the encoded command goes nowhere.

:func:`machine_check` adds the kernel facts (:mod:`controller.commands.machine`) and the verdict
(:mod:`controller.commands.machine_verdict`).
"""
from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.commands import machine as mc
from controller.commands import machine_verdict as mv
from controller.reports.numbers import percentiles
from controller.runtime.timing import DeadlineClock
from rths_common import jit
from rths_common.errors import ConfigError
from rths_common.link.session import TICK_MODULO
from rths_common.realtime import enter_realtime, leave_realtime, not_requested

__all__ = ["run_probe", "machine_check", "MachineCheck", "DEFAULT_PROBE_S"]

DEFAULT_PROBE_S = 2.0
STAND_IN_LAG_S = 0.014  # the default rig's lag at Kp 8 (DESIGN §4): keeps the compensator's input plausible
FEEDBACK_POOL = 1024    # pre-encoded feedback frames, reused in turn (a multiple of the 16 E2E counters)


def _pct(values_ns: np.ndarray) -> dict[str, float]:
    return percentiles(values_ns.astype(float) * 1e-3)


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for late in mask.tolist():
        run = run + 1 if late else 0
        best = max(best, run)
    return best


def run_probe(cfg, base_dir: Path | None = None, *, duration_s: float = DEFAULT_PROBE_S, realtime: bool = True,
              cpu: int | None = None, dbc: str | None = None) -> mv.ProbeResult:
    """Run the per-cycle work of test ``cfg`` for ``duration_s`` at its rate; return what was measured.

    ``realtime`` asks for the loop's real-time setup (SCHED_FIFO, pinning to ``cpu`` or the
    controller's default CPU, mlockall, ...) for the probe and leaves it afterwards.
    """
    from controller.commands.runner import build_source
    from controller.compensation import create as create_compensator
    from controller.control.law import DIAGNOSTIC_KEYS as LAW_KEYS
    from controller.control.law import DisplacementLaw
    from controller.runtime.safety import RUNNING, STATE_CODE, SafetyMonitor
    from controller.runtime.telemetry import RunFolder
    from rths_common.link.codec import Link, load_database

    if not 0 < duration_s <= 600:
        raise ConfigError(f"expected 0 < probe duration <= 600 s, got {duration_s:g}", key="probe duration")
    rate_hz = float(cfg.test.rate_hz)
    dt = 1.0 / rate_hz
    n = max(int(round(duration_s * rate_hz)), 1)
    db = load_database(dbc)
    link, rig = Link("RTHS", db), Link("RIG", db)
    pool = -(-min(n, FEEDBACK_POOL) // 16) * 16
    frames = [rig.encode("RIG_Feedback", {"command_counter_echo": i % 16, "disp_m": 1e-3 * math.sin(i * 0.01),
                                          "force_n": 100.0 * math.sin(i * 0.01)}) for i in range(pool)]
    source = build_source(cfg, base_dir)
    comp = create_compensator(cfg.compensation.name, dt, cfg.compensation.params)
    law = DisplacementLaw(cfg.control, dt)
    safety = SafetyMonitor(cfg.safety, dt)
    law_keys, comp_keys = tuple(LAW_KEYS), tuple(comp.DIAGNOSTIC_KEYS)
    late_ns = int(cfg.safety.late_fraction * dt * 1e9)
    running = STATE_CODE[RUNNING]
    alpha = dt / STAND_IN_LAG_S
    lateness = np.zeros(n, np.int64)
    compute = np.zeros(n, np.int64)
    workload = [f"classify RIG_Feedback + encode RTHS_Command ({len(db.messages)}-message DBC, E2E)",
                f"target: {type(source).__name__}" + (f" ({cfg.test.name})" if cfg.test.name else ""),
                f"compensator {cfg.compensation.name}", f"control law {cfg.control.law}", "safety checks",
                f"telemetry row ({len(law_keys) + len(comp_keys)} diagnostics) + 2 frame records"]
    with tempfile.TemporaryDirectory(prefix="rths_probe_") as tmp:
        run = RunFolder(Path(tmp), [f"law_{k}" for k in law_keys] + [f"comp_{k}" for k in comp_keys],
                        cfg.output.chunk_cycles)
        setup = enter_realtime(role="probe", cpu=cpu) if realtime else not_requested("probe", "--no-rt")
        try:
            clock = DeadlineClock(dt, spin_margin_s=cfg.test.spin_share * dt)
            before = mc.read_cpu_times()
            cpu0, wall0 = time.thread_time(), time.perf_counter()
            clock_ns = time.perf_counter_ns
            x_m, f_n, j, last_start = 0.0, 0.0, 0, None
            clock.start()
            for k in range(n):
                late = clock.wait()
                t0 = clock_ns()
                period_ns = 0 if last_start is None else t0 - last_start
                last_start = t0
                t_s = k * dt
                frame = frames[k % pool]
                run.frame(t_s, frame, rx=True)
                rx = link.classify(frame, t0)
                fb_new = rx.usable
                if j >= source.n_cycles:  # a short target: start it again
                    if hasattr(source, "reset"):
                        source.reset()
                    j = 0
                target = source.target_m(j)
                command = comp.step(target, x_m)
                valve = law.step(command, x_m, f_n)
                safety.check(cycle=k, feedback_new=fb_new, feedback_age_s=dt, measured_m=x_m, force_n=f_n,
                             target_m=target, command_m=command, valve_v=valve, late=late > late_ns,
                             tracking=True, rig_fault=None)
                msg = link.encode("RTHS_Command", {"command_mode": 1, "valve_cmd_v": max(-10.0, min(10.0, valve)),
                                                   "cycle_count": k % TICK_MODULO, "session_id": 0})
                run.frame(t_s, msg, rx=False)
                source.feedback(j, x_m, f_n)
                ld, cd = law.diagnostics(), comp.diagnostics()
                run.telemetry.append((k, t_s, running, target, command, x_m, f_n, valve, dt, fb_new,
                                      period_ns * 1e-3, late * 1e-3, 2, (clock_ns() - t0) * 1e-3,
                                      *[ld[key] for key in law_keys], *[cd[key] for key in comp_keys]))
                j += 1
                if math.isfinite(command):
                    x_m += (command - x_m) * alpha  # the actuator stand-in (no force: free specimen)
                compute[k] = clock_ns() - t0
                lateness[k] = late
            wall_s = time.perf_counter() - wall0
            cpu_s = time.thread_time() - cpu0
            after = mc.read_cpu_times()
            skipped = clock.skipped
        finally:
            if realtime:
                leave_realtime()
            run.close()
    late_mask = lateness > late_ns
    return mv.ProbeResult(
        rate_hz=rate_hz, duration_s=duration_s, cycles=n, lateness_us=_pct(lateness), compute_us=_pct(compute),
        late_cycles=int(late_mask.sum()), late_over_half_period=int((lateness > 0.5 * dt * 1e9).sum()),
        longest_late_run=_longest_run(late_mask), missed_deadlines=int(skipped),
        cpu_share=cpu_s / wall_s if wall_s > 0 else 0.0, late_fraction=float(cfg.safety.late_fraction),
        overrun_streak=int(cfg.safety.overrun_streak), spin_margin_us=clock.spin_margin_ns * 1e-3,
        steal_pct=mc.steal_pct(before, after) if before and after else None,
        realtime=setup.as_dict(), workload=workload)


@dataclass
class MachineCheck:
    """Facts, optionally a probe and its verdict, optionally the speed calibration."""

    facts: mc.MachineFacts
    probe: mv.ProbeResult | None = None
    verdict: mv.MachineVerdict | None = None
    calibration: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"facts": self.facts.as_dict(), "probe": self.probe.as_dict() if self.probe else None,
                "verdict": self.verdict.as_dict() if self.verdict else None, "calibration": self.calibration}

    def lines(self) -> list[str]:
        """What ``rths check`` and ``rths demo`` print."""
        out = mc.format_facts(self.facts)
        out.append(f"numerical kernels: {jit.status()}")
        if self.calibration:
            out.append(mc.calibration_line(self.calibration))
        if self.probe:
            out.append(self.probe.realtime.get("summary", ""))
            out.append(mv.format_probe(self.probe))
        if self.verdict:
            out += mv.format_verdict(self.verdict)
        return [line for line in out if line]


def machine_check(cfg=None, base_dir: Path | None = None, *, probe: bool = True,
                  duration_s: float = DEFAULT_PROBE_S, realtime: bool = True, cpu: int | None = None,
                  calibrate: bool = False, dbc: str | None = None) -> MachineCheck:
    """The facts, and with ``probe`` (needs ``cfg``) the probe of ``cfg``'s loop and its verdict."""
    result = MachineCheck(facts=mc.read_facts())
    if calibrate:
        result.calibration = mc.calibrate()
    if probe:
        if cfg is None:
            raise ValueError("machine_check(probe=True) needs the test configuration to probe")
        result.probe = run_probe(cfg, base_dir, duration_s=duration_s, realtime=realtime, cpu=cpu, dbc=dbc)
        result.verdict = mv.judge(result.probe, result.facts)
    return result
