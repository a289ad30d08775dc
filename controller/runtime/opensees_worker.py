"""The OpenSees model in a worker process: the multi-rate driver's stepper (engine "opensees", worker "process").

openseespy holds the GIL for the whole of ``analyze`` (measured: a Python thread beside a 300-DOF
``analyze(200)`` got 15 thousand loop turns in 0.22 s against 600 thousand while ``analyze`` was
called step by step), so a thread would stall the loop for every step: the model runs in its own
process, spawned (not forked: the controller has threads) before the bus opens. Per integration step
one message each way over a pipe: the attach-DOF load out, the floors back. The child starts as an
ordinary process; at the first result the loop asks for (on the loop's thread, after its real-time
placement) it follows the loop: SCHED_FIFO one priority below it on the loop's CPU, so it computes in
the loop's sleep and never delays a cycle. It exits when the pipe closes (the controller ended, however
it ended). A model that needs most of the loop's idle time would push the CPU's SCHED_FIFO share
towards the kernel's real-time throttling (950 ms/s): keep its step well inside ``(ready_substep − 1)``
periods' idle time.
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


def _follow_parent(policy: int, priority: int, cpus: set[int]) -> None:
    """Under a SCHED_FIFO loop: SCHED_FIFO one priority below it, on its CPUs. The loop preempts the
    worker the moment it wakes, and the worker preempts every ordinary process in the loop's sleep
    (without this, under a load of 14 the SCHED_OTHER worker was late for 842 of 6250 steps of the
    120-DOF chain and the loop waited for it: 574 missed cycles)."""
    if policy != getattr(os, "SCHED_FIFO", -1):
        return
    try:
        os.sched_setaffinity(0, cpus)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))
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
        if isinstance(msg, tuple) and msg[0] == "place":
            _follow_parent(*msg[1:])
            continue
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
        self._placed = False

    def _reply(self) -> Any:
        kind, value = self._conn.recv()
        if kind == "error":
            raise FloatingPointError(f"the OpenSees worker failed: {value}")
        return value

    def reset(self) -> None:
        """A fresh model; a step submitted and never taken (a reset mid-interval) is drained first, so
        its reply cannot be mistaken for the reset's."""
        while self._pending:  # not result(): that would place the worker now, before the loop is placed
            self._reply()
            self._pending -= 1
        self._conn.send("reset")
        self._reply()

    def submit(self, load_n: float) -> None:
        self._conn.send(load_n)
        self._pending += 1
        self.steps += 1

    def ready(self) -> bool:
        return self._conn.poll(0)

    def _place(self) -> None:
        """Tell the child how the loop is placed now (it runs on the loop's thread, after enter_realtime)."""
        self._placed = True
        try:
            policy = os.sched_getscheduler(0)
            priority = os.sched_getparam(0).sched_priority
            cpus = os.sched_getaffinity(0)
        except (AttributeError, OSError):
            return
        self._conn.send(("place", policy, priority, cpus))

    def result(self) -> np.ndarray:
        if not self._placed:
            self._place()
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
