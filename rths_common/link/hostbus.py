"""python-can interface ``hostbus``: a CAN bus between the processes of one host, with no relay process.

Registered through python-can's own plug-in point (the ``can.interface`` entry point), so any python-can
program on this host can join it::

    can.Bus(interface="hostbus", channel="rths")            # <runtime dir>/rths
    can.Bus(interface="hostbus", channel="/tmp/mybus")      # an absolute path: that directory

A channel is a directory, mode 0700, owned by the user (``$XDG_RUNTIME_DIR/rths-hostbus/<name>``, else
``<tmp>/rths-hostbus-<uid>/<name>``). Every bus instance listens on one ``AF_UNIX`` ``SOCK_SEQPACKET``
socket there; a member that joins connects to every member present, so each pair of members shares one
connection, and ``send`` writes the frame on each: every node sees every frame, as on a CAN bus. One
system call per member in the sender, one wake-up in each receiver, no process in between (the loopback
hub costs two more wake-ups and a JSON/websocket encoding per frame). Nothing leaves the host:
``AF_UNIX`` has no network address, and the directory's mode keeps other users out. Why connected
records rather than datagrams to a path (a queue of 11 frames per receiver), UDP, multicast or shared
memory: docs/hostbus.md.

Joins are serialised by an ``flock`` on the channel's ``generation`` file (two members starting at once
cannot connect to each other twice); the joiner then writes a new random value into that 8-byte file,
which every member has mapped into memory: ``send`` compares it (a memory read, no system call) and
accepts new connections only when it changed; ``recv`` sees them on its listening socket. A member that
leaves or is killed (SIGKILL too) has its connections closed by the kernel: the others read what it sent
before, then end-of-file, and forget it; the socket file a kill leaves is removed by the next member
that finds it refusing connections once its process is gone.

``recv`` asks a ``poll`` set with timeout 0 which connections have something (cheaper than a read that
fails with ``EAGAIN``) and waits, if it must, in ``select`` (microseconds; ``poll``, ``epoll`` and socket
timeouts round up to whole milliseconds in CPython 3.11). A drain (``timeout=0``) after an empty one, with
one other member, reads that member first without the poll: a controller cycle's drain is then one read
and one poll. A malformed record is counted in
:attr:`HostBus.stats` by reason and dropped, never raised. ``send`` never blocks: a member whose queue
is full (~278 frames) loses that frame, counted in ``stats.overruns``. Details: docs/hostbus.md.
"""
from __future__ import annotations

import errno
import fcntl
import logging
import os
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can
from can.typechecking import CanFilters

from rths_common.link import hostbus_frame as frame
from rths_common.link.hostbus_channel import (
    MEMBER_NAME,
    channel_directory,
    default_root,
    member_name,
    open_generation,
    private_directory,
    remove_if_stale,
)

log = logging.getLogger(__name__)
_BUS_LOG = logging.getLogger("can.bus")  # where can.BusABC.recv logs each received frame

MAX_SOCKET_PATH = 107  # sun_path holds 108 bytes with the terminating NUL
_RECV_SIZE = frame.MAX_RECORD + 1  # one more: a longer (cut) record shows as too long
_GONE = (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN, errno.ECONNREFUSED)
_SEND_FLAGS = socket.MSG_NOSIGNAL
# reads within one recv() that may return nothing (malformed records, joins, ends of file) before the
# timeout is looked at again: a drain (timeout 0) reads past that many bad records at once
_MAX_FRUITLESS_READS = 64


@dataclass
class HostBusStats:
    """What one member counted. ``malformed`` by reason (:data:`hostbus_frame.REASONS`)."""

    sent: int = 0
    received: int = 0
    malformed: dict[str, int] = field(default_factory=dict)
    overruns: int = 0        # copies a member could not take (its queue was full): it lost that frame
    members_gone: int = 0    # connections that ended (a member left or was killed)
    fd_skipped: int = 0      # CAN FD frames received on a bus opened without fd=True

    @property
    def malformed_total(self) -> int:
        return sum(self.malformed.values())


class HostBus(can.BusABC):
    """One member of a host-local CAN bus (see the module docstring).

    Parameters
    ----------
    channel:
        A channel name (a directory under :func:`default_root`) or an absolute directory path.
    receive_own_messages:
        Also receive the frames this instance sends (``is_rx`` False).
    fd:
        Send and receive CAN FD frames; without it FD frames are refused on send and skipped on receive
        (as on a SocketCAN socket without ``CAN_RAW_FD_FRAMES``).
    can_filters:
        python-can filters, applied by :class:`can.BusABC`.
    """

    def __init__(self, channel: Any = "rths", can_filters: CanFilters | None = None,
                 receive_own_messages: bool = False, fd: bool = False, **kwargs: Any):
        self.directory = channel_directory(channel)
        self.channel = str(channel)
        self.stats = HostBusStats()
        self._fd = bool(fd)
        self._sender_id = int.from_bytes(os.urandom(4), "little") or 1
        self._name = member_name(os.getpid(), self._sender_id)
        self._path = str(self.directory / self._name)
        if len(os.fsencode(self._path)) > MAX_SOCKET_PATH:
            raise can.CanInitializationError(
                f"hostbus: socket path {self._path} is {len(os.fsencode(self._path))} bytes, AF_UNIX "
                f"allows {MAX_SOCKET_PATH}; choose a shorter channel directory")
        if not os.path.isabs(self.channel):
            private_directory(self.directory.parent)
        private_directory(self.directory)
        self._lock = threading.Lock()
        self._links: tuple[socket.socket, ...] = ()  # read: one connection per other member (+ own loop)
        self._tx: tuple[socket.socket, ...] = ()     # send: the connections of members still there
        self._by_fd: dict[int, socket.socket] = {}
        self._poll = select.poll()
        self._wait_set: tuple[socket.socket, ...] = ()
        self._own_out: socket.socket | None = None
        self._rr = 0
        self._direct: socket.socket | None = None  # the only member, read without a poll by the next drain
        self._accept_failed = False
        self._buf = bytearray(_RECV_SIZE)
        self._gen_fd, self._gen_map = open_generation(self.directory)
        self._listen = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._join()
        except BaseException:
            self._close_all()
            raise
        if receive_own_messages:  # a private loop: own frames come back through the same read path
            out, back = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            out.setblocking(False)
            back.setblocking(False)
            self._own_out = out
            self._set_links(self._links + (back,), self._tx + (out,))
        self.channel_info = f"hostbus {self.directory} (member {self._name})"
        self._can_protocol = can.CanProtocol.CAN_FD if self._fd else can.CanProtocol.CAN_20
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- membership -----------------------------------------------------------------------------------

    def _join(self) -> None:
        """Bind, listen, and connect to every member present, all under the channel's lock."""
        fcntl.flock(self._gen_fd, fcntl.LOCK_EX)
        try:
            try:
                self._listen.bind(self._path)
                self._listen.listen(64)
            except OSError as err:
                raise can.CanInitializationError(
                    f"hostbus: cannot create the socket {self._path}: {err.strerror or err}") from err
            self._listen.setblocking(False)
            self._gen_seen = self._gen_map[0:8]
            try:
                names = [e.name for e in os.scandir(self.directory)
                         if e.name != self._name and MEMBER_NAME.fullmatch(e.name)]
            except OSError as err:
                raise can.CanInitializationError(
                    f"hostbus: cannot list {self.directory}: {err.strerror or err}") from err
            links = [sock for sock in map(self._connect, names) if sock is not None]
            self._set_links(tuple(links), tuple(links))
            self._gen_map[0:8] = os.urandom(8)  # random, not +1: two bumps can never cancel out
        finally:
            fcntl.flock(self._gen_fd, fcntl.LOCK_UN)

    def _connect(self, name: str) -> socket.socket | None:
        path = str(self.directory / name)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        sock.setblocking(False)
        try:
            sock.connect(path)
            return sock
        except OSError as err:
            sock.close()
            if err.errno == errno.ECONNREFUSED:
                remove_if_stale(self.directory, name)
            elif err.errno != errno.ENOENT:
                log.warning("hostbus: cannot reach the member %s: %s", path, err)
            return None

    def _accept(self) -> None:
        """Take the connections of members that joined since the last look."""
        with self._lock:
            self._gen_seen = self._gen_map[0:8]  # before accepting: a later join changes it again
            new = []
            while True:
                try:
                    sock, _ = self._listen.accept()
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as err:
                    if not self._accept_failed:
                        log.warning("hostbus: accept failed on %s: %s", self._path, err)
                    self._accept_failed = True
                    break
                sock.setblocking(False)
                new.append(sock)
            if new:
                self._set_links(self._links + tuple(new), self._tx + tuple(new))

    def _drop(self, sock: socket.socket) -> None:
        """Forget a member that has gone (read to its end of file)."""
        with self._lock:
            if sock in self._links:
                self._set_links(tuple(s for s in self._links if s is not sock),
                                tuple(s for s in self._tx if s is not sock))
                self.stats.members_gone += 1
        sock.close()

    def _gone_on_send(self, sock: socket.socket) -> None:
        """A send found the member gone. Frames it sent before it went may still be queued here: they
        stay readable (as frames on a wire before a node failed reached every node) until the end of
        file, where :meth:`_drop` forgets it; with nothing queued it is forgotten now."""
        try:
            queued = sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) != b""
        except BlockingIOError:
            queued = True  # no end of file yet: the reader will see it
        except OSError:
            queued = False
        if not queued:
            self._drop(sock)
            return
        with self._lock:
            self._set_links(self._links, tuple(s for s in self._tx if s is not sock))

    def _set_links(self, links: tuple[socket.socket, ...], tx: tuple[socket.socket, ...]) -> None:
        """Install new sets of connections (with the lock held, or before anyone else can see them)."""
        poll = select.poll()  # rebuilt: membership changes are rare, reads are not
        for sock in (self._listen, *links):
            poll.register(sock, select.POLLIN)
        self._by_fd = {sock.fileno(): sock for sock in links}
        self._wait_set = (self._listen, *links)
        self._poll = poll
        self._links = links
        self._tx = tx

    @property
    def members(self) -> int:
        """How many other members this instance is connected to."""
        if self._gen_map[0:8] != self._gen_seen:
            self._accept()
        return len(self._tx) - (self._own_out is not None)

    # -- frames ---------------------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the bus. Never blocks (``timeout`` is unused): a member whose queue is full
        loses this frame, counted in ``stats.overruns``."""
        if self._is_shutdown:
            raise can.CanOperationError("hostbus: send on a bus that has been shut down")
        if self._gen_map[0:8] != self._gen_seen:
            self._accept()
        record = frame.encode(msg, self._sender_id, fd_allowed=self._fd)
        for sock in self._tx:
            try:
                sock.send(record, _SEND_FLAGS)
            except BlockingIOError:
                self.stats.overruns += 1
            except OSError as err:
                if err.errno in _GONE or err.errno == errno.EBADF:  # EBADF: closed by a reader thread
                    self._gone_on_send(sock)
                elif err.errno == errno.ENOBUFS:
                    self.stats.overruns += 1
                else:
                    raise can.CanOperationError(f"hostbus: send failed: {err}", err.errno) from err
        self.stats.sent += 1

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """:meth:`can.BusABC.recv`. For ``timeout=0`` (a drain) that method makes exactly one
        :meth:`_recv_internal` call, then filters and logs: done here without its clock and loop."""
        if timeout != 0:
            return super().recv(timeout)
        msg = self._drain_one()
        if msg is None or (self._filters is not None and not self._matches_filters(msg)):
            return None
        if _BUS_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
            _BUS_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
        return msg

    def _drain_one(self) -> can.Message | None:
        """``_recv_internal(0)``: a frame that is there now, or ``None``."""
        if self._is_shutdown:
            raise can.CanOperationError("hostbus: receive on a bus that has been shut down")
        sock = self._direct
        if sock is not None:
            # the drain before this one ended empty (as at the start of a controller cycle): a frame of
            # the only member is probably waiting, and reading it at once saves the poll; nothing
            # waiting costs a failed read (EAGAIN), then the poll
            self._direct = None
            links = self._links
            if len(links) == 1 and links[0] is sock:
                msg = self._read_from(sock)
                if msg is not None:
                    return msg
        ready = self._poll.poll(0)
        if not ready:
            links = self._links
            if len(links) == 1:
                self._direct = links[0]
            return None
        msg = self._read_one(ready)
        if msg is not None:
            return msg
        return self._look(0.0, fruitless=1)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if timeout == 0:
            return self._drain_one(), False
        if self._is_shutdown:
            raise can.CanOperationError("hostbus: receive on a bus that has been shut down")
        return self._look(timeout)

    def _look(self, timeout: float | None, fruitless: int = 0) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.perf_counter() + timeout
        while True:
            # poll(0) says which members (or a new connection) have something: one system call, and
            # cheaper than a read that fails with EAGAIN; it cannot wait precisely (whole milliseconds)
            ready = self._poll.poll(0)
            if ready:
                msg = self._read_one(ready)
                if msg is not None:
                    return msg, False
                # a new member, a malformed record, an end of file: look again at once, but a descriptor
                # that stays ready and yields nothing (accept failing) must not hold a drain for ever
                fruitless += 1
                if fruitless < _MAX_FRUITLESS_READS:
                    continue
                if deadline is None:
                    time.sleep(0.001)
                    continue
                if time.perf_counter() >= deadline:
                    return None, False
                continue
            if deadline is None:
                left = None
            else:
                left = deadline - time.perf_counter()
                if left <= 0.0:
                    if timeout == 0 and len(self._links) == 1:
                        self._direct = self._links[0]
                    return None, False
            try:
                select.select(self._wait_set, (), (), left)  # microsecond timeout; poll(0) reads it
            except (ValueError, OSError):
                pass  # a connection closed by another thread meanwhile: look again with the new set

    def _read_one(self, ready: list[tuple[int, int]]) -> can.Message | None:
        """Read one record from one of the ready descriptors, taking them in turn."""
        self._rr += 1
        fd = ready[self._rr % len(ready)][0]
        sock = self._by_fd.get(fd)
        if sock is None:
            if fd == self._listen.fileno():
                self._accept()
            return None
        return self._read_from(sock)

    def _read_from(self, sock: socket.socket) -> can.Message | None:
        """Read one record from ``sock`` (``None``: nothing there, end of file, or not a frame)."""
        try:
            size = sock.recv_into(self._buf)
        except BlockingIOError:
            return None
        except OSError as err:
            if err.errno == errno.EBADF:  # closed by a sender thread that found the member gone
                return None
            if err.errno == errno.ECONNRESET:
                # the member went with frames of ours unread: the kernel says so once, before the
                # frames it had sent us, which the next reads return, and then end of file
                return None
            if err.errno not in _GONE:
                raise can.CanOperationError(f"hostbus: receive failed: {err}", err.errno) from err
            self._drop(sock)
            return None
        if size == 0 and self._at_end(sock):  # end of file: that member has gone
            self._drop(sock)
            return None
        msg = frame.decode(self._buf, size, self.channel, self._sender_id)
        if type(msg) is str:
            self._malformed(msg, size)
            return None
        if msg.is_fd and not self._fd:
            self.stats.fd_skipped += 1
            return None
        self.stats.received += 1
        return msg

    @staticmethod
    def _at_end(sock: socket.socket) -> bool:
        """After a read of 0 bytes: end of file, or a zero-length record (nothing queued behind it)?"""
        try:
            return sock.recv(1, socket.MSG_PEEK) == b""  # empty again: end of file (or more empty records)
        except BlockingIOError:
            return False
        except OSError:
            return True

    def _malformed(self, reason: str, size: int) -> None:
        counts = self.stats.malformed
        if not counts:
            log.warning("hostbus %s: dropped a malformed record (%s, %d bytes); further ones are "
                        "counted in stats.malformed", self.directory, reason, size)
        counts[reason] = counts.get(reason, 0) + 1

    def _close_all(self) -> None:
        with self._lock:
            links, self._links, self._tx = self._links, (), ()
        for sock in (*links, self._listen, *((self._own_out,) if self._own_out else ())):
            sock.close()
        try:
            os.unlink(self._path)
        except OSError:
            pass
        try:
            self._gen_map.close()
            os.close(self._gen_fd)
        except (ValueError, OSError):
            pass

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._close_all()  # the others see end-of-file on their connection to this member
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        try:
            return [{"interface": "hostbus", "channel": e.name} for e in os.scandir(default_root())
                    if e.is_dir()]
        except OSError:
            return []
