"""Values that used to be accepted without a word (issue 14 item 5) are refused with the key, the value,
the allowed range and where the value came from (command line option or TOML file)."""
from __future__ import annotations

import time

import can
import numpy as np
import pytest

from controller import cli as rths_cli
from controller.commands.ping import PingResult
from controller.runtime.session import crc_hint
from rths_common.link.codec import NOT_FOR_US, Link
from tests.conftest import REPO

SINE = REPO / "tests" / "files" / "sine_1hz_10mm.toml"


pytestmark = pytest.mark.usefixtures("keep_signal_handlers")  # every test runs a CLI that installs its own


def _error(capsys, argv) -> str:
    t0 = time.monotonic()
    code = rths_cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and time.monotonic() - t0 < 5.0  # at once, not after a wait
    return err


@pytest.mark.parametrize("argv, needles", [
    (["ping", "-i", "rigsim", "-b", "1000000000"], ["'--bitrate' in command line", "<= 1000000", "1000000000"]),
    (["ping", "-i", "rigsim", "--wait", "-1"], ["'wait' in command line", "0 <= --wait", "got -1"]),
    (["ping", "-i", "hub", "--hub-port", "70000"], ["'--hub-port' in command line", "<= 65535", "70000"]),
    # 1000 Hz of command + feedback at 100 kbit/s: 270 % of what the wire carries
    (["ping", "-i", "rigsim", "-b", "100000", "--rate", "1000"], ["'rate' in command line", "<= 370 Hz",
                                                                   "270 % bus load"]),
    (["ping", "-i", "rigsim", "--bus-option", "foo=1"], ["rigsim: unknown bus option(s) foo", "rate_hz"]),
])
def test_bus_and_ping_options_outside_their_range_are_refused(capsys, argv, needles):
    err = _error(capsys, argv)
    for needle in needles:
        assert needle in err, err


def test_a_target_frequency_above_nyquist_is_refused_naming_where_it_came_from(capsys, tmp_path):
    err = _error(capsys, ["run", str(SINE), "-i", "rigsim", "--out", str(tmp_path),
                          "--set", "target.frequency_hz=1e6"])
    assert "key 'target.frequency_hz' in command line (--set)" in err
    assert "< rate_hz / 2 = 500 Hz" in err and "got 1e+06" in err
    in_file = tmp_path / "fast.toml"
    in_file.write_text(SINE.read_text().replace("frequency_hz = 1.0", "frequency_hz = 1e6"))
    err = _error(capsys, ["run", str(in_file), "-i", "rigsim", "--out", str(tmp_path)])
    assert f"key 'target.frequency_hz' in {in_file}" in err and "command line" not in err
    # the rate from the command line makes a file's 400 Hz an alias: the rate's origin is in the message
    ok = tmp_path / "fourhundred.toml"
    ok.write_text(SINE.read_text().replace("frequency_hz = 1.0", "frequency_hz = 400.0"))
    err = _error(capsys, ["run", str(ok), "-i", "rigsim", "--out", str(tmp_path), "--rate", "500"])
    assert "< rate_hz / 2 = 250 Hz" in err


def test_an_option_error_is_attributed_to_the_option_not_the_file(capsys, tmp_path):
    err = _error(capsys, ["run", str(SINE), "-i", "rigsim", "--out", str(tmp_path), "--rate", "-5"])
    assert "key 'test.rate_hz' in command line (--rate)" in err
    err = _error(capsys, ["run", str(SINE), "-i", "rigsim", "--out", str(tmp_path), "--set", "safety.hold_s=-1"])
    assert "key 'safety.hold_s' in command line (--set)" in err and "got -1" in err


def test_rig_frames_with_crc_errors_are_named_when_the_rig_does_not_answer(db):
    link, rig = Link("RTHS", db), Link("RIG", db)
    assert crc_hint(link) == ""
    msg = rig.encode("RIG_Feedback", {"command_counter_echo": 0, "disp_m": 0.0, "force_n": 0.0})
    bad = bytearray(msg.data)
    bad[0] ^= 0xFF
    for _ in range(3):
        link.classify(can.Message(arbitration_id=msg.arbitration_id, data=bytes(bad), is_extended_id=False), 0)
    assert "3 frames from the rig arrived but failed their E2E CRC" in crc_hint(link)


def test_ping_does_not_count_its_own_looped_back_frames_as_errors(db):
    link = Link("RTHS", db)
    own = link.encode("RTHS_Command", {"command_mode": 0, "valve_cmd_v": 0.0, "cycle_count": 0, "session_id": 0})
    for _ in range(5):
        assert link.classify(own, 0).kind == NOT_FOR_US
    out = PingResult(sent=5, received=5, lost=0, rtt_us=np.zeros(5), link=link, late_sends=0,
                     duration_s=0.01).as_dict("bus")
    assert out["own_frames_heard"] == 5 and not any(out["errors"].values())
