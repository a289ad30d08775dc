"""Controller-side fault injection: stalls, late feedback and late-cycle jitter, deterministic.

What the controller's own machine does to a test (DESIGN §5: a shared VM stalls processes for 1–80
ms; feedback bursts arrive late), reproduced on purpose so that riding through it can be tested, in
lockstep bit for bit. Written like ``rig-sim run --fault`` (``KIND[:key=value,...]``), on the command
line (``rths run --fault stall:at_s=2.2,duration_s=0.02``) or as ``[[faults]]`` tables in a test file;
the resolved list is stored in the run folder's ``config.toml``. Keys carry their unit.

``stall``          the controller misses cycles: no command sent, no feedback read, for ``duration_s``
                   (required), starting at the RUNNING cycle at test time ``at_s`` (required). The
                   cycle after it starts ``duration_s`` late, so the deadlines in between are skipped
                   (the command's cycle tick jumps: a lockstep rig integrates the gap).
``late_feedback``  each feedback sample arrives 1..``max_cycles`` cycles late (default 2, uniform) with
                   probability ``fraction`` (default 0.3); samples stay in order (a late one holds back
                   the ones behind it, as on a CAN bus). A cycle that gets no new sample reuses the last
                   one and counts as "no new feedback", as in real time.
``jitter``         a cycle starts late by a uniform 0..``max_s`` (required) with probability
                   ``fraction`` (default 0.1); beyond one period it skips deadlines (a short stall).
``throttle``       a stall of ``stall_s`` (required) every ``period_s`` (default 0.1 s), the first at
                   ``at_s``: what a VM whose host caps its CPU time (a CFS bandwidth quota) does to
                   the loop under load (docs/machine.md, "Stalls every 100 ms under load").

``late_feedback``, ``jitter`` and ``throttle`` take ``at_s`` (default 0) and ``duration_s`` (default: to
the end); ``late_feedback`` and ``jitter`` take ``seed`` (default: ``[test] seed``), ``at_s`` (default 0) and
``duration_s`` (default: to the end). Every fault acts on RUNNING cycles, ``at_s`` is test time (the
record's time, RUNNING cycle × period). In lockstep the lateness is not waited for: it is what the
timing telemetry and the safety checks see, and its skipped deadlines are what the rig integrates; in
real time the loop sleeps it. Pure logic: no clock, no I/O.
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from rths_common.errors import ConfigError

KINDS = ("stall", "late_feedback", "jitter", "throttle")
# key -> (type, required, default); "seed" None = the test's seed
_KEYS: dict[str, dict[str, tuple[type, bool, Any]]] = {
    "stall": {"at_s": (float, True, None), "duration_s": (float, True, None)},
    "late_feedback": {"fraction": (float, False, 0.3), "max_cycles": (int, False, 2),
                      "seed": (int, False, None), "at_s": (float, False, 0.0),
                      "duration_s": (float, False, math.inf)},
    "jitter": {"max_s": (float, True, None), "fraction": (float, False, 0.1), "seed": (int, False, None),
               "at_s": (float, False, 0.0), "duration_s": (float, False, math.inf)},
    "throttle": {"stall_s": (float, True, None), "period_s": (float, False, 0.1),
                 "at_s": (float, False, 0.0), "duration_s": (float, False, math.inf)},
}
MAX_STALL_S = 10.0
MAX_LATE_CYCLES = 50  # longer is a feedback outage, not late feedback (the safety timeout)


@dataclass(frozen=True)
class CycleFault:
    """One controller-side fault (see the module docstring)."""

    kind: str
    at_s: float = 0.0
    duration_s: float = math.inf
    fraction: float = 0.0
    max_cycles: int = 0
    max_s: float = 0.0
    seed: int | None = None
    stall_s: float = 0.0
    period_s: float = 0.0

    def describe(self) -> str:
        if self.kind == "stall":
            return f"stall of {self.duration_s * 1e3:g} ms at t = {self.at_s:g} s"
        span = "" if math.isinf(self.duration_s) else f" for {self.duration_s:g} s"
        if self.kind == "throttle":
            return (f"stall of {self.stall_s * 1e3:g} ms every {self.period_s * 1e3:g} ms from "
                    f"t = {self.at_s:g} s{span}")
        what = (f"feedback 1-{self.max_cycles} cycles late" if self.kind == "late_feedback"
                else f"cycles up to {self.max_s * 1e3:g} ms late")
        return f"{what} on {self.fraction:.0%} of cycles from t = {self.at_s:g} s{span}"

    def as_table(self) -> dict[str, Any]:
        """The ``[[faults]]`` table of this fault (what config.toml stores)."""
        out: dict[str, Any] = {"kind": self.kind}
        for key in _KEYS[self.kind]:
            value = getattr(self, key)
            if value is not None and not (isinstance(value, float) and math.isinf(value)):
                out[key] = value
        return out


def _number(kind: str, key: str, value: Any, tp: type, source: str) -> Any:
    where = f"faults.{kind}.{key}"
    if isinstance(value, str):
        try:
            value = float(value) if tp is float else int(value)
        except ValueError:
            raise ConfigError(f"expected {'a number' if tp is float else 'an integer'} for {key}, got "
                              f"{value!r}", source=source, key=where) from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (tp is int and not isinstance(value, int)):
        raise ConfigError(f"expected {'a number' if tp is float else 'an integer'} for {key}, got {value!r}",
                          source=source, key=where)
    return float(value) if tp is float else int(value)


def fault_from_mapping(item: Mapping[str, Any], source: str = "test file") -> CycleFault:
    """One fault from a table (``kind`` plus its keys); every error names the key and what is allowed."""
    kind = item.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"unknown fault kind {kind!r}; allowed: {', '.join(KINDS)}", source=source,
                          key="faults.kind")
    keys = _KEYS[kind]
    unknown = [k for k in item if k != "kind" and k not in keys]
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]!r} for {kind}; allowed: {', '.join(keys)}", source=source,
                          key=f"faults.{kind}.{unknown[0]}")
    values: dict[str, Any] = {}
    for key, (tp, required, default) in keys.items():
        if key not in item:
            if required:
                raise ConfigError(f"{kind} needs {key}; keys: {', '.join(keys)}", source=source,
                                  key=f"faults.{kind}.{key}")
            values[key] = default
            continue
        values[key] = _number(kind, key, item[key], tp, source)
    fault = CycleFault(kind, **values)
    _check(fault, source)
    return fault


def _check(f: CycleFault, source: str) -> None:
    def need(ok: bool, key: str, text: str) -> None:
        if not ok:
            raise ConfigError(f"expected {key} {text}, got {getattr(f, key)!r}", source=source,
                              key=f"faults.{f.kind}.{key}")

    need(math.isfinite(f.at_s) and f.at_s >= 0, "at_s", ">= 0 s")
    if f.kind == "stall":
        need(0 < f.duration_s <= MAX_STALL_S, "duration_s", f"in (0, {MAX_STALL_S:g}] s")
        return
    need(f.duration_s > 0, "duration_s", "> 0 s")
    if f.kind == "throttle":
        need(0 < f.period_s <= MAX_STALL_S, "period_s", f"in (0, {MAX_STALL_S:g}] s")
        need(0 < f.stall_s < f.period_s, "stall_s", f"in (0, period_s = {f.period_s:g}) s")
        return
    need(0 < f.fraction <= 1, "fraction", "in (0, 1]")
    need(f.seed is None or f.seed >= 0, "seed", ">= 0")
    if f.kind == "late_feedback":
        need(1 <= f.max_cycles <= MAX_LATE_CYCLES, "max_cycles", f"an integer in 1..{MAX_LATE_CYCLES}")
    else:
        need(0 < f.max_s <= 1.0, "max_s", "in (0, 1] s")


def parse_cycle_fault(text: str, source: str = "--fault") -> CycleFault:
    """Parse ``KIND[:key=value,...]`` (``stall:at_s=2.2,duration_s=0.05``)."""
    kind, _, rest = text.strip().partition(":")
    item: dict[str, Any] = {"kind": kind.strip()}
    if item["kind"] not in KINDS:
        raise ConfigError(f"unknown fault kind {item['kind']!r}; allowed: {', '.join(KINDS)}", source=source,
                          key="fault")
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"expected key=value with key in {', '.join(_KEYS[item['kind']])}, got {part!r}",
                              source=source, key=f"faults.{item['kind']}")
        item[key.strip()] = value.strip()
    return fault_from_mapping(item, source)


def faults_from_tables(items: Iterable[Mapping[str, Any]], source: str = "test file") -> tuple[CycleFault, ...]:
    out = []
    for i, item in enumerate(items):
        if not isinstance(item, Mapping):
            raise ConfigError(f"expected a table, got {item!r}", source=source, key=f"faults[{i}]")
        out.append(fault_from_mapping(item, source))
    return tuple(out)


class CycleInjector:
    """Which RUNNING cycle starts late and which feedback sample arrives late (seeded, O(1) per cycle).

    Parameters
    ----------
    faults:
        The faults to inject.
    dt_s:
        Controller period.
    seed:
        Default seed of the random faults (``[test] seed``).
    """

    def __init__(self, faults: Sequence[CycleFault], dt_s: float, seed: int = 0):
        self.faults = tuple(faults)
        self.dt_s = float(dt_s)
        self._stalls = {}  # RUNNING cycle -> lateness s
        for f in self.faults:
            if f.kind == "stall":
                j = int(math.ceil(f.at_s / self.dt_s - 1e-9))
                self._stalls[j] = self._stalls.get(j, 0.0) + f.duration_s
        self._throttle = [(f, int(math.ceil(f.at_s / self.dt_s - 1e-9)),
                           max(1, int(round(f.period_s / self.dt_s)))) for f in self.faults if f.kind == "throttle"]
        self._jitter = [(f, random.Random(seed if f.seed is None else f.seed))
                        for f in self.faults if f.kind == "jitter"]
        self._late = [(f, random.Random(seed if f.seed is None else f.seed))
                      for f in self.faults if f.kind == "late_feedback"]
        self.late_feedback = bool(self._late)
        self.reset()

    def reset(self) -> None:
        self._queue: deque[tuple[int, int, float, float]] = deque()  # (usable from, received, disp, force)
        self._last_due = -1
        self._disp_m = math.nan
        self._force_n = math.nan
        self._received = 0
        self.late_samples = 0  # samples held back
        self.stale_cycles = 0  # cycles that got no new sample because of it

    def _active(self, f: CycleFault, j: int) -> bool:
        t = j * self.dt_s
        return f.at_s <= t < f.at_s + f.duration_s

    def delay_s(self, j: int) -> float:
        """How late RUNNING cycle ``j`` starts (stall and jitter), 0 for most cycles."""
        delay = self._stalls.get(j, 0.0)
        for f, j0, every in self._throttle:
            if j >= j0 and (j - j0) % every == 0 and self._active(f, j):
                delay += f.stall_s
        for f, rng in self._jitter:
            if self._active(f, j) and rng.random() < f.fraction:
                delay += rng.uniform(0.0, f.max_s)
        return delay

    def feedback(self, j: int, disp_m: float, force_n: float, new: bool) -> tuple[float, float, bool, int]:
        """The sample RUNNING cycle ``j`` gets: (disp, force, new, cycles since it was received).

        ``new`` says whether the loop received a new sample for this cycle; a held-back one is
        released 1..max_cycles cycles later, never before one received ahead of it. The first
        sample is never held back (there is no older one to use instead)."""
        if new:
            delay = 0
            if self._last_due >= 0:
                for f, rng in self._late:
                    if self._active(f, j) and rng.random() < f.fraction:
                        delay = max(delay, rng.randint(1, f.max_cycles))
            due = max(j + delay, self._last_due)
            self._last_due = due
            self.late_samples += due > j
            self._queue.append((due, j, disp_m, force_n))
        fresh = False
        while self._queue and self._queue[0][0] <= j:
            _, self._received, self._disp_m, self._force_n = self._queue.popleft()
            fresh = True
        if not fresh and new:
            self.stale_cycles += 1
        return self._disp_m, self._force_n, fresh, j - self._received

    def summary(self) -> dict[str, Any]:
        return {"faults": [f.as_table() for f in self.faults], "late_samples": self.late_samples,
                "cycles_stale_by_injection": self.stale_cycles}
