"""Start-up capability check of a CAN interface (``rths check``, and before every ``rths run``).

What can be known depends on the interface; everything is reported, nothing is guessed:

* SocketCAN: bitrate, sample point, controller state (ERROR-ACTIVE / ERROR-WARNING / ERROR-PASSIVE /
  BUS-OFF), TX/RX error counters and restart settings from ``ip -details -statistics -json link show``;
  whether the link is up;
* any python-can bus: ``bus.state`` where the interface implements it, ``channel_info``;
* the bus-load of this protocol at the controller rate and the interface's bitrate.

A bus in BUS-OFF or ERROR-PASSIVE, a link that is down, or a bitrate that does not match the one
the test expects is a problem that stops ``rths run`` before anything moves.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass, field
from typing import Any

import can

from rths_common.link.bus import BusSpec
from rths_common.link.wire import bus_load, protocol_frames_per_s


@dataclass
class BusCheck:
    interface: str
    channel: str | None
    state: str | None = None
    bitrate: int | None = None
    details: dict[str, Any] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict[str, Any]:
        return {"interface": self.interface, "channel": self.channel, "state": self.state,
                "bitrate": self.bitrate, "ok": self.ok, "problems": self.problems, "notes": self.notes,
                "details": self.details}


def socketcan_link_info(channel: str) -> dict[str, Any] | None:
    """Parsed ``ip -details -statistics -json link show CHANNEL`` (None if ip is unavailable)."""
    if shutil.which("ip") is None:
        return None
    out = subprocess.run(["ip", "-details", "-statistics", "-json", "link", "show", channel],
                         capture_output=True, text=True, timeout=5)
    if out.returncode != 0:
        return None
    try:
        data = json.loads(out.stdout)
    except json.JSONDecodeError:
        return None
    return data[0] if data else None


def check_bus(spec: BusSpec, bus: can.BusABC | None, *, rate_hz: float | None = None,
              expected_bitrate: int | None = None) -> BusCheck:
    chk = BusCheck(spec.interface, spec.channel)
    if bus is not None:
        chk.details["channel_info"] = getattr(bus, "channel_info", None)
        try:
            st = bus.state
            chk.state = getattr(st, "name", str(st))
        except (NotImplementedError, AttributeError, can.CanError):
            chk.notes.append(f"interface {spec.interface} does not report a bus state")
    if spec.interface == "socketcan" and spec.channel:
        info = socketcan_link_info(spec.channel)
        if info is None:
            chk.notes.append("could not read the link with `ip -details -json link show`")
        else:
            flags = info.get("flags", [])
            chk.details["link_flags"] = flags
            if "UP" not in flags:
                chk.problems.append(f"{spec.channel} is down: `sudo ip link set {spec.channel} up ...`")
            kind = info.get("linkinfo", {}).get("info_kind")
            data = info.get("linkinfo", {}).get("info_data", {}) or {}
            chk.details["kind"] = kind
            if kind == "can":
                timing = data.get("bittiming", {}) or {}
                chk.bitrate = timing.get("bitrate")
                chk.details["sample_point"] = timing.get("sample_point")
                chk.state = data.get("state", chk.state)
                chk.details["berr_counter"] = data.get("berr_counter")
                chk.details["restart_ms"] = data.get("restart_ms")
                if chk.state in ("BUS-OFF", "ERROR-PASSIVE", "STOPPED"):
                    chk.problems.append(f"controller state {chk.state}: check termination (2 x 120 ohm), "
                                        f"wiring and that every node uses the same bitrate")
                if not data.get("restart_ms"):
                    chk.notes.append("automatic bus-off restart is off (`ip link set ... restart-ms 100`)")
            elif kind == "vcan":
                chk.notes.append("virtual CAN: no bitrate, no wire time")
    if chk.bitrate is None and spec.bitrate:
        chk.bitrate = spec.bitrate
        chk.notes.append("bitrate as given on the command line (the interface does not report it)")
    if expected_bitrate and chk.bitrate and chk.bitrate != expected_bitrate:
        chk.problems.append(f"interface bitrate {chk.bitrate} bit/s differs from the test's "
                            f"bitrate_bit_per_s {expected_bitrate}")
    if rate_hz and (chk.bitrate or expected_bitrate):
        rate = chk.bitrate or expected_bitrate
        load = bus_load(protocol_frames_per_s(rate_hz), rate)
        chk.details["bus_load_at_rate"] = round(load, 4)
        if load > 0.8:
            chk.problems.append(f"bus load at {rate_hz:g} Hz would be {load:.0%} of {rate} bit/s (> 80 %)")
    if chk.state and chk.state.upper() in ("ERROR", "PASSIVE"):
        chk.problems.append(f"python-can reports bus state {chk.state}")
    return chk
