"""Frame fuzzing at bus speed into both processes during a test (tools/fuzz_frames.py).

Every frame is counted: each receiver's classes sum to the frames it received, and each class equals
what the flooder built plus what the peer sent. "Bus speed" is what a 1 Mbit/s bus can carry beside
the protocol: 7,400 frames/s of 8 bytes minus the protocol's 2,110 at 1 kHz = 5,290 frames/s (more
than that and a real bus would be saturated, delaying our frames by arbitration rather than testing
the receivers). CI form: 20,000 frames (3.8 s); long form (``--long``): 1,000,000 frames (189 s).

The ride-through test runs the hybrid test in lockstep (both programs): under a flood the loopback hub
forwards every flood frame to both clients and delays the protocol's frames by 10 ms and more, which in
real time destabilizes the loop and ends in a tracking-error abort (docs/reliability.md, finding 6) —
a limit of the hub, not of the receivers under test. In lockstep the physics advances per command, so
the hub's latency only slows the run down and the receivers' behaviour is what decides the outcome.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO
from tests.reliability.conftest import (
    HYBRID,
    RIG_RELAXED,
    TRACKING,
    assert_folder_intact,
    assert_valve_null,
    two_process_run,
)

pytestmark = pytest.mark.reliability

FUZZ = REPO / "tools" / "fuzz_frames.py"
BUS_SPEED_FPS = 7400 - 2110
# Malformed frames on protocol IDs are 1.5 % of the flood (~80/s), on the three messages that no
# detector rates (RTHS_Control, RIG_Status, RIG_Hydraulics): under the flood the hub slows the lockstep
# loop to ~13 cycles/s, so malformed commands or feedback at any useful rate would outnumber the good
# ones and stop the test (rightly: the rig's bucket, the controller's E2E rate; the malformed command
# flood test below and tests/integration cover those reactions).
NOISE_MIX = ("random_std=0.6,random_ext=0.2,remote=0.08,error=0.05,fd=0.055,"
             "bad_crc=0.005,wrong_length=0.005,out_of_range=0.005")


def _flooder(count: int, seed: int, mix: str, targets: str = "both", rate: float = BUS_SPEED_FPS,
             seconds: float = 600.0, delay: float = 0.0, messages: str | None = None) -> subprocess.Popen:
    extra = ["--messages", messages] if messages else []
    return subprocess.Popen([sys.executable, str(FUZZ), "-i", "hub", "--count", str(count), "--seed", str(seed),
                             "--delay", str(delay), *extra,
                             "--mix", mix, "--targets", targets, "--rate", str(rate), "--seconds", str(seconds)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _flood_during(result: dict, **kw):
    def during(ctl, rig, run_dir):
        proc = _flooder(**kw)
        out, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err
        result.update(json.loads(out))
    return during


def _check_counts(run, flood: dict, *, controller: bool = True) -> None:
    """Each class at each receiver = what the flooder built for it + what the peer sent
    (``controller``: also at the controller, which must then have outlived the flood)."""
    m, rig = run.metrics, run.rig
    ctl_cls, rig_cls = m["frames"]["classes"], rig["frames"]["classes"]
    assert sum(ctl_cls.values()) == m["frames"]["received"]
    assert sum(rig_cls.values()) == rig["frames"]["received_total"]
    for cls in ("crc_error", "wrong_length", "unknown_id", "out_of_range", "not_for_us"):
        if controller:
            assert ctl_cls[cls] == flood["expected"]["RTHS"][cls], (cls, ctl_cls, flood["expected"]["RTHS"])
        assert rig_cls[cls] == flood["expected"]["RIG"][cls], (cls, rig_cls, flood["expected"]["RIG"])
    # the rig received every frame the controller sent (it was up before and after the controller),
    # and nothing the flooder sent was taken for a good frame. The rig's session gate refuses some of
    # the controller's frames before its link classifies them (a STOP repeated after the rig is OFF, the
    # heartbeats of session 0 while a faulted rig still belongs to the session: docs/protocol.md
    # "Sessions"); they are counted there instead
    ctl_sent = sum(m["frames"]["sent"].values())
    refused = sum(rig["session_refusals"].values())
    assert rig_cls["valid"] + rig_cls["counter_jump"] + rig_cls["counter_repeat"] + refused == ctl_sent
    assert rig["frames"]["received_total"] + refused == ctl_sent + flood["sent_total"]


@pytest.mark.timeout(1800)  # the long form floods for ~190 s in a lockstep run of ~400 s of rig time
def test_flood_paced_at_bus_speed_is_counted_and_ridden_through(hub_port, tmp_path, long_form):
    count = 1_000_000 if long_form else 20_000
    flood_s = count / BUS_SPEED_FPS
    # the run must outlast the flood (which starts ~1-2 s after the rig): lockstep here runs at about
    # real time or up to ~2x faster, so twice the flood time of rig time (padding the record's free
    # vibration after its first 4 s) plus the start
    pad = ("--set", f"hybrid.pad_s={2.0 * flood_s + 3.0:.1f}")
    flood: dict = {}
    run = two_process_run(tmp_path, ctl_args=("--set", 'test.clock="lockstep"', *pad), test=HYBRID,
                          rig_args=("--clock", "lockstep"), rig_first=True,
                          during=_flood_during(flood, count=count, seed=11, mix=NOISE_MIX,
                                               messages="RTHS_Control,RIG_Status,RIG_Hydraulics"),
                          timeout_s=4 * flood_s + 120)
    m = run.metrics
    assert m is not None, run.ctl_stderr[-3000:]
    assert flood["sent_total"] == count and flood["send_errors"] == 0
    # paced at bus speed; what rate a shared 2-core machine sustains beside the run is a benchmark
    # figure (docs/reliability.md), not an assert: under load the flooder falls behind, and what this
    # test proves (every frame counted in its class, the run ridden through) holds at any rate
    print(f"flood: {flood['sent_total']} frames at {flood['rate_fps']:.0f} frames/s")
    assert run.rig is not None, run.rig_stderr[-3000:]
    assert "Traceback" not in run.ctl_stderr and "Traceback" not in run.rig_stderr
    assert_folder_intact(run)
    _check_counts(run, flood)
    assert m["final_state"] == "DONE", m.get("abort_detail")
    assert_valve_null(run.rig)


def test_malformed_command_flood_trips_the_rig_and_aborts(hub_port, tmp_path):
    """Malformed RTHS_Command/RTHS_Control frames at bus speed, from ~1-2 s into RUNNING: the rig's
    leaky bucket (+1 per bad command frame, -0.1 per good one, fault above 10) latches COMMAND_E2E
    within a few ms (valve null) and the controller aborts on the rig fault."""
    flood: dict = {}
    run = two_process_run(tmp_path, test=TRACKING, rig_args=RIG_RELAXED, rig_first=True,
                          during=_flood_during(flood, count=5000, seed=12, targets="rig", delay=0.5,
                                               mix="bad_crc=1,wrong_length=1,out_of_range=1"))
    m = run.metrics
    assert m is not None, run.ctl_stderr[-3000:]
    assert (m["final_state"], m["abort_reason"], m["rig_first_fault"]) == ("ABORT", "rig_fault", "COMMAND_E2E")
    assert run.rig["first_fault"] == "COMMAND_E2E"
    assert_valve_null(run.rig)
    assert_folder_intact(run)
    _check_counts(run, flood, controller=False)  # the controller left at the abort, the flood went on
