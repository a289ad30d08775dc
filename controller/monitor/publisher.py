"""The loop's side of the live monitor: publish, never wait.

:meth:`MonitorPublisher.cycle` is called once per cycle with the telemetry record the loop just wrote.
It keeps every ``decimate``-th record and, every ``publish_every`` cycles (~25 Hz), sends them with a
snapshot of the counters in one UDP datagram to the monitor on 127.0.0.1. The socket is non-blocking:
a datagram the kernel cannot take at once is dropped and counted (``dropped``), so a slow or absent
monitor costs updates, never cycles. On the same publish a STOP datagram from the monitor (its port,
its token) is looked for with a non-blocking receive; one sets the loop's ``stop`` event, the path
Ctrl-C takes (graded ramp-out).
"""
from __future__ import annotations

import json
import logging
import secrets
import socket
from array import array
from pathlib import Path
from typing import Any, Callable, Sequence

from controller.monitor import channel

log = logging.getLogger(__name__)

PUBLISH_HZ = 25.0
HISTORY_HZ = 100.0
MAX_DATAGRAM = 60000  # under the 64 KiB UDP limit on loopback


class MonitorPublisher:
    """Sends decimated telemetry and counters to a monitor; receives its STOP."""

    def __init__(self, udp_port: int, token: str, columns: Sequence[str], rate_hz: float, *,
                 stop_event=None, host: str = "127.0.0.1"):
        self.columns = tuple(columns)
        self._addr = (host, int(udp_port))
        self._token = token.encode("ascii")
        self.publish_every = max(1, int(round(rate_hz / PUBLISH_HZ)))
        self.decimate = max(1, int(round(rate_hz / HISTORY_HZ)))
        per_publish = -(-self.publish_every // self.decimate)
        if 8 * len(self.columns) * per_publish + 4096 > MAX_DATAGRAM:
            raise ValueError(f"expected at most {MAX_DATAGRAM} bytes per datagram, "
                             f"{len(self.columns)} columns x {per_publish} rows is more")
        self.stop_event = stop_event
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.setblocking(False)
        self._rows = array("d")
        self._n_rows = 0
        self._countdown = 1  # the first cycle publishes (the page shows the test at once)
        self._decim_left = 1
        self._cols_json = json.dumps(self.columns)
        self._snapshot: Callable[[], dict[str, Any]] = dict
        self.sent = 0
        self.dropped = 0
        self.stop_requests = 0
        self.bad_requests = 0

    def attach(self, snapshot: Callable[[], dict[str, Any]]) -> None:
        """``snapshot() -> dict``: the counters sent with each publish (state, frame classes, ...)."""
        self._snapshot = snapshot

    def cycle(self, rec: tuple) -> None:
        """One loop cycle: its record (telemetry column order)."""
        self._decim_left -= 1
        if self._decim_left == 0:
            self._decim_left = self.decimate
            self._rows.extend(rec)
            self._n_rows += 1
        self._countdown -= 1
        if self._countdown == 0:
            self._countdown = self.publish_every
            self.publish()

    def publish(self) -> None:
        """Send what was kept since the last publish, then look for a STOP (both non-blocking)."""
        info = self._snapshot()
        info["publisher"] = {"sent": self.sent, "dropped": self.dropped}
        body = (b'{"columns":' + self._cols_json.encode() + b',"snapshot":'
                + json.dumps(info, default=str).encode() + b"}")
        payload = channel.pack_header(self._token, len(self.columns), self._n_rows, len(body)) + body \
            + self._rows.tobytes()
        del self._rows[:]
        self._n_rows = 0
        try:
            self.sock.sendto(payload, self._addr)
            self.sent += 1
        except OSError:  # would block, nobody listening (ICMP), buffer full: the update is lost
            self.dropped += 1
        self._poll_stop()

    def _poll_stop(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(256)
            except OSError:  # nothing waiting (BlockingIOError) or an error queued by ICMP
                return
            if addr != self._addr or not data.startswith(channel.STOP_MAGIC) or not secrets.compare_digest(
                    data[len(channel.STOP_MAGIC):], self._token):
                self.bad_requests += 1
                continue
            self.stop_requests += 1
            if self.stop_event is not None and not self.stop_event.is_set():
                log.warning("STOP from the monitor: ramping out")
                self.stop_event.set()

    def close(self) -> None:
        self.sock.close()


def connect(columns: Sequence[str], rate_hz: float, stop_event, path: Path | None = None) -> MonitorPublisher | None:
    """A publisher to the running monitor, or None when none runs (see :mod:`controller.monitor.channel`)."""
    info = channel.read_discovery(path or channel.discovery_path())
    if info is None:
        return None
    log.info("publishing to the monitor on udp port %d", info["udp_port"])
    return MonitorPublisher(info["udp_port"], info["token"], columns, rate_hz, stop_event=stop_event)


def loop_snapshot(loop: Any) -> dict[str, Any]:
    """The counters of a :class:`~controller.runtime.loop.ControlLoop` a page shows beside the plots."""
    stats = loop.link.stats
    snap: dict[str, Any] = {
        "state": loop.state, "cycle": loop.cycle, "rig_state": loop.rig_state,
        "classes": dict(stats.classes), "lost_frames": stats.lost_frames, "received": stats.received_total,
        "indications": dict(loop.safety.indications), "stalls": loop.stalls, "missed_cycles": loop._missed_ticks,
        "test": loop.cfg.test.name, "rate_hz": loop.cfg.test.rate_hz, "clock": loop.cfg.test.clock,
        "late_fraction": loop.cfg.safety.late_fraction,
    }
    sub = getattr(loop.source, "sub", None)
    if sub is not None:  # a hybrid test: the floors at the last completed integration step
        k = int(sub.step_index)
        snap["floors_m"] = [float(v) for v in sub.disp_m[k]]
        snap["t_sub_s"] = float(sub.time_s[k])
    return snap
