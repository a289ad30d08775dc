"""What both command-line programs share: bus options, logging, signals, and the error contract.

An expected error (any :class:`RthsError`) prints ``error: ...`` and exits with status 2; ``--debug``
shows the traceback as well. SIGINT and SIGTERM set a stop event so that loops end cleanly (valve to
null, files closed, hub released) instead of dying mid-frame.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import traceback
from typing import Any, Callable

from rths_common.entry import EXIT_INTERRUPTED
from rths_common.errors import RthsError
from rths_common.jsonsafe import sanitize
from rths_common.link import bus as busmod

EXIT_OK = 0
EXIT_ERROR = 2


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group(
        "CAN bus",
        "Without --interface: python-can's own configuration (CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE, "
        "~/.canrc), else vcan0 if the kernel has it, else the host bus (hostbus: AF_UNIX datagrams "
        "between the programs of this host, no relay; channel $RTHS_HOSTBUS_CHANNEL or 'rths').")
    g.add_argument("--interface", "-i", metavar="NAME",
                   help="python-can interface: socketcan, pcan, kvaser, vector, remote, udp_multicast, "
                        "virtual, hostbus, ... or 'hub' for the loopback hub (python-can-remote on "
                        "127.0.0.1, started on demand)")
    g.add_argument("--channel", "-c", metavar="CH",
                   help="channel, e.g. vcan0, can0, PCAN_USBBUS1; for hostbus a name or a directory")
    g.add_argument("--bitrate", "-b", type=int, metavar="BIT_PER_S",
                   help="bus bitrate (for SocketCAN set it with `ip link`; used here for load checks)")
    g.add_argument("--hub-port", type=int, metavar="PORT",
                   help=f"TCP port of the loopback hub (default {busmod.DEFAULT_HUB_PORT} or "
                        f"${busmod.HUB_PORT_ENV})")
    g.add_argument("--can-context", metavar="NAME", help="context section of ~/.canrc to use")
    g.add_argument("--bus-option", action="append", metavar="KEY=VALUE",
                   help="extra keyword for the python-can interface, repeatable (e.g. fd=true, "
                        "rate_hz=1000 for -i rigsim); values are TOML (numbers, true/false, strings)")


# classic CAN: 1 Mbit/s at most; 5 kbit/s is the lowest rate a CAN controller is commonly set to
BITRATE_RANGE = (5_000, 1_000_000)


def check_bus_arguments(args: argparse.Namespace) -> None:
    """Refuse bus options outside what a bus can be (before anything waits on them)."""
    from rths_common.errors import ConfigError

    lo, hi = BITRATE_RANGE
    if args.bitrate is not None and not lo <= args.bitrate <= hi:
        raise ConfigError(f"expected {lo} <= --bitrate <= {hi} bit/s (classic CAN), got {args.bitrate}",
                          source="command line", key="--bitrate")
    if args.hub_port is not None and not 1 <= args.hub_port <= 65535:
        raise ConfigError(f"expected 1 <= --hub-port <= 65535 (a TCP port), got {args.hub_port}",
                          source="command line", key="--hub-port")


def bus_spec_from_args(args: argparse.Namespace) -> busmod.BusSpec:
    check_bus_arguments(args)
    spec = busmod.resolve(args.interface, args.channel, args.bitrate, hub_port=args.hub_port,
                          can_context=args.can_context)
    options = parse_key_values(args.bus_option, "--bus-option")
    if options:
        import dataclasses

        spec = dataclasses.replace(spec, extra=spec.extra + tuple(options.items()))
    return spec


def parse_key_values(items: list[str] | None, flag: str) -> dict[str, Any]:
    """``KEY=VALUE`` items with TOML values (a bare word is a string)."""
    import tomllib

    from rths_common.errors import ConfigError

    out: dict[str, Any] = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"expected KEY=VALUE, got {item!r}", source="command line", key=flag)
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    parser.add_argument("--quiet", "-q", action="store_true", help="only warnings and errors")


def setup_logging(args: argparse.Namespace, prog: str) -> None:
    level = logging.DEBUG if getattr(args, "debug", False) else (
        logging.WARNING if getattr(args, "quiet", False) else logging.INFO)
    logging.basicConfig(level=level, format=f"{prog}: %(levelname)s %(message)s", stream=sys.stderr,
                        force=True)
    for noisy in ("can", "can_remote", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(max(level, logging.WARNING))


def install_stop_handlers() -> threading.Event:
    """SIGINT/SIGTERM set the returned event (a second SIGINT raises KeyboardInterrupt)."""
    stop = threading.Event()

    def handler(signum, _frame):
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def run_main(prog: str, parser: argparse.ArgumentParser, argv: list[str] | None,
             dispatch: Callable[[argparse.Namespace], int]) -> int:
    """Parse, set up logging, dispatch; map expected errors to ``error: ...`` and exit status 2."""
    args = parser.parse_args(argv)
    setup_logging(args, prog)
    try:
        return dispatch(args)
    except RthsError as err:
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"{prog}: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK


def print_json(data: Any) -> None:
    print(json.dumps(sanitize(data), indent=2, sort_keys=False, default=_json_default))


def _json_default(obj: Any) -> Any:
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, float):
        return None
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
