"""An injected controller stall in real time, over two processes (``rths run --fault stall`` sleeps).

The deterministic ride-through tests are in lockstep (tests/integration/test_ride_through.py) and the
rig's valve-hold verdict on a fake clock (tests/unit/test_rig_node_gaps.py); this one checks that the
option works on the real-time clock: the loop sleeps past its deadline, the DeadlineClock skips the
deadlines, the stall is recorded, and the command after it carries the skipped deadlines in its tick.
"""
from __future__ import annotations

import numpy as np
import pytest

from rths_common.link.codec import load_database
from tests.reliability.conftest import RELAXED, RIG_RELAXED, TRACKING, environmental_abort, two_process_run

pytestmark = pytest.mark.reliability

STALL_S = 0.006


def test_injected_stall_in_real_time_skips_deadlines_and_the_tick_carries_them(hub_port, tmp_path):
    # the 1 Hz, 10 mm sine under the P loop, 4 s: a test the machine does not spoil (the hybrid one
    # diverges in real time on a loaded 2-core VM, issue 11)
    run = two_process_run(tmp_path, test=TRACKING, rig_args=RIG_RELAXED,
                          ctl_args=RELAXED + ("--set", "target.duration_s=4.0",
                                              "--fault", f"stall:at_s=2.0,duration_s={STALL_S}"),
                          retry_if=lambda r: environmental_abort(r, None))
    m = run.metrics
    assert m is not None, run.ctl_stderr
    assert m["final_state"] == "DONE", (m.get("abort_detail"), run.ctl_stderr[-2000:])
    injected = [s for s in m["ride_through"]["stalls"] if s["injected"]]
    assert len(injected) == 1
    s = injected[0]
    # the loop slept past its deadline by the stall: at least that many deadlines skipped (the
    # machine may add to it, never take from it)
    assert s["duration_s"] >= STALL_S and s["missed_cycles"] >= int(STALL_S * 1000)
    assert abs(s["record_t_s"] - 2.0) < 2e-3
    # the commands' cycle_count: one jump of the skipped deadlines + 1 at the stall (real time adds
    # its own smaller ones)
    msg = load_database().get_message_by_name("RTHS_Command")
    fr = run.frames()
    sent = fr[(fr["rx"] == 0) & (fr["id"] == msg.frame_id)]
    ticks = np.array([msg.decode(bytes(f["data"][:f["dlc"]]))["cycle_count"] for f in sent], dtype=np.int64)
    assert s["missed_cycles"] + 1 in np.diff(ticks).tolist()
