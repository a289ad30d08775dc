"""The host bus (python-can interface ``hostbus``): CAN broadcast semantics between bus instances, its
record format, its timeouts, and its behaviour when a member dies or sends garbage."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import can
import pytest

from rths_common.errors import BusError
from rths_common.link import bus as busmod
from rths_common.link.hostbus import HostBus

# The controller's echo wait: up to 0.4 ms inside a 1 ms cycle whose own work is budgeted at 0.15 ms
# (issue 11, p50). A wait that ends later than 1 - 0.15 ms after the cycle start costs the deadline.
ECHO_WAIT_S = 0.0004
PERIOD_S = 0.001
COMPUTE_BUDGET_S = 0.00015
MAX_OVERSHOOT_S = PERIOD_S - COMPUTE_BUDGET_S - ECHO_WAIT_S   # 0.45 ms


def msg(can_id: int, data: bytes = b"", **kw) -> can.Message:
    kw.setdefault("is_extended_id", False)
    return can.Message(arbitration_id=can_id, data=data, **kw)


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append(m)
    return out


def test_registered_through_python_cans_entry_point():
    assert "hostbus" in can.VALID_INTERFACES
    assert busmod.resolve("hostbus").interface == "hostbus"


def test_every_member_sees_every_frame_of_the_others_once_and_in_order(buses):
    a, b, c = buses(), buses(), buses()
    assert (a.members, b.members, c.members) == (2, 2, 2)
    for i in range(50):
        a.send(msg(0x100, bytes([i, 1, 2, 3, 4, 5, 6, 7])))
    c.send(msg(0x1ABCDEF, b"\xff", is_extended_id=True))
    for rx in (b, c):
        got = drain(rx)
        from_a = [m for m in got if m.arbitration_id == 0x100]
        assert [m.data[0] for m in from_a] == list(range(50))
        assert all(m.is_rx and m.dlc == 8 and not m.is_extended_id for m in from_a)
    assert [m.arbitration_id for m in drain(a)] == [0x1ABCDEF]  # only c's frame: never its own
    # b got c's frame too, with every field
    c.send(msg(0x1ABCDEF, b"\x01\x02", is_extended_id=True))
    (m,) = drain(b)
    assert (m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc) == (0x1ABCDEF, True, b"\x01\x02", 2)


def test_own_messages_only_when_asked_and_marked_as_sent(buses):
    a = buses(receive_own_messages=True)
    b = buses()
    a.send(msg(0x10, b"a"))
    b.send(msg(0x20, b"b"))
    got = [(m.arbitration_id, m.is_rx) for m in drain(a)]
    assert sorted(got) == [(0x10, False), (0x20, True)]
    assert [(m.arbitration_id, m.is_rx) for m in drain(b)] == [(0x10, True)]  # b: not its own
    assert a.members == 1


def test_filters_are_python_cans(buses):
    a = buses()
    b = buses(can_filters=[{"can_id": 0x120, "can_mask": 0x7F0, "extended": False}])
    for can_id in (0x120, 0x12F, 0x130, 0x020):
        a.send(msg(can_id))
    a.send(msg(0x125, is_extended_id=True))
    assert [m.arbitration_id for m in drain(b)] == [0x120, 0x12F]


def _elapsed_s(bus: can.BusABC, timeout_s: float, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        assert bus.recv(timeout=timeout_s) is None
        out.append(time.perf_counter() - t0)
    return sorted(out)


def test_sub_millisecond_timeouts_are_honoured(buses):
    """recv(0.4 ms) on an empty bus: never shorter, and (median) over before the cycle's work must
    start; a wait rounded up to a whole millisecond (poll, epoll, socket timeouts) misses that."""
    _other, b = buses(), buses()  # a second member: b waits on a bus with someone on it
    waits = _elapsed_s(b, ECHO_WAIT_S, 41)
    assert waits[0] >= ECHO_WAIT_S
    assert waits[len(waits) // 2] < ECHO_WAIT_S + MAX_OVERSHOOT_S, waits
    # a drain does not wait: a millisecond tick would be a whole cycle
    drains = _elapsed_s(b, 0.0, 41)
    assert drains[len(drains) // 2] < MAX_OVERSHOOT_S, drains


def test_a_frame_ends_a_long_wait_at_once(buses):
    a, b = buses(), buses()
    timer = threading.Timer(0.05, lambda: a.send(msg(0x7FF, b"x")))
    t0 = time.perf_counter()
    timer.start()
    m = b.recv(timeout=5.0)
    elapsed = time.perf_counter() - t0
    timer.join()
    assert m is not None and m.arbitration_id == 0x7FF
    assert elapsed < 2.5  # woken by the frame (at 0.05 s), not by the 5 s timeout


def test_a_member_waiting_in_recv_hears_one_that_joins_during_the_wait(buses):
    """The waiter is woken by the new connection itself, not only by a later generation check."""
    b = buses()
    result: list = []
    waiter = threading.Thread(target=lambda: result.append(b.recv(timeout=5.0)))
    t0 = time.perf_counter()
    waiter.start()
    time.sleep(0.05)
    c = buses()
    c.send(msg(0x321))
    waiter.join()
    elapsed = time.perf_counter() - t0
    assert result[0] is not None and result[0].arbitration_id == 0x321
    assert elapsed < 2.5  # not the 5 s timeout


def test_a_member_that_joins_later_is_heard_and_hears(buses):
    a = buses()
    a.send(msg(0x1))  # nobody there: no error (as on vcan)
    b = buses()
    a.send(msg(0x2))
    b.send(msg(0x3))
    assert [m.arbitration_id for m in drain(b)] == [0x2]
    assert [m.arbitration_id for m in drain(a)] == [0x3]


def test_members_joining_at_the_same_time_are_connected_exactly_once(chan):
    opened: list[HostBus] = []
    lock = threading.Lock()
    barrier = threading.Barrier(6)

    def join():
        barrier.wait()
        bus = HostBus(channel=chan)
        with lock:
            opened.append(bus)

    threads = [threading.Thread(target=join) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert [b.members for b in opened] == [5] * 6
        opened[0].send(msg(0x55))
        assert [len(drain(b)) for b in opened[1:]] == [1] * 5  # once each: no duplicate connection
    finally:
        for b in opened:
            b.shutdown()


def test_joins_are_serialised_so_that_slow_joins_cannot_connect_twice(chan, monkeypatch):
    """Each join binds, lists the directory and connects; with the listing slowed down, joins that were
    not serialised would all bind first and then connect to each other both ways."""
    from rths_common.link import hostbus

    real_scandir = os.scandir

    def slow_scandir(path):
        time.sleep(0.05)
        return real_scandir(path)

    monkeypatch.setattr(hostbus.os, "scandir", slow_scandir)
    opened: list[HostBus] = []
    lock = threading.Lock()

    def join():
        bus = HostBus(channel=chan)
        with lock:
            opened.append(bus)

    threads = [threading.Thread(target=join) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    monkeypatch.undo()
    try:
        assert [b.members for b in opened] == [3] * 4
        opened[0].send(msg(0x56))
        assert [len(drain(b)) for b in opened[1:]] == [1] * 3
    finally:
        for b in opened:
            b.shutdown()


def test_a_member_that_leaves_is_dropped_and_leaves_no_file(buses, chan):
    a, b = buses(), buses()
    b.shutdown()
    a.send(msg(0x1))
    assert a.members == 0
    assert set(os.listdir(chan)) == {"generation", a._name}


_CHILD = """
import sys, time, can
bus = can.Bus(interface="hostbus", channel=sys.argv[1])
for i in range(10):
    bus.send(can.Message(arbitration_id=0x77, data=[i], is_extended_id=False))
print("joined", flush=True)
while True:
    bus.recv(timeout=1.0)
"""


def test_a_member_killed_with_sigkill_does_not_stop_the_others(buses, chan):
    a, b = buses(), buses()
    child = subprocess.Popen([sys.executable, "-c", _CHILD, chan], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "joined"
        assert a.members == 2
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    stale = f"{child.pid}-"
    assert any(n.startswith(stale) for n in os.listdir(chan))  # a kill leaves its socket file
    for i in range(100):
        a.send(msg(0x100, bytes([i])))  # the first send finds it gone
    assert [m.data[0] for m in drain(b) if m.arbitration_id == 0x100] == list(range(100))
    assert a.members == 1
    # what it sent before it was killed is not lost, although a found it gone before reading
    b.send(msg(0x200))
    got = drain(a)
    assert [m.data[0] for m in got if m.arbitration_id == 0x77] == list(range(10))
    assert [m.arbitration_id for m in got if m.arbitration_id != 0x77] == [0x200]
    assert a.stats.members_gone == 1
    c = buses()  # the next member to join finds the dead one's file refusing and removes it
    assert c.members == 2
    assert not any(n.startswith(stale) for n in os.listdir(chan))


def test_frames_of_a_member_that_died_with_ours_unread_are_all_read(buses):
    """The kernel reports ECONNRESET before the frames the dead member had sent: they are read, not
    dropped, and nothing is counted as malformed."""
    a, b = buses(), buses()
    for i in range(3):
        a.send(msg(0x10 + i))  # b never reads these
    for i in range(5):
        b.send(msg(0x20, bytes([i])))
    b._close_all()  # gone without a word, as a killed process
    b._is_shutdown = True
    assert [m.data[0] for m in drain(a)] == list(range(5))
    assert a.stats.malformed == {} and a.stats.members_gone == 1 and a.members == 0


def test_a_reader_thread_and_a_sender_survive_members_coming_and_going(buses, chan):
    """python-can's Notifier receives in a thread while the program sends: members that leave or die
    meanwhile are dropped by whichever thread sees it first, and neither thread gets an error."""
    a = buses()
    errors: list[BaseException] = []
    got = []
    stop = threading.Event()

    def reader():
        try:
            while not stop.is_set():
                m = a.recv(timeout=0.002)
                if m is not None:
                    got.append(m.arbitration_id)
        except BaseException as err:  # noqa: BLE001 - the test reports it
            errors.append(err)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _round in range(20):
            others = [HostBus(channel=chan) for _ in range(2)]
            for i in range(20):
                a.send(msg(0x100 + i))
                others[i % 2].send(msg(0x200))
            others[0].shutdown()
            for _ in range(5):
                a.send(msg(0x300))
            others[1]._close_all()  # gone without a word (as a killed process)
            a.send(msg(0x400))
            others[1]._is_shutdown = True
    except BaseException as err:  # noqa: BLE001
        errors.append(err)
    finally:
        stop.set()
        t.join()
    got += [m.arbitration_id for m in drain(a)]  # what the reader had not read yet
    assert errors == []
    assert got.count(0x200) == 20 * 20  # a member's frames stay readable after it has gone
    assert a.members == 0


def test_shut_down_bus_says_so(buses):
    a = buses()
    a.shutdown()
    with pytest.raises(can.CanOperationError, match="shut down"):
        a.send(msg(1))
    with pytest.raises(can.CanOperationError, match="shut down"):
        a.recv(timeout=0)


# -- the channel directory ------------------------------------------------------------------------------


def test_a_directory_others_can_use_is_refused_naming_it(tmp_path):
    d = tmp_path / "open"
    d.mkdir(mode=0o755)
    d.chmod(0o755)
    with pytest.raises(can.CanInitializationError) as err:
        can.Bus(interface="hostbus", channel=str(d))
    assert str(d) in str(err.value) and "0755" in str(err.value) and "chmod 700" in str(err.value)
    with pytest.raises(BusError, match=str(d)):
        busmod.open_bus(busmod.resolve("hostbus", str(d)))


@pytest.mark.skipif(os.geteuid() != 0, reason="chown to another user needs root")
def test_a_directory_of_another_user_is_refused(tmp_path):
    d = tmp_path / "theirs"
    d.mkdir(mode=0o700)
    os.chown(d, 65534, 65534)
    with pytest.raises(BusError, match=f"{d}.*belongs to uid 65534"):
        busmod.open_bus(busmod.resolve("hostbus", str(d)))


_UNWRITABLE = """
import os, sys
from rths_common.errors import BusError
from rths_common.link import bus as busmod, hostbus, hostbus_channel  # all imported before dropping root
spec = busmod.resolve("hostbus", sys.argv[1])
spec.describe()
if os.geteuid() == 0:
    os.setgid(65534); os.setuid(65534)
try:
    busmod.open_bus(spec)
except BusError as err:
    print(err)
"""


def test_an_unwritable_directory_is_a_bus_error_naming_it():
    """The owner without write permission (as root: checked as nobody, since root may write anywhere)."""
    base = tempfile.mkdtemp(prefix="rths-hb-ro-")
    d = os.path.join(base, "bus")
    try:
        os.mkdir(d, 0o700)
        if os.geteuid() == 0:
            os.chmod(base, 0o755)
            os.chown(d, 65534, 65534)
        os.chmod(d, 0o500)
        out = subprocess.run([sys.executable, "-c", _UNWRITABLE, d], capture_output=True, text=True,
                             timeout=60, env={**os.environ, "PYTHONPATH": os.getcwd()})
    finally:
        os.chmod(d, 0o700)
        shutil.rmtree(base, ignore_errors=True)
    assert f"cannot open {d}/generation: Permission denied" in out.stdout, out.stdout + out.stderr


def test_a_channel_below_a_file_or_with_a_bad_name_is_named(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(BusError, match=f"cannot create the channel directory {f}/bus"):
        busmod.open_bus(busmod.resolve("hostbus", str(f / "bus")))
    with pytest.raises(can.CanInitializationError, match="expected a name"):
        can.Bus(interface="hostbus", channel="../escape")
    long_dir = tmp_path / ("d" * 100)
    with pytest.raises(can.CanInitializationError, match="AF_UNIX allows 107"):
        can.Bus(interface="hostbus", channel=str(long_dir))


# ------------------------------------------------------------------ drains: the per-cycle fast path
