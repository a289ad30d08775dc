"""The host bus's records on the socket: garbage counted by reason and never raised, the record codec,
frames no controller could send, and the direct-read fast path (split from test_hostbus.py)."""
from __future__ import annotations

import socket
import time

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rths_common.link import hostbus_frame as frame
from rths_common.link.hostbus import HostBus
from tests.unit.test_hostbus import drain, msg


def _raw_peer(bus: HostBus) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.connect(bus._path)
    return s


def _record(**over) -> bytes:
    fields = dict(magic=frame.MAGIC, version=frame.VERSION, flags=0, can_id=0x123, n=2, sender=7, ts=1.0,
                  data=b"ok")
    fields.update(over)
    return frame.HEADER.pack(fields["magic"], fields["version"], fields["flags"], fields["can_id"],
                             fields["n"], fields["sender"], fields["ts"]) + fields["data"]


GARBAGE = [
    (b"", "size"),
    (b"\x00" * 5, "size"),
    (b"\xaa" * 300, "size"),
    (_record(magic=b"XX"), "magic"),
    (_record(version=2), "version"),
    (_record(flags=0x40), "flags"),
    (_record(flags=frame.FLAG_BRS), "flags"),
    (_record()[:9] + b"\x01" + _record()[10:], "flags"),
    (_record(n=3), "length"),
    (_record(n=9, data=b"x" * 9), "length"),
    (_record(can_id=0x800), "id"),
    (_record(flags=frame.FLAG_EXTENDED, can_id=1 << 29), "id"),
]


def test_garbage_records_are_counted_by_reason_and_never_raise(buses):
    a = buses()
    raw = _raw_peer(a)
    try:
        for data, _ in GARBAGE:
            raw.send(data)
        raw.send(_record())  # a valid record behind the garbage still arrives, in the same drain
        m = a.recv(timeout=0.0)
        assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x123, b"ok")
        expected: dict[str, int] = {}
        for _, reason in GARBAGE:
            expected[reason] = expected.get(reason, 0) + 1
        assert a.stats.malformed == expected
        assert a.recv(timeout=0.0) is None
        assert a.members == 1  # a zero-length record did not end the connection
    finally:
        raw.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(min_size=0, max_size=120))
def test_random_bytes_never_raise_out_of_recv(private_hostbus, data):
    a = HostBus(channel=str(private_hostbus))
    raw = _raw_peer(a)
    try:
        raw.send(data)
        raw.send(_record())
        got = [a.recv(timeout=1.0), a.recv(timeout=0.0)]
        valid = [m for m in got if m is not None]
        assert any(m.arbitration_id == 0x123 for m in valid)
        assert a.stats.received + a.stats.malformed_total == 2 or data == _record()
    finally:
        raw.close()
        a.shutdown()


classic = st.builds(
    lambda ext, can_id, data, rtr: can.Message(
        arbitration_id=can_id % ((1 << 29) if ext else (1 << 11)), is_extended_id=ext,
        is_remote_frame=rtr, data=b"" if rtr else data, dlc=len(data)),
    st.booleans(), st.integers(0, (1 << 29) - 1), st.binary(max_size=8), st.booleans())
fd = st.builds(
    lambda ext, can_id, n, brs, esi, byte: can.Message(
        arbitration_id=can_id % ((1 << 29) if ext else (1 << 11)), is_extended_id=ext, is_fd=True,
        bitrate_switch=brs, error_state_indicator=esi, data=bytes([byte]) * n),
    st.booleans(), st.integers(0, (1 << 29) - 1), st.sampled_from(sorted(frame.FD_LENGTHS)), st.booleans(),
    st.booleans(), st.integers(0, 255))


@settings(max_examples=200, deadline=None)
@given(m=st.one_of(classic, fd))
def test_record_round_trip_keeps_every_field(m):
    rec = frame.encode(m, 42, fd_allowed=True)
    buf = bytearray(frame.MAX_RECORD + 1)
    buf[:len(rec)] = rec
    out = frame.decode(buf, len(rec), "x", own_id=1)
    assert isinstance(out, can.Message)
    assert out.equals(m, timestamp_delta=None, check_channel=False, check_direction=False)
    assert out.is_rx and out.channel == "x"


@settings(max_examples=400, deadline=None)
@given(magic=st.sampled_from([frame.MAGIC, b"HC", b"\x00\x00"]), version=st.sampled_from([1, 0, 2, 255]),
       flags=st.integers(0, 255), can_id=st.sampled_from([0, 0x7FF, 0x800, (1 << 29) - 1, 1 << 29, 2**32 - 1]),
       n=st.sampled_from([0, 1, 8, 9, 12, 13, 64, 65, 255]), reserved=st.sampled_from([b"\0\0\0", b"\0\1\0"]),
       extra=st.integers(-2, 2))
def test_the_decoding_shortcut_agrees_with_the_full_rules(magic, version, flags, can_id, n, reserved, extra):
    """decode() looks valid headers up in a table; diagnose() spells out every rule. Same verdicts."""
    head = bytearray(frame.HEADER.pack(magic, version, flags, can_id, n, 3, 2.0))
    head[9:12] = reserved
    size = max(0, min(frame.MAX_RECORD + 1, frame.HEADER.size + (0 if flags & frame.FLAG_REMOTE else n) + extra))
    buf = bytearray(frame.MAX_RECORD + 1)
    buf[:len(head)] = head
    out = frame.decode(buf, size, "x", own_id=1)
    reason = frame.diagnose(buf, size)
    if reason is None:
        assert isinstance(out, can.Message) and out.arbitration_id == can_id and out.dlc == n
    else:
        assert out == reason


def test_decoding_uses_python_cans_positional_order():
    """The fast path builds Messages positionally; it is on with the python-can installed here, and the
    round trip above goes through it."""
    assert frame._POSITIONAL


@pytest.mark.parametrize("bad, why", [
    (msg(0x800), "out of range"),
    (msg(1 << 29, is_extended_id=True), "out of range"),
    (can.Message(arbitration_id=1, is_extended_id=False, data=b"x" * 9, dlc=9), "0..8"),
    (can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=b"x" * 12), "fd=True"),
])
def test_frames_no_controller_could_send_are_refused(buses, bad, why):
    a = buses()
    with pytest.raises(can.CanOperationError, match=why):
        a.send(bad)


def test_fd_frames_need_fd_on_both_ends(buses):
    a, b, c = buses(fd=True), buses(fd=True), buses()
    a.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=b"y" * 64))
    (m,) = drain(b)
    assert m.is_fd and m.dlc == 64
    assert drain(c) == [] and c.stats.fd_skipped == 1


def test_a_full_queue_loses_frames_for_that_member_only_and_never_blocks(buses):
    a, slow, fast = buses(), buses(), buses()
    n = 2000
    got_fast = 0
    t0 = time.monotonic()
    for i in range(n):
        a.send(msg(0x1, bytes([i % 256])))
        got_fast += len(drain(fast))
    assert time.monotonic() - t0 < 60  # did not wait for the slow member (it never reads)
    assert got_fast == n
    queued = len(drain(slow))
    assert a.stats.overruns == n - queued > 0
    assert a.stats.sent == n


class _CountingPoll:
    def __init__(self, poll):
        self._poll, self.calls = poll, 0

    def poll(self, *args):
        self.calls += 1
        return self._poll.poll(*args)


def _count_polls(bus: HostBus) -> _CountingPoll:
    counter = _CountingPoll(bus._poll)
    bus._poll = counter
    return counter


def test_a_drain_after_an_empty_one_reads_the_only_member_without_a_poll_and_loses_nothing(buses):
    a, b = buses(), buses()
    assert (a.members, b.members) == (1, 1)
    assert b.recv(timeout=0.0) is None
    polls = _count_polls(b)
    for i in range(3):
        a.send(msg(0x100 + i, bytes([i])))
    assert [(m.arbitration_id, bytes(m.data)) for m in drain(b)] == [(0x100 + i, bytes([i])) for i in range(3)]
    assert polls.calls == 3  # frames 2 and 3, and the empty look at the end; frame 1 read at once
    assert b.recv(timeout=0.0) is None  # nothing waiting: the direct read fails, the poll says so
    assert polls.calls == 4 and b.stats.received == 3 and b.stats.malformed == {}


def test_garbage_read_directly_is_counted_and_the_frame_behind_it_arrives(buses):
    a = buses()
    raw = _raw_peer(a)
    try:
        assert a.recv(timeout=0.0) is None  # accepts the peer: its only member
        for data, _ in GARBAGE:
            raw.send(data)
        raw.send(_record())
        assert [(m.arbitration_id, bytes(m.data)) for m in drain(a)] == [(0x123, b"ok")]
        expected: dict[str, int] = {}
        for _, reason in GARBAGE:
            expected[reason] = expected.get(reason, 0) + 1
        assert a.stats.malformed == expected and a.members == 1
    finally:
        raw.close()


def test_a_member_gone_before_a_direct_read_is_dropped_and_the_next_one_heard(buses):
    a, b = buses(), buses()
    assert b.recv(timeout=0.0) is None
    a.send(msg(0x10))
    assert [m.arbitration_id for m in drain(b)] == [0x10]  # read at once, then the empty poll
    a.shutdown()
    assert b.recv(timeout=0.0) is None  # the direct read finds its end of file
    assert b.stats.members_gone == 1 and b.members == 0
    c = buses()
    c.send(msg(0x20))
    assert [m.arbitration_id for m in drain(b)] == [0x20]


@pytest.mark.parametrize("filters", [None, [{"can_id": 0x120, "can_mask": 0x7F0, "extended": False}]])
def test_a_drain_returns_and_logs_what_python_cans_recv_returns(buses, caplog, filters):
    """recv(timeout=0) against can.BusABC.recv itself, frame by frame, filters and receive log included."""
    tx, ours, ref = buses(), buses(can_filters=filters), buses(can_filters=filters)
    caplog.set_level(9, logger="can.bus")
    ids = [0x120, 0x130, 0x12F, 0x125, 0x020, 0x121]
    for i, can_id in enumerate(ids):
        tx.send(msg(can_id, bytes([i]), is_extended_id=can_id == 0x125))
    for _ in range(len(ids) + 2):
        caplog.clear()
        got = ours.recv(timeout=0.0)
        ours_log = [r.getMessage() for r in caplog.records]
        caplog.clear()
        want = can.BusABC.recv(ref, timeout=0.0)
        assert (got is None) == (want is None)
        if got is not None:
            assert (got.arbitration_id, bytes(got.data)) == (want.arbitration_id, bytes(want.data))
            assert ours_log == [r.getMessage() for r in caplog.records] == [f"Received: {got}"]
