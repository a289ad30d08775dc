"""What the stalls of a run did to the test (pure: telemetry, events and arrays in, numbers out).

A stall is a cycle that started more than one period late (the loop's ``stall`` event: injected or
the machine's own). The test pauses over it (the target and the numerical substructure advance per
executed cycle), the rig holds and then nulls its valve, and the loop resumes. Per stall, from the
RUNNING telemetry::

    before   the 0.5 s of RUNNING cycles before it: rms and peak |x_t − x_m|
    after    from the resuming cycle for 1 s (or up to the next stall, or the end of RUNNING)
    peak_error_m      max |x_t − x_m| after
    recovery_s        time from the resuming cycle until |x_t − x_m| is back within
                      max(peak before, 3 · rms before) and stays there for 50 ms (the record's own
                      error fluctuates: one later excursion of that size is not the stall's); None
                      if that did not happen within the window (not recovered)
    floor_peak_error_m / floor_peak_error_before_m
                      per numerical floor, max |x_num − x_ref| over the same windows (hybrid tests)

and for the run: stalls, deadlines they skipped, the fraction of RUNNING cycles without new feedback.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np

from controller.reports.numbers import fmt_number

__all__ = ["stall_metrics", "describe_stall"]

BEFORE_S = 0.5
AFTER_S = 1.0
SETTLED_S = 0.05
MAX_LISTED = 20  # stalls described one by one in metrics.json besides the injected ones
RUNNING_CODE = 3  # controller.runtime.safety.STATE_CODE["RUNNING"] (kept literal: no import of the loop side)


def _recovery_s(abs_err: np.ndarray, thr: float, n_settled: int, dt_s: float) -> float | None:
    """First time from which |e| stays <= thr for ``n_settled`` cycles (None: not within the window)."""
    ok = abs_err <= thr  # a NaN sample counts as not recovered
    if abs_err.size < n_settled:
        return 0.0 if ok.all() else None
    # windows of n_settled cycles that are all within thr, by a cumulative count of the misses
    bad = np.concatenate([[0], np.cumsum(~ok)])
    clean = np.flatnonzero(bad[n_settled:] - bad[:-n_settled] == 0)
    return float(clean[0]) * dt_s if clean.size else None


def _floor_windows(sub: Mapping[str, np.ndarray], j: int, n_before: int, n_after: int) -> dict[str, Any]:
    """Peak |numerical − reference| per floor after and before RUNNING cycle ``j``."""
    floors = np.asarray(sub["floors_m"], float)
    ref = np.asarray(sub["reference_floors_m"], float)
    n_sub = int(np.asarray(sub.get("n_sub", 1)))
    if floors.ndim == 1:
        floors, ref = floors[:, None], ref[:, None]
    k = (j + 1) // n_sub  # target j is sub-step j + 1 (controller.config.hybrid_source)
    steps = floors.shape[0]
    lo, hi = max(0, k - max(1, n_before // n_sub)), min(steps, k + max(1, n_after // n_sub))
    if k >= steps or lo >= k:
        return {}
    err = np.abs(floors - ref)
    return {"floor_peak_error_m": [float(v) for v in err[k:hi].max(axis=0)],
            "floor_peak_error_before_m": [float(v) for v in err[lo:k].max(axis=0)]}


def stall_metrics(tel: np.ndarray, events: Iterable[Mapping[str, Any]], dt_s: float, *,
                  substructure: Mapping[str, np.ndarray] | None = None,
                  injection: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``ride_through`` section of metrics.json (see the module docstring)."""
    stalls = [e for e in events if e.get("kind") == "stall"]
    running = tel["state"] == RUNNING_CODE
    n_run = int(running.sum())
    out: dict[str, Any] = {"stalls_recorded": len(stalls),
                           "missed_cycles": int(sum(int(e.get("missed_cycles", 0)) for e in stalls))}
    if n_run:
        out["no_new_feedback_fraction"] = float(np.mean(tel["feedback_new"][running] == 0))
    if injection:
        out["injection"] = dict(injection)
    rows = np.flatnonzero(running)
    if rows.size == 0:
        out["stalls"] = []
        return out
    first = int(tel["cycle"][rows[0]])
    err = np.asarray(tel["target_m"][rows] - tel["measured_m"][rows], float)
    n_before = int(round(BEFORE_S / dt_s))
    n_after = int(round(AFTER_S / dt_s))
    in_run = [e for e in stalls if e.get("running_cycle") is not None]
    starts = [int(e["cycle"]) - first for e in in_run]
    details = []
    for i, (e, j) in enumerate(zip(in_run, starts)):
        if not 0 <= j < err.size:
            continue
        end = min(err.size, j + n_after, starts[i + 1] if i + 1 < len(starts) else err.size)
        pre = err[max(0, j - n_before):j]
        pre = pre[np.isfinite(pre)]
        post = np.abs(err[j:end])
        d: dict[str, Any] = {
            "cycle": int(e["cycle"]), "record_t_s": j * dt_s, "duration_s": float(e.get("lateness_s", 0.0)),
            "missed_cycles": int(e.get("missed_cycles", 0)), "injected": bool(e.get("injected", False)),
            "peak_error_m": float(np.nanmax(post)) if post.size else None,
            "rms_error_before_m": float(np.sqrt(np.mean(pre ** 2))) if pre.size else None,
            "peak_error_before_m": float(np.max(np.abs(pre))) if pre.size else None,
        }
        if pre.size and post.size:
            thr = max(d["peak_error_before_m"], 3.0 * d["rms_error_before_m"])
            d["recovery_s"] = _recovery_s(post, thr, int(round(SETTLED_S / dt_s)), dt_s)
            d["recovery_threshold_m"] = thr
        if substructure is not None:
            try:
                d.update(_floor_windows(substructure, j, n_before, end - j))
            except (KeyError, ValueError, IndexError):
                pass
        details.append(d)
    # A loaded machine stalls hundreds of times a run: metrics.json (and `rths run --json` on a pipe)
    # keeps every injected stall and the MAX_LISTED worst others by peak error, in time order; the
    # figures over all of them stay beside.
    peaks = [d["peak_error_m"] for d in details if d["peak_error_m"] is not None]
    recs = [d["recovery_s"] for d in details if d.get("recovery_s") is not None]
    if details:
        out["peak_error_max_m"] = max(peaks) if peaks else None
        out["recovery_max_s"] = max(recs) if recs else None
        out["not_recovered"] = sum(1 for d in details if "recovery_s" in d and d["recovery_s"] is None)
    worst = sorted((d for d in details if not d["injected"]),
                   key=lambda d: -(d["peak_error_m"] or 0.0))[:MAX_LISTED]
    keep = {id(d) for d in worst} | {id(d) for d in details if d["injected"]}
    out["stalls"] = [d for d in details if id(d) in keep]
    out["stalls_listed"] = len(out["stalls"])
    other = len(stalls) - len(in_run)
    if other:
        out["stalls_outside_running"] = other
    return out


def describe_stall(d: Mapping[str, Any]) -> str:
    """One sentence for the report: what this stall did to the test."""
    def mm(v: float | None) -> str:
        return fmt_number(None if v is None else v * 1e3, ".3f") + " mm"

    rec = d.get("recovery_s")
    if rec == 0.0:
        back = "never left the error it had before"
    elif rec is not None:
        back = f"back within the error it had before ({mm(d.get('recovery_threshold_m'))}) after {rec * 1e3:.0f} ms"
    else:
        back = "not back within the error it had before within 1 s"
    text = (f"{'injected ' if d.get('injected') else ''}stall of {d['duration_s'] * 1e3:.1f} ms at "
            f"t = {d['record_t_s']:.3f} s (test paused, {d['missed_cycles']} deadlines skipped): peak "
            f"tracking error {mm(d.get('peak_error_m'))} after it ({mm(d.get('peak_error_before_m'))} "
            f"in the 0.5 s before), {back}")
    fl = d.get("floor_peak_error_m")
    if fl:
        before = d.get("floor_peak_error_before_m") or [None] * len(fl)
        text += "; numerical floors, peak error after (before): " + ", ".join(
            f"{i + 1}: {mm(a)} ({mm(b)})" for i, (a, b) in enumerate(zip(fl, before)))
    return text + "."
