"""``rths ping``: the first conversation over the wire, and a round-trip benchmark per bus.

Sends ``count`` RTHS_Command frames at ``rate_hz`` on absolute deadlines, with ``command_mode = NULL``
so that a real rig keeps its valve at null whatever happens; pairs each RIG_Feedback with its command
through the echoed alive counter, and reports round-trip percentiles and every error counter.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from controller.reports.numbers import percentiles
from controller.runtime.session import crc_hint
from controller.runtime.timing import DeadlineClock
from rths_common.errors import LinkTimeoutError
from rths_common.link.codec import COUNTER_MODULO, NOT_FOR_US, Link
from rths_common.link.session import TICK_MODULO


@dataclass
class PingResult:
    sent: int
    received: int
    lost: int
    rtt_us: np.ndarray
    link: Link
    late_sends: int
    duration_s: float
    interrupted: bool = False

    def as_dict(self, bus: str) -> dict[str, Any]:
        return {
            "bus": bus, "sent": self.sent, "received": self.received, "lost": self.lost,
            "rtt_us": percentiles(self.rtt_us, ("p50", "p90", "p99", "max", "mean")),
            # frames of our own node (a bus that loops them back, e.g. udp_multicast) are no errors
            "errors": {k: v for k, v in self.link.stats.errors.items() if k != NOT_FOR_US},
            "own_frames_heard": self.link.stats.classes[NOT_FOR_US],
            "lost_frames_by_counter": self.link.stats.lost_frames,
            "late_sends": self.late_sends, "duration_s": self.duration_s,
            "interrupted": self.interrupted,
        }


def wait_for_rig(bus: can.BusABC, link: Link, timeout_s: float) -> None:
    """Probe every 20 ms until the rig answers, so that start-up order does not count as loss."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        bus.send(link.encode("RTHS_Command", {"command_mode": 0, "valve_cmd_v": 0.0, "cycle_count": 0,
                                                 "session_id": 0}))
        end = time.monotonic() + 0.02
        while time.monotonic() < end:
            frame = bus.recv(timeout=max(0.0, end - time.monotonic()))
            if frame is None:
                continue
            rx = link.classify(frame, time.perf_counter_ns())
            if rx.name == "RIG_Session" and rx.usable and int(rx.values["session_id"]) != 0:
                owner = int(rx.values["session_id"])  # the rig answers no heartbeat while it is owned
                raise LinkTimeoutError(f"rig owned by session 0x{owner:04x}: a test is running on it; "
                                       "ping it when that test has ended")
            if rx.name == "RIG_Feedback" and rx.usable:
                _drain(bus, link, 0.05)
                link.reset_stats()  # count from a clean slate: probes are not part of the result
                return
    raise LinkTimeoutError(f"no RIG_Feedback within {timeout_s:g} s: is rig-sim running on this bus?"
                           + crc_hint(link))



def _drain(bus: can.BusABC, link: Link, seconds: float) -> None:
    """Receive what is in flight, classifying it, so the counters stay in sequence."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        frame = bus.recv(timeout=0.005)
        if frame is None:
            break
        link.classify(frame, time.perf_counter_ns())


def ping(bus: can.BusABC, link: Link, count: int, rate_hz: float, *, settle_s: float = 0.5,
         progress=None, stop=None) -> PingResult:
    """Send ``count`` commands at ``rate_hz``; return the pairing statistics.

    ``received`` counts every usable RIG_Feedback (the rig answers each command once); the round trip
    is measured for the feedback whose echoed counter matches a command still in flight.
    ``stop`` (a threading.Event) ends the run early; the result then covers what was sent.
    """
    sent_ns = [0] * COUNTER_MODULO
    pending = [False] * COUNTER_MODULO
    rtts = np.empty(count, dtype=np.float64)
    n_rtt = 0
    n_feedback = 0
    late = 0
    clock = DeadlineClock(1.0 / rate_hz)
    period_ns = clock.period_ns
    t_start = clock.start()

    def receive_until(deadline_ns: int) -> None:
        nonlocal n_rtt, n_feedback
        while True:
            left = deadline_ns - time.perf_counter_ns()
            if left <= 0:
                return
            frame = bus.recv(timeout=left * 1e-9)
            if frame is None:
                return
            now = time.perf_counter_ns()
            rx = link.classify(frame, now)
            if rx.name == "RIG_Feedback" and rx.usable:
                n_feedback += 1
                echo = int(rx.values["command_counter_echo"])
                if pending[echo]:
                    pending[echo] = False
                    if n_rtt < count:
                        rtts[n_rtt] = (now - sent_ns[echo]) * 1e-3
                        n_rtt += 1

    sent = 0
    for k in range(count):
        if stop is not None and stop.is_set():
            break
        msg = link.encode("RTHS_Command", {"command_mode": 0, "valve_cmd_v": 0.0, "cycle_count": k % TICK_MODULO,
                                              "session_id": 0})
        counter = msg.data[1] & 0x0F
        now = time.perf_counter_ns()
        bus.send(msg)
        sent_ns[counter] = now
        pending[counter] = True
        sent += 1
        # receive until shortly before the next deadline, then wait for it precisely
        receive_until(clock.next_ns - 150_000)
        if clock.wait() > period_ns // 2:
            late += 1
        if progress is not None and k % 100 == 0:
            progress(k)
    receive_until(time.perf_counter_ns() + int(settle_s * 1e9))
    duration = (time.perf_counter_ns() - t_start) * 1e-9
    received = min(n_feedback, sent)
    return PingResult(sent=sent, received=received, lost=sent - received, rtt_us=rtts[:n_rtt].copy(),
                      link=link, late_sends=late, duration_s=duration, interrupted=sent < count)
