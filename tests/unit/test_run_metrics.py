"""One metrics.json for a run that ended and for a killed one (controller/reports/run_metrics.py).

A short hybrid test runs in lockstep against the in-process rig simulator and aborts on its tracking
limit; the runner writes metrics.json. Then the folder is made to look killed (metrics.json and
substructure.npz gone, as after a SIGKILL) and the report computes the metrics again from what is
left. The two must agree: the report's version is what the user reads about a killed run.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def aborted_hybrid_run(tmp_path_factory):
    from controller.commands.runner import run_test
    from controller.config.testdef import load_test
    from rths_common.link import bus as busmod

    tmp = tmp_path_factory.mktemp("run_metrics")
    cfg = load_test(REPO / "controller" / "config" / "scenarios" / "hybrid_vrths_elcentro_none.toml",
                    {"test.clock": "lockstep", "hybrid.duration_s": 3.0, "hybrid.pad_s": 0.0,
                     "safety.ramp_in_s": 0.05, "safety.ramp_out_s": 0.05, "safety.tracking_warn_m": 0.0005,
                     "safety.max_tracking_error_m": 0.001, "output.report": False, "output.can_log": "none"})
    spec = dataclasses.replace(busmod.resolve("rigsim", "default"), extra=(("rate_hz", 1000.0),))
    run_dir, metrics = run_test(cfg, bus_spec=spec, out_dir=None, base_dir=tmp, realtime_privileges=False,
                                run_dir=tmp / "run")
    written = json.loads((run_dir / "metrics.json").read_text())
    (run_dir / "metrics.json").unlink()
    (run_dir / "substructure.npz").unlink()
    return written, run_dir


def _same(a, b, path=""):
    """Equal as JSON values, numbers to the last bit (NaN == NaN: the file writes both as null)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), f"{path}: keys {sorted(a.keys() ^ b.keys())} differ"
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), f"{path}: {len(a)} vs {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        pass
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def test_a_killed_run_reports_what_the_runner_would_have_written(aborted_hybrid_run):
    from controller.reports.report import load_run
    from rths_common.jsonsafe import sanitize

    written, run_dir = aborted_hybrid_run
    assert written["final_state"] == "ABORT" and written["abort_reason"] == "tracking_error"
    assert written["faults"] and written["rths"]["J4_pct"] > 0  # the comparison below has teeth
    run = load_run(run_dir)
    assert not run.finished and not run.notes
    rebuilt = json.loads(json.dumps(sanitize(run.metrics)))
    for key in ("faults", "frames", "rths", "tracking", "final_state", "abort_reason", "abort_detail"):
        _same(rebuilt[key], written[key], key)
    assert rebuilt["rths"]["J4_pct"] == written["rths"]["J4_pct"]  # (said once more: J4 and J5 agree)
    assert rebuilt["rths"]["J5_pct"] == written["rths"]["J5_pct"]
    for key in ("period_error_us", "lateness_us", "compute_us", "missed_cycles", "cycles"):
        _same(rebuilt["timing"][key], written["timing"][key], f"timing.{key}")


def test_frame_classes_are_rebuilt_from_the_recorded_frames(aborted_hybrid_run, tmp_path):
    """A corrupted feedback frame in frames.bin is classified as the loop would have (CRC error)."""
    from controller.reports.run_metrics import link_stats_from_frames
    from controller.runtime.telemetry import read_frames

    written, run_dir = aborted_hybrid_run
    frames = read_frames(run_dir).copy()
    rx = np.flatnonzero(frames["rx"] & (frames["id"] == 0x120))  # RIG_Feedback
    frames["data"][rx[len(rx) // 2], 7] ^= 0xFF  # one data byte flipped: the CRC no longer matches
    stats = link_stats_from_frames(frames)
    assert stats["classes"]["crc_error"] == written["frames"]["classes"]["crc_error"] + 1
    assert stats["received_total"] == written["frames"]["received"]
