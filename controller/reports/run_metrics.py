"""metrics.json of a run: one function for a run that ended and for a run that was killed.

The runner calls :func:`compute_metrics` with what the loop handed back (its result, the link's frame
counters, the target source). A killed run has none of these, only its folder; the report rebuilds
each from the folder (:func:`outcome_from_events`, :func:`link_stats_from_frames`,
:func:`replayed_source`) and calls the same function, so that the two agree on every number they both
can know: tracking, timing, frame classes, faults and, for a hybrid test, J1..J9.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from controller.reports import metrics as mt
from controller.reports.numbers import percentiles
from controller.runtime.safety import RUNNING, STATE_CODE
from controller.runtime.telemetry import fault_events

__all__ = ["compute_metrics", "faults_of", "outcome_from_events", "link_stats_from_frames", "replayed_source"]

RUNNING_CODE = STATE_CODE[RUNNING]
_PCT_KEYS = ("p50", "p99", "p999", "max")
# keys of a loop event that are not part of the fault it records (the run folder adds the wall time)
_EVENT_CLOCK_KEYS = ("wall_time",)


def faults_of(events: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The fault events (:func:`~controller.runtime.telemetry.fault_events`) without the folder's wall time."""
    return [{k: v for k, v in e.items() if k not in _EVENT_CLOCK_KEYS} for e in fault_events([dict(e) for e in events])]


def compute_metrics(header: Mapping[str, Any], tel: np.ndarray, *, dt_s: float, late_fraction: float,
                    outcome: Mapping[str, Any] | None, link_stats: Mapping[str, Any] | None,
                    source: Any = None, noise_rms_m: float | None = None) -> dict[str, Any]:
    """metrics.json from the telemetry of a run and what is known of its ending.

    Parameters
    ----------
    header:
        ``test``, ``kind``, ``rate_hz``, ``clock``, ``compensator``, ``control_law`` (copied first).
    outcome:
        ``final_state``, ``abort_reason``, ``abort_detail``, ``rig_first_fault``, ``indications``,
        ``events`` (the loop's), ``stalls``, ``injection``; None when not known.
    link_stats:
        :meth:`rths_common.link.codec.LinkStats.as_dict` of the controller's link, or None.
    source:
        The target source; a hybrid one (with ``metrics``) gives the ``rths`` part (J1..J9).
    """
    running = tel[tel["state"] == RUNNING_CODE]
    out: dict[str, Any] = dict(header)
    out.update({"cycles": int(len(tel)), "running_cycles": int(len(running))})
    if len(running) > 10:
        target = running["target_m"]
        measured = running["measured_m"]
        ok = np.isfinite(measured)
        tr = mt.tracking_metrics(target[ok], measured[ok], dt_s)
        if noise_rms_m:
            tr["J2_noise_floor_pct"] = mt.j2_noise_floor_pct(noise_rms_m, target[ok])
        out["tracking"] = tr
    period = tel["period_us"][1:].astype(float)
    period = period[period > 0]
    nominal_us = dt_s * 1e6
    late = tel["lateness_us"].astype(float)
    out["timing"] = {
        "nominal_period_us": nominal_us,
        "period_error_us": percentiles(np.abs(period - nominal_us), _PCT_KEYS),
        "lateness_us": percentiles(late, _PCT_KEYS),
        "compute_us": percentiles(tel["compute_us"].astype(float), _PCT_KEYS),
        "missed_cycles": int(np.sum(late > late_fraction * nominal_us)),
        "late_over_0_5ms": int(np.sum(late > 500.0)),
        "cycles": int(len(tel)),
    }
    if link_stats is not None:
        out["frames"] = {"sent": link_stats["sent"], "received": link_stats["received_total"],
                         "classes": link_stats["classes"], "lost_frames": link_stats["lost_frames"]}
    if outcome is not None:
        for key in ("final_state", "abort_reason", "abort_detail", "rig_first_fault", "indications"):
            out[key] = outcome.get(key)
        out["faults"] = faults_of(outcome.get("events") or [])
    if source is not None and hasattr(source, "metrics"):
        out["rths"] = source.metrics(running)
    if outcome is not None and (outcome.get("stalls") or outcome.get("injection")):
        from controller.reports.ridethrough import stall_metrics

        arrays = source.arrays() if source is not None and hasattr(source, "arrays") else None
        out["ride_through"] = stall_metrics(tel, list(outcome.get("events") or []), dt_s, substructure=arrays,
                                            injection=outcome.get("injection"))
        out["ride_through"]["stalls_total"] = outcome.get("stalls")
    return out


def outcome_from_events(events: Sequence[Mapping[str, Any]], last_row: tuple[int, int] | None,
                        states: Sequence[str]) -> dict[str, Any]:
    """The ending of a killed run, as far as its events.jsonl and its last telemetry row tell it.

    ``last_row`` is the (state code, cycle) of the last telemetry row. The final state is the later
    of that row's and the last ``state`` event's (the loop records no row in ABORT, and telemetry is
    written in chunks, events as they happen). Abort reason and detail come from the ABORT event, the
    rig's first fault from its last FAULT report. Indication counts are only logged at 1, 10, 100,
    ...: the last logged count is given, and stalls beyond the loop's event limit are not counted.
    """
    final, row_cycle = None, -1
    if last_row is not None:
        i, row_cycle = int(last_row[0]), int(last_row[1])
        final = states[i] if 0 <= i < len(states) else f"state {i}"
    out: dict[str, Any] = {"final_state": final, "abort_reason": None, "abort_detail": "",
                           "rig_first_fault": None, "indications": {}, "events": list(events),
                           "stalls": sum(1 for e in events if e.get("kind") == "stall"), "injection": None}
    for e in events:
        kind = e.get("kind")
        if kind == "state":
            if not isinstance(e.get("cycle"), int) or e["cycle"] > row_cycle:
                out["final_state"] = e.get("state")
            if e.get("state") == "ABORT":
                out["abort_reason"], out["abort_detail"] = e.get("reason"), e.get("detail", "")
        elif kind == "rig_state" and e.get("rig_state") == "FAULT":
            out["rig_first_fault"] = e.get("first_fault")
        elif kind == "indication" and e.get("reason"):
            out["indications"][str(e["reason"])] = e.get("count")
    return out


def link_stats_from_frames(frames: np.ndarray, dbc: str | None = None) -> dict[str, Any]:
    """The controller link's counters, by classifying frames.bin again in the order it was received.

    Each received frame goes through a fresh :class:`~rths_common.link.codec.Link` at the time it was
    recorded (the same check the loop made, with the same counter and freshness state); each sent
    frame is counted under its message name.
    """
    import can

    from rths_common.link.codec import Link, load_database

    link = Link("RTHS", load_database(dbc))
    names = {m.frame_id: m.name for m in link.db.messages}
    stats = link.stats
    for rec in frames:
        fid, dlc = int(rec["id"]), int(rec["dlc"])
        if not rec["rx"]:
            name = names.get(fid, hex(fid))
            stats.sent[name] = stats.sent.get(name, 0) + 1
            continue
        msg = can.Message(arbitration_id=fid, is_extended_id=fid > 0x7FF, dlc=dlc,
                          data=bytes(rec["data"][:dlc]))
        link.classify(msg, int(round(float(rec["t_s"]) * 1e9)))
    return stats.as_dict()


def replayed_source(config: Mapping[str, Any], tel: np.ndarray, events: Sequence[Mapping[str, Any]] = (),
                    base_dir: Path | None = None) -> Any:
    """The hybrid test's target source after the RUNNING cycles of ``tel``: its J1..J9 are the run's.

    The numerical substructure is deterministic given the forces fed back, and the telemetry holds the
    force of every RUNNING cycle, so feeding them in again rebuilds its state cycle for cycle. A cycle
    that stopped the test on a safety limit is recorded but fed back no more: when the events say the
    test stopped from RUNNING on a limit, its last RUNNING row is left out.
    """
    from controller.config.hybrid_source import build_hybrid_source
    from controller.config.testdef import TestConfig
    from rths_common.tomlconfig import from_mapping

    cfg = from_mapping(TestConfig, config, source="config.toml")
    source = build_hybrid_source(cfg, base_dir)
    running = tel[tel["state"] == RUNNING_CODE]
    n = min(len(running), source.n_cycles)
    if any(_stopped_running_on_a_limit(e) for e in events):
        n = min(n, len(running) - 1)
    measured, force = running["measured_m"].tolist(), running["force_n"].tolist()
    for j in range(n):
        source.target_m(j)
        source.feedback(j, measured[j], force[j])
    return source


def _stopped_running_on_a_limit(event: Mapping[str, Any]) -> bool:
    # an operator's stop ("interrupted") ends the loop before the cycle is recorded
    return (event.get("kind") == "state" and event.get("state") == "ABORT" and event.get("previous") == "RUNNING"
            and event.get("reason") != "interrupted")
