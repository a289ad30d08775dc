"""The report of a test run: plots/*.png and one self-contained report.html per run folder.

:func:`build_report` reads a run folder (layout in :mod:`controller.runtime.telemetry`) and writes
``plots/*.png`` and ``report.html`` into it; :func:`build_comparison_report` puts several runs side
by side (e.g. without and with compensation). The HTML embeds every PNG as a base64 data URI and its
CSS inline: one file to mail or archive, no external assets, no JavaScript.

The reader is tolerant, because the report matters most when a run went wrong: a partial trailing
telemetry record is dropped, a missing ``metrics.json`` (the run was killed) is replaced by what can
be computed from the telemetry and the report says "run did not finish", a missing or damaged
``substructure.npz`` only drops the hybrid figures, and a figure that fails is named in the report
instead of stopping it. Figures are drawn by :mod:`controller.reports.plots`; this module does the reading,
the numbers and the layout.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import logging
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from controller.reports import metrics as _metrics
from controller.runtime import telemetry as _tel

__all__ = ["RunData", "load_run", "build_report", "build_comparison_report"]

log = logging.getLogger(__name__)

try:  # the state codes of the safety state machine (the telemetry "state" column)
    from controller.runtime.safety import STATES
except Exception:  # noqa: BLE001 - a report of a crashed run must not depend on the rest importing
    STATES = ("IDLE", "ARMED", "RAMP_IN", "RUNNING", "RAMP_OUT", "DONE", "ABORT")
RUNNING_CODE = STATES.index("RUNNING")
SUBSTRUCTURE_NPZ = "substructure.npz"
METRICS_JSON = "metrics.json"
REPORT_HTML = "report.html"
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
}
_SHOWN_ELSEWHERE = {"noise_floor_pct", "J2_noise_floor_pct", "noise_rms_m", "J1_at_search_limit"}

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em auto;
max-width:1150px;color:#222;line-height:1.35;padding:0 1em}
h1{font-size:1.5em;margin-bottom:.2em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.4em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.2em .6em;text-align:left;vertical-align:top}
th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums}
.meta{color:#555}.badge{display:inline-block;padding:.1em .5em;border-radius:.3em;font-weight:bold}
.DONE{background:#d9f2d9}.ABORT{background:#f7d4d4}.other{background:#f5e6c8}
.warn{background:#fff3cd;border:1px solid #e0c060;padding:.5em .8em;margin:.6em 0}
.bad{background:#fbe3e3}.ind{background:#fff6dc}
figure{margin:1.2em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.9em;color:#444}
"""


# ----------------------------------------------------------------------------------------- reading

@dataclass
class RunData:
    """Everything a report needs from one run folder (each part may be missing)."""

    path: Path
    telemetry: np.ndarray | None = None
    metrics: dict = field(default_factory=dict)
    metrics_from_file: bool = False
    config: dict = field(default_factory=dict)
    run_info: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    frames: np.ndarray | None = None
    substructure: dict | None = None
    dt_s: float = 1e-3
    notes: list = field(default_factory=list)

    @property
    def finished(self) -> bool:
        return self.metrics_from_file

    @property
    def name(self) -> str:
        return str(self.metrics.get("test") or self.config.get("test", {}).get("name")
                   or self.path.name)

    @property
    def kind(self) -> str:
        return str(self.metrics.get("kind") or self.config.get("test", {}).get("kind") or "")

    @property
    def final_state(self) -> str:
        return str(self.metrics.get("final_state") or "unknown")

    def column(self, name: str) -> np.ndarray | None:
        tel = self.telemetry
        if tel is None or tel.dtype.names is None or name not in tel.dtype.names:
            return None
        return np.asarray(tel[name], dtype=float)

    def running_mask(self) -> np.ndarray | None:
        state = self.column("state")
        if state is None:
            return None
        mask = state == RUNNING_CODE
        return mask if mask.any() else np.ones(state.size, bool)


def _read_json(path: Path, notes: list, what: str) -> dict | None:
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        notes.append(f"{what} could not be read ({err})")
        return None
    if not isinstance(data, dict):
        notes.append(f"{what} is not a JSON object")
        return None
    return data


def _read_telemetry(run_dir: Path, notes: list) -> np.ndarray | None:
    if not (run_dir / _tel.TELEMETRY_SCHEMA).exists() or not (run_dir / _tel.TELEMETRY_BIN).exists():
        notes.append("no telemetry (telemetry.bin or telemetry.schema.json missing)")
        return None
    try:
        tel = _tel.read_telemetry(run_dir)
        itemsize = tel.dtype.itemsize
    except (OSError, ValueError, KeyError, TypeError) as err:
        notes.append(f"telemetry could not be read ({err})")
        return None
    extra = (run_dir / _tel.TELEMETRY_BIN).stat().st_size - tel.size * itemsize
    if extra:
        notes.append(f"telemetry.bin ends in a partial record ({extra} of {itemsize} bytes dropped)")
    if tel.size == 0:
        notes.append("telemetry holds no complete cycle")
    return tel


def _read_substructure(run_dir: Path, notes: list) -> dict | None:
    path = run_dir / SUBSTRUCTURE_NPZ
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: np.asarray(npz[k]) for k in npz.files}
    except Exception as err:  # noqa: BLE001 - zipfile, ValueError, OSError from a cut file
        notes.append(f"{SUBSTRUCTURE_NPZ} could not be read ({type(err).__name__}: {err})")
        return None
    return data


def _state_name(code: float) -> str:
    i = int(code)
    return STATES[i] if 0 <= i < len(STATES) else f"state {i}"


def _pcts(v: np.ndarray, keys=("p50", "p99", "p999", "max")) -> dict:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {}
    q = {"p50": 50, "p99": 99, "p999": 99.9}
    return {k: (float(v.max()) if k == "max" else float(np.percentile(v, q[k]))) for k in keys}


def _computed_metrics(run: RunData) -> dict:
    """What metrics.json would hold, from the telemetry, events and frames (a killed run)."""
    out: dict[str, Any] = {}
    run_mask = run.running_mask()
    target, measured = run.column("target_m"), run.column("measured_m")
    if target is not None and measured is not None and run_mask is not None:
        t, m = target[run_mask], measured[run_mask]
        ok = np.isfinite(t) & np.isfinite(m)
        if ok.sum() >= 4:
            try:
                out["tracking"] = _metrics.tracking_metrics(t[ok], m[ok], run.dt_s)
            except ValueError as err:
                run.notes.append(f"tracking metrics not computed ({err})")
    period, late, comp = run.column("period_us"), run.column("lateness_us"), run.column("compute_us")
    if period is not None:
        nominal_us = 1e6 * run.dt_s
        frac = float(run.config.get("safety", {}).get("late_fraction", 0.5))
        out["timing"] = {
            "period_error_us": _pcts(np.abs(period - nominal_us)),
            "lateness_us": _pcts(late),
            "compute_us": _pcts(comp, ("p50", "p99", "max")),
            "missed_cycles": int(np.sum(late > frac * nominal_us)),
            "cycles": int(period.size),
        }
    if run.frames is not None:
        rx = run.frames["rx"].astype(bool)
        out["frames"] = {"sent": int((~rx).sum()), "received": int(rx.sum())}
    out["faults"] = _tel.fault_events(run.events)
    state = run.column("state")
    if state is not None and state.size:
        out["final_state"] = _state_name(state[-1])
    for e in reversed(run.events):
        if "abort" in str(e.get("kind", "")).lower() or e.get("state") == "ABORT":
            if e.get("reason"):
                out["abort_reason"] = e.get("reason")
                break
    sub = run.substructure
    if sub is not None and {"floors_m", "reference_floors_m"} <= sub.keys():
        num, ref = _floors_2d(sub["floors_m"]), _floors_2d(sub["reference_floors_m"])
        n = min(num.shape[0], ref.shape[0])
        if n >= 2 and num.shape[1] == ref.shape[1]:
            nrms = [_metrics.nrms_error_pct(num[:n, i], ref[:n, i]) for i in range(num.shape[1])]
            peak = [_metrics.peak_error_pct(num[:n, i], ref[:n, i]) for i in range(num.shape[1])]
            rths = {"floor_nrms_pct": nrms, "floor_peak_pct": peak}
            for j, key in ((1, "J6_pct"), (2, "J7_pct")):
                rths[key] = nrms[j] if len(nrms) > j else None
            for j, key in ((1, "J8_pct"), (2, "J9_pct")):
                rths[key] = peak[j] if len(peak) > j else None
            out["rths"] = rths
    return out


def _floors_2d(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a[:, None] if a.ndim == 1 else a


def load_run(run_dir: Path) -> RunData:
    """Read a run folder tolerantly; ``notes`` says what was missing or cut."""
    run_dir = Path(run_dir)
    run = RunData(path=run_dir)
    notes = run.notes
    if not run_dir.is_dir():
        raise FileNotFoundError(f"expected a run folder, got {run_dir} (not a directory)")
    cfg_path = run_dir / "config.toml"
    if cfg_path.exists():
        try:
            run.config = tomllib.loads(cfg_path.read_text())
        except (OSError, ValueError) as err:
            notes.append(f"config.toml could not be read ({err})")
    run.run_info = _read_json(run_dir / "run.json", notes, "run.json") or {}
    run.telemetry = _read_telemetry(run_dir, notes)
    if (run_dir / _tel.FRAMES_BIN).exists():
        try:
            run.frames = _tel.read_frames(run_dir)
        except (OSError, ValueError) as err:
            notes.append(f"frames.bin could not be read ({err})")
    run.events = _tel.read_events(run_dir)
    run.substructure = _read_substructure(run_dir, notes)
    rate = run.config.get("test", {}).get("rate_hz") or run.run_info.get("rate_hz")
    t = run.column("t_s")
    if rate:
        run.dt_s = 1.0 / float(rate)
    elif t is not None and t.size > 2:
        run.dt_s = float(np.median(np.diff(t)))
    metrics = _read_json(run_dir / METRICS_JSON, notes, METRICS_JSON)
    if metrics is not None:
        run.metrics, run.metrics_from_file = metrics, True
    else:
        run.metrics = _computed_metrics(run)
    return run


# ----------------------------------------------------------------------------------------- figures

Figure = tuple[Path, str]  # (png path, caption)


def _floor(tracking: dict) -> float | None:
    """The J2 noise floor in % (the runner writes J2_noise_floor_pct; older folders noise_floor_pct)."""
    value = tracking.get("J2_noise_floor_pct", tracking.get("noise_floor_pct"))
    return None if value is None else float(value)


def _noise_rms_m(run: RunData) -> float | None:
    tr = run.metrics.get("tracking") or {}
    if tr.get("noise_rms_m") is not None:
        return float(tr["noise_rms_m"])
    pct, target, mask = _floor(tr), run.column("target_m"), run.running_mask()
    if pct is None or target is None or mask is None:
        return None
    x = target[mask]
    x = x[np.isfinite(x)]
    return float(pct) / 100.0 * float(np.std(x)) if x.size > 1 else None


def _comp_columns(run: RunData) -> dict:
    names = run.telemetry.dtype.names if run.telemetry is not None else ()
    return {n: run.column(n) for n in names if n.startswith("comp_")}


def _run_figures(run: RunData, plots_dir: Path, problems: list) -> list[Figure]:
    """Every figure of one run that its data allows; failures go to ``problems``."""
    from controller.reports import plots

    figs: list[Figure] = []

    def make(name: str, caption: str, fn: Callable[[Path], Path]) -> None:
        try:
            figs.append((fn(plots_dir / f"{name}.png"), caption))
        except Exception as err:  # noqa: BLE001 - one bad figure must not lose the report
            log.warning("figure %s failed: %s", name, err, exc_info=True)
            problems.append(f"figure {name} failed ({type(err).__name__}: {err})")

    t, tgt, meas = run.column("t_s"), run.column("target_m"), run.column("measured_m")
    state, cmd = run.column("state"), run.column("command_m")
    if t is not None and t.size >= 2 and tgt is not None and meas is not None:
        mask = run.running_mask()
        tr = run.metrics.get("tracking") or {}
        make("target_vs_measured", "Target and measured displacement; below, a 2-s zoom around the peak "
             "target (grey: ramp in/out, pink: abort; dashed: the compensated command).",
             lambda p: plots.target_vs_measured(p, t, tgt, meas, command_m=cmd, state=state,
                                                running=mask))
        noise = _noise_rms_m(run)
        make("tracking_error", "Tracking error x_m − x_t over time"
             + (" with the ±σ band of the measurement noise (the J2 noise floor)." if noise else "."),
             lambda p: plots.tracking_error(p, t, meas - tgt, noise_rms_m=noise, state=state))
        make("phase_plane", "Phase plane, measured vs target, RUNNING cycles (seed Fig. 6): a lagging "
             "actuator draws a loop (negative damping), a matched one the diagonal.",
             lambda p: plots.phase_plane(p, tgt[mask], meas[mask], loop_areas=[tr.get("loop_area")]))
        make("actuator_response", "Actuator response vs target at the largest displacement, the "
             "highest velocity and a small displacement (seed Fig. 5).",
             lambda p: plots.actuator_response(p, t, tgt, meas, command_m=cmd, running=mask))
    late, comp, period = run.column("lateness_us"), run.column("compute_us"), run.column("period_us")
    if late is not None and late.size:
        make("timing", "Loop timing per cycle, log scale: lateness after the deadline, compute time and "
             "period error, with p50/p99/max lines.",
             lambda p: plots.timing_histograms(p, late, comp, period_error_us=period - 1e6 * run.dt_s))
    comps = _comp_columns(run)
    if comps and t is not None and t.size >= 2:
        make("compensator", "Compensator diagnostics: Δu added to the target, health (engaged or "
             "fallback to the uncompensated command) and the compensator's other outputs.",
             lambda p: plots.compensator_diagnostics(p, t, comps, state=state))
    valve = run.column("valve_v")
    if valve is not None and t is not None and t.size >= 2:
        parts = {lab: run.column(c) for lab, c in (("PID part", "law_u_pid_v"), ("MCS part", "law_u_mcs_v"))
                 if run.column(c) is not None and np.any(run.column(c) != 0)}
        gains = {lab: run.column(c) for lab, c in (("K", "law_K"), ("K_vel", "law_K_vel"), ("K_R", "law_K_R"))
                 if run.column(c) is not None and np.any(run.column(c) != 0)}
        make("control", "Valve voltage (±10 V limit dashed) with its PID and MCS parts, and the MCS "
             "adaptive gains.",
             lambda p: plots.control_signals(p, t, valve, parts_v=parts, gains=gains,
                                              saturated=run.column("law_saturated"), state=state))
    _substructure_figures([run], ["hybrid test"], plots_dir, problems, make)
    return figs


def _substructure_figures(runs: Sequence[RunData], labels: Sequence[str], plots_dir: Path,
                          problems: list, make) -> None:
    """Floors and coupling force vs the reference (seed Fig. 7), from substructure.npz (if any).

    Figures are handed to ``make(name, caption, draw)``, which collects them.
    """
    from controller.reports import plots

    have = [(r, lab) for r, lab in zip(runs, labels) if r.substructure is not None]
    if not have:
        return
    sub0 = have[0][0].substructure
    need = {"t_s", "floors_m", "reference_floors_m"}
    if not need <= sub0.keys():
        problems.append(f"{SUBSTRUCTURE_NPZ} lacks {sorted(need - sub0.keys())}: no floor figures")
        return
    ok = [(r, lab) for r, lab in have if need <= r.substructure.keys()]
    ts = [np.asarray(r.substructure["t_s"], float) for r, _ in ok]
    fl = [_floors_2d(r.substructure["floors_m"]) for r, _ in ok]
    labs = [lab for _, lab in ok]
    ref = _floors_2d(sub0["reference_floors_m"])
    make("floors_time", "Floor displacements of the numerical substructure vs the reference solution of "
         "the complete structure (seed Fig. 7, time domain).",
         lambda p: plots.floors_time(p, ts, fl, ref, labels=labs))
    make("floors_fft", "Amplitude spectra of the floor displacements, hybrid test vs reference "
         "(seed Fig. 7, frequency domain).",
         lambda p: plots.floors_fft(p, ts, fl, ref, labels=labs))
    fok = [(r, lab) for r, lab in ok if "measured_force_n" in r.substructure]
    if "reference_force_n" in sub0 and fok:
        make("coupling_force", "Coupling force measured at the specimen vs the reference solution, in "
             "time and frequency (seed Fig. 7).",
             lambda p: plots.coupling_force(
                 p, [np.asarray(r.substructure["t_s"], float) for r, _ in fok],
                 [np.asarray(r.substructure["measured_force_n"], float) for r, _ in fok],
                 np.asarray(sub0["reference_force_n"], float),
                 labels=[lab for _, lab in fok] if len(fok) > 1 else ["measured"]))


# -------------------------------------------------------------------------------------------- html

def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return "; ".join(f"{k}={_fmt(x)}" for k, x in v.items())
    return str(v)


def _e(v: Any) -> str:
    return html.escape(_fmt(v) if not isinstance(v, str) else v)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], *, row_class: Sequence[str] | None = None,
           numeric_from: int = 1) -> str:
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{row_class[i]}"' if row_class and row_class[i] else ""
        cells = []
        for j, cell in enumerate(row):
            num = ' class="num"' if j >= numeric_from and isinstance(cell, (int, float)) else ""
            cells.append(f"<td{num}>{_e(cell)}</td>")
        out.append(f"<tr{cls}>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _metric_rows(tracking: dict) -> list[list[Any]]:
    rows = []
    for key in list(METRIC_INFO) + sorted(set(tracking) - set(METRIC_INFO)):
        if key not in tracking or key in _SHOWN_ELSEWHERE:
            continue
        sym, meaning, unit = METRIC_INFO.get(key, (key, "", ""))
        note = ""
        if key == "J2_pct" and _floor(tracking) is not None:
            note = f"noise floor {_fmt(_floor(tracking))} %"
        if key == "J1_ms" and tracking.get("J1_at_search_limit"):
            note = "at the search limit: only a bound"
        rows.append([sym, tracking[key], unit, meaning, note])
    return rows


def _timing_rows(timing: dict) -> list[list[Any]]:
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


def _events_html(events: list, dt_s: float) -> str:
    if not events:
        return "<p>No events recorded.</p>"
    t0 = next((float(e["wall_time"]) for e in events if isinstance(e.get("wall_time"), (int, float))), None)
    rows, classes = [], []
    for e in events[:MAX_EVENT_ROWS]:
        kind = str(e.get("kind", ""))
        detail = {k: v for k, v in e.items() if k not in ("kind", "wall_time", "t_s")}
        rows.append([_event_time(e, t0, dt_s), kind, _fmt(detail)])
        k = kind.lower()
        classes.append("bad" if ("fault" in k or "abort" in k or detail.get("state") == "ABORT"
                                 or detail.get("rig_state") == "FAULT")
                       else "ind" if ("indicat" in k or "warn" in k) else "")
    out = _table(["t (s)", "kind", "detail"], rows, row_class=classes)
    if len(events) > MAX_EVENT_ROWS:
        out += f"<p>… {len(events) - MAX_EVENT_ROWS} more events in events.jsonl.</p>"
    return out


def _img(path: Path, caption: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return (f'<figure><img alt="{html.escape(Path(path).stem)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _start_time(run: RunData) -> str:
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


def _badge(state: str) -> str:
    cls = state if state in ("DONE", "ABORT") else "other"
    return f'<span class="badge {cls}">{html.escape(state)}</span>'


def _page(title: str, body: list[str]) -> str:
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + f"\n<p class=\"meta\">Report written {now} by controller.reports.report.</p>"
            "\n</body></html>\n")


def _did_not_finish(run: RunData) -> str:
    return ('<div class="warn"><b>run did not finish</b>: metrics.json is missing (the run was killed '
            "or crashed); the numbers below are computed from the telemetry that was written.</div>")


def _setup_line(run: RunData) -> str:
    cfg = run.config
    bits = []
    if run.kind:
        bits.append(f"kind {run.kind}")
    test = cfg.get("test", {})
    if test.get("rate_hz"):
        bits.append(f"{_fmt(float(test['rate_hz']))} Hz")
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
        given = ", ".join(f"{k} {_fmt(v)}" for k, v in params.items())
        bits.append(f"compensation {comp['name']}" + (f" ({given})" if given else ""))
    if run.telemetry is not None:
        bits.append(f"{run.telemetry.size} cycles recorded")
    return " · ".join(html.escape(b) for b in bits)


def _machine_rows(info: dict) -> list[list[Any]]:
    """The machine check and real-time setup recorded in run.json (controller.commands.machine_probe)."""
    machine = info.get("machine") or {}
    facts = machine.get("facts") or {}
    probe = machine.get("probe") or {}
    verdict = machine.get("verdict") or {}
    rows: list[list[Any]] = []
    if verdict:
        rows.append(["verdict", verdict.get("headline")
                     + ("" if not verdict.get("reasons") else ": " + "; ".join(verdict["reasons"]))])
    if probe:
        lat, cu = probe.get("lateness_us") or {}, probe.get("compute_us") or {}

        def us(d: dict, *keys: str) -> str:
            return "/".join(f"{d[k]:.0f}" if isinstance(d.get(k), (int, float)) else "?" for k in keys)

        rows.append(["probe", f"{probe.get('cycles')} cycles at {_fmt(probe.get('rate_hz'))} Hz, nothing moving: "
                              f"lateness p50/p99/max {us(lat, 'p50', 'p99', 'max')} µs, compute p50/p99 "
                              f"{us(cu, 'p50', 'p99')} µs, {probe.get('late_over_half_period')} cycles > 0.5 "
                              f"period late, {probe.get('missed_deadlines')} missed deadlines, steal "
                              f"{_fmt(probe.get('steal_pct'))} %"])
    if facts:
        rows.append(["kernel", f"{facts.get('kernel')}: preemption {facts.get('preemption')}"])
        rt = facts.get("rt_runtime_us")
        rows.append(["RT throttling", "off" if rt == -1 else f"{rt} µs per {facts.get('rt_period_us')} µs"])
        load = facts.get("load_avg")
        rows.append(["CPUs", f"{facts.get('cpu_count')} (allowed {_fmt(facts.get('affinity'))}), "
                             f"load average {_fmt(load)}, clocksource {facts.get('clocksource')}"
                             + (", virtual machine" if facts.get("hypervisor") else "")])
    for key, label in (("realtime", "controller real time"), ("relay", "hub real time")):
        rt_info = info.get(key) or {}
        rt_info = rt_info.get("realtime", rt_info) if key == "relay" else rt_info
        if rt_info.get("summary"):
            rows.append([label, rt_info["summary"]])
    return rows


def _machine_html(info: dict) -> str:
    rows = _machine_rows(info)
    return _table(["machine", ""], rows, numeric_from=99) if rows else ""


def build_report(run_dir: Path) -> Path:
    """Write ``plots/*.png`` and a self-contained ``report.html`` into a run folder; return the HTML path.

    Works on partial folders (see the module docstring); raises only when ``run_dir`` is not a folder.
    """
    run = load_run(Path(run_dir))
    plots_dir = run.path / "plots"
    plots_dir.mkdir(exist_ok=True)
    problems: list[str] = []
    figs = _run_figures(run, plots_dir, problems)
    m = run.metrics
    body = [f"<h1>{html.escape(run.name)}</h1>",
            f'<p class="meta">{html.escape(_start_time(run))} · folder {html.escape(str(run.path))}</p>',
            f'<p class="meta">{_setup_line(run)}</p>',
            _machine_html(run.run_info),
            f"<p>Final state: {_badge(run.final_state)}"
            + (f" — abort reason: <b>{html.escape(_fmt(m['abort_reason']))}</b>" if m.get("abort_reason")
               else "") + "</p>"]
    if not run.finished:
        body.append(_did_not_finish(run))
    for note in run.notes + problems:
        body.append(f'<div class="warn">{html.escape(note)}</div>')
    body.append("<h2>Tracking metrics</h2>")
    tracking = m.get("tracking") or {}
    body.append(_table(["", "value", "unit", "meaning", "note"], _metric_rows(tracking))
                if tracking else "<p>No tracking metrics.</p>")
    rths = {k: v for k, v in (m.get("rths") or {}).items() if k not in tracking or tracking[k] != v}
    if rths:  # (J1-J3 and the loop of the hybrid run are shown once when they equal the tracking ones)
        body.append("<h2>Hybrid test: accuracy against the reference solution</h2>")
        body.append(_table(["", "value", "unit", "meaning", "note"], _metric_rows(rths)))
    timing = m.get("timing") or {}
    body.append("<h2>Timing</h2>")
    if timing:
        body.append(_table(["µs", "p50", "p99", "p99.9", "max"], _timing_rows(timing)))
        body.append(_table(["", "value"], [["cycles", timing.get("cycles")],
                                           ["missed cycles (late)", timing.get("missed_cycles")]]))
    else:
        body.append("<p>No timing data.</p>")
    frames = m.get("frames") or {}
    body.append("<h2>CAN frames</h2>")
    if frames:
        rows = [[k, v] for k, v in frames.items() if k != "classes"]
        rows += [[f"class: {k}", v] for k, v in (frames.get("classes") or {}).items()]
        body.append(_table(["counter", "value"], rows))
    else:
        body.append("<p>No frame counters.</p>")
    body.append("<h2>Faults</h2>")
    faults = m.get("faults") or []
    body.append(_table(["#", "fault"], [[i + 1, _fmt(f)] for i, f in enumerate(faults)],
                       row_class=["bad"] * len(faults)) if faults else "<p>No faults.</p>")
    from controller.reports.report_stalls import section as stalls_section

    body += stalls_section(m.get("ride_through"), run.column, plots_dir, problems, _img, _table)
    body.append("<h2>Events</h2>")
    body.append(_events_html(run.events, run.dt_s))
    body.append("<h2>Figures</h2>")
    body += [_img(p, c) for p, c in figs] or ["<p>No figures: no usable telemetry.</p>"]
    out = run.path / REPORT_HTML
    out.write_text(_page(f"{run.name} — run report", body))
    return out


# ------------------------------------------------------------------------------------- comparison

def _comparison_rows(runs: Sequence[RunData]) -> list[list[Any]]:
    rows: list[list[Any]] = []
    for section in ("tracking", "rths"):
        keys: list[str] = []
        for r in runs:
            for k in (r.metrics.get(section) or {}):
                if k not in keys and k not in _SHOWN_ELSEWHERE:
                    keys.append(k)
        keys.sort(key=lambda k: list(METRIC_INFO).index(k) if k in METRIC_INFO else len(METRIC_INFO))
        for k in keys:
            sym, meaning, unit = METRIC_INFO.get(k, (k, "", ""))
            label = f"{sym} ({unit})" if unit else sym
            if section == "rths" and k in ("J1_ms", "J2_pct", "J3_pct"):
                label += " [hybrid]"
            rows.append([label] + [(r.metrics.get(section) or {}).get(k) for r in runs])
            if section == "tracking" and k == "J2_pct":
                nf = [_floor(r.metrics.get("tracking") or {}) for r in runs]
                if any(v is not None for v in nf):
                    rows.append(["J2 noise floor (%)"] + nf)
    for key, q, label in (("lateness_us", "p99", "lateness p99 (µs)"),
                          ("period_error_us", "p99", "period error p99 (µs)"),
                          ("compute_us", "p50", "compute p50 (µs)")):
        rows.append([label] + [((r.metrics.get("timing") or {}).get(key) or {}).get(q) for r in runs])
    rows.append(["missed cycles"] + [(r.metrics.get("timing") or {}).get("missed_cycles") for r in runs])
    rows.append(["final state"] + [r.final_state for r in runs])
    rows.append(["abort reason"] + [r.metrics.get("abort_reason") for r in runs])
    rows.append(["finished"] + [r.finished for r in runs])
    return rows


def build_comparison_report(run_dirs: Sequence[Path], labels: Sequence[str], out_html: Path) -> Path:
    """One report comparing runs: a side-by-side metrics table and overlay figures.

    Overlays: the phase plane, target vs measured and the tracking error of every run; for hybrid
    runs with ``substructure.npz``, floors and coupling force vs the reference solution (of the
    first such run). PNGs go to ``<out_html stem>_plots/`` beside ``out_html``.
    """
    from controller.reports import plots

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
    figs: list[Figure] = []

    def make(name: str, caption: str, fn: Callable[[Path], Path]) -> None:
        try:
            figs.append((fn(plots_dir / f"{name}.png"), caption))
        except Exception as err:  # noqa: BLE001
            log.warning("comparison figure %s failed: %s", name, err, exc_info=True)
            problems.append(f"figure {name} failed ({type(err).__name__}: {err})")

    cols = [(r, lab, r.column("t_s"), r.column("target_m"), r.column("measured_m"))
            for r, lab in zip(runs, labels)]
    ok = [c for c in cols if c[2] is not None and c[3] is not None and c[4] is not None and c[2].size >= 2]
    for r, lab, *_ in cols:
        if all(r is not o[0] for o in ok):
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
    _substructure_figures(runs, list(labels), plots_dir, problems, make)
    title = "Comparison: " + " vs ".join(labels)
    body = [f"<h1>{html.escape(title)}</h1>",
            f'<p class="meta">test: {html.escape(runs[0].name)}</p>',
            _table(["run", "folder", "start", "final state"],
                   [[lab, str(r.path), _start_time(r), r.final_state] for r, lab in zip(runs, labels)],
                   numeric_from=99)]
    first = next((r for r in runs if r.run_info.get("machine")), None)
    if first is not None:  # a demo checks the machine once, before its runs
        body.append(_machine_html(first.run_info))
    for r, lab in zip(runs, labels):
        if not r.finished:
            body.append(f'<div class="warn"><b>{html.escape(lab)}: run did not finish</b> (metrics.json '
                        "missing; numbers computed from its telemetry)</div>")
        for note in r.notes:
            body.append(f'<div class="warn">{html.escape(lab)}: {html.escape(note)}</div>')
    for note in problems:
        body.append(f'<div class="warn">{html.escape(note)}</div>')
    body.append("<h2>Metrics side by side</h2>")
    body.append(_table(["metric"] + list(labels), _comparison_rows(runs)))
    try:
        from controller.reports.case_settings import differing_settings

        settings = differing_settings([r.config for r in runs])
    except Exception as err:  # noqa: BLE001 - a config this version cannot read must not lose the report
        log.warning("settings table failed: %s", err, exc_info=True)
        settings = []
    if settings:
        body.append("<h2>What differs between the cases</h2>")
        body.append("<p>Each run's value (the registered default where its test definition sets none) and "
                    "what the setting does. docs/osi.md (“OSI as published”) measures each step from the "
                    "published method to ours in lockstep.</p>")
        body.append(_table(["setting"] + list(labels) + ["what it does"], settings, numeric_from=99))
    body.append("<h2>Figures</h2>")
    body += [_img(p, c) for p, c in figs] or ["<p>No figures: no usable telemetry.</p>"]
    out_html.write_text(_page(title, body))
    return out_html
