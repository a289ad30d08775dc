"""python-can interface ``rigsim``: the rig simulator inside the calling process, on the lockstep clock.

Registered through python-can's own plug-in point (the ``can.interface`` entry point), so a program
uses it like any other bus and never imports the rig simulator::

    can.Bus(interface="rigsim", channel="default", rate_hz=1000)
    rths run test.toml -i rigsim -c default --bus-option rate_hz=1000

``channel`` is ``default``, ``benchmark`` or the path of a rig TOML file. Every frame still goes through
the DBC codec and E2E protection on both sides; what is skipped is the process boundary and the wire,
so a run is deterministic and as fast as the two computations allow (no wall-clock pacing). Each
command sent is answered before ``send`` returns: the rig node advances exactly one controller period
and replies, as ``rig-sim run --clock lockstep`` does over a real bus.

Extra options: ``rate_hz`` (the controller rate; default 1000), ``seed`` (noise), ``faults`` (a list of
``KIND:k=v`` strings as for ``rig-sim run --fault``, or one string with ``;`` between them),
``watchdog_s`` and ``valve_hold_s`` (override the rig file's ``[safety]`` values; ``valve_hold_s=0``
holds the last command until the watchdog).

Every rig timer runs on rig time here (one controller period per command): a ``delay:delay=0.005``
fault holds a feedback back for five commands at 1 kHz, whatever the wall clock does. There is no
wall-clock watchdog: the controller and the rig live and die together in one process; the rig-time
watchdog and valve hold act on the gaps of the command's tick (a controller stall). ``recv`` never
waits: nothing can arrive that was not already answered by the last ``send``.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import can

from rths_common.link.codec import Link, load_database


class _Pipe(can.BusABC):
    """The rig node's side: receives what the controller sent, sends into the controller's queue."""

    def __init__(self, inbox: deque, outbox: deque):
        self._inbox = inbox
        self._outbox = outbox
        self.channel_info = "rigsim rig side"
        super().__init__(channel="rigsim-rig")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._outbox.append(msg)

    def _recv_internal(self, timeout: float | None):
        if self._inbox:
            return self._inbox.popleft(), False
        return None, False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame from the controller, or ``None`` at once (the node polls with timeout 0)."""
        inbox = self._inbox
        while inbox:
            msg = inbox.popleft()
            if self._matches_filters(msg):
                return msg
        return None


# what python-can itself may pass to any interface (from its configuration or the caller)
_PYTHON_CAN_KEYWORDS = frozenset(("can_filters", "bitrate", "receive_own_messages", "fd", "data_bitrate"))


class RigSimBus(can.BusABC):
    """The controller's side of an in-process simulated rig."""

    def __init__(self, channel: Any = "default", rate_hz: float = 1000.0, seed: int | None = None,
                 faults: Any = None, watchdog_s: float | None = None, valve_hold_s: float | None = None,
                 **kwargs: Any):
        from rig_sim import config as rigcfg
        from rig_sim.faults import FaultPlan, parse_fault
        from rig_sim.node import NodeSettings, RigNode
        from rig_sim.plant import build_plant

        unknown = sorted(set(kwargs) - _PYTHON_CAN_KEYWORDS)
        if unknown:  # a typo must not pass for an option (python-can hands every --bus-option on)
            raise ValueError(f"rigsim: unknown bus option(s) {', '.join(unknown)}; it takes rate_hz, seed, "
                             f"faults, watchdog_s, valve_hold_s")
        name = str(channel or "default")
        if name == "default":
            cfg = rigcfg.default_rig_config()
        elif name == "benchmark":
            cfg = rigcfg.benchmark_rig_config()
        else:
            cfg = rigcfg.load_rig_config(name)
        rate_hz = float(rate_hz)
        if not rate_hz > 0:
            raise ValueError(f"expected rate_hz > 0, got {rate_hz}")
        if isinstance(faults, str):
            faults = [f for f in faults.split(";") if f]
        plan = FaultPlan([parse_fault(f) for f in faults or []], seed=cfg.sim.seed if seed is None else seed)
        self._to_rig: deque = deque()
        self._from_rig: deque = deque()
        s = cfg.safety
        settings = NodeSettings(clock="lockstep", period_s=1.0 / rate_hz,
                                watchdog_timeout_s=float(watchdog_s or s.watchdog_timeout_s),
                                valve_hold_s=(rigcfg.valve_hold_s(cfg) if valve_hold_s is None
                                              else float(valve_hold_s)),
                                lockstep_timeout_s=math.inf,
                                stroke_limit_m=s.stroke_limit_m, force_limit_n=s.force_limit_n,
                                min_supply_pressure_pa=s.min_supply_pressure_pa)
        self.rig_config = cfg
        self.node = RigNode(_Pipe(self._to_rig, self._from_rig), Link("RIG", load_database()),
                            build_plant(cfg, seed=cfg.sim.seed if seed is None else seed), settings, plan)
        self.channel_info = f"rigsim in-process rig '{cfg.profile.name}' (lockstep, {rate_hz:g} Hz)"
        super().__init__(channel=name, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._to_rig.append(msg)
        while self._to_rig:
            self.node.poll(0.0)

    def _recv_internal(self, timeout: float | None):
        if self._from_rig:
            return self._from_rig.popleft(), False
        return None, False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame from the rig, or ``None`` at once (BusABC.recv would spin until timeout)."""
        while self._from_rig:
            msg = self._from_rig.popleft()
            if self._matches_filters(msg):
                return msg
        return None

    def shutdown(self) -> None:
        self.node.shutdown()
        self.node.bus.shutdown()
        super().shutdown()
