"""The monitor process's live feed: the controller's datagrams into the last 10 s of samples.

A thread receives on the monitor's UDP socket; the HTTP handlers read :meth:`LiveFeed.view`.
A datagram that is not ours (magic, token, lengths) is counted in ``rejected`` and dropped.
A page's stream (:meth:`LiveFeed.wait_for`) wakes on each datagram taken.
"""
from __future__ import annotations

import collections
import logging
import socket
import threading
from typing import Any

import numpy as np

from controller.monitor import channel
from controller.monitor.view import WINDOW_S, RunningScore, build_view, window_numbers

log = logging.getLogger(__name__)

HISTORY_HZ = 100.0
# J1 and the percentiles over the 10 s window are recomputed after this much new data, not on every
# view: they move by a few samples in 10 s between two 25 Hz updates, and they are the costly part
NUMBERS_EVERY_S = 0.2


class LiveFeed:
    def __init__(self, sock: socket.socket, token: str):
        self.sock = sock
        self._token = token.encode("ascii")
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._numbers: tuple[int, float, dict[str, Any]] | None = None  # (run_id, t_s, window numbers)
        self._n_keep = int(WINDOW_S * HISTORY_HZ)
        self.columns: tuple[str, ...] = ()
        self._rows = np.zeros((0, 0))
        self._snapshot: dict[str, Any] = {}
        self._floors: collections.deque = collections.deque(maxlen=int(WINDOW_S * 25))
        self._score = RunningScore()
        self._controller: tuple[str, int] | None = None
        self._last_cycle = -1
        self.received = 0
        self.rejected = 0
        self._cache: tuple[tuple, dict[str, Any]] | None = None
        self.run_id = 0  # +1 per test seen (the page starts its plots afresh)
        self._dt_s = 1.0 / HISTORY_HZ
        self._thread = threading.Thread(target=self._receive, name="monitor-feed", daemon=True)
        self._running = True

    @property
    def running(self) -> bool:
        return self._running

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        with self._changed:
            self._running = False
            self._changed.notify_all()
        self.sock.close()

    def _receive(self) -> None:
        self.sock.settimeout(0.5)
        while self._running:
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            parsed = channel.unpack(data, self._token)
            if parsed is None or addr[0] != "127.0.0.1":
                self.rejected += 1
                continue
            self._take(parsed, addr)

    def _take(self, parsed, addr) -> None:
        info, raw, n_cols = parsed
        columns = tuple(info.get("columns") or ())
        snap = info.get("snapshot") or {}
        if len(columns) != n_cols:
            self.rejected += 1
            return
        rows = np.frombuffer(raw, dtype="<f8").reshape(-1, n_cols) if n_cols else np.zeros((0, 0))
        with self._lock:
            cycle = int(snap.get("cycle", 0))
            if columns != self.columns or addr != self._controller or cycle < self._last_cycle:
                self._start_run(columns, addr)  # a new test (a demo runs several): start its window afresh
            self._last_cycle = cycle
            self.received += 1
            self._snapshot = snap
            if len(rows):
                self._rows = np.concatenate((self._rows, rows))[-self._n_keep:]
                c = {name: rows[:, i] for i, name in enumerate(columns)}
                if "target_m" in c and "measured_m" in c and "state" in c:
                    self._score.add(c["target_m"], c["measured_m"], c["state"])
                if "t_s" in c and len(rows) > 1:
                    self._dt_s = float(rows[1, columns.index("t_s")] - rows[0, columns.index("t_s")]) or self._dt_s
            if "floors_m" in snap and len(self._rows) and "t_s" in self.columns:
                # on the telemetry's clock (the last sample of this datagram): the page merges both alike
                self._floors.append((float(self._rows[-1, self.columns.index("t_s")]), snap["floors_m"]))
            self._changed.notify_all()

    def _start_run(self, columns: tuple[str, ...], addr) -> None:
        self.columns = columns
        self._controller = addr
        self.run_id += 1
        self._rows = np.zeros((0, len(columns)))
        self._floors.clear()
        self._score.reset()
        log.info("monitoring a test from %s:%d", *addr)

    def wait_for(self, seen: int, timeout_s: float) -> int:
        """Block until a datagram after number ``seen`` has been taken (or ``timeout_s``); ``received``."""
        with self._changed:
            self._changed.wait_for(lambda: self.received != seen or not self._running, timeout_s)
            return self.received

    def _window_numbers(self, cols: dict[str, np.ndarray]) -> dict[str, Any]:
        t_now = float(cols["t_s"][-1]) if "t_s" in cols and len(cols["t_s"]) else 0.0
        cached = self._numbers
        if cached is None or cached[0] != self.run_id or not 0.0 <= t_now - cached[1] < NUMBERS_EVERY_S:
            cached = (self.run_id, t_now, window_numbers(cols, dt_s=self._dt_s, snapshot=self._snapshot))
            self._numbers = cached
        return cached[2]

    def view(self, after_t_s: float | None = None, run_id: int | None = None) -> dict[str, Any]:
        """The page's data; ``after_t_s`` of the page's ``run_id``: only the samples it lacks."""
        with self._lock:
            if run_id != self.run_id:
                after_t_s = None
            key = (self.received, after_t_s)
            if self._cache is not None and self._cache[0] == key:
                return self._cache[1]  # polled again before the next datagram: the same answer
            cols = {name: self._rows[:, i] for i, name in enumerate(self.columns)}
            floors = None
            fresh = [e for e in self._floors if after_t_s is None or e[0] > after_t_s]
            if fresh:
                t, f = zip(*fresh)
                floors = {"t_s": list(t), "floors_m": [list(x) for x in f]}
            view = build_view(cols, dt_s=self._dt_s, score=self._score, snapshot=self._snapshot, mode="live",
                              seq=self.received, floors=floors, after_t_s=after_t_s,
                              window=self._window_numbers(cols),
                              extra={"monitor": {"received": self.received, "rejected": self.rejected},
                                     "connected": self._controller is not None, "run_id": self.run_id})
            self._cache = (key, view)
            return view

    def stop(self) -> bool:
        """Send STOP to the controller that published last; False when none has."""
        with self._lock:
            addr = self._controller
        if addr is None:
            return False
        self.sock.sendto(channel.STOP_MAGIC + self._token, addr)
        return True
