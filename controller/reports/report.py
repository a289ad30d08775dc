"""The report of a test run: plots/*.png and one self-contained report.html per run folder.

:func:`build_report` reads a run folder (layout in :mod:`controller.runtime.telemetry`) and writes
``plots/*.png`` and ``report.html`` into it; :func:`build_comparison_report` puts several runs side
by side (e.g. without and with compensation). The HTML embeds every PNG as a base64 data URI and its
CSS inline: one file to mail or archive, no external assets, no JavaScript.

The parts: :mod:`~controller.reports.run_folder` reads the folder tolerantly (a killed run's metrics
are rebuilt by the runner's own function), :mod:`~controller.reports.report_figures` chooses and
draws the figures, :mod:`~controller.reports.html_parts` holds the tables and the page; the sections'
order is the templates ``templates/run.html`` and ``templates/comparison.html``. This module fills them.
"""
from __future__ import annotations

import html
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from controller.reports import html_parts as hp
from controller.reports.numbers import fmt_value
from controller.reports.report_figures import Figure, collector, j2_floor_pct, run_figures, substructure_figures
from controller.reports.run_folder import RunData, load_run
from controller.reports.verdict import case_verdict, machine_line, overall_line

__all__ = ["RunData", "load_run", "build_report", "build_comparison_report"]

log = logging.getLogger(__name__)

REPORT_HTML = "report.html"
_METRIC_HEADER = ["", "value", "unit", "meaning", "note"]


def _warn(text: str) -> str:
    return f'<div class="warn">{text}</div>'


def _figures_html(figs: list[Figure]) -> str:
    return "\n".join([hp.img(p, c) for p, c in figs] or ["<p>No figures: no usable telemetry.</p>"])


def _frames_html(frames: dict) -> str:
    if not frames:
        return "<p>No frame counters.</p>"
    rows = [[k, v] for k, v in frames.items() if k != "classes"]
    rows += [[f"class: {k}", v] for k, v in (frames.get("classes") or {}).items()]
    return hp.table(["counter", "value"], rows)


def _timing_html(timing: dict) -> str:
    if not timing:
        return "<p>No timing data.</p>"
    return (hp.table(["µs", "p50", "p99", "p99.9", "max"], hp.timing_rows(timing)) + "\n"
            + hp.table(["", "value"], [["cycles", timing.get("cycles")],
                                       ["missed cycles (late)", timing.get("missed_cycles")]]))


def build_report(run_dir: Path) -> Path:
    """Write ``plots/*.png`` and a self-contained ``report.html`` into a run folder; return the HTML path.

    Works on partial folders (see :mod:`controller.reports.run_folder`); raises only when ``run_dir``
    is not a folder.
    """
    from controller.reports.report_stalls import section as stalls_section

    run = load_run(Path(run_dir))
    plots_dir = run.path / "plots"
    plots_dir.mkdir(exist_ok=True)
    problems: list[str] = []
    figs = run_figures(run, plots_dir, problems)
    m = run.metrics
    verdict = case_verdict(run)
    warnings = [] if run.finished else [_warn(
        "<b>run did not finish</b>: metrics.json is missing (the run was killed or crashed); the numbers "
        "below are computed from the telemetry that was written.")]
    warnings += [_warn(html.escape(note)) for note in run.notes + problems]
    tracking = m.get("tracking") or {}
    # J1-J3 and the loop of a hybrid run are shown once when they equal the tracking ones
    rths = {k: v for k, v in (m.get("rths") or {}).items() if k not in tracking or tracking[k] != v}
    faults = m.get("faults") or []
    stalls = stalls_section(m.get("ride_through"), run.column, plots_dir, problems, hp.img, hp.table)
    body = hp.template("run.html").substitute(
        name=html.escape(run.name), start=html.escape(hp.start_time(run)), folder=html.escape(str(run.path)),
        setup=hp.setup_line(run), machine=hp.machine_html(run.run_info),
        verdict=hp.verdict_html([(run.name, verdict)], machine_line(run), overall_line([verdict])),
        warnings="\n".join(warnings),
        tracking=(hp.table(_METRIC_HEADER, hp.metric_rows(tracking)) if tracking else "<p>No tracking metrics.</p>"),
        hybrid=("<h2>Hybrid test: accuracy against the reference solution</h2>\n"
                + hp.table(_METRIC_HEADER, hp.metric_rows(rths)) if rths else ""),
        timing=_timing_html(m.get("timing") or {}), frames=_frames_html(m.get("frames") or {}),
        faults=(hp.table(["#", "fault"], [[i + 1, fmt_value(f)] for i, f in enumerate(faults)],
                         row_class=["bad"] * len(faults)) if faults else "<p>No faults.</p>"),
        stalls="\n".join(stalls), events=hp.events_html(run.events, run.dt_s), figures=_figures_html(figs))
    out = run.path / REPORT_HTML
    out.write_text(hp.page(f"{run.name} — run report", [body]))
    return out


# ------------------------------------------------------------------------------------- comparison

def _comparison_rows(runs: Sequence[RunData]) -> list[list[Any]]:
    """Each metric once: a hybrid run's J1-J3 and loop figures are the tracking ones (the same RUNNING
    samples), so its ``rths`` section adds a row only where some run's value differs from its tracking
    value (then marked "[hybrid]"). Final states and abort reasons are in the verdict above the table."""
    rows: list[list[Any]] = []
    tracking = [r.metrics.get("tracking") or {} for r in runs]
    hybrid = [r.metrics.get("rths") or {} for r in runs]
    for section, values in (("tracking", tracking), ("rths", hybrid)):
        keys: list[str] = []
        for v in values:
            for k in v:
                if k in keys or k in hp.SHOWN_ELSEWHERE:
                    continue
                if section == "rths" and all(k in t and t[k] == h.get(k) for t, h in zip(tracking, hybrid)
                                             if k in h):
                    continue  # the same number as the tracking row
                keys.append(k)
        keys.sort(key=lambda k: list(hp.METRIC_INFO).index(k) if k in hp.METRIC_INFO else len(hp.METRIC_INFO))
        for k in keys:
            sym, meaning, unit = hp.METRIC_INFO.get(k, (k, "", ""))
            label = f"{sym} ({unit})" if unit else sym
            if section == "rths" and any(k in t for t in tracking):
                label += " [hybrid]"
            rows.append([label] + [v.get(k) for v in values])
            if section == "tracking" and k == "J2_pct":
                nf = [j2_floor_pct(t) for t in tracking]
                if any(v is not None for v in nf):
                    rows.append(["J2 noise floor (%)"] + nf)
    for key, q, label in (("lateness_us", "p99", "lateness p99 (µs)"),
                          ("period_error_us", "p99", "period error p99 (µs)"),
                          ("compute_us", "p50", "compute p50 (µs)")):
        rows.append([label] + [((r.metrics.get("timing") or {}).get(key) or {}).get(q) for r in runs])
    rows.append(["missed cycles"] + [(r.metrics.get("timing") or {}).get("missed_cycles") for r in runs])
    return rows


def _comparison_figures(runs: Sequence[RunData], labels: Sequence[str], plots_dir: Path,
                        problems: list[str]) -> list[Figure]:
    """Overlays of every run: phase plane, target vs measured, tracking error, then the floors."""
    from controller.reports import plots

    figs: list[Figure] = []
    make = collector(plots_dir, figs, problems)
    ok: list[tuple[RunData, str, np.ndarray, np.ndarray, np.ndarray]] = []
    for r, lab in zip(runs, labels):
        t, tgt, meas = r.column("t_s"), r.column("target_m"), r.column("measured_m")
        if t is not None and tgt is not None and meas is not None and t.size >= 2:
            ok.append((r, lab, t, tgt, meas))
        else:
            problems.append(f"{lab}: no usable telemetry, left out of the overlay figures")
    if ok:
        masks = [r.running_mask() for r, *_ in ok]
        labs = [lab for _, lab, *_ in ok]
        make("phase_plane", "Phase plane of every run, RUNNING cycles (seed Fig. 6): the loop area is the "
             "negative damping that the actuator lag feeds into the test.",
             lambda p: plots.phase_plane(
                 p, [c[3][mk] for c, mk in zip(ok, masks)], [c[4][mk] for c, mk in zip(ok, masks)],
                 labels=labs, loop_areas=[(c[0].metrics.get("tracking") or {}).get("loop_area") for c in ok]))
        make("target_vs_measured", "Target (of the first run) and the measured displacement of every run; "
             "below, a 2-s zoom around the peak target.",
             lambda p: plots.target_vs_measured(p, [c[2] for c in ok], ok[0][3], [c[4] for c in ok],
                                                labels=labs, running=masks[0]))
        make("tracking_error", "Tracking error x_m − x_t of every run.",
             lambda p: plots.tracking_error(p, [c[2] for c in ok], [c[4] - c[3] for c in ok], labels=labs))
    substructure_figures(runs, list(labels), plots_dir, problems, make)
    return figs


def _settings_html(runs: Sequence[RunData], labels: Sequence[str]) -> str:
    try:
        from controller.reports.case_settings import differing_settings

        settings = differing_settings([r.config for r in runs])
    except Exception as err:  # noqa: BLE001 - a config this version cannot read must not lose the report
        log.warning("settings table failed: %s", err, exc_info=True)
        settings = []
    if not settings:
        return ""
    return hp.template("settings.html").substitute(
        table=hp.table(["setting"] + list(labels) + ["what it does"], settings, numeric_from=99))


def build_comparison_report(run_dirs: Sequence[Path], labels: Sequence[str], out_html: Path) -> Path:
    """One report comparing runs: a side-by-side metrics table and overlay figures.

    Overlays: the phase plane, target vs measured and the tracking error of every run; for hybrid
    runs with ``substructure.npz``, floors and coupling force vs the reference solution (of the
    first such run). PNGs go to ``<out_html stem>_plots/`` beside ``out_html``.
    """
    if len(run_dirs) != len(labels):
        raise ValueError(f"expected one label per run folder, got {len(labels)} labels for "
                         f"{len(run_dirs)} folders")
    if not run_dirs:
        raise ValueError("expected at least one run folder, got none")
    runs = [load_run(Path(d)) for d in run_dirs]
    out_html = Path(out_html)
    plots_dir = out_html.parent / f"{out_html.stem}_plots"
    plots_dir.mkdir(parents=True, exist_ok=True)
    problems: list[str] = []
    figs = _comparison_figures(runs, labels, plots_dir, problems)
    warnings = []
    for r, lab in zip(runs, labels):
        if not r.finished:
            warnings.append(_warn(f"<b>{html.escape(lab)}: run did not finish</b> (metrics.json missing; "
                                  "numbers computed from its telemetry)"))
        warnings += [_warn(f"{html.escape(lab)}: {html.escape(note)}") for note in r.notes]
    warnings += [_warn(html.escape(note)) for note in problems]
    first = next((r for r in runs if r.run_info.get("machine")), None)  # a demo checks the machine once
    title = "Comparison: " + " vs ".join(labels)
    verdicts = [case_verdict(r) for r in runs]
    body = hp.template("comparison.html").substitute(
        title=html.escape(title),
        verdict=hp.verdict_html(list(zip(labels, verdicts)), machine_line(first or runs[0]), overall_line(verdicts)),
        runs=hp.table(["run", "test", "folder", "start"],
                      [[lab, r.name, str(r.path), hp.start_time(r)] for r, lab in zip(runs, labels)],
                      numeric_from=99),
        machine=hp.machine_html(first.run_info) if first is not None else "", warnings="\n".join(warnings),
        metrics=hp.table(["metric"] + list(labels), _comparison_rows(runs)), settings=_settings_html(runs, labels),
        figures=_figures_html(figs))
    out_html.write_text(hp.page(title, [body]))
    return out_html
