"""`rths demo` on a bus of its own (issue 14 item 4): a private channel or hub port by default, a named
bus checked for someone else's rig before a rig starts, and a non-zero exit naming each aborted case."""
from __future__ import annotations

import threading
from pathlib import Path

import can
import pytest

from controller import cli as rths_cli
from controller.commands import demo
from controller.commands.demo_bus import BusInUseError, check_bus_free, frames_heard, private_bus
from rig_sim.node import NodeSettings, RigNode
from rths_common.link import bus as busmod
from rths_common.link.codec import Link
from tests.unit.test_rig_node import FakePlant


def test_the_default_bus_becomes_this_demos_own(monkeypatch):
    monkeypatch.delenv(busmod.HOSTBUS_CHANNEL_ENV, raising=False)
    monkeypatch.delenv(busmod.HUB_PORT_ENV, raising=False)
    default = busmod.BusSpec(busmod.HOSTBUS, "rths", None, "embedded default: no vcan0")
    spec, args, private = private_bus(default, [], channel_given=False, port_given=False)
    assert private and spec.channel != "rths" and args == ["--interface", "hostbus", "--channel", spec.channel]
    hub = busmod.BusSpec(busmod.HUB, None, None, "command line")
    a, args_a, _ = private_bus(hub, ["--interface", "hub"], channel_given=False, port_given=False)
    b, _, _ = private_bus(hub, ["--interface", "hub"], channel_given=False, port_given=False)
    assert a.hub_port != busmod.DEFAULT_HUB_PORT and a.hub_port != b.hub_port  # two demos: two hubs
    assert args_a == ["--interface", "hub", "--hub-port", str(a.hub_port)]


def test_a_bus_the_user_named_is_kept(monkeypatch):
    monkeypatch.delenv(busmod.HUB_PORT_ENV, raising=False)
    named = busmod.BusSpec(busmod.HOSTBUS, "lab", None, "command line")
    assert private_bus(named, ["--channel", "lab"], channel_given=True, port_given=False) == (
        named, ["--channel", "lab"], False)
    hub = busmod.BusSpec(busmod.HUB, None, None, "command line", 50123)
    assert private_bus(hub, [], channel_given=False, port_given=True)[2] is False
    monkeypatch.setenv(busmod.HUB_PORT_ENV, "50124")  # the environment names one too
    assert private_bus(hub, [], channel_given=False, port_given=False)[2] is False


def test_a_named_bus_with_a_rig_on_it_is_refused_and_a_quiet_one_is_not():
    spec = busmod.BusSpec("virtual", "demo-bus-check", None, "command line")
    check_bus_free(spec)  # nobody there
    stop = threading.Event()
    node = RigNode(can.Bus(interface="virtual", channel="demo-bus-check"), Link("RIG"), FakePlant(), NodeSettings())
    rig = threading.Thread(target=node.run, args=(stop,), daemon=True)
    rig.start()
    try:
        assert frames_heard(spec) >= 2       # an idle rig's 10 Hz status, 0.3 s
        with pytest.raises(BusInUseError, match=r"is in use: \d+ frames .*another rths demo"):
            check_bus_free(spec)
    finally:
        stop.set()
        rig.join(5)
        node.bus.shutdown()


def test_demo_exits_non_zero_naming_each_aborted_case(tmp_path, monkeypatch, capsys, keep_signal_handlers):
    def fake_demo(out_dir, **_kw):
        res = demo.DemoResult(out_dir=Path(out_dir), report=None)
        res.cases = [{"label": "ours", "final_state": "DONE", "abort_reason": None, "abort_detail": "",
                      "run_dir": "x"},
                     {"label": "published", "final_state": "ABORT", "abort_reason": "tracking_error",
                      "abort_detail": "tracking error 12 mm", "run_dir": "y"}]
        return res

    monkeypatch.setattr(demo, "run_demo", fake_demo)
    monkeypatch.setattr(demo, "format_summary", lambda result: "")
    code = rths_cli.main(["demo", "--out", str(tmp_path / "demo"), "-i", "rigsim"])
    err = capsys.readouterr().err
    assert code == 1
    assert "error: case 'published' aborted (tracking_error: tracking error 12 mm)" in err
    assert "'ours'" not in err
