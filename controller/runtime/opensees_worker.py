"""The OpenSees model in a worker process: the multi-rate driver's stepper (engine "opensees", worker "process").

openseespy holds the GIL for the whole of ``analyze`` (measured: a Python thread beside a 300-DOF
``analyze(200)`` got 15 thousand loop turns in 0.22 s against 600 thousand while ``analyze`` was
called step by step), so a thread would stall the loop for every step: the model runs in its own
process, spawned (not forked: the controller has threads) before the bus opens. Per integration step
one message each way over a pipe: the attach-DOF load out, the floors back. The child drops the
loop's real-time placement (SCHED_OTHER, every CPU, or the CPU given) so it does not compete with
the loop at its priority; it exits when the pipe closes (the controller ended, however it ended).
"""
from __future__ import annotations

import multiprocessing as mp
import os
from typing import Any

import numpy as np

from rths_common.errors import ConfigError

__all__ = ["ProcessStepper"]


def _place_child(cpu: int | None) -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        cpus = {cpu} if cpu is not None else set(range(os.cpu_count() or 1))
        os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError, ValueError):
        pass


def _worker(conn: Any, script_path: str, acc: np.ndarray, dt_int_s: float, cpu: int | None) -> None:
    _place_child(cpu)
    try:
        from controller.config.opensees_script import load_model_script
        from controller.substructure.opensees_engine import OpenSeesStepper, import_opensees

        ops = import_opensees()
        stepper = OpenSeesStepper(load_model_script(script_path, None), acc, dt_int_s, ops=ops)
    except Exception as err:  # reported to the parent, which raises it as a configuration error
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", stepper.attach, stepper.specimen_mass_kg))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        try:
            if msg == "reset":
                stepper.reset()
                conn.send(("ok", None))
            else:
                conn.send(("ok", stepper.step(float(msg))))
        except Exception as err:
            conn.send(("error", f"{type(err).__name__}: {err}"))


class ProcessStepper:
    """:class:`~controller.substructure.multirate.AsyncStepper` over a worker process running the model script.

    Attributes ``attach`` and ``specimen_mass_kg`` come from the child (its model); ``steps`` counts the
    steps it made.
    """

    def __init__(self, script_path: str, ground_acc_m_per_s2: np.ndarray, dt_int_s: float, *,
                 cpu: int | None = None, start_timeout_s: float = 120.0):
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker, name="rths-opensees",
                                 args=(child, script_path, np.asarray(ground_acc_m_per_s2, float), dt_int_s, cpu),
                                 daemon=True)
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout_s):
            self.close()
            raise ConfigError(f"the OpenSees worker did not start within {start_timeout_s:g} s",
                              key="hybrid.structure.worker")
        msg = self._conn.recv()
        if msg[0] != "ready":
            self.close()
            raise ConfigError(f"the OpenSees worker could not build the model: {msg[1]}",
                              key="hybrid.structure.script")
        _, self.attach, self.specimen_mass_kg = msg
        self.pid = self._proc.pid
        self.steps = 0
        self._pending = 0

    def _reply(self) -> Any:
        kind, value = self._conn.recv()
        if kind == "error":
            raise FloatingPointError(f"the OpenSees worker failed: {value}")
        return value

    def reset(self) -> None:
        """A fresh model; a step submitted and never taken (a reset mid-interval) is drained first, so
        its reply cannot be mistaken for the reset's."""
        while self._pending:
            self.result()
        self._conn.send("reset")
        self._reply()

    def submit(self, load_n: float) -> None:
        self._conn.send(load_n)
        self._pending += 1
        self.steps += 1

    def ready(self) -> bool:
        return self._conn.poll(0)

    def result(self) -> np.ndarray:
        out = self._reply()
        self._pending -= 1
        return out

    def close(self) -> None:
        """Ask the child to leave; terminate it if it does not within 2 s."""
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        self._conn.close()
