"""The embedded loopback hub: a python-can-remote server on 127.0.0.1 with a virtual bus behind it.

Programs call :func:`ensure_hub` before connecting. If nothing listens on the port, a hub process is
started (``python -m rths_common.link.hub``), in its own session so that a Ctrl-C in the terminal reaches
the programs, not the hub. The hub counts its clients and exits by itself once the last one has left
(after a short grace, so that a program starting right behind another finds it still there), or if
nobody connects at all within the start-up grace. It binds 127.0.0.1 only.

If two programs start at the same instant, both may spawn a hub; the second cannot bind, exits at once,
and both connect to the first.

The hub is on the loop path (every frame passes through it), so it asks for SCHED_FIFO 45 pinned to the
first allowed CPU, beside the rig and away from the controller's (docs/machine.md), unless ``--no-rt``
or ``RTHS_HUB_RT=0``; while it runs, ``$TMPDIR/rths-hub-<port>.json`` says what it got.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from rths_common.errors import BusError
from rths_common.realtime import HUB_PRIORITY, enter_realtime, not_requested

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
HUB_CHANNEL = "rths-hub"
EXIT_PORT_BUSY = 3
RT_ENV = "RTHS_HUB_RT"    # "0": a hub started by this program runs at normal priority
CPU_ENV = "RTHS_HUB_CPU"  # the CPU a hub started by this program is pinned to


def url(port: int) -> str:
    return f"ws://{HOST}:{port}/"


def port_open(port: int, timeout_s: float = 0.2) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:port."""
    try:
        with socket.create_connection((HOST, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def status_path(port: int) -> Path:
    """Where a running hub says who it is and what real-time setup it got (removed when it exits)."""
    return Path(tempfile.gettempdir()) / f"rths-hub-{port}.json"


def read_status(port: int) -> dict | None:
    """The status of the hub on ``port`` (pid, real-time setup), or None if none is recorded or its
    process has gone."""
    try:
        data = json.loads(status_path(port).read_text())
        pid = int(data["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not Path(f"/proc/{pid}").exists():
        return None
    return data


def ensure_hub(port: int, *, start_timeout_s: float = 10.0) -> None:
    """Make sure a hub listens on ``port``, starting one if none does.

    The hub asks for real-time priority by default (``--no-rt`` or ``RTHS_HUB_RT=0`` in the
    environment of the program that starts it: normal priority); what it got is logged here once."""
    if port_open(port):
        return
    log.info("starting loopback hub on %s", url(port))
    subprocess.Popen(
        [sys.executable, "-m", "rths_common.link.hub", "--port", str(port)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True, close_fds=True)
    deadline = time.monotonic() + start_timeout_s
    while time.monotonic() < deadline:
        if port_open(port):
            _log_status(port)
            return
        time.sleep(0.02)
    raise BusError(f"the loopback hub did not start on {url(port)} within {start_timeout_s:g} s")


def _log_status(port: int, wait_s: float = 1.0) -> None:
    """Log the real-time line of the hub just started (it writes its status right after binding)."""
    deadline = time.monotonic() + wait_s
    while (status := read_status(port)) is None and time.monotonic() < deadline:
        time.sleep(0.02)
    log.info("hub: %s", (status or {}).get("realtime", {}).get("summary", "no real-time record"))


def open_client(port: int, *, retry_s: float = 5.0) -> can.BusABC:
    """Start the hub if needed and connect to it.

    A hub that is just exiting (its last client left a moment ago) resets new connections; that is
    transient: wait for it to go, start a new one, and connect again. A silent or foreign listener on
    the port is not transient and is reported at once.
    """
    deadline = time.monotonic() + retry_s
    while True:
        ensure_hub(port)
        ok, why = looks_like_hub(port)
        if ok:
            try:
                return connect(port, checked=True)
            except BusError as err:  # the hub may start exiting between the probe and the connect
                why = str(err.__cause__ or err)
                if not _transient(why) or time.monotonic() > deadline:
                    raise
        elif not _transient(why) or time.monotonic() > deadline:
            raise _busy(port, why)
        time.sleep(0.2)


def _transient(why: str) -> bool:
    """A refused or reset connection: a hub that is just exiting, not a foreign listener."""
    return why.startswith(("[Errno 104]", "[Errno 111]", "connection closed")) or "reset" in why


def _busy(port: int, why: str) -> BusError:
    return BusError(
        f"port {port} on {HOST} is busy: something that is not a python-can-remote hub listens "
        f"there ({why}). Free the port or choose another with --hub-port or the RTHS_HUB_PORT "
        f"environment variable")


def looks_like_hub(port: int, timeout_s: float = 3.0) -> tuple[bool, str]:
    """Ask for a websocket upgrade with a timeout (python-can-remote's own client has none, so a
    silent listener on the port would hang it forever). True if a websocket server answered 101."""
    request = (f"GET / HTTP/1.1\r\nHost: {HOST}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: cnRocy1odWItcHJvYmU=\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: can.json.v1\r\n\r\n").encode()
    try:
        with socket.create_connection((HOST, port), timeout=timeout_s) as sock:
            sock.settimeout(timeout_s)
            sock.sendall(request)
            reply = sock.recv(256)
    except socket.timeout:
        return False, f"no answer within {timeout_s:g} s"
    except OSError as err:
        return False, str(err)
    status = reply.split(b"\r\n", 1)[0].decode("latin-1", "replace")
    return (" 101 " in status + " "), (status or "connection closed without a reply")


def connect(port: int, *, checked: bool = False) -> can.BusABC:
    """A python-can ``remote`` client on the hub. A port held by something else is a clear BusError."""
    if not checked:
        ok, why = looks_like_hub(port)
        if not ok:
            raise _busy(port, why)
    try:
        return can.Bus(interface="remote", channel=url(port))
    except Exception as err:  # noqa: BLE001 - websocket/handshake failures come in many types
        raise BusError(
            f"port {port} on {HOST} is busy: something that is not a python-can-remote hub listens "
            f"there ({type(err).__name__}: {err}). Free the port or choose another with --hub-port "
            f"or the RTHS_HUB_PORT environment variable") from err


def serve(port: int, *, idle_exit_s: float = 1.5, startup_grace_s: float = 15.0,
          stop: threading.Event | None = None, on_bound=None) -> int:
    """Run the hub until it has been without clients for ``idle_exit_s`` (or ``stop`` is set).

    ``on_bound()`` is called once the port is ours (not by a hub that lost the race for it)."""
    from can_remote.server import RemoteServer

    try:
        server = RemoteServer(host=HOST, port=port, interface="virtual", channel=HUB_CHANNEL,
                              receive_own_messages=False)
    except OSError as err:
        log.warning("hub: cannot bind %s:%d: %s", HOST, port, err)
        return EXIT_PORT_BUSY
    if on_bound is not None:
        on_bound()
    stop = stop or threading.Event()
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    thread.start()
    started = time.monotonic()
    seen_client = False
    idle_since = time.monotonic()
    try:
        while not stop.wait(0.05):
            now = time.monotonic()
            # A client killed mid-write makes python-can-remote's handler raise before it removes
            # itself from server.clients; its protocol's `running` flag is cleared in any case.
            if any(getattr(c, "running", True) for c in list(server.clients)):
                seen_client = True
                idle_since = now
                continue
            if seen_client and now - idle_since >= idle_exit_s:
                break
            if not seen_client and now - started >= startup_grace_s:
                break
    finally:
        server.shutdown()
        server.server_close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rths_common.link.hub",
        description="Loopback CAN hub (python-can-remote on 127.0.0.1, virtual bus behind it). "
                    "Started on demand by rths and rig-sim; exits when its last client leaves.")
    parser.add_argument("--port", type=int, default=54701)
    parser.add_argument("--idle-exit", type=float, default=1.5, metavar="S",
                        help="exit this many seconds after the last client left (default 1.5)")
    parser.add_argument("--startup-grace", type=float, default=15.0, metavar="S",
                        help="exit if no client connects within this time (default 15)")
    parser.add_argument("--no-rt", action="store_true",
                        help=f"normal priority (also {RT_ENV}=0); default: SCHED_FIFO {HUB_PRIORITY} "
                             f"pinned with the rig to the first allowed CPU, where permitted")
    parser.add_argument("--cpu", type=int, metavar="N",
                        help=f"pin to this CPU (also {CPU_ENV}=N; default: the first allowed CPU)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="hub: %(message)s")

    logging.getLogger("can_remote").setLevel(logging.WARNING)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    # Real time before the server exists: its threads (one pair per client) inherit the policy and CPU.
    if args.no_rt or os.environ.get(RT_ENV, "1").strip() in ("0", "no", "false"):
        setup = not_requested("hub", "--no-rt" if args.no_rt else f"{RT_ENV}=0")
    else:
        cpu = args.cpu
        if cpu is None and os.environ.get(CPU_ENV, "").strip():
            try:
                cpu = int(os.environ[CPU_ENV])
            except ValueError:
                parser.error(f"{CPU_ENV}: expected a CPU number, got {os.environ[CPU_ENV]!r}")
        setup = enter_realtime(priority=HUB_PRIORITY, cpu=cpu, role="hub")
    if setup.mlockall:  # locked memory includes every thread's stack: 1 MiB each, not the 8 MiB default
        threading.stack_size(1 << 20)
    print(f"hub: {setup.summary()}", file=sys.stderr, flush=True)
    status = status_path(args.port)

    def write_status() -> None:
        tmp = status.with_name(status.name + f".{os.getpid()}.tmp")
        try:
            tmp.write_text(json.dumps({"pid": os.getpid(), "port": args.port, "realtime": setup.as_dict()}))
            tmp.replace(status)
        except OSError as err:
            log.warning("cannot write %s: %s", status, err)

    try:
        return serve(args.port, idle_exit_s=args.idle_exit, startup_grace_s=args.startup_grace, stop=stop,
                     on_bound=write_status)
    finally:
        try:
            if json.loads(status.read_text())["pid"] == os.getpid():
                status.unlink()
        except (OSError, ValueError, KeyError):
            pass


if __name__ == "__main__":
    sys.exit(main())
