"""Two separate OS processes, `rig-sim run` and `rths ping`, over real python-can buses."""
from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import time

import pytest

from rths_common.link.bus import vcan0_available
from rths_common.link.hub import port_open
from tests.conftest import program, start, wait_ready

pytestmark = pytest.mark.integration

N_FRAMES = 2000


def _ping_json(*bus_args: str, count: int = N_FRAMES, timeout_s: float = 90) -> dict:
    out = subprocess.run(program("rths") + ["ping", "--count", str(count), "--rate", "1000", "--json",
                                             *bus_args], capture_output=True, text=True, timeout=timeout_s)
    assert out.returncode in (0, 1), out.stderr
    return json.loads(out.stdout)


def _assert_no_loss(result: dict) -> None:
    assert result["sent"] == N_FRAMES
    assert result["lost"] == 0 and result["received"] == N_FRAMES, result
    # nothing arrived corrupted, stale or out of order on a loss-free local bus
    for kind in ("crc_error", "counter_repeat", "counter_jump", "wrong_length", "out_of_range"):
        assert result["errors"][kind] == 0, result["errors"]


def test_ping_over_loopback_hub(hub_port):
    rig = start("rig-sim", "run", "--interface", "hub", "--quiet")
    try:
        wait_ready(rig)
        result = _ping_json("--interface", "hub")
    finally:
        rig.send_signal(signal.SIGTERM)
        rig.wait(timeout=20)
    _assert_no_loss(result)
    assert result["rtt_us"]["p50"] > 0
    assert rig.returncode == 0, rig.stderr.read()


def test_embedded_default_is_the_host_bus_here_and_leaves_nothing_behind(hub_port, private_hostbus):
    """No --interface at all: the programs agree on the embedded default (the host bus where vcan0 is
    missing), every command is answered, no hub is started and no socket is left behind."""
    ok, _ = vcan0_available()
    if ok:
        pytest.skip("vcan0 exists here: the embedded default is vcan0, tested in test_ping_over_vcan0")
    rig = start("rig-sim", "run", "--quiet")
    try:
        line = wait_ready(rig)
        assert f"host bus {private_hostbus} (embedded default" in line, line
        result = _ping_json(count=N_FRAMES)
    finally:
        rig.send_signal(signal.SIGINT)
        rig.wait(timeout=20)
    assert rig.returncode == 0, rig.stderr.read()
    _assert_every_command_answered(result)
    assert not port_open(hub_port)  # the hub_port fixture also checks that no hub is left
    assert [p.name for p in private_hostbus.iterdir()] == ["generation"]


def _assert_every_command_answered(result: dict) -> None:
    """Every command got its feedback, nothing corrupted, stale or lost on the way. (``lost`` in the
    result counts round trips that could not be paired because a reply came more than 16 commands late:
    a scheduling delay of this machine, not a frame the bus lost.)"""
    assert result["sent"] == N_FRAMES and result["received"] == N_FRAMES, result
    for kind in ("crc_error", "counter_repeat", "counter_jump", "wrong_length", "out_of_range"):
        assert result["errors"][kind] == 0, result["errors"]


def test_ping_over_the_host_bus_by_name(private_hostbus):
    """`-i hostbus -c DIR` explicitly, as a user on another python-can program would name it."""
    rig = start("rig-sim", "run", "-i", "hostbus", "-c", str(private_hostbus), "--quiet")
    try:
        wait_ready(rig)
        result = _ping_json("-i", "hostbus", "-c", str(private_hostbus))
    finally:
        rig.send_signal(signal.SIGTERM)
        rig.wait(timeout=20)
    assert rig.returncode == 0, rig.stderr.read()
    _assert_every_command_answered(result)
    assert result["rtt_us"]["p50"] > 0


@pytest.mark.netns
def test_ping_over_udp_multicast_in_private_netns(tmp_path):
    """udp_multicast only inside a network namespace this test creates: it never reaches the LAN."""
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs root, unshare and ip to create a private network namespace")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"unshare -n refused: {probe.stderr.decode().strip()}")
    group = "239.74.163.2"
    rig = " ".join(map(shlex.quote, program("rig-sim") + ["run", "-i", "udp_multicast", "-c", group,
                                                           "--quiet", "--duration", "40"]))
    ping = " ".join(map(shlex.quote, program("rths") + ["ping", "-i", "udp_multicast", "-c", group,
                                                         "--count", str(N_FRAMES), "--rate", "1000",
                                                         "--json"]))
    script = (f"set -e; ip link set lo up; ip link set lo multicast on; "
              f"ip route add 224.0.0.0/4 dev lo; {rig} > {tmp_path}/rig.out 2>&1 & rig=$!; "
              f"{ping} > {tmp_path}/ping.json; rc=$?; kill -TERM $rig; wait $rig; exit $rc")
    out = subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True,
                         timeout=120, env=dict(os.environ))
    assert out.returncode == 0, out.stderr + (tmp_path / "rig.out").read_text()
    result = json.loads((tmp_path / "ping.json").read_text())
    _assert_no_loss(result)


@pytest.mark.vcan
def test_ping_over_vcan0():
    ok, why = vcan0_available()
    if not ok:
        pytest.skip(f"SocketCAN vcan0 unavailable: {why}")
    rig = start("rig-sim", "run", "-i", "socketcan", "-c", "vcan0", "--quiet")
    try:
        wait_ready(rig)
        result = _ping_json("-i", "socketcan", "-c", "vcan0")
    finally:
        rig.send_signal(signal.SIGTERM)
        rig.wait(timeout=20)
    _assert_no_loss(result)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_exit_cleanly_and_release_the_hub(hub_port, sig):
    rig = start("rig-sim", "run", "--interface", "hub")
    ping = None
    try:
        wait_ready(rig)
        ping = start("rths", "ping", "--interface", "hub", "--count", "100000", "--rate", "1000")
        # the signal must reach a ping that is talking to the rig (its first line says so), not one
        # still importing numpy: on a loaded machine that takes longer than any fixed sleep
        wait_ready(ping, timeout_s=60.0, marker="the rig answers")
        time.sleep(1.0)
        ping.send_signal(sig)
        _, ping_err = ping.communicate(timeout=20)
        rig.send_signal(sig)
        _, rig_err = rig.communicate(timeout=20)
    finally:  # a failed wait must not leave a real-time rig-sim running after the test
        for proc in (ping, rig):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    for name, proc, err in (("rths ping", ping, ping_err), ("rig-sim", rig, rig_err)):
        assert "Traceback" not in err, f"{name}: {err}"
        assert proc.returncode in (0, 130), f"{name} exited {proc.returncode}: {err}"
    # the hub exits after its idle grace once both have left (checked by the hub_port fixture too)
    deadline = time.monotonic() + 10
    while port_open(hub_port) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not port_open(hub_port)
