"""The machine check and real-time defaults on the command line: help texts, `rths check --no-bus`,
`rths demo` stopping on CANNOT HOLD before anything starts, `rig-sim run` asking for real time by
default, the report's machine rows, and the load generator stopping by itself."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from controller import cli as rths_cli
from controller.commands import machine as mc
from controller.commands import machine_verdict as mv
from tests.conftest import REPO, program


@pytest.mark.parametrize("command, options", [
    ("demo", ("--force", "--no-probe", "--probe-duration", "--cpu", "--rig-cpu", "--no-rt", "CANNOT HOLD")),
    ("check", ("--no-probe", "--probe-duration", "--test", "--no-calibration", "--no-bus", "--cpu", "--no-rt")),
    ("run", ("--probe", "--probe-duration", "--force", "--cpu", "--no-rt")),
])
def test_help_names_the_machine_options(capsys, command, options):
    with pytest.raises(SystemExit) as exc:
        rths_cli.main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for opt in options:
        assert opt in out, f"{command} --help lacks {opt}"


def test_rig_sim_help_names_no_rt_and_cpu(capsys):
    from rig_sim import cli as rig_cli

    with pytest.raises(SystemExit):
        rig_cli.main(["run", "--help"])
    out = capsys.readouterr().out
    assert "--no-rt" in out and "--cpu" in out


def test_check_machine_only_prints_facts_probe_and_verdict(capsys, keep_signal_handlers, monkeypatch):
    monkeypatch.delenv("RTHS_HUB_RT", raising=False)
    code = rths_cli.main(["check", "--no-bus", "--no-calibration", "--probe-duration", "0.2", "--no-rt",
                          "--json"])
    # --no-rt reached the command's hubs through the environment, and ends with the command: an
    # in-process main() left RTHS_HUB_RT=0 behind once, and every later hub ran at normal priority
    assert "RTHS_HUB_RT" not in os.environ
    got = json.loads(capsys.readouterr().out)
    m = got["machine"]
    assert m["facts"]["kernel"] == os.uname().release
    assert m["probe"]["cycles"] == 200 and m["probe"]["realtime"]["requested"] is False
    assert m["verdict"]["level"] in (mv.OK, mv.MARGINAL, mv.CANNOT)
    # exit status follows the verdict: only CANNOT HOLD fails the check
    assert code == (1 if m["verdict"]["level"] == mv.CANNOT else 0)
    assert got["ok"] is (code == 0)


def test_check_text_output_has_the_verdict_line(capsys, monkeypatch):
    from controller.commands import machine_probe

    monkeypatch.setattr(mc, "calibrate", lambda repeat=1: {
        "python_loop_s": 1.78, "numpy_s": 0.5, "slower_than_reference": 1.78 / 1.54, "python": "3", "numpy": "2",
        "load_avg": 1.0})
    real = machine_probe.run_probe
    monkeypatch.setattr(machine_probe, "run_probe", lambda *a, **k: real(*a, **{**k, "duration_s": 0.1}))
    code = rths_cli.main(["check", "--no-bus", "--no-rt"])
    out = capsys.readouterr().out
    assert "machine verdict: " in out and "probe: 100 cycles at 1000 Hz" in out
    assert "machine speed: pure-Python 10 M-step loop 1.78 s" in out
    assert "preemption" in out and "RT throttling" in out
    assert code in (0, 1)


def test_check_fails_on_cannot_hold(capsys, monkeypatch):
    from controller.commands import machine_probe

    monkeypatch.setattr(machine_probe, "machine_check", _cannot_check)
    assert rths_cli.main(["check", "--no-bus"]) == 1
    assert "machine verdict: CANNOT HOLD 1000 Hz" in capsys.readouterr().out


def _cannot_check(*_a, **_k):
    from controller.commands.machine_probe import MachineCheck

    p = mv.ProbeResult(rate_hz=1000.0, duration_s=2.0, cycles=2000, lateness_us={"p50": 1, "p99": 9, "max": 9},
                       compute_us={"p50": 900.0, "p99": 1200.0, "max": 1500.0}, late_cycles=0,
                       late_over_half_period=0, longest_late_run=0, missed_deadlines=0, cpu_share=0.99,
                       late_fraction=0.5, overrun_streak=20, spin_margin_us=200.0, realtime={"requested": True})
    facts = mc.read_facts()
    return MachineCheck(facts=facts, probe=p, verdict=mv.judge(p, facts))


def test_demo_stops_before_the_rig_on_cannot_hold(tmp_path, monkeypatch, capsys, keep_signal_handlers):
    from controller.commands import demo, machine_probe

    monkeypatch.setattr(machine_probe, "machine_check", _cannot_check)

    def no_rig(*_a, **_k):
        raise AssertionError("the rig was started although the machine cannot hold the rate")

    monkeypatch.setattr(demo, "start_rig", no_rig)
    code = rths_cli.main(["demo", "--out", str(tmp_path / "demo"), "-i", "hub", "--hub-port", "1"])
    err = capsys.readouterr().err
    assert code == 1
    assert "CANNOT HOLD 1000 Hz" in err and "--force" in err and "Nothing was started" in err
    assert not list((tmp_path / "demo").glob("*/run.json"))


def test_demo_force_goes_on_to_start_the_rig(tmp_path, monkeypatch):
    from controller.commands import demo, machine_probe

    monkeypatch.setattr(machine_probe, "machine_check", _cannot_check)
    started = []

    class Started(Exception):
        pass

    def fake_rig(args, _log, _say, env=None):
        started.append(list(args))
        started.append(env)
        raise Started

    monkeypatch.setattr(demo, "start_rig", fake_rig)
    said: list[str] = []
    cpus = sorted(os.sched_getaffinity(0))
    with pytest.raises(Started):
        demo.run_demo(tmp_path / "demo", spec=_hub_spec(), force=True, say=said.append, cpu=cpus[-1])
    assert any("--force" in s for s in said)
    # the rig: real time, on another CPU than the controller's when there is one
    rig_cpu = cpus[0] if len(cpus) > 1 else cpus[-1]
    assert "--no-rt" not in started[0] and started[0][-2:] == ["--cpu", str(rig_cpu)]
    assert started[1] == {"RTHS_HUB_CPU": str(rig_cpu)}  # a hub the rig starts sits beside it


def test_demo_without_rt_starts_the_rig_without_rt(tmp_path, monkeypatch):
    from controller.commands import demo, machine_probe

    monkeypatch.setattr(machine_probe, "machine_check",
                        lambda *a, **k: machine_probe.MachineCheck(facts=mc.read_facts()))
    seen = {}

    class Started(Exception):
        pass

    def fake_rig(args, _log, _say, env=None):
        seen.update(args=list(args), env=env)
        raise Started

    monkeypatch.setattr(demo, "start_rig", fake_rig)
    with pytest.raises(Started):
        demo.run_demo(tmp_path / "demo", spec=_hub_spec(), realtime_privileges=False)
    assert "--no-rt" in seen["args"] and seen["env"] == {"RTHS_HUB_RT": "0"}


def _hub_spec():
    from rths_common.link import bus as busmod

    return busmod.resolve("hub", hub_port=1)


@pytest.mark.parametrize("argv, requested, why", [
    ([], True, ""),
    (["--rt"], True, ""),  # the old opt-in flag is accepted and changes nothing
    (["--no-rt"], False, "--no-rt"),
    (["--clock", "lockstep"], False, "lockstep clock"),
])
def test_rig_sim_run_asks_for_real_time_by_default(tmp_path, capsys, keep_signal_handlers, argv, requested, why):
    from rig_sim import cli as rig_cli

    report = tmp_path / "rig.json"
    before = os.sched_getaffinity(0)
    assert rig_cli.main(["run", "-i", "virtual", "-c", f"rt-{len(argv)}", "--quiet", "--duration", "0.2",
                         "--report", str(report), *argv]) == 0
    ready = [line for line in capsys.readouterr().out.splitlines() if "ready" in line]
    rt = json.loads(report.read_text())["realtime"]
    assert rt["requested"] is requested and rt["role"] == "rig" and rt["why_not"] == why
    assert len(ready) == 1 and rt["summary"] in ready[0]  # one line says what was granted/refused
    if requested:
        assert rt["summary"].startswith("real time (rig): granted") and "refused" in rt["summary"]
    # in-process (as here) the rig leaves real time when it stops
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and os.sched_getaffinity(0) == before


def test_report_shows_the_machine_and_real_time_rows():
    from controller.reports.html_parts import machine_rows as _machine_rows

    rows = dict(_machine_rows({
        "machine": {"verdict": {"headline": "MARGINAL", "reasons": ["compute p50 271 us > 150 us"]},
                    "facts": {"kernel": "6.18", "preemption": "dynamic build, active mode unknown",
                              "rt_runtime_us": 950000, "rt_period_us": 1000000, "cpu_count": 2,
                              "affinity": [0, 1], "load_avg": [1.0, 2.0, 3.0], "clocksource": "tsc"},
                    "probe": {"cycles": 2000, "rate_hz": 1000.0, "lateness_us": {"p50": 0.1, "p99": 3.2, "max": 667},
                              "compute_us": {"p50": 167.3, "p99": 360.0}, "late_over_half_period": 2,
                              "missed_deadlines": 0, "steal_pct": 0.0}},
        "realtime": {"summary": "real time (controller): granted CPU 1; refused nothing"},
        "relay": {"pid": 1, "realtime": {"summary": "real time (hub): granted CPU 0; refused nothing"}}}))
    assert rows["verdict"] == "MARGINAL: compute p50 271 us > 150 us"
    assert "lateness p50/p99/max 0/3/667 µs" in rows["probe"] and "compute p50/p99 167/360 µs" in rows["probe"]
    assert "unknown" in rows["kernel"] and rows["RT throttling"] == "950000 µs per 1000000 µs"
    assert rows["controller real time"].startswith("real time (controller)")
    assert rows["hub real time"].startswith("real time (hub)")


def test_load_generator_stops_by_itself_and_cleans_up(tmp_path):
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "load_generator.py"), "--duration", "1.5",
                           "--io-mib", "4", "--dir", str(tmp_path)], capture_output=True, text=True, timeout=30)
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr
    first = proc.stdout.splitlines()[0]
    assert "cpu pid" in first and "file-io pid" in first
    pids = [int(w) for w in first.replace(";", " ").replace(",", " ").split() if w.isdigit()]
    assert len(pids) >= 3
    assert "stopped after" in proc.stdout and "written" in proc.stdout
    # it stopped on its own: its workers honour the deadline (the parent's backstop ends them only
    # 10 s after it; start-up of two interpreters takes well under 8 s even on a loaded machine)
    assert wall < 1.5 + 8
    assert list(tmp_path.iterdir()) == []  # its temporary folder is gone
    for pid in pids:
        assert not os.path.exists(f"/proc/{pid}") or "zombie" in open(f"/proc/{pid}/status").read().lower()


def test_load_generator_refuses_a_bad_duration():
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "load_generator.py"), "--duration", "0"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "--duration" in proc.stderr


def test_machine_speed_tool_prints_the_calibration_line():
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(program("rths")[:1] + [str(REPO / "tools" / "machine_speed.py"), "--repeat", "1",
                                                 "--json"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    cal = json.loads(proc.stdout)
    assert cal["python_loop_s"] > 0 and cal["numpy_s"] > 0 and cal["repeat"] == 1


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_run_json_records_the_machine_and_the_real_time_setup(tmp_path, clock):
    import dataclasses

    from controller.commands.runner import run_test
    from controller.config.testdef import load_test
    from rths_common.link import bus as busmod

    cfg = load_test(REPO / "tests" / "files" / "sine_1hz_10mm.toml",
                    {"test.clock": clock, "target.duration_s": 0.3, "safety.ramp_in_s": 0.05,
                     "safety.ramp_out_s": 0.05, "output.report": False, "output.can_log": "none",
                     "safety.feedback_timeout_cycles": 100})
    spec = dataclasses.replace(busmod.resolve("rigsim", "default"), extra=(("rate_hz", 1000.0),))
    run_dir, _ = run_test(cfg, bus_spec=spec, out_dir=None, base_dir=tmp_path, realtime_privileges=False,
                          run_dir=tmp_path / "run")
    info = json.loads((run_dir / "run.json").read_text())
    assert info["realtime"]["requested"] is False
    if clock == "realtime":
        assert info["realtime"]["why_not"] == "--no-rt"
        facts = info["machine"]["facts"]  # a real-time run records the facts without a probe
        assert facts["kernel"] == os.uname().release and "preemption" in facts
        assert info["machine"]["probe"] is None
        from controller.reports.report import build_comparison_report, build_report

        assert "RT throttling" in build_report(run_dir).read_text()  # the report's setup section
        html = build_comparison_report([run_dir], ["a"], tmp_path / "cmp.html").read_text()
        assert "RT throttling" in html and "controller real time" in html
    else:
        assert info["realtime"]["why_not"] == "lockstep clock" and "machine" not in info
