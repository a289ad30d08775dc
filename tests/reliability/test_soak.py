"""Soak: a long real-time hybrid run with the resident memory (VmRSS) of both processes sampled every
second. CI form ~20 s of RUNNING (the first 15 s of El Centro + 5 s free vibration); long form
(``--long``): 10 minutes (the whole record + 569 s of free vibration; every per-cycle code path runs
whatever the amplitude).

"Flat", from first principles: per-cycle data goes into preallocated chunks that are written out
(telemetry, frames), compensator and control state is preallocated, counters are fixed dicts; nothing
should grow per cycle. A leak of b bytes per cycle grows RSS by b * 1000 * T bytes over T seconds. The
bound is 5 MB of growth after the warm-up (imports, first chunk flushes, allocator arenas filled): over
the 540 s after a 60 s warm-up of the long form that catches any leak of >= 10 bytes per cycle (less
than one Python float object, 24 bytes); over the CI form's ~14 s it catches >= 360 bytes per cycle,
a coarse check that still fails on, e.g., a list of per-cycle dicts. The bound applies to the loop;
the post-run peak (metrics and can.blf computed from the whole run) is reported, not bounded.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tests.reliability.conftest import (
    HYBRID,
    TRACKING,
    assert_folder_intact,
    assert_valve_null,
    environmental_abort,
    rss_kb,
    two_process_run,
)

pytestmark = pytest.mark.reliability

MAX_GROWTH_KB = 5 * 1024


def _sampler(samples: list):
    def during(ctl, rig, run_dir):
        t0 = time.monotonic()
        while ctl.poll() is None:
            samples.append((time.monotonic() - t0, time.time(), rss_kb(ctl.pid), rss_kb(rig.pid)))
            time.sleep(1.0)
    return during


def summarize(samples: list, warmup_s: float, loop_end_wall: float) -> dict:
    """RSS over the loop (warm-up to the end of the test's last phase); after it the controller computes
    metrics and writes can.blf from the whole run, a separate, one-off peak (``post_run``)."""
    arr = np.array([(t, c, r) for t, w, c, r in samples if c is not None and r is not None
                    and w <= loop_end_wall], dtype=float)
    post = [c for t, w, c, r in samples if c is not None and w > loop_end_wall]
    out = {"samples": int(len(arr)), "warmup_s": warmup_s,
           "post_run_controller_peak_kb": max(post) if post else None}
    after = arr[arr[:, 0] >= warmup_s]
    for col, name in ((1, "controller"), (2, "rig")):
        v = after[:, col]
        slope = np.polyfit(after[:, 0], v, 1)[0] if len(after) > 2 else float("nan")
        out[name] = {"first_kb": int(arr[0, col]), "at_warmup_kb": int(v[0]), "end_kb": int(v[-1]),
                     "max_kb": int(v.max()), "growth_kb": int(v.max() - v[0]),
                     "slope_kb_per_min": float(slope * 60.0)}
    return out


@pytest.mark.timeout(1800)  # the long form runs 10 minutes
def test_soak_memory_stays_flat(hub_port, tmp_path, long_form):
    # The long form soaks the hybrid test. The CI form soaks the 1 Hz sine under the P loop: beside a
    # load, this VM's 100 ms quota stalls (docs/machine.md) made the short hybrid run lose control once
    # (force limit at 2.2 s) - a real loss of control, which a memory test must neither hide by a retry
    # nor fail on.
    if long_form:
        test = HYBRID
        sets, warmup_s, planned_s = ("--set", "hybrid.duration_s=32", "--set", "hybrid.pad_s=569"), 60.0, 600.0
    else:
        test = TRACKING
        sets, warmup_s, planned_s = ("--set", "target.duration_s=20"), 6.0, 20.0
    samples: list = []

    def spoiled(run):
        if environmental_abort(run):
            samples.clear()
            return True
        return False

    # about memory, not the stall detectors: a 10-minute run on this shared machine meets 50-100 ms
    # scheduler stalls (one long soak aborted after 121 s on a 50-cycle stall)
    soak_relaxed = ("--set", "safety.feedback_timeout_cycles=1000", "--set", "safety.feedback_timeout_s=2.0",
                    "--set", "safety.max_tracking_error_m=0.05")  # conftest.RELAXED says why
    run = two_process_run(tmp_path, test=test, ctl_args=(*soak_relaxed, *sets), rig_args=("--watchdog", "1.0"),
                          during=_sampler(samples), timeout_s=planned_s + 120,
                          retry_if=None if long_form else spoiled)
    m = run.metrics
    assert m is not None, run.ctl_stderr[-3000:]
    assert m["final_state"] == "DONE", m.get("abort_detail")  # before the summary, which needs a whole run
    end = next(e["wall_time"] for e in run.events() if e["kind"] == "state" and e.get("state") in ("DONE", "ABORT"))
    summary = summarize(samples, warmup_s, end)
    summary.update({"planned_s": planned_s, "running_cycles": m["running_cycles"],
                    "final_state": m["final_state"], "abort_detail": m.get("abort_detail"),
                    "J2_pct": m.get("rths", {}).get("J2_pct", m.get("tracking", {}).get("J2_pct")),
                    "late_over_0_5ms": m["timing"]["late_over_0_5ms"],
                    "period_error_us": m["timing"]["period_error_us"]})
    (tmp_path / "soak.json").write_text(json.dumps({**summary, "samples_t_wall_ctl_rig_kb": samples}, indent=1))
    print(json.dumps(summary))
    assert m["final_state"] == "DONE", m.get("abort_detail")
    assert_folder_intact(run)
    assert_valve_null(run.rig)
    assert m["running_cycles"] >= planned_s * 1000 * 0.99
    assert summary["samples"] >= planned_s * 0.8
    for proc in ("controller", "rig"):
        assert summary[proc]["growth_kb"] < MAX_GROWTH_KB, (proc, summary[proc])
