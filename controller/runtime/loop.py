"""The fixed-rate controller loop: read -> check -> target -> compensate -> control -> send -> record.

One cycle, in this order, on an absolute-deadline clock (DESIGN §5):

1. read feedback (realtime: drain the bus and take the newest usable frame; lockstep: the reply to the
   previous command, waited for with a timeout);
2. safety checks (freshness, E2E error rate, limits, tracking error, non-finite values, rig FAULT,
   overrun streaks);
3. target (the tracking signal, or the numerical substructure in a hybrid test);
4. compensation: target -> control displacement;
5. displacement control (PID / MCS + PID / direct) -> valve volts, saturated;
6. send the command frame; 7. record the cycle into telemetry.

The numerical cores always get the nominal period; measured periods go to telemetry only.
"""
from __future__ import annotations

import logging
import math
import operator
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import can
import numpy as np

from controller.compensation import create as create_compensator
from controller.config.testdef import TestConfig
from controller.control.law import DIAGNOSTIC_KEYS as LAW_DIAGNOSTIC_KEYS
from controller.control.law import DisplacementLaw
from controller.runtime import safety as sf
from controller.runtime.faultinject import CycleInjector, faults_from_tables
from controller.runtime.loop_idle import IdlePhases
from controller.runtime.rig_values import FAULT_NAMES, RIG_FAULT, RIG_STATE_NAMES
from controller.runtime.session import ControllerSession
from controller.runtime.telemetry import RunFolder
from controller.runtime.timing import DeadlineClock
from rths_common.link import codec

log = logging.getLogger(__name__)

BAD_FEEDBACK = frozenset((codec.CRC_ERROR, codec.COUNTER_REPEAT, codec.WRONG_LENGTH, codec.OUT_OF_RANGE))
# A run that stalls this often has more to say than its stall events: the rest are only counted.
MAX_STALL_EVENTS = 1000


class TargetSource(Protocol):
    """What the loop follows during RUNNING: a tracking signal or a numerical substructure."""

    n_cycles: int

    def target_m(self, k: int) -> float:
        """Target displacement of RUNNING cycle ``k`` (called once per cycle, in order)."""

    def feedback(self, k: int, measured_m: float, force_n: float) -> None:
        """The measurement of cycle ``k`` (a hybrid test feeds the force into its integrator)."""


class ArrayTarget:
    """A precomputed target (tracking tests)."""

    def __init__(self, samples_m: np.ndarray):
        self.samples = np.ascontiguousarray(samples_m, dtype=float)
        self.n_cycles = len(self.samples)
        self._list = self.samples.tolist()  # float indexing without numpy scalars on the hot path

    def target_m(self, k: int) -> float:
        return self._list[k]

    def feedback(self, k: int, measured_m: float, force_n: float) -> None:
        pass


@dataclass
class LoopResult:
    final_state: str
    abort_reason: str | None
    abort_detail: str
    cycles: int
    running_slice: tuple[int, int]
    rig_first_fault: str | None
    indications: dict[str, int]
    realtime_notes: tuple[str, ...] = ()
    events: list[dict[str, Any]] = field(default_factory=list)
    stalls: int = 0                       # cycles that started more than a period late
    missed_cycles: int = 0                # the deadlines they skipped
    injection: dict[str, Any] | None = None  # what the fault injector did (None: nothing injected)


def _values_getter(keys: tuple[str, ...]) -> Callable[[dict], tuple]:
    """``get(d) -> tuple``: the values of ``keys`` in ``d``, in that order (one C call per dict)."""
    if len(keys) > 1:
        return operator.itemgetter(*keys)
    if keys:
        key = keys[0]
        return lambda d: (d[key],)
    return lambda d: ()


def _cosine_ramp(start_m: float, end_m: float, j: int, n: int) -> float:
    """Sample j (0..n-1) of a raised-cosine ramp that reaches ``end_m`` at the last sample."""
    s = 0.5 - 0.5 * math.cos(math.pi * (j + 1) / n)
    return start_m + (end_m - start_m) * s


class ControlLoop(IdlePhases):
    """Runs one test on an open bus and writes it into a run folder."""

    def __init__(self, bus: can.BusABC, link: codec.Link, cfg: TestConfig, source: TargetSource,
                 run: RunFolder, *, progress: Callable[[dict], None] | None = None, stop=None,
                 reset_rig: bool = False, monitor=None):
        self.bus = bus
        self.link = link
        self.cfg = cfg
        self.source = source
        self.run = run
        self.progress = progress
        self.stop = stop
        self.monitor = monitor  # controller.monitor.publisher.MonitorPublisher: gets each record, never waits
        self.reset_rig = reset_rig
        self.dt_s = 1.0 / cfg.test.rate_hz
        self.lockstep = cfg.test.clock == "lockstep"
        self.law = DisplacementLaw(cfg.control, self.dt_s)
        self.comp = create_compensator(cfg.compensation.name, self.dt_s, cfg.compensation.params)
        passed = self.comp.stale_cycles_passed()
        self._stale_is_missing = passed is not None
        self._stale_passed = int(passed) if passed is not None else 0
        self._stale_run = 0  # RUNNING cycles in a row without a new sample
        self._echo_wait_s = float(cfg.test.echo_wait_s)
        self.safety = sf.SafetyMonitor(cfg.safety, self.dt_s)
        self._law_keys = tuple(LAW_DIAGNOSTIC_KEYS)  # the run folder schema uses the same order
        self._comp_keys = tuple(self.comp.DIAGNOSTIC_KEYS)
        self._law_values = _values_getter(self._law_keys)
        self._comp_values = _values_getter(self._comp_keys)
        # the frames of every cycle, without a dict on the way (same frames, classes and counters)
        self._read_feedback = link.reader("RIG_Feedback", ("disp_m", "force_n", "command_counter_echo"))
        self._encode_command = link.encoder("RTHS_Command", ("command_mode", "valve_cmd_v", "cycle_count",
                                                             "session_id"))
        self.session = ControllerSession(link.db)  # nonce, the rig's RIG_Session, ticks (runtime/session.py)
        # the measurement as last received
        self.fb_disp_m = math.nan
        self.fb_force_n = math.nan
        self.fb_ns: int | None = None
        self.fb_counter_echo: int | None = None
        self.fb_new = False
        self.rig_state = -1
        self.rig_first_fault = 0
        self.rig_status_ns: int | None = None
        self.hydraulics: dict[str, float] = {}
        self.state = sf.IDLE
        self.cycle = 0
        self._t0_ns = time.perf_counter_ns()
        self._last_start_ns: int | None = None
        self._events: list[dict[str, Any]] = []
        self._cmd_counter = 0
        # Stalls: a cycle that starts more than a period late skips deadlines (DeadlineClock). The
        # command's cycle_count is the controller's clock tick, cycle + the deadlines skipped so far,
        # so that a lockstep rig integrates the gap; the test itself pauses (the target and the
        # numerical substructure advance per executed cycle). The cycle after the one that resumed
        # reads the first measurement taken after the gap: the adaptive parts are told then.
        self._period_ns = int(round(self.dt_s * 1e9))
        self._missed_ticks = 0
        self._gap_pending = False
        self.stalls = 0
        faults = faults_from_tables(cfg.faults, "test definition")
        self._inject = CycleInjector(faults, self.dt_s, cfg.test.seed) if faults else None
        for f in faults:
            log.info("fault injection: %s", f.describe())

    # ----------------------------------------------------------------- frames
    def _now_s(self, ns: int) -> float:
        return (ns - self._t0_ns) * 1e-9

    def _send(self, name: str, values: dict) -> None:
        self._put(self.link.encode(name, values), name == "RTHS_Command")

    def _put(self, msg: can.Message, command: bool) -> None:
        now = time.perf_counter_ns()
        try:
            self.bus.send(msg)
        except can.CanError as err:
            log.warning("send failed: %s", err)
        self.run.frame((now - self._t0_ns) * 1e-9, msg, False)
        if command:
            self._cmd_counter = msg.data[1] & 0x0F

    def _take(self, frame: can.Message) -> None:
        now = time.perf_counter_ns()
        self.run.frame((now - self._t0_ns) * 1e-9, frame, True)
        fb = self._read_feedback(frame, now)
        if fb is not None:  # RIG_Feedback, classified: its values, or the class of a frame not used
            if fb.__class__ is tuple:
                self.safety.note_frame(False)
                self.fb_disp_m, self.fb_force_n, echo = fb
                self.fb_ns = now
                self.fb_counter_echo = int(echo)
                self.fb_new = True
            else:
                self.safety.note_frame(fb in BAD_FEEDBACK)
            return
        rx = self.link.classify(frame, now)
        if rx.name == "RIG_Feedback":
            self.safety.note_frame(rx.kind in BAD_FEEDBACK)
            if rx.usable:
                v = rx.values
                self.fb_disp_m = v["disp_m"]
                self.fb_force_n = v["force_n"]
                self.fb_ns = now
                self.fb_counter_echo = int(v["command_counter_echo"])
                self.fb_new = True
        elif rx.name == "RIG_Status" and rx.usable:
            state = int(rx.values["rig_state"])
            if state != self.rig_state:
                self._event("rig_state", rig_state=RIG_STATE_NAMES.get(state, str(state)),
                            first_fault=FAULT_NAMES.get(int(rx.values["first_fault"])))
            self.rig_state = state
            self.rig_first_fault = int(rx.values["first_fault"])
            self.rig_status_ns = now
        elif rx.name == "RIG_Hydraulics" and rx.usable:
            self.hydraulics = rx.values
        elif rx.name == "RIG_Session" and rx.usable:
            self.session.note(rx.values)

    def _drain(self) -> None:
        recv = self.bus.recv
        while True:
            frame = recv(timeout=0.0)
            if frame is None:
                return
            self._take(frame)

    def _wait_echo(self, timeout_s: float) -> bool:
        """Receive until the feedback answering the last command arrives or ``timeout_s`` is over.

        Lockstep waits for every echo; real time waits up to ``[test] echo_wait_s`` for a late one."""
        deadline = time.perf_counter_ns() + int(timeout_s * 1e9)
        while True:
            left = deadline - time.perf_counter_ns()
            if left <= 0:
                return False
            frame = self.bus.recv(timeout=left * 1e-9)
            if frame is None:
                continue  # a bus may return early without a frame: the deadline decides
            self._take(frame)
            if self.fb_new and self.fb_counter_echo == self._cmd_counter:
                return True

    def _event(self, kind: str, **fields: Any) -> None:
        rec = {"t_s": round(self._now_s(time.perf_counter_ns()), 6), "cycle": self.cycle, "kind": kind,
               **fields}
        self._events.append(rec)
        self.run.event(kind, **{k: v for k, v in rec.items() if k != "kind"})

    def _set_state(self, state: str, **why: Any) -> None:
        if state != self.state:
            log.info("state %s -> %s %s", self.state, state, why or "")
            self._event("state", state=state, previous=self.state, **why)
            self.state = state

    # ----------------------------------------------------------------- phases
    def execute(self) -> LoopResult:
        """Connect, arm, ramp in, run, ramp out (or abort); returns what happened."""
        abort: sf.Verdict | None = None
        running = (0, 0)
        try:
            abort = self._connect_and_arm()
            if abort is None:
                abort, running = self._run_phases()
        except KeyboardInterrupt:
            abort = sf.Verdict(sf.STOP, "interrupted", "operator interrupt")
        if abort is not None:
            self._abort(abort)
        else:
            self._finish()
        self.run.flush()
        return LoopResult(
            final_state=self.state, abort_reason=abort.reason if abort else None,
            abort_detail=abort.detail if abort else "", cycles=self.cycle, running_slice=running,
            rig_first_fault=FAULT_NAMES.get(self.rig_first_fault), indications=dict(self.safety.indications),
            events=self._events, stalls=self.stalls, missed_cycles=self._missed_ticks,
            injection=self._inject.summary() if self._inject is not None else None)

    def _cycle_io(self, valve_v: float, active: bool, echo_timeout_s: float | None = None) -> None:
        """Send this cycle's command; in lockstep also wait for its reply (``echo_timeout_s``, default
        ``feedback_timeout_s * 200`` of wall time: a lockstep rig may be slow)."""
        session = self.session
        self._put(self._encode_command(1 if active else 0, max(-10.0, min(10.0, valve_v)),
                                       session.tick(self.cycle + self._missed_ticks), session.tag), True)
        if self.lockstep:
            self.fb_new = False
            self._wait_echo(self.cfg.safety.feedback_timeout_s * 200 if echo_timeout_s is None
                            else echo_timeout_s)

    def _run_phases(self) -> tuple[sf.Verdict | None, tuple[int, int]]:
        c = self.cfg.safety
        n_in = int(round(c.ramp_in_s / self.dt_s))
        n_out = int(round(c.ramp_out_s / self.dt_s))
        n_run = self.source.n_cycles
        x_home = self.fb_disp_m
        first = self.source.target_m(0) if n_run else x_home
        self._first_target = first
        clock = DeadlineClock(self.dt_s, spin_margin_s=self.cfg.test.spin_share * self.dt_s)
        self._clock = clock
        clock.start()
        self._last_start_ns = None
        self._set_state(sf.RAMP_IN)
        run_start = run_end = 0
        # phase table: (state, cycles)
        phases = ((sf.RAMP_IN, n_in), (sf.RUNNING, n_run), (sf.RAMP_OUT, n_out))
        last_cmd = x_home
        for state, n in phases:
            self._set_state(state)
            if state == sf.RUNNING:
                run_start = self.cycle
            for j in range(n):
                if state == sf.RAMP_IN:
                    target = _cosine_ramp(x_home, first, j, n)
                elif state == sf.RUNNING:
                    target = None
                else:
                    target = _cosine_ramp(last_cmd, x_home, j, n)
                verdict = self._one_cycle(state, j, target)
                if verdict is None and state != sf.RAMP_OUT and self.run.write_error is not None:
                    verdict = self._ramp_out_unrecorded(self._last_target, x_home, n_out)  # disk full
                if verdict is not None:
                    return verdict, (run_start, self.cycle if state == sf.RUNNING else run_end)
                if state == sf.RUNNING:
                    last_cmd = self._last_target
            if state == sf.RUNNING:
                run_end = self.cycle
        return None, (run_start, run_end)

    def _one_cycle(self, state: str, j: int, fixed_target: float | None) -> sf.Verdict | None:
        """One controller period. ``fixed_target`` is the ramp set-point (None: follow the source)."""
        if self.stop is not None and self.stop.is_set():
            return sf.Verdict(sf.STOP, "interrupted", "operator interrupt")
        running = state == sf.RUNNING
        inject = self._inject if running else None  # injected faults act on RUNNING cycles
        delay_s = 0.0 if inject is None else inject.delay_s(j)
        if self.lockstep:  # an injected lateness is not waited for; its skipped deadlines are counted
            lateness_ns = int(round(delay_s * 1e9))
            missed = lateness_ns // self._period_ns
        else:
            if delay_s > 0.0:  # start late: sleep past this cycle's deadline
                time.sleep(max(0, self._clock.time_left_ns()) * 1e-9 + delay_s)
            skipped = self._clock.skipped
            lateness_ns = self._clock.wait()
            missed = self._clock.skipped - skipped
        if self._gap_pending:  # this cycle reads the first measurement taken after a gap
            self._gap_pending = False
            self.law.interrupted()
        if missed:
            self._stalled(state, j, missed, lateness_ns, delay_s > 0.0)
        t_start = time.perf_counter_ns()
        period_ns = 0 if self._last_start_ns is None else t_start - self._last_start_ns
        self._last_start_ns = t_start
        # 1. read
        t_work = t_start  # compute time is counted from here (not the echo wait)
        if not self.lockstep:
            self._drain()
            if self._echo_wait_s > 0.0 and self.cycle > 0 and not (
                    self.fb_new and self.fb_counter_echo == self._cmd_counter):
                # the answer to the last command is late: a bounded wait beats an older sample
                self._wait_echo(self._echo_wait_s)
                t_work = time.perf_counter_ns()
        fb_new = self.fb_new
        self.fb_new = False
        x_m = self.fb_disp_m
        f_n = self.fb_force_n
        age_s = math.inf if self.fb_ns is None else (t_work - self.fb_ns) * 1e-9
        fresh = fb_new or self.lockstep  # lockstep: the reply to the last command, always waited for
        check_age_s = 0.0 if self.lockstep else age_s
        if inject is not None and inject.late_feedback:  # the sample as it would arrive, late or not
            x_m, f_n, fresh, age_cycles = inject.feedback(j, x_m, f_n, fresh)
            fb_new = fresh
            if self.lockstep:
                check_age_s = age_s = age_cycles * self.dt_s
        # 3.-5. target, compensation, control
        if running:
            target = self.source.target_m(j)
            self._stale_run = 0 if fresh else self._stale_run + 1
            missing = self._stale_is_missing and self._stale_run > self._stale_passed
            command = self.comp.step(target, math.nan if missing else x_m)
        else:
            target = fixed_target
            command = fixed_target
        self._last_target = target
        valve = self.law.step(command, x_m, f_n) if math.isfinite(x_m) else 0.0
        # 2. safety (after the numbers exist, so non-finite results are caught before sending)
        late = lateness_ns > self.cfg.safety.late_fraction * self._period_ns
        verdict = self.safety.check(
            cycle=self.cycle, feedback_new=fresh,
            feedback_age_s=check_age_s, measured_m=x_m, force_n=f_n,
            target_m=target, command_m=command, valve_v=valve, late=late, tracking=running,
            rig_fault=FAULT_NAMES.get(self.rig_first_fault, "?") if self.rig_state == RIG_FAULT else None)
        if verdict is not None and verdict.level == sf.STOP:
            self._record(state, target, command, x_m, f_n, 0.0, age_s, fb_new, period_ns, lateness_ns,
                         t_work)
            return verdict
        if verdict is not None and self.safety.indications.get(verdict.reason, 0) in (1, 10, 100, 1000):
            self._event("indication", reason=verdict.reason, detail=verdict.detail,
                        count=self.safety.indications[verdict.reason])
        # 6. send
        self._cycle_io(valve, active=True)
        if running:
            self.source.feedback(j, x_m, f_n)
        # 7. record
        self._record(state, target, command, x_m, f_n, valve, age_s, fb_new, period_ns, lateness_ns, t_work)
        if self.lockstep and not self.fb_new:
            return sf.Verdict(sf.STOP, "feedback_timeout", f"no reply to command {self.cycle - 1} in lockstep")
        if self.progress is not None and self.cycle % 100 == 0:
            self.progress({"state": state, "cycle": self.cycle, "t_s": self.cycle * self.dt_s,
                           "error_m": target - x_m})
        return None

    def _stalled(self, state: str, j: int, missed: int, lateness_ns: int, injected: bool) -> None:
        """This cycle starts ``missed`` deadlines late: the tick jumps, the next cycle is told."""
        self._missed_ticks += missed
        self._gap_pending = True
        self.stalls += 1
        if self.stalls <= MAX_STALL_EVENTS:
            self._event("stall", state=state, running_cycle=j if state == sf.RUNNING else None,
                        missed_cycles=missed, lateness_s=lateness_ns * 1e-9, injected=injected)
            if self.stalls == MAX_STALL_EVENTS:
                log.warning("%d stalls: further ones are counted, not recorded as events", self.stalls)

    def _record(self, state, target, command, x_m, f_n, valve, age_s, fb_new, period_ns, lateness_ns,
                t_work) -> None:
        # one tuple in telemetry.BASE_COLUMNS order, then law_* and comp_* diagnostics
        law = self._law_values(self.law.diagnostics())
        comp = self._comp_values(self.comp.diagnostics())
        compute_us = (time.perf_counter_ns() - t_work) * 1e-3
        cycle = self.cycle
        rec = (
            cycle, cycle * self.dt_s, sf.STATE_CODE[state], target, command, x_m, f_n, valve,
            age_s if age_s < 1e300 else -1.0, fb_new, period_ns * 1e-3, lateness_ns * 1e-3, self.rig_state,
            compute_us, *law, *comp)
        self.run.telemetry.append(rec)
        if self.monitor is not None:
            self.monitor.cycle(rec)
        self.cycle = cycle + 1

    # ----------------------------------------------------------------- endings
