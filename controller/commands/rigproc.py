"""The rig simulator as a child process: start ``rig-sim run`` and wait for its ready line; stop it.

Used by the commands that run a real-time test against a rig of their own (``rths demo``, ``rths
compare`` with a real-time rig). The rig is started in its own session, so that a signal to the
controller's terminal does not reach it, and always stopped by the caller (in a ``finally``).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from rths_common.errors import RthsError

__all__ = ["READY_TIMEOUT_S", "STOP_TIMEOUT_S", "RigProcessError", "start_rig", "stop_rig"]

READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 15.0


class RigProcessError(RthsError, RuntimeError):
    """The rig simulator did not start (exited early, or printed no ready line in time)."""


def start_rig(bus_args: Sequence[str], log_path: Path, say: Callable[[str], None],
              env: dict[str, str] | None = None) -> subprocess.Popen:
    """``rig-sim run`` (real time) with ``bus_args``; returns once it printed its ready line.

    ``env``: extra environment variables (e.g. ``RTHS_HUB_RT=0`` for a hub the rig starts)."""
    cmd = [sys.executable, "-m", "rig_sim", "run", *bus_args]
    say(f"starting the rig simulator: {' '.join(cmd[1:])} (log: {log_path})")
    log = open(log_path, "w")  # noqa: SIM115 - closed by the caller through proc.log_file
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True, env={**os.environ, **(env or {})})
    proc.log_file = log  # type: ignore[attr-defined]
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        text = log_path.read_text(errors="replace")
        for line in text.splitlines():
            if "ready" in line:
                say(line.strip())
                return proc
        if proc.poll() is not None:
            log.close()
            raise RigProcessError(f"rig-sim exited with status {proc.returncode} before it was ready:\n"
                                  + log_path.read_text(errors="replace")[-2000:])
        time.sleep(0.05)
    stop_rig(proc)
    raise RigProcessError(f"rig-sim printed no ready line within {READY_TIMEOUT_S:g} s (log: {log_path})")


def stop_rig(proc: subprocess.Popen | None) -> int | None:
    """SIGTERM (the rig nulls its valve and exits), SIGKILL if it does not within the timeout."""
    if proc is None:
        return None
    try:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
    finally:
        log = getattr(proc, "log_file", None)
        if log is not None:
            log.close()
    return proc.returncode
