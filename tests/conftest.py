"""Shared fixtures: the protocol database, free ports, and helpers to run the two programs."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_addoption(parser):
    parser.addoption("--long", action="store_true", default=False,
                     help="run the long form of the reliability suite (soak, 20 kill trials, 1e6 frames)")


@pytest.fixture(scope="session")
def db():
    from rths_common.link.codec import load_database

    return load_database()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(autouse=True)
def _environment_restored():
    """What a test changes in os.environ ends with it. A CLI called in-process with --no-rt sets
    RTHS_HUB_RT=0 for the hubs its command starts; left behind, it made every later test's hub run at
    normal priority, and beside the load generator the two-process real-time tests then failed in a
    fresh-clone CI (and passed when run alone)."""
    saved = dict(os.environ)
    yield
    if dict(os.environ) != saved:
        os.environ.clear()
        os.environ.update(saved)


@pytest.fixture(autouse=True)
def private_hostbus(monkeypatch) -> Path:
    """Every test on its own host bus channel (the embedded default where vcan0 is missing), so tests
    running at the same time on one machine never hear each other's frames. A short path: an AF_UNIX
    socket path holds at most 107 bytes."""
    root = tempfile.mkdtemp(prefix="rths-hb-")
    channel = Path(root) / "bus"
    monkeypatch.setenv("RTHS_HOSTBUS_CHANNEL", str(channel))
    yield channel
    shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def hub_port(monkeypatch):
    """A private hub port per test, so tests never share (or leave behind) a hub."""
    port = free_port()
    monkeypatch.setenv("RTHS_HUB_PORT", str(port))
    yield port
    from rths_common.link.hub import port_open

    deadline = time.monotonic() + 10
    while port_open(port) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not port_open(port), f"a hub is still listening on port {port} after the test"


def program(name: str) -> list[str]:
    """Command line of one of our programs, run from this interpreter (works without PATH)."""
    module = {"rths": "controller", "rig-sim": "rig_sim"}[name]
    return [sys.executable, "-m", module]


# Every program a test starts, so that none outlives its test (the fixture below): a test that failed
# between start and stop once left six real-time rig-sims at SCHED_FIFO on CPU 0 for half an hour,
# under every real-time run that came after them.
_STARTED: list[subprocess.Popen] = []


def track(proc: subprocess.Popen) -> subprocess.Popen:
    """Register a started program with the no-leftover fixture; returns it."""
    _STARTED.append(proc)
    return proc


@pytest.fixture(autouse=True)
def _no_program_outlives_its_test():
    first = len(_STARTED)
    yield
    for proc in _STARTED[first:]:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    del _STARTED[first:]


def start(name: str, *args: str, env: dict | None = None, **kw) -> subprocess.Popen:
    e = dict(os.environ)
    e.update(env or {})
    return track(subprocess.Popen(program(name) + list(args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=e, **kw))


def wait_ready(proc: subprocess.Popen, timeout_s: float = 30.0, marker: str = "ready") -> str:
    """Wait for a line containing ``marker`` on stdout (rig-sim's 'ready' line by default)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"process exited early ({proc.returncode}): {proc.stderr.read()}")
        if sel.select(timeout=0.1):
            line = proc.stdout.readline()
            if marker in line:
                return line
    raise AssertionError(f"no {marker!r} line in time")


class EndedBeforeRunning(AssertionError):
    """The controller exited before it recorded RUNNING; ``metrics`` is its run folder's metrics.json
    (None if it wrote none), ``reason`` the abort reason in it."""

    def __init__(self, message: str, metrics: dict | None):
        super().__init__(message)
        self.metrics = metrics
        self.reason = (metrics or {}).get("abort_reason")

    @property
    def machine_caused(self) -> bool:
        """The production classifier's verdict (a stall detector, the rig's watchdog): run it again."""
        from controller.runtime.safety import machine_caused_abort

        return machine_caused_abort(self.metrics or {})


def run_metrics(out_dir: Path) -> dict | None:
    """The metrics.json of the run folder under ``out_dir`` (None if there is none or it is cut)."""
    for path in Path(out_dir).glob("*/metrics.json"):
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None
    return None


def wait_running(proc: subprocess.Popen, out_dir: Path, *, then_s: float = 0.0, timeout_s: float = 90.0) -> None:
    """Wait until a controller writing its run folder under ``out_dir`` records the RUNNING state, then
    ``then_s`` more. A fixed sleep is not enough on a slow, shared machine: the start-up (imports, the
    compiled kernels, arming) took 2-6 s there, and a test that kills the rig "inside RUNNING" must
    not kill it while the controller is still connecting."""
    from controller.runtime.telemetry import read_events

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise EndedBeforeRunning(f"controller exited ({proc.returncode}) before RUNNING: "
                                     f"{proc.stderr.read()[-2000:]}", run_metrics(out_dir))
        for events in Path(out_dir).glob("*/events.jsonl"):
            if any(e.get("kind") == "state" and e.get("state") == "RUNNING" for e in read_events(events.parent)):
                time.sleep(then_s)
                return
        time.sleep(0.05)
    raise AssertionError(f"no RUNNING state under {out_dir} within {timeout_s:g} s")
