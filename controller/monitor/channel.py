"""How a controller finds a running monitor, and the datagrams between them.

``rths monitor`` binds a UDP socket on 127.0.0.1, draws a random token and writes both into a file
only its user can read (mode 0600, ``$RTHS_MONITOR_FILE`` or ``~/.rths/monitor.json``). A controller
that starts a test reads that file: it publishes to that port with the token, and it accepts a STOP
datagram only from that port with that token. Somebody else on the machine cannot read the file, so
cannot forge data or a STOP, and the page needs the same token.

Datagram from the controller (one per publish, ~25 a second)::

    b"RTHSMON1" token(32 ascii) u32 n_cols u32 n_rows u32 json_len  json  float64[n_rows * n_cols]

``json`` holds the column names (every publish: a monitor may join at any time) and the snapshot of
counters (state, frame classes, indications, stalls). Rows are telemetry records, decimated.
STOP from the monitor: ``b"RTHSSTOP" token``.
"""
from __future__ import annotations

import json
import os
import secrets
import struct
from pathlib import Path
from typing import Any

from rths_common.errors import ConfigError

MAGIC = b"RTHSMON1"
STOP_MAGIC = b"RTHSSTOP"
TOKEN_LEN = 32
_HEAD = struct.Struct("<III")
HEADER_SIZE = len(MAGIC) + TOKEN_LEN + _HEAD.size


def discovery_path() -> Path:
    env = os.environ.get("RTHS_MONITOR_FILE")
    return Path(env) if env else Path.home() / ".rths" / "monitor.json"


def new_token() -> str:
    return secrets.token_hex(TOKEN_LEN // 2)


def write_discovery(path: Path, udp_port: int, token: str, http_url: str) -> None:
    """Write the file a controller reads (0600 from its creation: never readable by others)."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump({"udp_port": udp_port, "token": token, "pid": os.getpid(), "url": http_url}, fh)
    os.replace(tmp, path)


def read_discovery(path: Path) -> dict[str, Any] | None:
    """The monitor's port and token, or None when no monitor runs (no file, or its process is gone)."""
    try:
        info = json.loads(path.read_text())
        port, token, pid = int(info["udp_port"]), str(info["token"]), int(info["pid"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"unreadable monitor file ({err}); remove it or restart rths monitor",
                          source=str(path)) from None
    if len(token) != TOKEN_LEN or not 0 < port < 65536:
        raise ConfigError(f"expected a {TOKEN_LEN}-character token and a port, got {info!r}", source=str(path))
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None  # a monitor that died left its file: nobody listens
    except PermissionError:
        pass
    return {"udp_port": port, "token": token, "pid": pid}


def remove_discovery(path: Path, token: str) -> None:
    """Remove the file if it is still ours (another monitor may have replaced it)."""
    try:
        if json.loads(path.read_text()).get("token") == token:
            path.unlink()
    except (OSError, ValueError):
        pass


def pack_header(token: bytes, n_cols: int, n_rows: int, json_len: int) -> bytes:
    return MAGIC + token + _HEAD.pack(n_cols, n_rows, json_len)


def unpack(datagram: bytes, token: bytes) -> tuple[dict[str, Any], memoryview, int] | None:
    """``(info, rows_bytes, n_cols)`` of a valid datagram with our token, else None (counted by the caller)."""
    if len(datagram) < HEADER_SIZE or not datagram.startswith(MAGIC):
        return None
    if not secrets.compare_digest(datagram[len(MAGIC):len(MAGIC) + TOKEN_LEN], token):
        return None
    n_cols, n_rows, json_len = _HEAD.unpack_from(datagram, len(MAGIC) + TOKEN_LEN)
    body = memoryview(datagram)[HEADER_SIZE:]
    if len(body) != json_len + 8 * n_cols * n_rows:
        return None
    try:
        info = json.loads(bytes(body[:json_len]))
    except ValueError:
        return None
    if not isinstance(info, dict):
        return None
    return info, body[json_len:], n_cols
