"""The live page's stream (``/api/stream``, server-sent events) and how fresh the window's numbers are."""
from __future__ import annotations

import http.client
import json
import socket
import threading
import time

import numpy as np
import pytest

from controller.monitor.live import NUMBERS_EVERY_S, LiveFeed
from controller.monitor.publisher import MonitorPublisher
from controller.monitor.server import MonitorServer
from controller.monitor.view import RUNNING_CODE, window_numbers

COLS = ("cycle", "t_s", "state", "target_m", "measured_m")
TOKEN = "ab" * 16


@pytest.fixture
def served():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    feed = LiveFeed(sock, TOKEN)
    feed.start()
    server = MonitorServer(0, TOKEN, feed)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield feed, server.server_address[1]
    server.shutdown()
    server.server_close()
    feed.close()


def _records(start, n, lag_s=0.03):
    for k in range(start, start + n):
        t = k * 1e-3
        yield (k, t, RUNNING_CODE, 0.01 * np.sin(2 * np.pi * t), 0.01 * np.sin(2 * np.pi * (t - lag_s)))


def _events(resp, until):
    """Events of a server-sent stream, until ``until(event)``; comment lines are skipped."""
    out, data = [], b""
    while True:
        line = resp.fp.readline()
        assert line, "the stream ended"
        if line.startswith(b"data: "):
            data += line[6:].rstrip(b"\n")
        elif line == b"\n" and data:
            out.append(json.loads(data))
            data = b""
            if until(out[-1]):
                return out


def _stream(port, query=""):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", f"/api/stream?token={TOKEN}{query}")
    return conn, conn.getresponse()


def test_stream_carries_every_sample_once_and_starts_a_new_test_afresh(served):
    feed, port = served
    conn, resp = _stream(port)
    assert resp.status == 200 and resp.getheader("Content-Type") == "text/event-stream"
    first = _events(resp, lambda e: True)[0]  # at once: the (empty) window, before any datagram
    assert first["seq"] == 0 and first["series"] == {}
    pub = MonitorPublisher(feed.sock.getsockname()[1], TOKEN, COLS, 1000.0)
    pub.attach(lambda: {"state": "RUNNING"})
    recs = list(_records(0, 401))
    for rec in recs:
        pub.cycle(rec)
    events = _events(resp, lambda e: e["seq"] == pub.sent)
    seqs = [e["seq"] for e in events]
    assert seqs == sorted(set(seqs)) and seqs[-1] == 11     # each snapshot once, in order
    t = [x for e in events for x in e["series"]["t_s"]]
    assert t == [r[1] for r in recs[::10]]                   # every kept sample, none twice
    run_id = events[-1]["run_id"]
    # another test starts (a demo's next case, from another socket): its window from its first sample
    pub2 = MonitorPublisher(feed.sock.getsockname()[1], TOKEN, COLS, 1000.0)
    pub2.attach(lambda: {"state": "RUNNING"})
    for rec in _records(0, 41):
        pub2.cycle(rec)
    later = _events(resp, lambda e: e["run_id"] == run_id + 1 and e["series"].get("t_s", [None])[-1] == 0.04)
    assert [x for e in later if e["run_id"] == run_id + 1 for x in e["series"]["t_s"]] == [0.0, 0.01, 0.02,
                                                                                           0.03, 0.04]
    conn.close()
    pub.close()
    pub2.close()


def test_stream_resumes_after_the_pages_last_sample_and_needs_the_token(served):
    feed, port = served
    pub = MonitorPublisher(feed.sock.getsockname()[1], TOKEN, COLS, 1000.0)
    pub.attach(lambda: {"state": "RUNNING"})
    for rec in _records(0, 81):
        pub.cycle(rec)
    deadline = time.monotonic() + 5
    while feed.received < pub.sent:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    conn, resp = _stream(port, f"&after=0.05&run={feed.run_id}")  # a page that reconnects
    assert _events(resp, lambda e: True)[0]["series"]["t_s"] == [0.06, 0.07, 0.08]
    conn.close()
    for token, status in (("", 401), ("cd" * 16, 403)):
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        c.request("GET", f"/api/stream?token={token}")
        assert c.getresponse().status == status
        c.close()
    pub.close()


def test_window_numbers_are_never_older_than_numbers_every_s(served):
    feed, _ = served
    pub = MonitorPublisher(feed.sock.getsockname()[1], TOKEN, COLS, 1000.0)
    pub.attach(lambda: {"state": "RUNNING", "rate_hz": 1000.0})
    fresh: list[tuple[float, float]] = []  # (newest sample, J1 of the window then)
    shown, cached = [], 0
    for k in range(40):  # 1.6 s of datagrams; the lag changes halfway, so J1 moves
        for rec in _records(40 * k + 1 if k else 0, 40 if k else 41, lag_s=0.03 if k < 20 else 0.06):
            pub.cycle(rec)
        deadline = time.monotonic() + 5
        while feed.received < pub.sent:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        cols = {name: feed._rows[:, i] for i, name in enumerate(feed.columns)}
        t_now = float(cols["t_s"][-1])
        j1_now = window_numbers(cols, dt_s=feed._dt_s, snapshot={})["J1_window_ms"]
        fresh.append((t_now, None if np.isnan(j1_now) else j1_now))  # the view is JSON: NaN is None
        j1 = feed.view()["numbers"]["J1_window_ms"]
        shown.append(j1)
        if j1 != fresh[-1][1]:
            cached += 1
        # what the page shows is the J1 of a window that ended at most NUMBERS_EVERY_S before now
        assert any(j1 == f for t, f in fresh if 0 <= t_now - t < NUMBERS_EVERY_S + 1e-9), (t_now, j1, fresh[-6:])
    assert cached > 0                        # some views reused the numbers (the point of the cache)
    j1s = [x for x in shown if x is not None]
    assert max(j1s) - min(j1s) > 10.0        # and they followed the lag from 30 ms towards 60 ms
    pub.close()
