"""The machine check: kernel facts parsed from sample text, the verdict rules on synthetic probes,
the probe itself (short, no timing asserts), and the real-time placement helpers."""
from __future__ import annotations

import dataclasses
import gzip
import math
import os

import pytest

from controller.commands import machine as mc
from controller.commands import machine_verdict as mv
from controller.runtime import timing
from rths_common import realtime
from rths_common.link import bus as busmod

# ------------------------------------------------------------------------------------ parsers


@pytest.mark.parametrize("version, model", [
    ("#1 SMP PREEMPT_DYNAMIC @0", "dynamic"),
    ("#1 SMP PREEMPT_DYNAMIC Debian 6.12.38-1 (2025-07-16)", "dynamic"),
    ("#1 SMP PREEMPT_RT Thu Jan  4 12:00:00 UTC 2024", "rt"),
    ("#1 SMP PREEMPT Fri Mar 1 10:00:00 UTC 2024", "full"),
    ("#1 SMP PREEMPT_LAZY Sat Jun 1 10:00:00 UTC 2025", "lazy"),
    ("#1 SMP Debian 6.1.76-1 (2024-02-01)", "none/voluntary"),
])
def test_uname_names_the_preemption_model(version, model):
    assert mc.parse_uname_preemption(version) == model


def test_debugfs_and_cmdline_give_the_active_mode():
    assert mc.parse_debugfs_preempt("none voluntary (full) lazy\n") == "full"
    assert mc.parse_debugfs_preempt("(none) voluntary full\n") == "none"
    assert mc.parse_debugfs_preempt("none voluntary full\n") is None
    assert mc.parse_cmdline_preempt("console=ttyS0 preempt=voluntary quiet") == "voluntary"
    assert mc.parse_cmdline_preempt("console=ttyS0 nopreempt=x quiet") is None


CONFIG = """\
CONFIG_PREEMPT_BUILD=y
CONFIG_PREEMPT_NONE=y
# CONFIG_PREEMPT_VOLUNTARY is not set
# CONFIG_PREEMPT is not set
CONFIG_PREEMPT_COUNT=y
CONFIG_PREEMPTION=y
CONFIG_PREEMPT_DYNAMIC=y
CONFIG_RT_GROUP_SCHED=y
CONFIG_HZ_250=y
CONFIG_HZ=250
"""


def test_kernel_config_default_mode_and_tick():
    cfg = mc.parse_kernel_config(CONFIG)
    assert cfg["preempt_default"] == "none"  # CONFIG_PREEMPT_COUNT / _BUILD do not make it "full"
    assert cfg["preempt_dynamic"] is True and cfg["hz"] == 250 and cfg["rt_group_sched"] is True
    full = mc.parse_kernel_config(CONFIG.replace("CONFIG_PREEMPT_NONE=y", "CONFIG_PREEMPT=y"))
    assert full["preempt_default"] == "full"


STAT_BEFORE = "cpu  100 0 50 800 10 0 0 40 0 0\ncpu0 50 0 25 400 5 0 0 20 0 0\nintr 1 2 3\n"
# 1000 jiffies later: 140 of them stolen; guest time (5) is already inside user time and must not count twice
STAT_AFTER = "cpu  200 0 100 1500 20 0 0 180 5 0\ncpu0 100 0 50 750 10 0 0 90 5 0\nintr 4 5 6\n"


def test_steal_time_between_two_proc_stat_snapshots():
    before, after = mc.parse_proc_stat(STAT_BEFORE), mc.parse_proc_stat(STAT_AFTER)
    assert before.total["cpu"] == 1000 and after.total["cpu"] == 2000
    assert mc.steal_pct(before, after) == pytest.approx(14.0)
    assert mc.steal_pct(before, after, "cpu0") == pytest.approx(100.0 * 70 / 500)
    assert mc.steal_pct(before, before) is None  # no time passed
    assert mc.steal_pct(before, after, "cpu7") is None


def _fake_root(tmp_path, *, debugfs: str | None = None, cmdline: str = "console=ttyS0 quiet"):
    files = {
        "proc/stat": STAT_AFTER,
        "proc/loadavg": "4.72 2.57 1.13 4/154 6275\n",
        "proc/cmdline": cmdline + "\n",
        "proc/sys/kernel/sched_rt_runtime_us": "950000\n",
        "proc/sys/kernel/sched_rt_period_us": "1000000\n",
        "proc/cpuinfo": "model name\t: Test CPU\nflags\t\t: fpu sse2 hypervisor avx\n",
        "proc/self/cgroup": "1:cpu:/\n0::/\n",
        "sys/fs/cgroup/cpu/cpu.rt_runtime_us": "950000\n",
        "sys/devices/system/clocksource/clocksource0/current_clocksource": "tsc\n",
    }
    if debugfs is not None:
        files["sys/kernel/debug/sched/preempt"] = debugfs
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (tmp_path / "proc/config.gz").write_bytes(gzip.compress(CONFIG.encode()))
    return tmp_path


UNAME = os.uname_result(("Linux", "vm", "6.18.44-test", "#1 SMP PREEMPT_DYNAMIC @0", "x86_64"))


def test_facts_of_a_dynamic_kernel_without_debugfs(tmp_path):
    f = mc.read_facts(_fake_root(tmp_path), uname=UNAME)
    assert f.preempt_build == "dynamic"
    assert f.preempt_active == "unknown (debugfs not mounted)"
    assert "none" in f.preempt_source and "config.gz" in f.preempt_source
    assert f.rt_runtime_us == 950000 and f.rt_period_us == 1000000 and f.rt_share == pytest.approx(0.95)
    assert f.cgroup_rt_runtime_us == 950000
    assert f.load_avg == (4.72, 2.57, 1.13) and f.clocksource == "tsc" and f.hz == 250
    assert f.hypervisor is True and f.cpu_model == "Test CPU"
    assert f.boot_steal_pct == pytest.approx(100.0 * 180 / 2000)
    assert "unknown (debugfs not mounted)" in f.as_dict()["preemption"]


def test_facts_take_debugfs_then_the_boot_line(tmp_path):
    f = mc.read_facts(_fake_root(tmp_path / "a", debugfs="none voluntary (full) lazy\n"), uname=UNAME)
    assert (f.preempt_active, f.preempt_source) == ("full", "debugfs")
    f = mc.read_facts(_fake_root(tmp_path / "b", cmdline="quiet preempt=full"), uname=UNAME)
    assert f.preempt_active.startswith("unknown") and f.preempt_source == "booted with preempt=full"


def test_facts_of_an_empty_tree_are_unknown_not_an_error(tmp_path):
    f = mc.read_facts(tmp_path, uname=os.uname_result(("Linux", "x", "1.0", "#1 SMP", "x86_64")))
    assert f.rt_share is None and f.load_avg is None and f.clocksource is None
    assert f.preempt_build == "none/voluntary"


def test_facts_of_this_machine_read_without_error():
    f = mc.read_facts()
    assert f.kernel == os.uname().release and f.cpu_count == os.cpu_count()
    assert f.affinity == sorted(os.sched_getaffinity(0))


# ------------------------------------------------------------------------------------ verdict

T_US = 1000.0


def _probe(**kw) -> mv.ProbeResult:
    """A probe that passes every rule at 1 kHz (each test breaks one)."""
    base = dict(rate_hz=1000.0, duration_s=2.0, cycles=2000, lateness_us={"p50": 1.0, "p99": 10.0, "max": 300.0},
                compute_us={"p50": 100.0, "p99": 250.0, "max": 600.0}, late_cycles=2, late_over_half_period=2,
                longest_late_run=1, missed_deadlines=0, cpu_share=0.35, late_fraction=0.5, overrun_streak=20,
                spin_margin_us=200.0, steal_pct=0.0, realtime={"requested": True, "sched_fifo": True})
    base.update(kw)
    return mv.ProbeResult(**base)


FACTS = mc.MachineFacts(rt_runtime_us=950000, rt_period_us=1000000, affinity=[0, 1], preempt_build="rt",
                        preempt_active="rt")


def test_a_probe_within_every_requirement_is_ok():
    v = mv.judge(_probe(), FACTS)
    assert v.level == mv.OK and v.reasons == [] and v.headline == "OK"


@pytest.mark.parametrize("change, words", [
    ({"compute_us": {"p50": 151.0, "p99": 250.0, "max": 600.0}}, "compute p50"),
    ({"compute_us": {"p50": 100.0, "p99": 401.0, "max": 600.0}}, "compute p99"),
    ({"lateness_us": {"p50": 1.0, "p99": 51.0, "max": 300.0}}, "lateness p99"),
    ({"late_cycles": 21}, "late by more than"),
    ({"longest_late_run": 10, "late_cycles": 10}, "half way"),
    ({"steal_pct": 5.5}, "hypervisor"),
])
def test_each_marginal_rule(change, words):
    v = mv.judge(_probe(**change), FACTS)
    assert v.level == mv.MARGINAL, v.reasons
    assert len(v.reasons) == 1 and words in v.reasons[0]


def test_marginal_thresholds_are_the_loop_requirements_at_the_boundary():
    # 150 us p50, 400 us p99, 50 us lateness p99 at 1 kHz (issue 11 item 1): equal is still OK
    at = _probe(compute_us={"p50": 150.0, "p99": 400.0, "max": 600.0},
                lateness_us={"p50": 1.0, "p99": 50.0, "max": 300.0}, late_cycles=20, longest_late_run=9)
    assert mv.judge(at, FACTS).level == mv.OK
    # the thresholds scale with the period: the same figures at 2 kHz are marginal
    assert mv.judge(dataclasses.replace(at, rate_hz=2000.0), FACTS).level == mv.MARGINAL


@pytest.mark.parametrize("change, words", [
    ({"cpu_share": 0.96}, "real-time budget 95 %"),
    ({"compute_us": {"p50": 100.0, "p99": 1000.0, "max": 2000.0}}, "compute p99 1000 us >= the period"),
    ({"longest_late_run": 20, "late_cycles": 20}, "overrun_streak = 20"),
    ({"late_cycles": 1160}, "expects an overrun-streak abort"),
])
def test_each_cannot_hold_rule(change, words):
    v = mv.judge(_probe(**change), FACTS)
    assert v.level == mv.CANNOT and v.headline == "CANNOT HOLD 1000 Hz"
    assert any(words in r for r in v.reasons), v.reasons


def test_cpu_budget_without_fifo_is_the_whole_cpu():
    # without SCHED_FIFO nothing throttles: 96 % is marginal work, not a throttled loop
    v = mv.judge(_probe(cpu_share=0.96, realtime={"requested": True, "sched_fifo": False}), FACTS)
    assert v.level == mv.OK and any("SCHED_FIFO was refused" in n for n in v.notes)
    v = mv.judge(_probe(cpu_share=1.0, realtime={"requested": True, "sched_fifo": False}), FACTS)
    assert v.level == mv.CANNOT


def test_abort_share_follows_from_the_overrun_streak():
    # n q^S = 1 for a 60-s test: 60 000 cycles at 1 kHz, S = 20 -> q = 60000^(-1/20)
    q = mv.abort_late_share(1000.0, 20)
    assert q == pytest.approx(60000 ** (-1 / 20)) and 0.57 < q < 0.58
    assert 60000 * q ** 20 == pytest.approx(1.0)
    just_below = _probe(late_cycles=int(q * 2000) - 1)
    assert mv.judge(just_below, FACTS).level == mv.MARGINAL


def test_a_non_preemptible_kernel_is_noted_not_judged():
    facts = dataclasses.replace(FACTS, preempt_build="dynamic", preempt_active="unknown (debugfs not mounted)",
                                preempt_config_default="none")
    v = mv.judge(_probe(), facts)
    assert v.level == mv.OK and any("not preempted" in n for n in v.notes)


# ------------------------------------------------------------------------------------ the probe

@pytest.fixture
def no_bus(monkeypatch):
    def refuse(*_a, **_k):
        raise AssertionError("the probe opened a bus")

    monkeypatch.setattr(busmod, "open_bus", refuse)


def _osi_case():
    from controller.commands.demo import DEMO_CASES, scenario_path
    from controller.config.testdef import load_test

    path = scenario_path(DEMO_CASES[-1].scenario)
    return load_test(path), path.parent


def test_probe_runs_the_loop_work_and_returns_sane_fields(no_bus):
    from controller.commands.machine_probe import run_probe

    cfg, base = _osi_case()
    p = run_probe(cfg, base, duration_s=0.2, realtime=False)
    assert p.cycles == 200 and p.rate_hz == 1000.0
    for q in (p.lateness_us, p.compute_us):
        assert set(q) == {"p50", "p99", "max"} and all(math.isfinite(v) and v >= 0 for v in q.values())
        assert q["p50"] <= q["p99"] <= q["max"]
    assert p.compute_us["p50"] > 0  # the work was done
    assert 0 <= p.late_cycles <= p.cycles and 0 <= p.longest_late_run <= p.late_cycles
    assert 0 < p.cpu_share <= 1.05
    assert (p.late_fraction, p.overrun_streak) == (cfg.safety.late_fraction, cfg.safety.overrun_streak)
    assert any("osi" in w for w in p.workload) and any("HybridSource" in w for w in p.workload)
    assert p.realtime["requested"] is False
    assert mv.judge(p, mc.read_facts()).level in (mv.OK, mv.MARGINAL, mv.CANNOT)


def test_probe_leaves_real_time_as_it_found_it(no_bus):
    from controller.commands.machine_probe import run_probe

    cfg, base = _osi_case()
    before = os.sched_getaffinity(0)
    p = run_probe(cfg, base, duration_s=0.05, realtime=True)
    assert p.realtime["requested"] is True and p.realtime["summary"].startswith("real time (probe)")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert os.sched_getaffinity(0) == before  # a rig started after the probe must not inherit its CPU


def test_probe_refuses_a_bad_duration():
    from controller.commands.machine_probe import run_probe
    from rths_common.errors import ConfigError

    cfg, base = _osi_case()
    with pytest.raises(ConfigError, match="probe duration"):
        run_probe(cfg, base, duration_s=0.0, realtime=False)


# ------------------------------------------------------------------------------------ calibration

def test_calibration_figures_and_line(monkeypatch):
    monkeypatch.setattr(mc, "PYTHON_LOOP_SOURCE", mc.PYTHON_LOOP_SOURCE.replace("10_000_000", "1000"))
    monkeypatch.setattr(mc, "PYTHON_LOOP_STEPS", 1000)
    monkeypatch.setattr(mc, "NUMPY_REPS", 2)
    cal = mc.calibrate(repeat=2)
    assert len(cal["python_loop_runs_s"]) == 2 and cal["python_loop_s"] == min(cal["python_loop_runs_s"])
    assert cal["numpy_s"] > 0 and cal["reference_python_loop_s"] == 1.54
    line = mc.calibration_line(cal)
    assert line.startswith("machine speed: pure-Python 10 M-step loop") and "numpy" in line


def test_calibration_loop_runs_at_module_level():
    # the reference figure (1.54 s) is for a loop whose names are globals, as in a script
    code = compile(mc.PYTHON_LOOP_SOURCE, "<calibration>", "exec")
    assert "range" in code.co_names and "total" in code.co_names and not code.co_varnames


# ------------------------------------------------------------------------------------ placement

def test_spin_margin_is_65_percent_of_the_period():
    assert timing.DeadlineClock(1e-3).spin_margin_ns == 650_000
    assert timing.DeadlineClock(0.5e-3).spin_margin_ns == 325_000
    assert timing.DeadlineClock(1e-3, spin_margin_s=50e-6).spin_margin_ns == 50_000


class _FakeTime:
    """A clock that only sleeping and spinning advance (spinning by 1 us per reading)."""

    def __init__(self):
        self.now_ns = 0
        self.slept_ns: list[int] = []

    def clock(self) -> int:
        self.now_ns += 1_000
        return self.now_ns

    def sleep(self, s: float) -> None:
        self.slept_ns.append(int(round(s * 1e9)))
        self.now_ns += int(round(s * 1e9))


@pytest.mark.parametrize("compute_us, expect_sleep_us", [
    (200, 150),   # a normal cycle: sleep until the last 650 us
    (300, 100),   # 700 us left: the spin would use all of them, the minimum sleep (10 %) is kept
    (700, 100),   # 300 us left: still room for 100 us asleep and 100 us of wake-up slack
    (850, None),  # 150 us left: sleeping would wake up late, spin instead
])
def test_clock_sleeps_at_least_a_tenth_of_the_period_when_there_is_room(monkeypatch, compute_us, expect_sleep_us):
    fake = _FakeTime()
    monkeypatch.setattr(timing.time, "sleep", fake.sleep)
    clock = timing.DeadlineClock(1e-3, clock_ns=fake.clock)
    clock.start()
    fake.now_ns += compute_us * 1000 - 1000  # the cycle's work (the reading in wait() adds 1 us)
    late_ns = clock.wait()
    if expect_sleep_us is None:
        assert fake.slept_ns == []
    else:
        assert len(fake.slept_ns) == 1 and abs(fake.slept_ns[0] - expect_sleep_us * 1000) <= 1000
    assert 0 <= late_ns <= 1000  # the spin ends at the deadline


def test_controller_and_rig_default_to_different_cpus():
    assert realtime.default_cpu("controller", [0, 1]) == 1
    assert realtime.default_cpu("probe", [0, 1]) == 1
    assert realtime.default_cpu("rig", [0, 1]) == 0 and realtime.default_cpu("hub", [0, 1]) == 0
    assert realtime.default_cpu("rig", [3]) == realtime.default_cpu("controller", [3]) == 3
    assert realtime.default_cpu("rig", []) is None
    with pytest.raises(ValueError):
        realtime.default_cpu("spinner", [0, 1])


def test_setup_summary_says_what_was_granted_and_refused():
    s = realtime.RealtimeSetup(role="rig", granted=("CPU 0", "mlockall"), refused=("SCHED_FIFO 40",))
    assert s.summary() == "real time (rig): granted CPU 0, mlockall; refused SCHED_FIFO 40"
    assert realtime.not_requested("rig", "--no-rt").as_dict()["summary"] == \
        "real time (rig): not requested (--no-rt); normal priority"


@pytest.mark.parametrize("share", [0.0, 0.3, 0.65])
def test_the_tests_spin_share_is_the_loops_spin_margin(tmp_path, monkeypatch, share):
    """[test] spin_share reaches the clock of the RUNNING phases (and not just the default 65 %)."""
    from pathlib import Path

    from controller.commands.runner import run_test
    from controller.config.testdef import load_test
    from controller.runtime import loop as loop_mod

    margins = []

    class Recording(timing.DeadlineClock):
        def __init__(self, period_s, **kw):
            super().__init__(period_s, **kw)
            margins.append(self.spin_margin_ns)

    monkeypatch.setattr(loop_mod, "DeadlineClock", Recording)
    repo = Path(__file__).resolve().parents[2]
    cfg = load_test(repo / "tests" / "files" / "sine_1hz_10mm.toml",
                    {"test.clock": "lockstep", "test.spin_share": share, "target.duration_s": 0.05,
                     "safety.ramp_in_s": 0.01, "safety.ramp_out_s": 0.01, "output.report": False,
                     "output.can_log": "none"})
    spec = dataclasses.replace(busmod.resolve("rigsim", "default"), extra=(("rate_hz", 1000.0),))
    run_test(cfg, bus_spec=spec, out_dir=tmp_path, base_dir=tmp_path, realtime_privileges=False)
    assert margins == [round(share * 1e6)]


def test_a_spin_share_above_90_percent_is_refused_with_its_key():
    from pathlib import Path

    from controller.config.testdef import load_test
    from rths_common.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        load_test(Path(__file__).resolve().parents[2] / "tests" / "files" / "sine_1hz_10mm.toml",
                  {"test.spin_share": 0.95})
    assert err.value.key == "test.spin_share" and "0.9" in str(err.value)
