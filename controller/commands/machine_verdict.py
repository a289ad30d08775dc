"""The verdict on a machine probe: OK / MARGINAL / CANNOT HOLD <rate>, with the reasons.

:func:`judge` takes what :func:`controller.commands.machine_probe.run_probe` measured (a :class:`ProbeResult`)
and the kernel facts (:class:`controller.commands.machine.MachineFacts`). The rules follow from the loop's
requirements and its safety settings; ``docs/machine.md`` derives each threshold. Pure logic, no I/O.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from controller.commands.machine import MachineFacts, preemption_line

__all__ = ["ProbeResult", "MachineVerdict", "judge", "abort_late_share", "OK", "MARGINAL", "CANNOT",
           "format_probe", "format_verdict"]

OK, MARGINAL, CANNOT = "OK", "MARGINAL", "CANNOT HOLD"


@dataclass
class ProbeResult:
    """What :func:`controller.commands.machine_probe.run_probe` measured (times in microseconds)."""

    rate_hz: float
    duration_s: float
    cycles: int
    lateness_us: dict[str, float]     # p50, p99, max
    compute_us: dict[str, float]      # p50, p99, max
    late_cycles: int                  # lateness > late_fraction x period (the loop's "missed cycles")
    late_over_half_period: int
    longest_late_run: int             # consecutive late cycles (the overrun detector's streak)
    missed_deadlines: int             # deadlines skipped because a cycle was more than a period late
    cpu_share: float                  # CPU time of the probing thread / wall time
    late_fraction: float              # of the test's [safety]
    overrun_streak: int               # of the test's [safety]
    spin_margin_us: float
    steal_pct: float | None = None
    realtime: dict[str, Any] = field(default_factory=dict)
    workload: list[str] = field(default_factory=list)

    @property
    def period_us(self) -> float:
        return 1e6 / self.rate_hz

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class MachineVerdict:
    level: str                         # OK, MARGINAL, CANNOT HOLD
    rate_hz: float
    reasons: list[str] = field(default_factory=list)   # why not OK (empty when OK)
    notes: list[str] = field(default_factory=list)     # facts worth knowing that do not change it

    @property
    def headline(self) -> str:
        return f"{CANNOT} {self.rate_hz:g} Hz" if self.level == CANNOT else self.level

    def as_dict(self) -> dict[str, Any]:
        return {"level": self.level, "headline": self.headline, "rate_hz": self.rate_hz,
                "reasons": list(self.reasons), "notes": list(self.notes)}


# Thresholds (docs/machine.md derives them). MARGINAL: the loop's own requirements (DESIGN §9) as
# shares of the period: compute <= 150 us p50 / 400 us p99 and p99 period error <= 50 us at 1 kHz;
# the loop's "missed cycles" (lateness > late_fraction) in at most 1 % of cycles.
COMPUTE_P50_SHARE = 0.15
COMPUTE_P99_SHARE = 0.40
LATENESS_P99_SHARE = 0.05
LATE_CYCLES_MAX_SHARE = 0.01
STEAL_MAX_PCT = 5.0
# CANNOT HOLD: a test of this length (cycles at the probe's rate) would expect one overrun-streak
# abort if late cycles came independently with probability q = n_test ** (-1 / overrun_streak).
TEST_LENGTH_S = 60.0


def abort_late_share(rate_hz: float, overrun_streak: int) -> float:
    """Late-cycle share q at which a TEST_LENGTH_S test expects one run of ``overrun_streak`` late cycles
    (independent cycles: n q^S = 1)."""
    n = max(TEST_LENGTH_S * rate_hz, 1.0)
    return n ** (-1.0 / max(overrun_streak, 1))


def judge(probe: ProbeResult, facts: MachineFacts | None = None) -> MachineVerdict:
    """OK, MARGINAL or CANNOT HOLD <rate>, with the reasons (rules: docs/machine.md)."""
    T = probe.period_us
    cannot: list[str] = []
    marginal: list[str] = []
    notes: list[str] = []
    c50, c99 = probe.compute_us["p50"], probe.compute_us["p99"]
    l99 = probe.lateness_us["p99"]
    n = max(probe.cycles, 1)
    q = probe.late_cycles / n
    fifo = bool(probe.realtime.get("sched_fifo"))
    rt_share = facts.rt_share if facts is not None and fifo else None
    budget = rt_share if rt_share is not None else 1.0
    # -- CANNOT HOLD
    if probe.cpu_share >= budget:
        cannot.append(f"the loop used {100 * probe.cpu_share:.0f} % of its CPU "
                      + (f"(real-time budget {100 * budget:.0f} %: the kernel throttles it for the rest of "
                         f"each second)" if rt_share is not None else "(no time left to sleep)"))
    if c99 >= T:
        cannot.append(f"compute p99 {c99:.0f} us >= the period {T:.0f} us: more than 1 % of cycles "
                      f"overrun on compute alone")
    if probe.longest_late_run >= probe.overrun_streak:
        cannot.append(f"{probe.longest_late_run} consecutive late cycles in {probe.duration_s:g} s; the "
                      f"loop aborts at overrun_streak = {probe.overrun_streak}")
    q_abort = abort_late_share(probe.rate_hz, probe.overrun_streak)
    if q >= q_abort:
        cannot.append(f"{100 * q:.1f} % of cycles late (> {probe.late_fraction:g} period): at >= "
                      f"{100 * q_abort:.0f} % a {TEST_LENGTH_S:g}-s test expects an overrun-streak abort")
    # -- MARGINAL
    if c50 > COMPUTE_P50_SHARE * T:
        marginal.append(f"compute p50 {c50:.0f} us > {COMPUTE_P50_SHARE * T:.0f} us "
                        f"({100 * COMPUTE_P50_SHARE:.0f} % of the period)")
    if c99 > COMPUTE_P99_SHARE * T:
        marginal.append(f"compute p99 {c99:.0f} us > {COMPUTE_P99_SHARE * T:.0f} us "
                        f"({100 * COMPUTE_P99_SHARE:.0f} % of the period)")
    if l99 > LATENESS_P99_SHARE * T:
        marginal.append(f"lateness p99 {l99:.0f} us > {LATENESS_P99_SHARE * T:.0f} us "
                        f"({100 * LATENESS_P99_SHARE:.0f} % of the period)")
    if q > LATE_CYCLES_MAX_SHARE:
        marginal.append(f"{probe.late_cycles} of {probe.cycles} cycles ({100 * q:.1f} %) late by more than "
                        f"{probe.late_fraction:g} period (limit {100 * LATE_CYCLES_MAX_SHARE:g} %)")
    if 2 * probe.longest_late_run >= probe.overrun_streak:
        marginal.append(f"{probe.longest_late_run} consecutive late cycles: half way to the overrun "
                        f"abort ({probe.overrun_streak}) within {probe.duration_s:g} s")
    if probe.steal_pct is not None and probe.steal_pct > STEAL_MAX_PCT:
        marginal.append(f"the hypervisor took {probe.steal_pct:.1f} % of the CPU time during the probe "
                        f"(steal > {STEAL_MAX_PCT:g} %)")
    # -- notes
    if probe.realtime.get("requested") and not fifo:
        notes.append("SCHED_FIFO was refused: the probe ran at normal priority, as the test will")
    elif not probe.realtime.get("requested", True):
        notes.append("the probe ran without real-time privileges (--no-rt)")
    if facts is not None:
        active = facts.preempt_active
        if facts.preempt_build in ("none/voluntary",) or active in ("none", "voluntary") or (
                active.startswith("unknown") and facts.preempt_config_default in ("none", "voluntary")):
            notes.append(f"kernel preemption {preemption_line(facts)}: kernel code is not preempted, so "
                         f"stalls of milliseconds under load are likely even at SCHED_FIFO; 2 s may not "
                         f"show them")
        if facts.rt_share is None and facts.rt_runtime_us == -1:
            notes.append("real-time throttling is off (sched_rt_runtime_us = -1): a runaway real-time "
                         "loop can starve the machine")
        if len(facts.affinity) == 1:
            notes.append("one CPU only: the controller and the rig share it")
    notes.append("the bus (send/receive, relay) is not in the probe; a real cycle costs more")
    level = CANNOT if cannot else MARGINAL if marginal else OK
    return MachineVerdict(level, probe.rate_hz, cannot + marginal, notes)


def format_probe(p: ProbeResult) -> str:
    lat, cu = p.lateness_us, p.compute_us
    steal = f", steal {p.steal_pct:.1f} %" if p.steal_pct is not None else ""
    return (f"probe: {p.cycles} cycles at {p.rate_hz:g} Hz in {p.duration_s:g} s: lateness p50/p99/max "
            f"{lat['p50']:.0f}/{lat['p99']:.0f}/{lat['max']:.0f} us, compute p50/p99 "
            f"{cu['p50']:.0f}/{cu['p99']:.0f} us, {p.late_over_half_period} cycles > 0.5 period late, "
            f"{p.missed_deadlines} missed deadlines, longest late run {p.longest_late_run}, "
            f"CPU {100 * p.cpu_share:.0f} %{steal}")


def format_verdict(v: MachineVerdict) -> list[str]:
    lines = [f"machine verdict: {v.headline}"]
    lines += [f"  because {r}" for r in v.reasons]
    lines += [f"  note: {n}" for n in v.notes]
    return lines
