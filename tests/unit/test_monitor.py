"""The live monitor's channel, feed and view (issue 15), in one process over loopback UDP."""
from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time

import numpy as np
import pytest

from controller.monitor import channel
from controller.monitor.live import LiveFeed
from controller.monitor.publisher import MonitorPublisher
from controller.monitor.view import RUNNING_CODE, RunningScore, build_view
from controller.reports.metrics import nrms_error_pct

COLS = ("cycle", "t_s", "state", "target_m", "measured_m")
TOKEN = "ab" * 16


def _wait(cond, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


@pytest.fixture
def feed():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    f = LiveFeed(sock, TOKEN)
    f.start()
    yield f
    f.close()


def _records(n):
    for k in range(n):
        yield (k, k * 1e-3, RUNNING_CODE, 0.01 * np.sin(k * 1e-2), 0.009 * np.sin(k * 1e-2 - 0.1))


def test_published_records_arrive_decimated_with_the_snapshot(feed):
    stop = threading.Event()
    pub = MonitorPublisher(feed.sock.getsockname()[1], TOKEN, COLS, 1000.0, stop_event=stop)
    pub.attach(lambda: {"state": "RUNNING", "cycle": 7, "classes": {"valid": 3}})
    recs = list(_records(401))
    for rec in recs:
        pub.cycle(rec)
    _wait(lambda: feed.received == pub.sent)
    assert pub.sent == 11 and pub.dropped == 0  # cycle 1, then every 40 cycles
    view = feed.view()
    kept = recs[::10]  # the first, then every 10th record (100 Hz of 1 kHz)
    assert view["series"]["t_s"] == [r[1] for r in kept]
    assert view["series"]["target_m"] == [r[3] for r in kept]
    assert view["snapshot"]["classes"] == {"valid": 3} and view["snapshot"]["publisher"]["sent"] == 10
    # the page asks for what it lacks: only the samples after its last one
    after = feed.view(after_t_s=kept[-3][1], run_id=view["run_id"])
    assert after["series"]["t_s"] == [kept[-2][1], kept[-1][1]]
    assert feed.view(after_t_s=kept[-3][1], run_id=view["run_id"] + 1)["series"]["t_s"] == view["series"]["t_s"]
    pub.close()


def test_datagrams_without_the_token_are_counted_and_dropped(feed):
    wrong = MonitorPublisher(feed.sock.getsockname()[1], "cd" * 16, COLS, 1000.0)
    for rec in _records(1):
        wrong.cycle(rec)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.sendto(b"RTHSMON1" + b"\x00" * 3, feed.sock.getsockname())
    _wait(lambda: feed.rejected == 2)
    assert feed.received == 0 and feed.view()["snapshot"] == {}
    wrong.close()
    junk.close()


def test_stop_needs_the_monitors_port_and_token(feed):
    stop = threading.Event()
    pub = MonitorPublisher(feed.sock.getsockname()[1], TOKEN, COLS, 1000.0, stop_event=stop)
    pub.publish()
    _wait(lambda: feed.received == 1)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # right token, wrong sender
    other.sendto(channel.STOP_MAGIC + TOKEN.encode(), pub.sock.getsockname())
    feed.sock.sendto(channel.STOP_MAGIC + b"cd" * 16, pub.sock.getsockname())  # right sender, wrong token
    time.sleep(0.1)
    pub.publish()
    assert not stop.is_set() and pub.bad_requests == 2
    assert feed.stop()
    time.sleep(0.1)
    pub.publish()
    assert stop.is_set() and pub.stop_requests == 1
    other.close()
    pub.close()


def test_a_send_that_would_block_is_dropped_and_counted():
    class FullSocket:
        def sendto(self, data, addr):
            raise BlockingIOError

        def recvfrom(self, n):
            raise BlockingIOError

    pub = MonitorPublisher(9, TOKEN, COLS, 1000.0)
    pub.sock.close()
    pub.sock = FullSocket()  # type: ignore[assignment]
    for rec in _records(81):
        pub.cycle(rec)
    assert pub.dropped == 3 and pub.sent == 0


def test_running_j2_is_the_reports_j2():
    rng = np.random.default_rng(3)
    t = 0.01 * np.sin(np.arange(3000) * 0.01)
    m = t + 1e-4 * rng.standard_normal(t.size)
    state = np.full(t.size, RUNNING_CODE)
    state[:200] = 0  # not RUNNING: not scored
    score = RunningScore()
    for i in range(0, t.size, 7):  # in datagram-sized pieces
        score.add(t[i:i + 7], m[i:i + 7], state[i:i + 7])
    assert score.n == t.size - 200
    assert score.j2_pct() == pytest.approx(nrms_error_pct(m[200:], t[200:]), rel=1e-9)


def test_view_estimates_the_delay_of_the_window():
    dt = 0.01
    k = np.arange(1000)
    target = 0.01 * np.sin(2 * np.pi * 1.0 * k * dt)
    measured = 0.01 * np.sin(2 * np.pi * 1.0 * (k * dt - 0.03))  # 30 ms behind
    cols = {"t_s": k * dt, "state": np.full(k.size, RUNNING_CODE), "target_m": target, "measured_m": measured}
    view = build_view(cols, dt_s=dt, score=RunningScore(), snapshot={}, mode="live", seq=1)
    assert view["numbers"]["J1_window_ms"] == pytest.approx(30.0, abs=1.0)  # 100 Hz samples: ±1 ms
    json.dumps(view, allow_nan=False)  # what the server sends


def test_discovery_file_is_private_and_a_dead_monitor_is_none(tmp_path):
    path = tmp_path / "d" / "monitor.json"
    channel.write_discovery(path, 4242, TOKEN, "http://127.0.0.1:1/")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert channel.read_discovery(path) == {"udp_port": 4242, "token": TOKEN, "pid": os.getpid()}
    data = json.loads(path.read_text())
    data["pid"] = 2 ** 22 + 12345  # above pid_max: no such process
    path.write_text(json.dumps(data))
    assert channel.read_discovery(path) is None
    assert channel.read_discovery(tmp_path / "none.json") is None


def test_a_port_in_use_is_a_clear_error(feed):
    from controller.monitor.server import MonitorServer
    from rths_common.errors import BusError

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    with pytest.raises(BusError, match="--port 0"):
        MonitorServer(taken.getsockname()[1], TOKEN, feed)
    taken.close()
