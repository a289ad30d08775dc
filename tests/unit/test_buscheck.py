"""Start-up capability check and the dry run (nothing armed)."""
from __future__ import annotations

import json
import subprocess

from controller.commands import buscheck
from rths_common.link.bus import BusSpec
from tests.conftest import program

IP_JSON = {  # shape of `ip -details -statistics -json link show can0` for a PCAN-USB
    "ifname": "can0", "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"],
    "linkinfo": {"info_kind": "can", "info_data": {
        "state": "ERROR-ACTIVE", "restart_ms": 100, "berr_counter": {"tx": 0, "rx": 0},
        "bittiming": {"bitrate": 1000000, "sample_point": "0.750"}}},
}


def _spec():
    return BusSpec("socketcan", "can0", None, "test")


def test_healthy_socketcan_link(monkeypatch):
    monkeypatch.setattr(buscheck, "socketcan_link_info", lambda ch: IP_JSON)
    chk = buscheck.check_bus(_spec(), None, rate_hz=1000, expected_bitrate=1_000_000)
    assert chk.ok, chk.problems
    assert chk.bitrate == 1_000_000 and chk.state == "ERROR-ACTIVE"
    assert abs(chk.details["bus_load_at_rate"] - 0.285) < 0.001  # 2110 frames/s x 135 bit / 1 Mbit/s


def test_bus_off_down_link_and_bitrate_mismatch_are_problems(monkeypatch):
    bad = json.loads(json.dumps(IP_JSON))
    bad["flags"] = ["NOARP", "ECHO"]
    bad["linkinfo"]["info_data"]["state"] = "BUS-OFF"
    bad["linkinfo"]["info_data"]["bittiming"]["bitrate"] = 500000
    monkeypatch.setattr(buscheck, "socketcan_link_info", lambda ch: bad)
    chk = buscheck.check_bus(_spec(), None, rate_hz=2000, expected_bitrate=1_000_000)
    text = " ".join(chk.problems)
    assert not chk.ok
    assert "down" in text and "BUS-OFF" in text and "differs" in text and "bus load" in text


def test_check_and_dry_run_against_the_in_process_rig():
    out = subprocess.run(program("rths") + ["check", "-i", "rigsim", "-c", "default", "--json",
                                             "--duration", "0.5"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    dry = res["dry_run"]
    assert dry["ok"] and dry["rig_state"] == "OFF"  # answered, and never armed
    assert dry["feedback_valid"] == dry["commands_sent"] > 0
    assert dry["frames"]["sent"]["RTHS_Control"] == 0  # a dry run sends no control request at all
