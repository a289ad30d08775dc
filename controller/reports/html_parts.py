"""The HTML pieces of the reports: tables, figures, the event list, the setup and machine lines, the page.

Every cell goes through :func:`controller.reports.numbers.fmt_value` and :func:`html.escape`; the page
around the pieces is the template ``templates/page.html`` (CSS inline, no external assets, no
JavaScript), filled with :class:`string.Template`.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any, Sequence

from controller.reports.numbers import fmt_number, fmt_value
from controller.reports.report_figures import j2_floor_pct
from controller.reports.run_folder import RunData
from controller.runtime import telemetry as _tel

__all__ = ["METRIC_INFO", "SHOWN_ELSEWHERE", "verdict_html", "table", "metric_rows", "timing_rows", "events_html",
           "img", "start_time", "badge", "page", "template", "setup_line", "machine_rows", "machine_html", "esc"]

MAX_EVENT_ROWS = 400

#: Rows of the metrics tables: key -> (symbol, meaning, unit).
METRIC_INFO: dict[str, tuple[str, str, str]] = {
    "J1_ms": ("J1", "tracking delay (cross-correlation peak, sub-sample)", "ms"),
    "J2_pct": ("J2", "NRMS tracking error 100·σ(x_m − x_t)/σ(x_t)", "%"),
    "J3_pct": ("J3", "peak tracking error 100·max|x_m − x_t|/max|x_t|", "%"),
    "J4_pct": ("J4", "NRMS error, measured vs reference at the specimen DOF", "%"),
    "J5_pct": ("J5", "peak error, measured vs reference at the specimen DOF", "%"),
    "J6_pct": ("J6", "NRMS error, floor 2, numerical vs reference", "%"),
    "J7_pct": ("J7", "NRMS error, floor 3, numerical vs reference", "%"),
    "J8_pct": ("J8", "peak error, floor 2, numerical vs reference", "%"),
    "J9_pct": ("J9", "peak error, floor 3, numerical vs reference", "%"),
    "loop_area": ("loop", "phase-plane loop area, normalized (sin φ for a sine; 0 = no loop)", ""),
    "loop_area_m2": ("loop, signed", "signed loop area ∫(x_m − x_t) dx_t", "m²"),
    "loop_delay_ms": ("loop delay", "energy-equivalent delay of the loop", "ms"),
    "floor_nrms_pct": ("floors NRMS", "NRMS error of each floor (floor 1 first)", "%"),
    "floor_peak_pct": ("floors peak", "peak error of each floor (floor 1 first)", "%"),
    "force_nrms_pct": ("force NRMS", "NRMS error of the measured coupling force vs the reference", "%"),
    "completed_fraction": ("completed", "share of the record's integration steps that ran", ""),
    "bad_forces": ("bad forces", "non-finite force readings replaced by the last good one", ""),
    "peak_reference_floor1_m": ("reference floor 1 peak", "peak floor-1 displacement of the reference "
                                "solution", "m"),
    "peak_reference_force_n": ("reference force peak", "peak specimen force of the reference solution", "N"),
}
# in the verdict, beside J2, or the same number as another row
SHOWN_ELSEWHERE = {"noise_floor_pct", "J2_noise_floor_pct", "noise_rms_m", "J1_at_search_limit",
                   "completed_steps", "n_steps"}


def verdict_html(cases: Sequence[tuple[str, Any]], machine: str, overall: str) -> str:
    """The verdict section: ``cases`` are (label, :class:`controller.reports.verdict.CaseVerdict`)."""
    ok = all(v.ok for _, v in cases)
    rows = [[label, v.state, v.why, v.figures_text, v.next_step] for label, v in cases]
    cls = "ok" if ok else "notok"
    return (f'<h2>Verdict</h2>\n<p class="verdict {cls}"><b>{html.escape(overall)}</b></p>\n'
            + table(["case", "final state", "why", "figures", "what to do next"], rows, numeric_from=99,
                    row_class=["" if v.ok else "bad" for _, v in cases])
            + f'\n<p class="verdict-machine">{html.escape(machine)}</p>')


def template(name: str) -> Template:
    """``templates/<name>`` of this package, as a :class:`string.Template`."""
    return Template(resources.files("controller.reports").joinpath("templates", name).read_text("utf-8"))


def esc(v: Any) -> str:
    """A value as escaped HTML text (strings as they are, everything else through fmt_value)."""
    return html.escape(fmt_value(v) if not isinstance(v, str) else v)


def table(header: Sequence[str], rows: Sequence[Sequence[Any]], *, row_class: Sequence[str] | None = None,
           numeric_from: int = 1) -> str:
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{row_class[i]}"' if row_class and row_class[i] else ""
        cells = []
        for j, cell in enumerate(row):
            num = ' class="num"' if j >= numeric_from and isinstance(cell, (int, float)) else ""
            cells.append(f"<td{num}>{esc(cell)}</td>")
        out.append(f"<tr{cls}>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def metric_rows(tracking: dict) -> list[list[Any]]:
    rows = []
    for key in list(METRIC_INFO) + sorted(set(tracking) - set(METRIC_INFO)):
        if key not in tracking or key in SHOWN_ELSEWHERE:
            continue
        sym, meaning, unit = METRIC_INFO.get(key, (key, "", ""))
        note = ""
        if key == "J2_pct" and j2_floor_pct(tracking) is not None:
            note = f"noise floor {fmt_value(j2_floor_pct(tracking))} %"
        if key == "J1_ms" and tracking.get("J1_at_search_limit"):
            note = "at the search limit: only a bound"
        rows.append([sym, tracking[key], unit, meaning, note])
    return rows


def timing_rows(timing: dict) -> list[list[Any]]:
    rows = []
    for key, label in (("period_error_us", "period error"), ("lateness_us", "lateness"),
                       ("compute_us", "compute time")):
        q = timing.get(key)
        if isinstance(q, dict):
            rows.append([label, q.get("p50"), q.get("p99"), q.get("p999"), q.get("max")])
    return rows


def _event_time(e: dict, t0: float | None, dt_s: float) -> Any:
    """Test time of an event: its t_s, else cycle·dt, else wall time since the first event."""
    if isinstance(e.get("t_s"), (int, float)):
        return float(e["t_s"])
    if isinstance(e.get("cycle"), int):
        return round(e["cycle"] * dt_s, 6)
    if t0 is not None and isinstance(e.get("wall_time"), (int, float)):
        return round(float(e["wall_time"]) - t0, 3)
    return None


def events_html(events: list, dt_s: float) -> str:
    if not events:
        return "<p>No events recorded.</p>"
    t0 = next((float(e["wall_time"]) for e in events if isinstance(e.get("wall_time"), (int, float))), None)
    rows, classes = [], []
    for e in events[:MAX_EVENT_ROWS]:
        kind = str(e.get("kind", ""))
        detail = {k: v for k, v in e.items() if k not in ("kind", "wall_time", "t_s")}
        rows.append([_event_time(e, t0, dt_s), kind, fmt_value(detail)])
        k = kind.lower()
        classes.append("bad" if ("fault" in k or "abort" in k or detail.get("state") == "ABORT"
                                 or detail.get("rig_state") == "FAULT")
                       else "ind" if ("indicat" in k or "warn" in k) else "")
    out = table(["t (s)", "kind", "detail"], rows, row_class=classes)
    if len(events) > MAX_EVENT_ROWS:
        out += f"<p>… {len(events) - MAX_EVENT_ROWS} more events in events.jsonl.</p>"
    return out


def img(path: Path, caption: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return (f'<figure><img alt="{html.escape(Path(path).stem)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def start_time(run: RunData) -> str:
    for key in ("start_time", "start_utc", "started", "start_wall_time", "date"):
        v = run.run_info.get(key)
        if isinstance(v, (int, float)):
            return _dt.datetime.fromtimestamp(float(v), _dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
        if isinstance(v, str) and v:
            return v
    for e in run.events:
        if isinstance(e.get("wall_time"), (int, float)):
            return _dt.datetime.fromtimestamp(float(e["wall_time"]), _dt.timezone.utc).strftime(
                "%Y-%m-%d %H:%M:%S UTC")
    p = run.path / _tel.TELEMETRY_BIN
    if p.exists():
        return _dt.datetime.fromtimestamp(p.stat().st_mtime, _dt.timezone.utc).strftime(
            "%Y-%m-%d %H:%M:%S UTC (file time)")
    return "unknown"


def badge(state: str) -> str:
    cls = state if state in ("DONE", "ABORT") else "other"
    return f'<span class="badge {cls}">{html.escape(state)}</span>'


def page(title: str, body: list[str]) -> str:
    """The whole HTML document: ``templates/page.html`` around the body's pieces."""
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return template("page.html").substitute(title=html.escape(title), body="\n".join(body), written=now)


def setup_line(run: RunData) -> str:
    cfg = run.config
    bits = []
    if run.kind:
        bits.append(f"kind {run.kind}")
    test = cfg.get("test", {})
    if test.get("rate_hz"):
        bits.append(f"{fmt_value(float(test['rate_hz']))} Hz")
    if test.get("clock"):
        bits.append(f"clock {test['clock']}")
    control = cfg.get("control", {})
    if control.get("law"):
        dp = control.get("delta_p", {})
        bits.append(f"control {control['law']}" + (" with delta-P compensation" if dp.get("enabled") else ""))
    comp = cfg.get("compensation", {})
    if comp.get("name"):
        # the parameters the test set (config.toml keeps only those; the rest are the registered defaults)
        params = comp.get("params") or {}
        given = ", ".join(f"{k} {fmt_value(v)}" for k, v in params.items())
        bits.append(f"compensation {comp['name']}" + (f" ({given})" if given else ""))
    if run.telemetry is not None:
        bits.append(f"{run.telemetry.size} cycles recorded")
    return " · ".join(html.escape(b) for b in bits)


def machine_rows(info: dict, *, verdict_row: bool = True) -> list[list[Any]]:
    """The machine check and real-time setup recorded in run.json (controller.commands.machine_probe);
    without ``verdict_row`` where the report's verdict section says it already."""
    machine = info.get("machine") or {}
    facts = machine.get("facts") or {}
    probe = machine.get("probe") or {}
    verdict = machine.get("verdict") or {}
    rows: list[list[Any]] = []
    if verdict and verdict_row:
        rows.append(["verdict", str(verdict.get("headline", ""))
                     + ("" if not verdict.get("reasons") else ": " + "; ".join(verdict["reasons"]))])
    if probe:
        lat, cu = probe.get("lateness_us") or {}, probe.get("compute_us") or {}

        def us(d: dict, *keys: str) -> str:
            return "/".join(fmt_number(d.get(k), ".0f") for k in keys)

        rows.append(["probe", f"{probe.get('cycles')} cycles at {fmt_value(probe.get('rate_hz'))} Hz, nothing moving: "
                              f"lateness p50/p99/max {us(lat, 'p50', 'p99', 'max')} µs, compute p50/p99 "
                              f"{us(cu, 'p50', 'p99')} µs, {probe.get('late_over_half_period')} cycles > 0.5 "
                              f"period late, {probe.get('missed_deadlines')} missed deadlines, steal "
                              f"{fmt_value(probe.get('steal_pct'))} %"])
    if facts:
        rows.append(["kernel", f"{facts.get('kernel')}: preemption {facts.get('preemption')}"])
        rt = facts.get("rt_runtime_us")
        rows.append(["RT throttling", "off" if rt == -1 else f"{rt} µs per {facts.get('rt_period_us')} µs"])
        load = facts.get("load_avg")
        rows.append(["CPUs", f"{facts.get('cpu_count')} (allowed {fmt_value(facts.get('affinity'))}), "
                             f"load average {fmt_value(load)}, clocksource {facts.get('clocksource')}"
                             + (", virtual machine" if facts.get("hypervisor") else "")])
    for key, label in (("realtime", "controller real time"), ("relay", "hub real time")):
        rt_info = info.get(key) or {}
        rt_info = rt_info.get("realtime", rt_info) if key == "relay" else rt_info
        if rt_info.get("summary"):
            rows.append([label, rt_info["summary"]])
    return rows


def machine_html(info: dict) -> str:
    """The machine table of a report (its verdict is in the report's verdict section)."""
    rows = machine_rows(info, verdict_row=False)
    return table(["machine", ""], rows, numeric_from=99) if rows else ""


