"""Kill/stop trials: either process SIGKILLed, SIGSTOPped (then SIGCONT) or SIGTERMed at a random moment.

Whatever happens, a rig that is still alive ends with its valve at null (state OFF or FAULT, coil
current ~0), and the controller leaves a readable run folder (complete with metrics.json unless it
was SIGKILLed). CI form: 6 trials, one of each action (controller and rig killed, stopped and
SIGTERMed); long form (``--long``): 20 trials cycling through all six actions. Moments are drawn from a seeded
random source (``RTHS_RELIABILITY_SEED``, default 7), so a failing trial can be replayed.

The controller's stall detectors are relaxed (50 cycles, 0.5 s) and a run that a stall stopped before
the signal is run again; the rig keeps its default watchdog, the subject of the controller
trials. Any abort reason is an acceptable way to the end state.
"""
from __future__ import annotations

import json
import os
import random
import signal
import time

import numpy as np
import pytest

from rig_sim.config import default_rig_config
from tests.reliability.conftest import (
    RELAXED,
    assert_folder_intact,
    assert_valve_null,
    environmental_abort,
    two_process_run,
)

pytestmark = pytest.mark.reliability

ACTIONS = (("controller", "kill"), ("rig", "kill"), ("controller", "stop"), ("rig", "stop"),
           ("controller", "term"), ("rig", "term"))
CI_TRIALS, LONG_TRIALS = 6, 20  # CI: each action once, SIGTERM of either process included
SEED = int(os.environ.get("RTHS_RELIABILITY_SEED", "7"))
WATCHDOG_S = default_rig_config().safety.watchdog_timeout_s  # rig-sim default
# RUNNING lasts ~4.5 s after ~0.4 s of arming and ramp; draw moments over the whole test and a bit after
MOMENT_RANGE_S = (0.2, 5.5)


def _trial(i: int) -> tuple[str, str, float, float]:
    rng = random.Random(SEED * 1000 + i)
    who, what = ACTIONS[i % len(ACTIONS)]
    return who, what, rng.uniform(*MOMENT_RANGE_S), rng.uniform(0.05, 0.5)


@pytest.mark.parametrize("i", range(LONG_TRIALS))
def test_kill_or_stop_leaves_a_safe_rig_and_a_readable_folder(hub_port, tmp_path, long_form, i):
    if i >= CI_TRIALS and not long_form:
        pytest.skip("long form only (--long)")
    who, what, moment_s, pause_s = _trial(i)
    info = {}

    def act(ctl, rig, run_dir):
        target = ctl if who == "controller" else rig
        time.sleep(moment_s)
        info["alive_at_signal"] = ctl.poll() is None
        info["t_signal"] = time.time()
        if target.poll() is not None:
            return
        if what == "kill":
            target.send_signal(signal.SIGKILL)
        elif what == "term":
            target.send_signal(signal.SIGTERM)
        else:
            target.send_signal(signal.SIGSTOP)
            time.sleep(pause_s)
            target.send_signal(signal.SIGCONT)

    # after the controller ended, the rig keeps running for 0.5 s (>> its 100 ms watchdog) before it
    # is told to stop: its report then shows what it did on its own
    # the controller's stall detectors relaxed and a run the machine spoiled before the moment run again:
    # with the defaults (4 cycles) 19 of 20 trials here had already aborted on a stall when the signal
    # came, testing the end of an abort instead of a kill mid-test. The rig keeps its default watchdog.
    run = two_process_run(tmp_path, ctl_args=RELAXED, during=act, settle_s=0.5, timeout_s=90,
                          retry_if=lambda r: environmental_abort(r, moment_s))
    label = f"trial {i}: {what} {who} at {moment_s:.2f} s (pause {pause_s:.2f} s), seed {SEED}"
    controller_killed = who == "controller" and what == "kill" and run.ctl_rc == -signal.SIGKILL
    # the controller's folder
    if controller_killed:
        tel = run.telemetry()  # readable up to the last chunk; a cut record is dropped
        assert np.array_equal(tel["cycle"], np.arange(len(tel))), label
        assert run.events(), label
        assert (run.run_dir / "run.json").exists() and not (run.run_dir / "metrics.json").exists(), label
    else:
        # -SIGTERM: the signal came while the interpreter was shutting down (handlers restored), after
        # the run folder was complete (seen once in 20 trials); asserted complete below
        ok_rc = (0, 1, -signal.SIGTERM) if (who, what) == ("controller", "term") else (0, 1)
        assert run.ctl_rc in ok_rc, f"{label}: controller exit {run.ctl_rc}: {run.ctl_stderr[-2000:]}"
        assert_folder_intact(run)
        m = json.loads((run.run_dir / "metrics.json").read_text())
        if info.get("alive_at_signal") and what != "stop" and who == "rig" and m["final_state"] == "DONE":
            # a rig gone mid-test is never DONE: the phases ended before the signal (or within the
            # relaxed 50-cycle feedback timeout after it)
            done = next(e["wall_time"] for e in run.events() if e["kind"] == "state" and e.get("state") == "DONE")
            assert done < info["t_signal"] + 0.1, label
        if info.get("alive_at_signal") and who == "controller" and what == "term":
            assert m["final_state"] in ("ABORT", "DONE"), label
            if m["final_state"] == "ABORT":
                assert m["abort_reason"] in ("interrupted", "feedback_timeout", "rig_fault", "overrun_streak",
                                             "rig_not_ready"), label
    # the rig
    if who == "rig" and what == "kill":
        assert run.rig is None, label  # nothing to ask a dead rig; the controller side is checked above
        return
    rig = run.rig
    if (who, what) == ("rig", "term") and rig["state"] == "OFF" and rig["transitions"][-1][2] == "shutdown":
        # SIGTERM: the rig's own shutdown nulls the valve and exits at once; its report samples the coil
        # current before the null was integrated (seen 0.25 mA), so only the state is asserted
        assert rig["first_fault"] in ("NONE", "WATCHDOG"), label
    else:
        assert_valve_null(rig)
    if who == "controller":
        # once the commands stopped, the rig either tripped its watchdog or had been told to stop (or
        # never armed); it was never left armed without commands
        reasons = [why for _, _, why in rig["transitions"]]
        if rig["first_fault"] == "WATCHDOG":
            silence = rig["watchdog_silence_s"]
            # DESIGN §9: valve null within 3 command periods after the watchdog time. The rig checks at
            # every wake-up (<= 1 ms apart); its own scheduling here adds a few ms (values recorded in
            # docs/reliability.md)
            assert WATCHDOG_S < silence < WATCHDOG_S + 0.010, f"{label}: silence {silence * 1e3:.1f} ms"
        else:
            assert rig["first_fault"] in ("NONE",), f"{label}: {rig['first_fault']}"
            assert "stop" in reasons or "arm" not in reasons, f"{label}: {rig['transitions']}"


def test_lockstep_controller_ends_promptly_after_its_rig_is_killed(hub_port, tmp_path):
    """Lockstep: the controller waits feedback_timeout_s * 200 of wall time for each reply (a lockstep
    rig may be slow); after that it aborts. Its release sequence (40 null commands) then waits only
    NULL_ECHO_TIMEOUT_S (0.1 s) per command: it used to wait the full reply time for each, 40 x 20 s
    with the defaults, after a rig had died. Here the reply time is 0.02 s * 200 = 4 s."""
    timing = {}

    def kill_rig(ctl, rig, run_dir):
        time.sleep(3.0)
        rig.send_signal(signal.SIGKILL)
        timing["killed"] = time.monotonic()

    run = two_process_run(tmp_path, ctl_args=("--set", 'test.clock="lockstep"',
                                              "--set", "safety.feedback_timeout_s=0.02", "--set", "hybrid.pad_s=20"),
                          rig_args=("--clock", "lockstep"), during=kill_rig, timeout_s=120)
    ended_after_s = time.monotonic() - timing["killed"]
    m = run.metrics
    assert m is not None, run.ctl_stderr[-2000:]
    assert (m["final_state"], m["abort_reason"]) == ("ABORT", "feedback_timeout"), m.get("abort_detail")
    assert_folder_intact(run)
    # 4 s reply wait + 40 x 0.1 s release + exit (report, can.blf): well under the 80 s of before
    assert ended_after_s < 20.0, ended_after_s
