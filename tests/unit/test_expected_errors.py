"""No traceback for an expected error (issue 14 item 5): an output folder that cannot be written is an
``error:`` with exit 2 before anything moves; a write error mid-run ramps out and keeps what was
written; a python-can backend that fails (``-i kvaser`` without Kvaser's library) is ``error:`` exit 2."""
from __future__ import annotations

import errno

import pytest

from controller import cli as rths_cli
from controller.commands.runner import run_test
from controller.config.testdef import load_test
from controller.runtime import telemetry as tm
from rig_sim import cli as rig_cli
from rths_common.link import bus as busmod
from tests.conftest import REPO

SINE = REPO / "tests" / "files" / "sine_1hz_10mm.toml"


def test_an_output_folder_that_cannot_be_written_stops_before_the_bus_is_opened(tmp_path, monkeypatch, capsys):
    def no_bus(*_a, **_k):
        raise AssertionError("the bus was opened although the run folder cannot be written")

    monkeypatch.setattr(busmod, "open_bus", no_bus)
    code = rths_cli.main(["run", str(SINE), "-i", "rigsim", "--out", "/dev/null/x", "--no-report"])
    err = capsys.readouterr().err
    assert code == 2
    assert "error: cannot create the run folder /dev/null/x/" in err and "Not a directory" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("main, prog", [(rths_cli.main, "rths"), (rig_cli.main, "rig-sim")])
def test_a_python_can_backend_that_fails_is_an_error_not_a_traceback(tmp_path, capsys, main, prog):
    # python-can's kvaser backend without Kvaser's canlib fails with NameError inside python-can
    argv = (["run", str(SINE), "--out", str(tmp_path), "--no-report"] if prog == "rths" else ["run"])
    code = main([*argv, "-i", "kvaser", "-c", "0"])
    err = capsys.readouterr().err
    assert code == 2
    assert f"{prog}: error: cannot open kvaser:0" in err and "Traceback" not in err


class FullDisk:
    """A file that takes ``budget`` bytes, then fails as a full disk does."""

    def __init__(self, fh, budget: int):
        self.fh, self.left = fh, budget

    def write(self, data: bytes) -> int:
        if len(data) > self.left:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.left -= len(data)
        return self.fh.write(data)

    def close(self) -> None:
        self.fh.close()


def test_a_full_disk_mid_run_ramps_out_and_keeps_what_was_written(tmp_path, monkeypatch):
    original = tm.ChunkWriter.__init__
    chunks = 3

    def init(self, path, dtype, chunk):
        original(self, path, dtype, chunk)
        if path.name == tm.TELEMETRY_BIN:  # three chunks fit, the fourth does not
            self._fh = FullDisk(self._fh, chunks * chunk * dtype.itemsize)

    monkeypatch.setattr(tm.ChunkWriter, "__init__", init)
    cfg = load_test(SINE, {"test.clock": "lockstep", "output.report": False, "output.can_log": "none"})
    spec = busmod.BusSpec("rigsim", "default", None, "test", extra=(("rate_hz", 1000.0),))
    path, metrics = run_test(cfg, bus_spec=spec, out_dir=tmp_path, base_dir=SINE.parent)
    assert metrics["final_state"] == "ABORT" and metrics["abort_reason"] == "write_error"
    assert "No space left on device" in metrics["abort_detail"] and "keeps the" in metrics["abort_detail"]
    tel = tm.read_telemetry(path)
    chunk = len(tel) // chunks
    assert len(tel) == chunks * chunk and len(tel) < 9000  # what was written before, complete rows
    assert list(tel["cycle"]) == list(range(len(tel)))
    events = tm.read_events(path)
    ramp = [e for e in events if e["kind"] == "state" and e["state"] == "RAMP_OUT"]
    assert ramp and ramp[0]["reason"] == "write_error"  # ramped out first, then the abort
    states = [e["state"] for e in events if e["kind"] == "state"]
    assert states[-2:] == ["RAMP_OUT", "ABORT"]
    rig_states = [e["rig_state"] for e in events if e["kind"] == "rig_state"]
    assert rig_states[-1] == "OFF"  # and the rig was released: HOLD, STOP, valve at null
