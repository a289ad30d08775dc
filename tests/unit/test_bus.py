"""Bus selection and the programs' answers to bad input before anything is sent."""
from __future__ import annotations

import os
import socket
import subprocess

import pytest

from rths_common.errors import BusError
from rths_common.link import bus as busmod
from tests.conftest import program


def test_unknown_interface_lists_the_available_ones():
    with pytest.raises(BusError) as err:
        busmod.resolve("no_such_bus")
    msg = str(err.value)
    assert "no_such_bus" in msg and "socketcan" in msg and "hub" in msg and "udp_multicast" in msg


def test_python_can_environment_configuration_is_followed(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "test-chan")
    spec = busmod.resolve()
    assert (spec.interface, spec.channel, spec.origin) == ("virtual", "test-chan", "python-can configuration")


def test_command_line_beats_environment(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    assert busmod.resolve("hub").interface == "hub"


def test_embedded_default(monkeypatch):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", "/nonexistent")
    spec = busmod.resolve()
    ok, why = busmod.vcan0_available()
    if ok:
        assert (spec.interface, spec.channel) == ("socketcan", "vcan0")
    else:
        assert spec.interface == "hostbus" and why in spec.origin
        assert spec.channel == os.environ["RTHS_HOSTBUS_CHANNEL"]  # the test's private channel


def test_embedded_default_host_bus_channel(monkeypatch):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", "/nonexistent")
    if busmod.vcan0_available()[0]:
        pytest.skip("vcan0 exists: the embedded default is vcan0")
    monkeypatch.delenv("RTHS_HOSTBUS_CHANNEL")
    spec = busmod.resolve()
    assert (spec.interface, spec.channel) == ("hostbus", "rths")
    assert spec.describe().startswith("host bus /") and spec.describe().split()[2].endswith("/rths")
    monkeypatch.setenv("RTHS_HOSTBUS_CHANNEL", "../up")
    with pytest.raises(BusError, match="RTHS_HOSTBUS_CHANNEL"):
        busmod.resolve()


def test_hub_stays_selectable(monkeypatch):
    spec = busmod.resolve("hub")
    assert spec.interface == "hub" and "loopback hub" in spec.describe()


def test_bad_hub_port_environment(monkeypatch):
    monkeypatch.setenv("RTHS_HUB_PORT", "eighty")
    with pytest.raises(BusError, match="RTHS_HUB_PORT"):
        busmod.resolve()


def test_busy_hub_port_is_reported_clearly():
    """Something that is not a hub holds the port: the program says so instead of hanging."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    try:
        out = subprocess.run(program("rths") + ["ping", "--interface", "hub", "--hub-port", str(port),
                                                 "--count", "1"], capture_output=True, text=True, timeout=60)
    finally:
        srv.close()
    assert out.returncode == 2
    assert f"port {port}" in out.stderr and "busy" in out.stderr
    assert "Traceback" not in out.stderr


def test_unknown_interface_from_the_command_line_exits_nonzero():
    out = subprocess.run(program("rig-sim") + ["run", "--interface", "bogus"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "available:" in out.stderr and "Traceback" not in out.stderr


def test_broken_dbc_is_named(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a dbc")
    out = subprocess.run(program("rths") + ["ping", "--dbc", str(bad), "--interface", "virtual"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and str(bad) in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run(program("rig-sim") + ["run", "--dbc", str(tmp_path / "missing.dbc"),
                                               "--interface", "virtual"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "missing.dbc" in out.stderr and "not found" in out.stderr
