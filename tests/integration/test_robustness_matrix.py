"""The robustness matrix of issue 13 item 3 (tools/robustness_matrix.py).

The long form (``pytest --long``) runs the whole matrix, lags {8, 15, 25, 40 ms} x specimen stiffness
{x1, x3} x target amplitude {2, 6, 15 mm} x El Centro + three seeded Kanai-Tajimi motions (96 cells,
lockstep, the strong-motion window of each record) and holds the default OSI to the issue's criteria.
The CI form checks the tool's verdicts on a hand-made table: a cell is "accurate" only under the
J2/J1 limits, "best" only when no other compensated row is lower, and a fallback is a divergence.
"""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TOOL = REPO / "tools" / "robustness_matrix.py"
FIELDS = ("lag_ms", "kp_v_per_v", "stiffness_x", "amplitude_mm", "record", "compensator", "final_state",
          "J1_ms", "J2_pct", "J2_noise_floor_pct", "fallbacks", "sweep_lag_ms", "osi_lag_s", "run_dir",
          "J2_after_startup_pct")


def _write(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in FIELDS})


def _row(cell: int, comp: str, j2: float, j1: float = 0.0, floor: float = 0.2, state: str = "DONE",
         fallbacks: float = 0.0, late: float | None = None) -> dict:
    return {"lag_ms": 15, "stiffness_x": 1, "amplitude_mm": cell, "record": "elcentro", "compensator": comp,
            "final_state": state, "J1_ms": j1, "J2_pct": j2, "J2_noise_floor_pct": floor, "fallbacks": fallbacks,
            "sweep_lag_ms": 14.5, "J2_after_startup_pct": j2 if late is None else late}


def test_the_matrix_verdicts_follow_the_criteria(tmp_path):
    rows = [
        _row(1, "none", 18.0), _row(1, "osi", 0.60), _row(1, "ats", 0.70),            # accurate and best
        _row(2, "none", 18.0), _row(2, "osi", 0.60, late=0.40), _row(2, "ats", 0.59, late=0.45),  # not best,
        #                                                                  but best after the start-up
        _row(3, "osi", 1.05), _row(3, "ats", 2.0),                                    # J2 above 1 % (floor 0.2)
        _row(4, "osi", 1.05, floor=0.7), _row(4, "ats", 2.0),                         # floor + 0.5 pp allows it
        _row(5, "osi", 0.5, j1=0.6), _row(5, "ats", 2.0),                             # |J1| above 0.5 ms
        _row(6, "osi", 0.5, fallbacks=1), _row(6, "ats", 2.0),                        # fell back: diverged
        _row(7, "osi", 0.5), _row(7, "ats", 0.1, state="ABORT"),                      # an aborted row never wins
        _row(8, "osi", 3.0, state="ABORT"), _row(8, "ats", 2.0, state="ABORT"),       # beyond the rig: all stop
        _row(9, "osi", 0.5, state="ABORT"), _row(9, "ats", 0.6),                      # only OSI stopped: diverged
    ]
    _write(tmp_path / "matrix.csv", rows)
    proc = subprocess.run([sys.executable, str(TOOL), "--out", str(tmp_path), "--table-only"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    table = {int(line.split("|")[3]): [c.strip() for c in line.split("|")[1:-1]]
             for line in (tmp_path / "matrix.md").read_text().splitlines()
             if line.startswith("| 15 ")}
    verdict = {amp: (cols[10], cols[11]) for amp, cols in table.items()}
    assert verdict == {1: ("yes", "yes"), 2: ("yes", "**no**"), 3: ("**no**", "yes"), 4: ("yes", "yes"),
                       5: ("**no**", "yes"), 6: ("**no**", "**no**"), 7: ("yes", "yes"), 8: ("n/a", "n/a"),
                       9: ("**no**", "**no**")}
    assert table[2][12] == "0.40 / 0.45" and table[8][4] == "beyond the rig" and table[9][4] == "ABORT"
    text = (tmp_path / "matrix.md").read_text()
    assert text.startswith("9 cells, 1 beyond the rig (every compensator stopped by the safety layer; not counted). "
                           "Of the other 8: default OSI accurate")
    assert "best of the compensated rows in 5 (62 %)" in text
    assert "diverged or fell back in 2; best after the start-up (J2 from 4 s) in 6." in text  # all but 6 and 9
    assert "15 ms x1 2 mm elcentro (0.600 vs ats 0.590 %)" in text  # the losing cells are named


@pytest.fixture(scope="module")
def matrix_verdicts(request, tmp_path_factory):
    """The whole matrix, run once for the tests below (about 1 h on the shared 2-core machine)."""
    if not request.config.getoption("--long"):
        pytest.skip("the robustness matrix (96 cells, about 1 h) runs with --long")
    out = tmp_path_factory.mktemp("matrix")
    proc = subprocess.run([sys.executable, str(TOOL), "--out", str(out), "--jobs", "1"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    import importlib.util

    spec = importlib.util.spec_from_file_location("robustness_matrix", TOOL)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    verdicts = tool.cell_verdicts(tool.read_csv(out / "matrix.csv"))
    assert len(verdicts) == 96
    return verdicts


@pytest.mark.slow
@pytest.mark.timeout(4 * 3600)
def test_only_the_cells_beyond_the_rig_stop_every_compensator(matrix_verdicts):
    # the cells where every compensator is stopped are those asking more force than the rig has: x3 stiffness
    # (3.57e6 N/m) at 15 mm is 54 kN of spring force against A (p_s - p_r) = 41.4 kN and the 30 kN limit
    assert {(v["stiffness_x"], v["amplitude_mm"]) for v in matrix_verdicts if v["beyond_rig"]} <= {(3.0, 15.0)}


@pytest.mark.slow
@pytest.mark.timeout(4 * 3600)
def test_default_osi_never_diverges_over_the_matrix(matrix_verdicts):
    """96 cells x (osi, ats, model_based), lockstep: the default OSI ends every cell DONE without a fallback
    (measured 2026-12-18 with initial_lead on 84 cells: no fallback; from theta(0) = 0 one, a start-up burst)."""
    assert [v for v in matrix_verdicts if v["diverged"]] == []


@pytest.mark.slow
@pytest.mark.timeout(4 * 3600)
@pytest.mark.xfail(strict=True, reason="not met, measured 2026-12-18: accurate in 47 of 80 cells (2 mm and the "
                                       "25-40 ms lags miss J2 <= max(1 %, floor + 0.5); docs/benchmarks.md "
                                       "'Robustness matrix')")
def test_default_osi_is_accurate_over_the_matrix(matrix_verdicts):
    """J2 <= 1 % and |J1| <= 0.5 ms, J2 <= floor + 0.5 pp where the floor is above 0.5 % (DESIGN §9)."""
    assert [(v["lag_ms"], v["stiffness_x"], v["amplitude_mm"], v["record"], v["osi_J2_pct"], v["osi_J1_ms"])
            for v in matrix_verdicts if not v["accurate"] and not v["beyond_rig"]] == []


@pytest.mark.slow
@pytest.mark.timeout(4 * 3600)
@pytest.mark.xfail(strict=True, reason="not met, measured 2026-12-18: best in 37 of 80 cells (docs/benchmarks.md "
                                       "'Robustness matrix'; ATS or model-based win at 2 mm and at 40 ms)")
def test_default_osi_is_the_best_in_90_percent_of_the_cells(matrix_verdicts):
    counted = [v for v in matrix_verdicts if not v["beyond_rig"]]
    assert sum(v["best"] for v in counted) >= 0.9 * len(counted)
