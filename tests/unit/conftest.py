"""Fixtures of the host-bus tests (test_hostbus.py, test_hostbus_records.py)."""
from __future__ import annotations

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
