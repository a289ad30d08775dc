"""Shared fixtures of the unit tests: the host-bus members (test_hostbus*.py), and the process's signal
handlers kept across a CLI that installs its own (keep_signal_handlers)."""
from __future__ import annotations

import signal

import can
import pytest


@pytest.fixture
def chan(private_hostbus) -> str:
    return str(private_hostbus)


@pytest.fixture
def buses(chan):
    opened: list[can.BusABC] = []

    def make(**kw) -> can.BusABC:
        b = can.Bus(interface="hostbus", channel=chan, **kw)
        opened.append(b)
        return b

    yield make
    for b in opened:
        b.shutdown()


@pytest.fixture
def keep_signal_handlers():
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)
