"""A finished (or killed) run folder as the monitor's source: the same page, with a time slider."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.monitor.view import WINDOW_S, RunningScore, build_view
from controller.reports.run_folder import floors_2d, load_run
from controller.runtime.safety import STATES

HISTORY_HZ = 100.0


class RunReplay:
    def __init__(self, run_dir: Path):
        self.run = load_run(Path(run_dir))
        tel = self.run.telemetry
        if tel is None or len(tel) == 0:
            raise FileNotFoundError(f"expected telemetry in {run_dir}, found none ({'; '.join(self.run.notes)})")
        self.dt_s = self.run.dt_s
        step = max(1, int(round(1.0 / (HISTORY_HZ * self.dt_s))))
        self.tel = tel[::step]
        self.sample_dt_s = self.dt_s * step
        self.t_s = np.asarray(self.tel["t_s"], float)
        self.duration_s = float(self.t_s[-1]) if len(self.t_s) else 0.0
        m = self.run.metrics
        self._final = {"test": self.run.name, "final_state": self.run.final_state,
                       "abort_reason": m.get("abort_reason"), "classes": (m.get("frames") or {}).get("classes")
                       or m.get("classes") or {}, "rate_hz": 1.0 / self.dt_s}
        sub = self.run.substructure
        self._floors = None
        if sub is not None and "floors_m" in sub and "t_s" in sub:
            self._floors = (np.asarray(sub["t_s"], float), floors_2d(sub["floors_m"]))

    def view(self, t_s: float | None) -> dict[str, Any]:
        t_end = self.duration_s if t_s is None else min(max(float(t_s), 0.0), self.duration_s)
        stop = int(np.searchsorted(self.t_s, t_end, side="right"))
        start = int(np.searchsorted(self.t_s, t_end - WINDOW_S, side="left"))
        win = self.tel[start:stop]
        cols = {name: np.asarray(win[name], float) for name in self.tel.dtype.names or ()}
        score = RunningScore()
        upto = self.tel[:stop]
        score.add(np.asarray(upto["target_m"], float), np.asarray(upto["measured_m"], float),
                  np.asarray(upto["state"]))
        snap = dict(self._final)
        if len(win):
            snap["state"] = STATES[int(win["state"][-1])]
            snap["rig_state"] = int(win["rig_state"][-1])
            snap["cycle"] = int(win["cycle"][-1])
        floors = None
        if self._floors is not None:
            ft, fm = self._floors
            sel = (ft <= t_end) & (ft >= t_end - WINDOW_S)
            stride = max(1, int(sel.sum() // 500))
            floors = {"t_s": ft[sel][::stride].tolist(), "floors_m": fm[sel][::stride].tolist()}
        return build_view(cols, dt_s=self.sample_dt_s, score=score, snapshot=snap, mode="run", seq=stop,
                          floors=floors, extra={"duration_s": self.duration_s, "t_s": t_end})

    def close(self) -> None:
        """Nothing to release (the folder was read at start); the live feed's counterpart."""
