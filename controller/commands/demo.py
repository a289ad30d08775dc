"""``rths demo``: the seed paper's virtual substructure test, uncompensated, with OSI as published, and ours.

One command shows the whole product: start the rig simulator as its own process (real time, the
embedded default bus), run the vRTHS partition under El Centro at full scale three times — one run
folder each — then one comparison report (phase plane as seed Fig. 6, floors and coupling force
against the reference solution as seed Fig. 7, the compensator settings that differ between the
cases and what each does) and the headline J1..J9 of the three cases:

* uncompensated;
* OSI as published (Nguyen & Dorka): K from seed Eq. 3 with the identified lag, n_u 6, λ 0.98, the
  plain RLS, no identification delay, no filter, and only the three safeguards without which it
  diverges on this rig (``hybrid_vrths_elcentro_osi_as_published.toml`` names them);
* OSI with the identification delay — our variant (K 2, D 15, 96 Hz notch, all safeguards).

The control loop (P loop, load-pressure compensation) is the same in all three: they differ only in
the compensator. docs/osi.md "OSI as published" measures each addition.

The rig process is always terminated (in a ``finally``); with ``-i hub`` the loopback hub leaves by
itself when its last client has gone. With ``--interface rigsim`` no process is started: the rig runs in-process on
the lockstep clock (fast; used by the tests).
"""
from __future__ import annotations

import importlib.resources
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from controller.commands.demo_bus import check_bus_free
from controller.commands.rigproc import start_rig, stop_rig
from controller.reports.numbers import fmt_number
from controller.runtime.safety import machine_caused_abort
from rths_common.errors import RthsError

__all__ = ["DEMO_CASES", "DemoCase", "run_demo", "scenario_path", "scenario_names", "format_summary"]

# A shared VM stalls both processes now and then (DESIGN §5: design for it; docs/benchmarks.md has the
# stalls measured here). The demo
# rides through such stalls instead of aborting on them: feedback may be missing for up to 100 cycles
# (default 4) and the simulated rig's watchdog waits 200 ms (default 20 ms). Real tests keep the
# defaults of their test file and rig file.
DEMO_SAFETY = {"safety.feedback_timeout_cycles": 100, "safety.feedback_timeout_s": 0.25}
DEMO_RIG_WATCHDOG_S = 0.2
# A case aborted by the machine (controller.runtime.safety.machine_caused_abort) runs once more if the
# time budget allows, and says so. Instability aborts are never retried.
DEMO_BUDGET_S = 240.0  # three cases of ~45 s each plus rig start-ups leave room for one retry
HEADLINE_KEYS = ("J1_ms", "J2_pct", "J3_pct", "J4_pct", "J5_pct", "J6_pct", "J7_pct", "J8_pct", "J9_pct")


class DemoError(RthsError, RuntimeError):
    """The demo could not run (the rig simulator did not start, ...)."""


class MachineCannotHold(DemoError):
    """The machine check's verdict was CANNOT HOLD and the demo was not forced; nothing was started."""

    def __init__(self, check):
        self.check = check
        v = check.verdict
        super().__init__(f"this machine {v.headline}: {'; '.join(v.reasons)}. Nothing was started "
                         f"(rths demo --force runs anyway)")


@dataclass(frozen=True)
class DemoCase:
    label: str
    scenario: str


#: The cases, in order; the last one is the demo's own OSI case (``rths demo`` probes it, the
#: machine check of ``rths run`` uses it as the demo's workload).
DEMO_CASES = (DemoCase("uncompensated", "hybrid_vrths_elcentro_none.toml"),
              DemoCase("OSI as published", "hybrid_vrths_elcentro_osi_as_published.toml"),
              DemoCase("OSI + identification delay (ours)", "hybrid_vrths_elcentro.toml"))


def scenario_dir() -> Path:
    """Folder of the shipped test definitions (package data ``controller/config/scenarios``)."""
    return Path(str(importlib.resources.files("controller.config") / "scenarios"))


def scenario_names() -> list[str]:
    """The shipped test definitions (rig files ``rig_*.toml`` beside them are not tests)."""
    return sorted(p.name for p in scenario_dir().glob("*.toml") if not p.name.startswith("rig_"))


def scenario_path(name: str) -> Path:
    path = scenario_dir() / name
    if not path.is_file():
        raise DemoError(f"shipped scenario {name!r} not found in {scenario_dir()} (installed package "
                        f"data missing?); shipped: {', '.join(scenario_names())}")
    return path


@dataclass
class DemoResult:
    out_dir: Path
    report: Path | None
    cases: list[dict[str, Any]] = field(default_factory=list)
    wall_time_s: float = 0.0
    rig: str = ""
    rig_pids: list[int] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    machine: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"out_dir": str(self.out_dir), "report": str(self.report) if self.report else None,
                "wall_time_s": self.wall_time_s, "rig": self.rig, "rig_pids": self.rig_pids,
                "cases": self.cases,
                "problems": self.problems, "machine": self.machine}


# ------------------------------------------------------------------------------------- the demo

def _case_summary(case: DemoCase, run_dir: Path, metrics: dict[str, Any]) -> dict[str, Any]:
    rths = metrics.get("rths") or {}
    tr = metrics.get("tracking") or {}
    return {
        "label": case.label, "scenario": case.scenario, "compensator": metrics.get("compensator"),
        "run_dir": str(run_dir), "final_state": metrics.get("final_state"),
        "abort_reason": metrics.get("abort_reason"), "abort_detail": metrics.get("abort_detail"),
        "rig_first_fault": metrics.get("rig_first_fault"),
        "completed_fraction": rths.get("completed_fraction"),
        "J": {k: rths.get(k) for k in HEADLINE_KEYS},
        "J2_noise_floor_pct": rths.get("J2_noise_floor_pct", tr.get("J2_noise_floor_pct")),
        "loop_area": rths.get("loop_area"),
        "period_error_p99_us": ((metrics.get("timing") or {}).get("period_error_us") or {}).get("p99"),
    }


def run_demo(out_dir: Path | None, *, spec, bus_args: Sequence[str] = (), realtime_privileges: bool = True,
             say: Callable[[str], None] = lambda s: None, progress_factory=None, stop=None,
             cases: Sequence[DemoCase] = DEMO_CASES, overrides: dict[str, Any] | None = None,
             cpu: int | None = None, rig_cpu: int | None = None, probe: bool = True,
             probe_duration_s: float = 2.0, force: bool = False, check_bus: bool = False) -> DemoResult:
    """Run the demo; returns what it did (the CLI prints it).

    Parameters
    ----------
    out_dir:
        Folder for the run folders and ``report.html`` (default ``./demo-<timestamp>``).
    spec:
        The resolved bus (:class:`rths_common.link.bus.BusSpec`). For ``rigsim`` the rig runs
        in-process (lockstep); otherwise ``rig-sim run`` is started with ``bus_args``.
    realtime_privileges:
        Ask for SCHED_FIFO etc. in the controller, the rig and a hub the rig starts (all their
        defaults); False passes ``--no-rt`` to the rig and ``RTHS_HUB_RT=0`` to a hub.
    cpu, rig_cpu:
        CPUs of the controller and the rig (defaults: the last and the first allowed CPU; with only
        ``cpu`` given the rig takes another one). Placement: docs/machine.md.
    probe, probe_duration_s, force:
        Real time: before the rig starts, probe the OSI case's per-cycle work (``say`` prints the
        facts, the probe and the verdict; they go into every run.json). On CANNOT HOLD raise
        :class:`MachineCannotHold` unless ``force``. In-process lockstep: the facts only.
    say:
        Progress lines (the CLI writes them to stderr).
    progress_factory:
        ``label -> (callback, close)`` for a per-run progress display, optional.
    overrides:
        Extra dotted-key overrides applied to every test definition (tests shorten the record).
    check_bus:
        Before each rig starts, listen on the bus and refuse (:class:`BusInUseError`) if another rig
        or controller is on it (the CLI sets it for a bus the user named; its default bus is private,
        :mod:`controller.commands.demo_bus`).
    """
    from controller.commands.runner import run_test
    from controller.config.testdef import load_test
    from controller.reports.report import build_comparison_report

    t0 = time.monotonic()
    out = Path(out_dir) if out_dir is not None else Path(f"demo-{time.strftime('%Y%m%d-%H%M%S')}")
    try:  # before anything starts: a folder that cannot be written is an error, not a traceback
        out.mkdir(parents=True, exist_ok=True)
        check_file = out / ".rths-write-check"
        check_file.write_bytes(b"")
        check_file.unlink()
    except OSError as err:
        from rths_common.errors import OutputError

        raise OutputError(f"cannot write the demo's output folder {out}: {err.strerror or err}") from err
    inproc = spec.interface == "rigsim"
    common: dict[str, Any] = {"test.clock": "lockstep" if inproc else "realtime", "output.report": False,
                              **DEMO_SAFETY}
    common.update(overrides or {})
    # load and check every definition before anything starts (bad input never moves the rig)
    configs = []
    for case in cases:
        path = scenario_path(case.scenario)
        cfg = load_test(path, common)
        from controller.config.hybrid_source import build_hybrid_source

        build_hybrid_source(cfg, path.parent)
        configs.append((case, cfg, path))
    result = DemoResult(out_dir=out, report=None, rig="in-process rigsim (lockstep)" if inproc else "")
    cpu, rig_cpu = _placement(cpu, rig_cpu, say) if not inproc else (cpu, rig_cpu)
    result.machine = _check_machine(configs, inproc=inproc, probe=probe, duration_s=probe_duration_s,
                                    realtime=realtime_privileges, cpu=cpu, force=force, say=say)
    run_dirs: list[Path] = []
    rig_args = [*bus_args, "--watchdog", str(DEMO_RIG_WATCHDOG_S)]
    rig_args += ["--cpu", str(rig_cpu)] if realtime_privileges and rig_cpu is not None else []
    rig_args += [] if realtime_privileges else ["--no-rt"]
    # a hub the rig starts: beside the rig (its CPU), or at normal priority with --no-rt
    rig_env = {"RTHS_HUB_RT": "0"} if not realtime_privileges else (
        {"RTHS_HUB_CPU": str(rig_cpu)} if rig_cpu is not None else {})
    for i, (case, cfg, path) in enumerate(configs, 1):
        if stop is not None and stop.is_set():
            result.problems.append("interrupted before all cases ran")
            break
        attempt = 1
        while True:
            run_dir = out / (f"{i}-{cfg.compensation.name}" + ("" if attempt == 1 else f"-attempt{attempt}"))
            say(f"case {i}/{len(configs)}: {case.label} ({cfg.test.name}), "
                f"{'lockstep' if inproc else 'real time'} -> {run_dir}")
            t_case = time.monotonic()
            rig = None
            try:
                if not inproc:  # a fresh rig per case: no state (or latched FAULT) carries over
                    if check_bus:  # a bus the user named: start a rig only where nobody else is
                        check_bus_free(spec)
                    rig = start_rig(rig_args, out / f"rig-sim-{i}-{attempt}.log", say, env=rig_env)
                    result.rig = f"rig-sim run (real time, one process per case) on {spec.describe()}"
                    result.rig_pids.append(rig.pid)
                progress, close = progress_factory(case.label) if progress_factory else (None, lambda: None)
                try:
                    run_dir, metrics = run_test(cfg, bus_spec=spec, out_dir=None, base_dir=path.parent,
                                                stop=stop, progress=progress, reset_rig=True,
                                                realtime_privileges=realtime_privileges and not inproc,
                                                run_dir=run_dir, cpu=cpu, machine=result.machine)
                finally:
                    close()
            finally:
                code = stop_rig(rig)
                if rig is not None:
                    say(f"rig simulator stopped (exit status {code})")
            summary = _case_summary(case, run_dir, metrics)
            summary["attempt"] = attempt
            state = summary["final_state"]
            say(f"case {i}: {state}" + (f" — aborted: {summary['abort_reason']}: {summary['abort_detail']}"
                                        if state != "DONE" else ""))
            took = time.monotonic() - t_case
            left = DEMO_BUDGET_S - (time.monotonic() - t0) - took * (len(configs) - i)
            if (state != "DONE" and machine_caused_abort(summary) and attempt == 1
                    and left > took and not (stop is not None and stop.is_set())):
                note = (f"{case.label}: attempt 1 aborted by the machine, not the test "
                        f"({summary['abort_reason']}: {summary['abort_detail']}); ran it again")
                result.problems.append(note)
                say(note)
                attempt += 1
                continue
            break
        result.cases.append(summary)
        run_dirs.append(run_dir)
    if run_dirs:
        say("writing the comparison report")
        result.report = build_comparison_report(run_dirs, [c["label"] for c in result.cases], out / "report.html")
    result.wall_time_s = time.monotonic() - t0
    return result


def _placement(cpu: int | None, rig_cpu: int | None, say: Callable[[str], None]) -> tuple[int | None, int | None]:
    """Controller and rig CPUs: never the same one when two are allowed (docs/machine.md)."""
    from rths_common.realtime import allowed_cpus, default_cpu

    cpus = allowed_cpus()
    for name, value in (("cpu", cpu), ("rig_cpu", rig_cpu)):
        if value is not None and cpus and value not in cpus:
            raise DemoError(f"expected {name} in the allowed CPUs {cpus}, got {value}")
    cpu = default_cpu("controller") if cpu is None else cpu
    if rig_cpu is None:
        others = [c for c in cpus if c != cpu]
        rig_cpu = others[0] if others else cpu
    if cpu is not None and cpu == rig_cpu:
        say(f"note: the controller and the rig share CPU {cpu}: the controller's spin delays the rig's "
            f"answers" + ("" if len(cpus) < 2 else " (give them different CPUs)"))
    return cpu, rig_cpu


def _check_machine(configs, *, inproc: bool, probe: bool, duration_s: float, realtime: bool, cpu: int | None,
                   force: bool, say: Callable[[str], None]) -> dict[str, Any]:
    """The machine check before anything starts: facts, and in real time the probe of the case with
    the most work (the last compensated one: OSI with K 2 updates every second cycle) and its verdict."""
    from controller.commands.machine_probe import machine_check
    from controller.commands.machine_verdict import CANNOT

    if inproc or not probe:
        check = machine_check(probe=False)
    else:
        case, cfg, path = next(((c, g, p) for c, g, p in reversed(configs) if g.compensation.name != "none"),
                               configs[-1])
        say(f"probing this machine for {duration_s:g} s with the per-cycle work of '{case.label}' "
            f"(nothing moves)")
        check = machine_check(cfg, path.parent, duration_s=duration_s, realtime=realtime, cpu=cpu)
    for line in check.lines():
        say(line)
    if check.verdict is not None and check.verdict.level == CANNOT:
        if not force:
            raise MachineCannotHold(check)
        say(f"--force: running although this machine {check.verdict.headline}")
    return check.as_dict()


def format_summary(result: DemoResult) -> str:
    """The headline numbers of the cases as a small text table."""
    names = [c["label"] for c in result.cases]
    w = max([16] + [len(n) + 2 for n in names])
    lines = [f"{'':14s}" + "".join(f"{n:>{w}s}" for n in names)]
    lines.append(f"{'final state':14s}" + "".join(f"{c['final_state'] or '?':>{w}s}" for c in result.cases))
    units = {"J1_ms": "ms"}
    for k in HEADLINE_KEYS:
        label = f"{k.split('_')[0]} ({units.get(k, '%')})"
        lines.append(f"{label:14s}" + "".join(f"{fmt_number(c['J'].get(k)):>{w}s}" for c in result.cases))
    lines.append(f"{'J2 floor (%)':14s}" + "".join(f"{fmt_number(c['J2_noise_floor_pct']):>{w}s}"
                                                 for c in result.cases))
    lines.append(f"{'loop area':14s}" + "".join(f"{fmt_number(c['loop_area'], '.4f'):>{w}s}" for c in result.cases))
    for note in result.problems:
        lines.append(f"note: {note}")
    for c in result.cases:
        if c["final_state"] != "DONE":
            frac = c.get("completed_fraction")
            lines.append(f"{c['label']}: ABORTED ({c['abort_reason']}: {c['abort_detail']})"
                         + (f" after {100 * frac:.0f} % of the record" if frac is not None else "")
                         + "; its J values cover the part that ran")
    lines.append("J1 tracking delay; J2/J3 NRMS/peak tracking error; J4/J5 specimen DOF vs reference; "
                 "J6–J9 floors 2–3 vs reference (Silva et al. 2020)")
    return "\n".join(lines)
