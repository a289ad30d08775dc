"""Bus selection shared by both programs: python-can's own registry is the plug-in point.

Precedence, resolved once at start:

1. ``--interface`` / ``--channel`` / ``--bitrate`` on the command line;
2. python-can's own configuration: ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` environment
   variables, ``CAN_CONFIG``, ``~/.canrc`` or ``can.ini`` contexts (``--can-context``);
3. the embedded default: SocketCAN ``vcan0`` if the kernel has it, otherwise the host bus
   (``hostbus``: AF_UNIX datagrams between the processes of this host, no relay process, see
   :mod:`rths_common.link.hostbus`), channel ``$RTHS_HOSTBUS_CHANNEL`` or ``rths``.

``--interface hub`` names the loopback hub (python-can-remote bound to 127.0.0.1, started on demand,
see :mod:`rths_common.link.hub`), the default before the host bus. Nothing binds or sends anywhere but
loopback or the host unless the user names a real interface.
"""
from __future__ import annotations

import logging
import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import can.util

from rths_common.errors import BusError

log = logging.getLogger(__name__)

HUB = "hub"
DEFAULT_HUB_PORT = 54701
HUB_PORT_ENV = "RTHS_HUB_PORT"
HOSTBUS = "hostbus"
DEFAULT_HOSTBUS_CHANNEL = "rths"
HOSTBUS_CHANNEL_ENV = "RTHS_HOSTBUS_CHANNEL"


@dataclass(frozen=True)
class BusSpec:
    """Which bus to open; ``origin`` says where the choice came from (for logs and the run folder)."""

    interface: str
    channel: str | None
    bitrate: int | None
    origin: str
    hub_port: int = DEFAULT_HUB_PORT
    extra: tuple[tuple[str, Any], ...] = ()

    def describe(self) -> str:
        rate = f" @ {self.bitrate} bit/s" if self.bitrate else ""
        if self.interface == HUB:
            return f"loopback hub ws://127.0.0.1:{self.hub_port}/ ({self.origin})"
        if self.interface == HOSTBUS:
            from rths_common.link.hostbus_channel import channel_directory

            try:
                where = str(channel_directory(self.channel or DEFAULT_HOSTBUS_CHANNEL))
            except can.CanError:
                where = repr(self.channel)
            return f"host bus {where} ({self.origin})"
        return f"{self.interface}:{self.channel}{rate} ({self.origin})"


def socketcan_available() -> tuple[bool, str]:
    """Whether this kernel offers SocketCAN; the reason if not (for skips and messages)."""
    if not hasattr(socket, "PF_CAN"):
        return False, "this Python has no socket.PF_CAN"
    try:
        s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as err:
        return False, f"socket(PF_CAN) failed: {err.strerror or err}"
    s.close()
    return True, ""


def interface_exists(name: str) -> bool:
    return Path("/sys/class/net", name).exists()


def vcan0_available() -> tuple[bool, str]:
    ok, why = socketcan_available()
    if not ok:
        return False, why
    if not interface_exists("vcan0"):
        return False, "no network interface vcan0 (create it with tools/vcan-up.sh)"
    return True, ""


def hub_port_from_env(default: int = DEFAULT_HUB_PORT) -> int:
    raw = os.environ.get(HUB_PORT_ENV)
    if raw is None:
        return default
    try:
        port = int(raw)
    except ValueError:
        raise BusError(f"{HUB_PORT_ENV}: expected a TCP port number 1024..65535, got {raw!r}") from None
    if not 1024 <= port <= 65535:
        raise BusError(f"{HUB_PORT_ENV}: expected a TCP port number 1024..65535, got {port}")
    return port


def hostbus_channel_from_env(default: str = DEFAULT_HOSTBUS_CHANNEL) -> str:
    """The host bus channel of the embedded default: ``$RTHS_HOSTBUS_CHANNEL`` (a name or an absolute
    directory), else ``rths``."""
    raw = os.environ.get(HOSTBUS_CHANNEL_ENV)
    if raw is None or raw == "":
        return default
    from rths_common.link.hostbus_channel import channel_directory

    try:
        channel_directory(raw)
    except can.CanError as err:
        raise BusError(f"{HOSTBUS_CHANNEL_ENV}: {err}") from None
    return raw


def available_interfaces() -> list[str]:
    return sorted(set(can.VALID_INTERFACES) | {HUB})


def resolve(interface: str | None = None, channel: str | None = None, bitrate: int | None = None,
            *, hub_port: int | None = None, can_context: str | None = None) -> BusSpec:
    """Decide which bus to use (see the module docstring for the precedence)."""
    port = hub_port if hub_port is not None else hub_port_from_env()
    if interface is not None:
        if interface not in available_interfaces():
            raise BusError(f"unknown CAN interface {interface!r}; available: "
                           f"{', '.join(available_interfaces())}")
        if interface == HUB:
            return BusSpec(HUB, None, bitrate, "command line", port)
        if interface == HOSTBUS and channel is None:
            return BusSpec(HOSTBUS, hostbus_channel_from_env(), bitrate, "command line", port)
        if channel is None and interface not in ("virtual",):
            cfg = _python_can_config(can_context)
            channel = cfg.get("channel") if cfg and cfg.get("interface") == interface else None
        return BusSpec(interface, channel, bitrate, "command line", port)
    cfg = _python_can_config(can_context)
    if cfg:
        iface = cfg["interface"]
        if iface not in available_interfaces():
            raise BusError(f"python-can configuration names unknown interface {iface!r}; available: "
                           f"{', '.join(available_interfaces())}")
        extra = tuple((k, v) for k, v in cfg.items() if k not in ("interface", "channel", "bitrate"))
        return BusSpec(iface, None if cfg.get("channel") is None else str(cfg["channel"]),
                       bitrate or cfg.get("bitrate"), "python-can configuration", port, extra)
    ok, why = vcan0_available()
    if ok:
        return BusSpec("socketcan", "vcan0", bitrate, "embedded default: vcan0 exists", port)
    return BusSpec(HOSTBUS, hostbus_channel_from_env(), bitrate, f"embedded default: {why}", port)


def _python_can_config(context: str | None) -> dict[str, Any] | None:
    """python-can's own configuration (env vars, CAN_CONFIG, ~/.canrc), or None if it names nothing."""
    has_env = any(os.environ.get(k) for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"))
    files = [Path("~/.canrc").expanduser(), Path("can.ini"), Path("~/can.ini").expanduser()]
    if not has_env and not context and not any(p.exists() for p in files):
        return None
    try:
        cfg = dict(can.util.load_config(context=context))
    except can.CanInterfaceNotImplementedError:
        return None
    except Exception as err:  # noqa: BLE001 - python-can raises several kinds on broken files
        raise BusError(f"python-can configuration is unreadable: {err}") from err
    if not cfg.get("interface"):
        return None
    return cfg


def open_bus(spec: BusSpec, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open the bus of ``spec``; for the hub, start it first if nobody has. Errors are BusError."""
    if spec.interface == HUB:
        from rths_common.link import hub

        return hub.open_client(spec.hub_port)
    kwargs: dict[str, Any] = dict(spec.extra)
    if spec.channel is not None:
        kwargs["channel"] = spec.channel
    if spec.bitrate is not None:
        kwargs["bitrate"] = spec.bitrate
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    try:
        return can.Bus(interface=spec.interface, **kwargs)
    except can.CanInterfaceNotImplementedError as err:
        raise BusError(f"CAN interface {spec.interface!r} is not usable here: {err}") from err
    except Exception as err:  # noqa: BLE001 - a backend's own failure (a missing vendor library ends in
        # NameError inside python-can's kvaser module, others in OSError, ImportError, ...) is the user's
        # setup, never a traceback
        raise BusError(f"cannot open {spec.describe()}: {type(err).__name__}: {err}") from err
