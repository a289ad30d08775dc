"""A bus of its own for each ``rths demo`` (issue 14): two demos started together never hear each other.

``rths demo`` starts a rig of its own per case. Two demos on one bus would each hear the other's rig
and controller (the sessions keep the rigs apart, but a controller cannot tell two rigs' feedback
apart). So:

* **a private bus by default.** When the user named no channel or port (the embedded default's host
  bus ``rths``, or ``-i hub`` on the default port), the demo takes one of its own: the host-bus channel
  ``demo-<pid>``, or a free hub port on 127.0.0.1, and passes it to the rigs it starts;
* **a named bus is checked.** On a bus the user chose (``--channel``, ``--hub-port``, the environment, a
  python-can configuration, vcan0) the demo listens for :data:`LISTEN_S` before it starts each rig;
  any frame of this protocol heard there means someone else uses it, and the demo refuses with a
  :class:`BusInUseError` instead of starting a rig beside theirs.
"""
from __future__ import annotations

import dataclasses
import os
import socket
import time

from rths_common.errors import BusError
from rths_common.link import bus as busmod
from rths_common.link.codec import SENDER, load_database

LISTEN_S = 0.3  # RIG_Status goes out at 10 Hz even on an idle rig: three of them


class BusInUseError(BusError):
    """Another rig or controller is on the bus this demo would use."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def private_bus(spec: busmod.BusSpec, bus_args: list[str], *, channel_given: bool,
                port_given: bool) -> tuple[busmod.BusSpec, list[str], bool]:
    """``(spec, bus_args, private)``: this demo's own bus where the user named none, else ``spec``."""
    if spec.interface == busmod.HOSTBUS and not channel_given and spec.origin.startswith("embedded default") \
            and not os.environ.get(busmod.HOSTBUS_CHANNEL_ENV):
        channel = f"demo-{os.getpid()}"
        return (dataclasses.replace(spec, channel=channel, origin=f"{spec.origin}; this demo's own channel"),
                [*bus_args, "--interface", busmod.HOSTBUS, "--channel", channel], True)
    if spec.interface == busmod.HUB and not port_given and not os.environ.get(busmod.HUB_PORT_ENV):
        port = _free_port()
        return (dataclasses.replace(spec, hub_port=port, origin=f"{spec.origin}; this demo's own hub port"),
                [*bus_args, "--hub-port", str(port)], True)
    return spec, bus_args, False


def frames_heard(spec: busmod.BusSpec, seconds: float = LISTEN_S) -> int:
    """Frames of this protocol heard on ``spec`` within ``seconds`` (0 for a hub nobody runs)."""
    if spec.interface == busmod.HUB:
        from rths_common.link import hub

        if not hub.port_open(spec.hub_port):
            return 0
        bus = hub.connect(spec.hub_port)
    else:
        bus = busmod.open_bus(spec)
    ours = {m.frame_id for m in load_database().messages if m.name in SENDER}
    heard = 0
    try:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            frame = bus.recv(timeout=left)
            if frame is not None and frame.arbitration_id in ours:
                heard += 1
    finally:
        bus.shutdown()
    return heard


def check_bus_free(spec: busmod.BusSpec) -> None:
    """Raise :class:`BusInUseError` if someone else's frames are on ``spec``."""
    heard = frames_heard(spec)
    if heard:
        raise BusInUseError(
            f"{spec.describe()} is in use: {heard} frames of a rig or controller heard in {LISTEN_S:g} s "
            "before this demo started its rig (another rths demo, rig-sim run or rths run?); give this "
            "demo a bus of its own (--channel NAME for the host bus, --hub-port PORT for the hub), or "
            "run it without naming one")
