"""The report leads with the verdict (issue 15): each case's final state and why, whether its figures
are valid, what the machine check said, what to do next; and each metric appears once."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from controller.reports.report import build_comparison_report, build_report
from controller.reports.run_folder import RunData
from controller.reports.verdict import MACHINE_NEXT, case_verdict, machine_line
from tests.unit.test_report import RAMP_CYCLES, make_run


def _section(html: str, title: str) -> str:
    """The HTML from the heading ``title`` to the next h2."""
    start = html.index(f"<h2>{title}</h2>")
    end = html.find("<h2>", start + 4)
    return html[start:end if end > 0 else None]


def _first_column(table_html: str) -> list[str]:
    return [re.sub("<[^>]+>", "", c) for c in re.findall(r"<tr><td[^>]*>(.*?)</td>", table_html)]


def test_a_finished_run_leads_with_its_verdict(tmp_path):
    html = build_report(make_run(tmp_path / "done")).read_text()
    assert html.index("<h2>Verdict</h2>") < html.index("<h2>Metrics</h2>") < html.index("<h2>Timing</h2>")
    verdict = _section(html, "Verdict")
    assert "DONE: every J value below covers the whole test" in verdict
    assert "ran to the end of its target" in verdict
    assert 'class="verdict ok"' in verdict
    assert "machine check: not run" in verdict  # run.json has no machine check, clock not lockstep


def test_an_aborted_runs_j_values_are_marked_as_covering_only_what_ran(tmp_path):
    html = build_report(make_run(tmp_path / "abort", abort_at=1500)).read_text()
    verdict = _section(html, "Verdict")
    assert 'class="verdict notok"' in verdict and '<tr class="bad">' in verdict
    assert "ABORT" in verdict and "the tracking error passed the test&#x27;s limit" in verdict
    # RUNNING from cycle 200 to the abort at 1500: 1.3 s at 1 kHz
    ran_s = (1500 - RAMP_CYCLES) * 1e-3
    assert f"partial: the J values cover only the {ran_s:.1f} s that ran" in verdict
    assert "check the compensation and loop gains" in verdict


def test_a_killed_run_says_so_and_its_figures_are_partial(tmp_path):
    html = build_report(make_run(tmp_path / "killed", finish=False)).read_text()
    verdict = _section(html, "Verdict")
    assert "killed" in verdict and "metrics.json was never written" in verdict
    assert "rebuilt from the telemetry that was written" in verdict


def _run(metrics: dict, **kw) -> RunData:
    return RunData(Path("x"), metrics=metrics, metrics_from_file=True, **kw)


@pytest.mark.parametrize("reason, first_fault, why, next_step", [
    ("interrupted", None, "stopped by the operator", "run it again to its end"),
    ("feedback_timeout", None, "feedback stopped arriving", MACHINE_NEXT),
    ("rig_fault", "WATCHDOG", "the rig reported FAULT (WATCHDOG)", MACHINE_NEXT),
    ("rig_fault", "SUPPLY_PRESSURE", "the rig reported FAULT (SUPPLY_PRESSURE)", "remove its cause"),
    ("displacement_limit", None, "displacement passed the test's limit", "lower the target amplitude"),
    ("something_new", None, "aborted: something_new", "see the abort detail"),
])
def test_each_abort_reason_says_why_and_what_next(reason, first_fault, why, next_step):
    v = case_verdict(_run({"final_state": "ABORT", "abort_reason": reason, "rig_first_fault": first_fault,
                           "running_cycles": 2500, "abort_detail": "at cycle 2700"}, dt_s=1e-3))
    assert v.state == "ABORT" and why in v.why and "at cycle 2700" in v.why
    assert next_step in v.next_step
    assert v.figures == "partial" and "only the 2.5 s that ran" in v.figures_text and not v.ok


def test_an_abort_before_running_has_no_figures_and_a_hybrid_one_says_how_much_ran():
    v = case_verdict(_run({"final_state": "ABORT", "abort_reason": "rig_not_ready", "running_cycles": 0}))
    assert v.figures == "none"
    v = case_verdict(_run({"final_state": "ABORT", "abort_reason": "tracking_error", "running_cycles": 9000,
                           "rths": {"completed_fraction": 0.25}}))
    assert "integration steps (25 %)" in v.figures_text


def test_machine_line_names_the_checks_verdict_or_why_there_is_none():
    checked = _run({}, run_info={"machine": {"verdict": {"headline": "MARGINAL", "reasons": ["steal 4 %"]}}})
    assert machine_line(checked) == "machine check: MARGINAL: steal 4 %"
    assert "not needed (lockstep clock" in machine_line(_run({"clock": "lockstep"}))
    assert "not run" in machine_line(_run({"clock": "realtime"}))


def _hybrid_like_a_real_one(path: Path, **kw) -> Path:
    """A hybrid run whose J1-J3 and loop figures in ``rths`` equal its tracking ones, as a real
    hybrid run's do (the same RUNNING samples)."""
    make_run(path, hybrid=True, **kw)
    m = json.loads((path / "metrics.json").read_text())
    for k in ("J1_ms", "J2_pct", "J3_pct", "loop_area", "loop_area_m2", "loop_delay_ms"):
        m["rths"][k] = m["tracking"][k]
    m["rths"] |= {"completed_steps": 10, "n_steps": 10, "completed_fraction": 1.0, "force_nrms_pct": 1.3}
    (path / "metrics.json").write_text(json.dumps(m))
    return path


def test_comparison_shows_each_metric_once_after_the_verdict(tmp_path):
    runs = [_hybrid_like_a_real_one(tmp_path / "a"), _hybrid_like_a_real_one(tmp_path / "b", delay_cycles=3),
            make_run(tmp_path / "c", hybrid=True, abort_at=2000)]
    info = json.loads((runs[0] / "run.json").read_text())
    info["machine"] = {"verdict": {"headline": "MARGINAL", "reasons": ["steal 4.2 %"]}}
    (runs[0] / "run.json").write_text(json.dumps(info))
    html = build_comparison_report(runs, ["one", "two", "three"], tmp_path / "cmp.html").read_text()
    assert html.index("<h2>Verdict</h2>") < html.index("<h2>Metrics side by side</h2>")
    verdict = _section(html, "Verdict")
    assert "2 of 3 DONE, figures valid for 2 of 3" in verdict
    assert verdict.count('<tr class="bad">') == 1 and "partial" in verdict
    assert "machine check: MARGINAL: steal 4.2 %" in verdict and html.count("steal 4.2 %") == 1
    labels = _first_column(_section(html, "Metrics side by side"))
    assert len(labels) == len(set(labels)), labels
    for label in ("J1 (ms)", "J2 (%)", "J3 (%)", "loop", "loop delay (ms)", "J4 (%)", "force NRMS (%)"):
        assert labels.count(label) == 1, (label, labels)
    # run c's rths J2/J3 differ from its tracking ones (make_run's): that number is kept, marked
    assert "J2 (%) [hybrid]" in labels and "J1 (ms) [hybrid]" not in labels
    assert not {"final state", "abort reason", "finished", "completed_steps", "n_steps"} & set(labels)
