"""Absolute-deadline scheduling for the fixed-rate loop (the ADwin stand-in).

``next += period`` on ``time.perf_counter_ns``: a late cycle does not shift the ones after it. The wait
is hybrid: sleep until ``spin_margin`` before the deadline (the kernel wakes us up to ~100 us late),
then spin on the clock. Measured on the 2-core VM (DESIGN §5): this gives p99 lateness of a few us
with SCHED_FIFO, ~70 us without; plain sleep gives ~90 us median lateness, and pure spinning under
SCHED_FIFO trips the kernel's real-time throttling.
"""
from __future__ import annotations

import time

SPIN_SHARE = 0.65
MIN_SLEEP_SHARE = 0.10
WAKE_SLACK_S = 100e-6


def default_spin_margin_s(period_s: float) -> float:
    """The last 65 % of each period is spun (650 us at 1 kHz).

    Why so long: on the project's VM a cycle that starts after a sleep runs 1.3-1.5x slower than one
    that starts after a spin (the CPU's caches and the hypervisor's view of the vCPU go cold while it
    sleeps). With the machine probe (`rths check`, the demo's OSI work, 5 interleaved repeats of 3 s)
    the compute p50 medians were 152 / 118 / 111 us at 200 / 450 / 650 us of spin (docs/machine.md).

    What bounds it: under SCHED_FIFO the kernel throttles a CPU whose real-time tasks use more than
    sched_rt_runtime_us per sched_rt_period_us (95 % by default). The clock therefore sleeps at least
    MIN_SLEEP_SHARE of every period that leaves room for it (:meth:`DeadlineClock.wait`), so the
    loop's CPU share stays at or below 90 % whatever the compute time, and the controller's CPU is
    its own (docs/machine.md, "Real-time placement").
    """
    return SPIN_SHARE * period_s


class DeadlineClock:
    """Yields absolute deadlines ``t0 + k * period``; :meth:`wait` blocks until the next one.

    ``wait`` returns the lateness in ns (how far past its deadline the cycle actually started).
    If a cycle is more than one period late, the missed deadlines are skipped (counted by the caller
    from the returned lateness) so the loop does not try to catch up with a burst of cycles.
    """

    def __init__(self, period_s: float, *, spin_margin_s: float | None = None, clock_ns=time.perf_counter_ns):
        if not period_s > 0:
            raise ValueError(f"expected period_s > 0, got {period_s}")
        self.period_ns = int(round(period_s * 1e9))
        if spin_margin_s is None:
            spin_margin_s = default_spin_margin_s(period_s)
        self.spin_margin_ns = int(spin_margin_s * 1e9)
        # a long cycle still sleeps this long (RT throttling), if that leaves WAKE_SLACK to the deadline
        self.min_sleep_ns = min(int(MIN_SLEEP_SHARE * self.period_ns), max(0, self.period_ns - self.spin_margin_ns))
        self._sleep_floor_ns = self.min_sleep_ns + int(WAKE_SLACK_S * 1e9)
        self._clock = clock_ns
        self.next_ns = clock_ns() + self.period_ns
        self.skipped = 0

    def start(self) -> int:
        now = self._clock()
        self.next_ns = now + self.period_ns
        return now

    def wait(self) -> int:
        deadline = self.next_ns
        now = self._clock()
        remaining = deadline - now - self.spin_margin_ns
        if remaining < self.min_sleep_ns and deadline - now >= self._sleep_floor_ns:
            remaining = self.min_sleep_ns  # a long cycle: spin less rather than use the whole period
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        while True:
            now = self._clock()
            if now >= deadline:
                break
        late = now - deadline
        self.next_ns = deadline + self.period_ns
        if late > self.period_ns:  # skip the deadlines already gone
            missed = late // self.period_ns
            self.skipped += missed
            self.next_ns += missed * self.period_ns
        return late

    def time_left_ns(self) -> int:
        return self.next_ns - self._clock()
