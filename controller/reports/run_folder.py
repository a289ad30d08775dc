"""Reading a run folder for the report: every part may be missing or cut, and ``notes`` says which.

The reader is tolerant, because the report matters most when a run went wrong: a partial trailing
telemetry record is dropped, a missing ``metrics.json`` (the run was killed) is replaced by what can
be computed from the telemetry (:mod:`controller.reports.run_metrics`, the same function the runner
uses), and a missing or damaged ``substructure.npz`` only drops the hybrid figures.
"""
from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.runtime import telemetry as _tel

__all__ = ["RunData", "load_run", "STATES", "SUBSTRUCTURE_NPZ", "METRICS_JSON", "floors_2d"]

from controller.runtime.safety import STATES  # the codes of the telemetry "state" column

RUNNING_CODE = STATES.index("RUNNING")
SUBSTRUCTURE_NPZ = "substructure.npz"
METRICS_JSON = "metrics.json"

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



def _killed_run_metrics(run: RunData) -> dict:
    """What metrics.json would hold, rebuilt from the folder by the runner's own function."""
    from controller.config.testdef import SafetySection
    from controller.reports import run_metrics

    cfg, test = run.config, run.config.get("test", {})
    header = {"test": test.get("name"), "kind": test.get("kind"), "rate_hz": test.get("rate_hz"),
              "clock": test.get("clock"), "compensator": cfg.get("compensation", {}).get("name"),
              "control_law": cfg.get("control", {}).get("law")}
    tel = run.telemetry
    last_row = (int(tel["state"][-1]), int(tel["cycle"][-1])) if tel is not None and tel.size else None
    outcome = run_metrics.outcome_from_events(run.events, last_row, STATES)
    ending = {"final_state": outcome["final_state"], "abort_reason": outcome["abort_reason"],
              "faults": run_metrics.faults_of(run.events)}
    if tel is None:
        return ending
    link_stats = None
    if run.frames is not None:
        try:
            link_stats = run_metrics.link_stats_from_frames(run.frames)
        except Exception as err:  # noqa: BLE001 - a DBC or frame this version cannot read
            run.notes.append(f"frame classes not computed ({type(err).__name__}: {err})")
    source = None
    if header["kind"] == "hybrid":
        try:
            source = run_metrics.replayed_source(cfg, tel, run.events)
        except Exception as err:  # noqa: BLE001 - a config this version cannot rebuild loses J1..J9 only
            run.notes.append(f"hybrid criteria J1..J9 not computed ({type(err).__name__}: {err})")
    late_fraction = float(cfg.get("safety", {}).get("late_fraction", SafetySection().late_fraction))
    try:
        return run_metrics.compute_metrics(header, tel, dt_s=run.dt_s, late_fraction=late_fraction,
                                           outcome=outcome, link_stats=link_stats, source=source,
                                           noise_rms_m=getattr(source, "noise_rms_m", None))
    except (ValueError, KeyError) as err:
        run.notes.append(f"metrics not computed ({type(err).__name__}: {err})")
        return ending


def floors_2d(a) -> np.ndarray:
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
        run.metrics = _killed_run_metrics(run)
    return run

