"""Where a host bus channel lives, who may use it, and its files: the members' sockets and the shared
``generation`` word that tells members a new one joined (see docs/hostbus.md).

A name means ``$XDG_RUNTIME_DIR/rths-hostbus/<name>``, else ``<tmp>/rths-hostbus-<uid>/<name>``; an
absolute path is used as it is. Directories are created with mode 0700 and refused if they are not
plain directories of this user that nobody else may enter: anyone who can enter one can inject frames.
Errors are :class:`can.CanInitializationError` naming the path (python-can's contract for opening).
"""
from __future__ import annotations

import logging
import mmap
import os
import re
import stat
import tempfile
from pathlib import Path
from typing import Any

import can

log = logging.getLogger(__name__)

_CHANNEL_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
GENERATION_FILE = "generation"
SOCKET_SUFFIX = ".sock"
MEMBER_NAME = re.compile(r"(\d+)-[0-9a-f]{8}\.sock")  # <pid>-<sender id>.sock


def default_root() -> Path:
    """Where named channels live: ``$XDG_RUNTIME_DIR/rths-hostbus``, else ``<tmp>/rths-hostbus-<uid>``."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isabs(xdg) and os.path.isdir(xdg):
        return Path(xdg) / "rths-hostbus"
    return Path(tempfile.gettempdir()) / f"rths-hostbus-{os.geteuid()}"


def channel_directory(channel: Any) -> Path:
    """The directory of ``channel``: an absolute path as it is, a name under :func:`default_root`."""
    name = str(channel)
    if os.path.isabs(name):
        return Path(name)
    if not _CHANNEL_NAME.fullmatch(name):
        raise can.CanInitializationError(
            f"hostbus channel: expected a name of letters, digits, '_', '.', '-' (at most 64) or an "
            f"absolute directory path, got {name!r}")
    return default_root() / name


def private_directory(path: Path) -> None:
    """Create ``path`` (mode 0700) if missing; insist that it is our directory and nobody else's."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError as err:
        raise can.CanInitializationError(
            f"hostbus: cannot create the channel directory {path}: {err.strerror or err}") from err
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode):
        raise can.CanInitializationError(
            f"hostbus: {path} is not a directory (a symlink or a file); remove it or choose another "
            f"channel")
    if st.st_uid != os.geteuid():
        raise can.CanInitializationError(
            f"hostbus: directory {path} belongs to uid {st.st_uid}, expected uid {os.geteuid()} (this "
            f"user); remove it or choose another channel")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise can.CanInitializationError(
            f"hostbus: directory {path} has mode {mode:04o}, expected 0700 (group or others could "
            f"inject frames); fix it with `chmod 700 {path}` or choose another channel")


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (a zombie not yet reaped counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def member_name(pid: int, sender_id: int) -> str:
    """The socket file name of a member: its process and its 32-bit sender id."""
    return f"{pid}-{sender_id:08x}{SOCKET_SUFFIX}"


def open_generation(directory: Path) -> tuple[int, mmap.mmap]:
    """The channel's 8-byte ``generation`` file, opened (created if need be) and mapped."""
    path = directory / GENERATION_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    except OSError as err:
        raise can.CanInitializationError(f"hostbus: cannot open {path}: {err.strerror or err}") from err
    try:
        if os.fstat(fd).st_size < 8:
            os.ftruncate(fd, 8)
        return fd, mmap.mmap(fd, 8)
    except (OSError, ValueError) as err:
        os.close(fd)
        raise can.CanInitializationError(f"hostbus: cannot map {path}: {err}") from err


def remove_if_stale(directory: Path, name: str) -> None:
    """Remove a member's socket file nobody listens on, once the process that made it is gone."""
    m = MEMBER_NAME.fullmatch(name)
    if m is None or pid_alive(int(m.group(1))):
        return
    try:
        os.unlink(directory / name)
        log.info("hostbus: removed the stale socket %s", directory / name)
    except OSError:
        pass
