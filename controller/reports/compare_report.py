"""What a comparison (``rths compare``) becomes for people: the markdown table, the verdict line and
the overlay plots of every compensator's first run."""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from controller.reports.numbers import fmt_number

if TYPE_CHECKING:
    from controller.config.compare_scenario import Scenario

__all__ = ["compare_markdown", "verdict_text", "compare_plots", "identified_summary"]


def compare_plots(rows: list[dict[str, Any]], out: Path, scenario: Scenario, dt_s: float) -> list[Path]:
    from controller.reports import plots
    from controller.runtime.safety import RUNNING, STATE_CODE
    from controller.runtime.telemetry import read_telemetry

    ts, xs, ms, labels, areas = [], [], [], [], []
    for r in rows:
        tel = read_telemetry(Path(r["runs"][0]["run_dir"]))
        run = tel[tel["state"] == STATE_CODE[RUNNING]]
        ts.append(np.arange(len(run)) * dt_s)
        xs.append(np.asarray(run["target_m"]))
        ms.append(np.asarray(run["measured_m"]))
        labels.append(r["compensator"])
        areas.append(r["runs"][0].get("loop_area"))
    title = f"{scenario.name}: every compensator (seed {rows[0]['runs'][0]['seed']})"
    return [plots.phase_plane(out / "compare_phase_plane.png", xs, ms, labels=labels, loop_areas=areas,
                              title=title),
            plots.target_vs_measured(out / "compare_target_vs_measured.png", ts, xs[0], ms, labels=labels,
                                     title=title),
            plots.tracking_error(out / "compare_tracking_error.png", ts, [m - x for m, x in zip(ms, xs)],
                                 labels=labels, noise_rms_m=scenario.rig_noise_rms_m(), title=title)]


def compare_markdown(result: Mapping[str, Any]) -> str:
    """The comparison table (markdown): one line per compensator, seeds aggregated (mean; J2 range)."""
    rows = result["rows"]
    event = result.get("event_s") is not None
    steady = any("J2_steady_pct" in r for r in rows)
    head = ["compensator", "J1 ms", "J2 %", "J2 range %", "J3 %", "loop area"]
    if event:
        head += ["J2 2 s after change %", "J2 after that %"]
    if steady:
        head += ["J2 steady %"]
    head += ["fallbacks", "loop compute p50 µs", "step() p50 / p99 µs", "state"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["compensator"], fmt_number(r.get("J1_ms")), fmt_number(r.get("J2_pct")),
                 f"{fmt_number(r.get('J2_pct_min'))}–{fmt_number(r.get('J2_pct_max'))}", fmt_number(r.get("J3_pct")),
                 fmt_number(r.get("loop_area"), ".4f")]
        if event:
            cells += [fmt_number(r.get("J2_after_event_pct")), fmt_number(r.get("J2_steady_after_event_pct"))]
        if steady:
            cells += [fmt_number(r.get("J2_steady_pct"))]
        cells += [fmt_number(r.get("fallbacks"), ".1f"),
                  fmt_number(r.get("loop_compute_us_p50"), ".0f"),
                  f"{fmt_number(r.get('step_us_p50'), '.1f')} / {fmt_number(r.get('step_us_p99'), '.1f')}",
                  "DONE" if r.get("all_done") else "ABORT"]
        lines.append("| " + " | ".join(cells) + " |")
    floor = [r.get("J2_noise_floor_pct") for r in rows if r.get("J2_noise_floor_pct") is not None]
    ident = result.get("identified")
    notes = [f"scenario {Path(result['scenario']).name}, rig {result['rig']}, law {result['law']}, "
             f"{result['clock']}, {result['rate_hz']:g} Hz, seeds {', '.join(map(str, result['seeds']))}"]
    if floor:
        notes.append(f"J2 noise floor σ_noise/σ(x_t): {np.mean(floor):.2f} %")
    if ident:
        notes.append(f"anchors tuned by the sweep: delay {ident['delay_ms_at_target']:.2f} ms at the target's "
                     f"frequencies" + (", 3-pole model for model_based" if ident.get("model_based_params") else "")
                     + (f"; OSI identification delay {ident['osi_k_lag']} sub-steps from seed Eq. 3 "
                        f"(largest lag in the target's band {ident['max_delay_ms_at_target']:.2f} ms)"
                        if ident.get("osi_k_lag") else ""))
    verdict = verdict_text(rows)
    if verdict:
        notes.append(verdict)
    return "\n".join(lines) + "\n\n" + "\n".join(f"* {n}" for n in notes)


def verdict_text(rows: Sequence[Mapping[str, Any]]) -> str:
    """Who has the lowest mean J2; where an anchor beats OSI, say so."""
    valid = [r for r in rows if r.get("J2_pct") is not None]
    if not valid:
        return ""
    best = min(valid, key=lambda r: r["J2_pct"])
    osi = [r for r in valid if r["name"] == "osi"]
    anchors = [r for r in valid if r["name"] not in ("osi", "none")]
    text = f"lowest J2: {best['compensator']} ({best['J2_pct']:.2f} %)"
    if osi and anchors:
        o = min(osi, key=lambda r: r["J2_pct"])
        a = min(anchors, key=lambda r: r["J2_pct"])
        if a["J2_pct"] < o["J2_pct"]:
            text += (f"; an anchor beats OSI: {a['compensator']} {a['J2_pct']:.2f} % < "
                     f"{o['compensator']} {o['J2_pct']:.2f} %")
        else:
            text += (f"; OSI ({o['compensator']}) beats every anchor "
                     f"(best anchor {a['compensator']} {a['J2_pct']:.2f} %)")
    return text


def identified_summary(identified: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """What the comparison reports of the identification sweep (delays in ms, OSI's K, the model)."""
    if not identified:
        return None
    return {"delay_ms_at_target": identified["delay_s_at_target"] * 1e3,
            "max_delay_ms_at_target": identified.get("max_delay_s_at_target", math.nan) * 1e3,
            "osi_k_lag": identified.get("osi_k_lag"),
            "delay_ms_overall": identified["delay_ms_overall"],
            "delay_ms_mean_0_5_to_5hz": identified["delay_ms_mean_0_5_to_5hz"],
            "model_based_params": identified.get("model_based_params"), "run_dir": identified.get("run_dir")}
