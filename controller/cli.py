"""``rths``: the real-time hybrid simulation controller.

Examples::

    rths demo                                    # the paper's virtual substructure test, with a report
    rths ping --count 2000 --rate 1000           # talk to rig-sim: round trips, losses, frame errors
    rths check -i socketcan -c can0 -b 1000000   # bench check: interface state + dry run, nothing armed
    rths run TEST.toml                           # a test (tracking or hybrid) -> run folder + report.html
    rths run TEST.toml -i rigsim -c default --bus-option rate_hz=1000 --clock lockstep   # in-process rig
    rths sweep                                   # closed-loop delay per frequency, model for model_based
    rths compare SCENARIO.toml                   # every compensator on one scenario, J1/J2/J3 table
    rths benchmark                               # the vRTHS benchmark problem, J1..J9 per compensator
    rths motion elcentro --plot elcentro.png     # a ground-motion record: PGA, duration, step
    rths report RUN_DIR                          # rebuild a run folder's report (also after a crash)

Without --interface the programs use python-can's configuration, else vcan0, else the host bus (hostbus).
Each command has --help.
"""
from __future__ import annotations

import argparse
import sys
import textwrap

from controller.reports.numbers import fmt_number
from rths_common import cliutil
from rths_common.jsonsafe import sanitize

PROG = "rths"


def cmd_ping(args: argparse.Namespace) -> int:
    from rths_common.errors import ConfigError
    from rths_common.link import bus as busmod
    from rths_common.link.codec import Link, load_database
    from controller.commands.ping import ping, wait_for_rig

    if args.count < 1:
        raise ConfigError(f"expected --count >= 1, got {args.count}", source="command line", key="count")
    if not 0 < args.rate <= 10000:
        raise ConfigError(f"expected 0 < --rate <= 10000 Hz, got {args.rate:g}", source="command line",
                          key="rate")
    db = load_database(args.dbc)
    spec = cliutil.bus_spec_from_args(args)
    stop = cliutil.install_stop_handlers()
    bus = busmod.open_bus(spec)
    try:
        link = Link("RTHS", db)
        wait_for_rig(bus, link, args.wait)
        progress = None
        if not args.json and not args.quiet and sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=args.count, unit="frame", desc="ping", leave=False)
            progress = lambda k: bar.update(100)  # noqa: E731
        result = ping(bus, link, args.count, args.rate, progress=progress, stop=stop)
    finally:
        bus.shutdown()
    out = result.as_dict(spec.describe())
    if args.json:
        cliutil.print_json(out)
    else:
        r = out["rtt_us"]
        print(f"bus: {out['bus']}")
        print(f"sent {out['sent']}, received {out['received']}, lost {out['lost']} "
              f"in {out['duration_s']:.2f} s ({args.rate:g} Hz)")
        print(f"round trip us: p50 {r['p50']:.0f}  p90 {r['p90']:.0f}  p99 {r['p99']:.0f}  "
              f"max {r['max']:.0f}")
        errs = ", ".join(f"{k} {v}" for k, v in out["errors"].items() if v) or "none"
        print(f"frame errors: {errs}")
    if result.interrupted:
        return cliutil.EXIT_INTERRUPTED
    return cliutil.EXIT_OK if out["lost"] == 0 or args.allow_loss else 1


def cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from controller.commands.runner import run_test
    from controller.config.testdef import load_test

    overrides = cliutil.parse_key_values(args.set, "--set")
    if args.rate is not None:
        overrides["test.rate_hz"] = args.rate
    if args.clock is not None:
        overrides["test.clock"] = args.clock
    if args.bitrate is not None:
        overrides["test.bitrate_bit_per_s"] = args.bitrate
    if args.no_report:
        overrides["output.report"] = False
    cfg = load_test(args.test, overrides, faults=args.fault or ())
    spec = cliutil.bus_spec_from_args(args)
    _no_rt_hub(args)
    machine = None
    if args.probe and cfg.test.clock == "realtime":
        check = _probe_or_stop(cfg, Path(args.test).resolve().parent, args)
        if check is None:
            return 1
        machine = check.as_dict()
    stop = cliutil.install_stop_handlers()
    progress, close = _progress_bar(cfg, args)
    try:
        run_dir, metrics = run_test(cfg, bus_spec=spec, out_dir=Path(args.out) if args.out else None,
                                    base_dir=Path(args.test).resolve().parent, dbc=args.dbc, stop=stop,
                                    progress=progress, reset_rig=args.reset_rig,
                                    realtime_privileges=not args.no_rt, cpu=args.cpu, machine=machine)
    finally:
        close()
    if args.json:
        cliutil.print_json({"run_dir": str(run_dir), **metrics})
    else:
        _print_summary(run_dir, metrics)
    return cliutil.EXIT_OK if metrics.get("final_state") == "DONE" else 1


def _no_rt_hub(args: argparse.Namespace) -> None:
    """With --no-rt, a loopback hub this program starts runs at normal priority too."""
    import os

    if getattr(args, "no_rt", False):
        os.environ["RTHS_HUB_RT"] = "0"


def _probe_or_stop(cfg, base_dir, args):
    """``rths run --probe``: the machine check of this test; None (after saying why) on CANNOT HOLD
    without --force."""
    from controller.commands.machine_probe import machine_check
    from controller.commands.machine_verdict import CANNOT

    check = machine_check(cfg, base_dir, duration_s=args.probe_duration, realtime=not args.no_rt, cpu=args.cpu,
                          dbc=args.dbc)
    if not args.quiet:
        for line in check.lines():
            _say(line)
    if check.verdict.level == CANNOT and not args.force:
        _say(f"error: this machine {check.verdict.headline}: {'; '.join(check.verdict.reasons)}. "
             f"Nothing was started (--force runs anyway)")
        return None
    return check


def _progress_bar(cfg, args):
    if args.json or args.quiet or not sys.stderr.isatty():
        return None, lambda: None
    from tqdm import tqdm

    from controller.config.testdef import TestConfig  # noqa: F401

    bar = tqdm(total=None, unit="cycle", desc=cfg.test.name[:24], leave=False, mininterval=0.25)
    last = [0]

    def progress(info: dict) -> None:
        bar.update(info["cycle"] - last[0])
        last[0] = info["cycle"]
        bar.set_postfix_str(f"{info['state']:8s} t={info['t_s']:7.2f} s  err={info['error_m'] * 1e3:+7.3f} mm",
                            refresh=False)

    return progress, bar.close


def _print_summary(run_dir, metrics: dict) -> None:
    tr = metrics.get("tracking", {})
    tm = metrics.get("timing", {})
    print(f"run folder: {run_dir}")
    print(f"final state: {metrics.get('final_state')}"
          + (f"  (abort: {metrics.get('abort_reason')}: {metrics.get('abort_detail')})"
             if metrics.get("abort_reason") else ""))
    if tr:
        floor = tr.get("J2_noise_floor_pct")
        print(f"tracking: J1 {fmt_number(tr.get('J1_ms'))} ms  J2 {fmt_number(tr.get('J2_pct'))} %"
              + (f" (noise floor {fmt_number(floor)} %)" if floor is not None else "")
              + f"  J3 {fmt_number(tr.get('J3_pct'))} %")
    if "rths" in metrics:
        r = metrics["rths"]
        print("hybrid: " + "  ".join(f"{k} {v:.2f}" for k, v in r.items()
                                     if k.startswith("J") and isinstance(v, float)))
    if tm:
        pe, cu = tm["period_error_us"], tm["compute_us"]
        print(f"timing: period error p50 {pe['p50']:.0f} us, p99 {pe['p99']:.0f} us, max {pe['max']:.0f} us; "
              f"compute p50 {cu['p50']:.0f} us; missed {tm['missed_cycles']} of {tm['cycles']}")
    report = run_dir / "report.html"
    if report.exists():
        print(f"report: {report}")


def cmd_sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    from controller.commands import sweep as sw
    from rths_common import tomlconfig
    from rths_common.errors import ConfigError
    from controller.commands.runner import run_test
    from controller.config.testdef import TestConfig, load_test

    settings = sw.SweepSettings(amplitude_m=args.amplitude_mm * 1e-3, f0_hz=args.f0, f1_hz=args.f1,
                                duration_s=args.duration)
    if not 0 < settings.f0_hz < settings.f1_hz:
        raise ConfigError(f"expected 0 < --f0 < --f1, got {settings.f0_hz:g} and {settings.f1_hz:g}",
                          source="command line", key="f0")
    overrides = {"test.name": "sweep", "test.kind": "tracking", "compensation.name": "none",
                 "compensation.params": {}, "target": sw.sweep_target(settings)}
    if args.rate is not None:
        overrides["test.rate_hz"] = args.rate
    if args.clock is not None:
        overrides["test.clock"] = args.clock
    overrides.update(cliutil.parse_key_values(args.set, "--set"))
    if args.test:
        cfg = load_test(args.test, overrides)
    else:
        data: dict = {}
        for key, value in overrides.items():
            tomlconfig.set_dotted(data, key, value)
        cfg = tomlconfig.from_mapping(TestConfig, data, source="rths sweep")
    spec = cliutil.bus_spec_from_args(args)
    stop = cliutil.install_stop_handlers()
    run_dir, metrics = run_test(cfg, bus_spec=spec, out_dir=Path(args.out) if args.out else None,
                                base_dir=Path.cwd(), dbc=args.dbc, stop=stop, reset_rig=args.reset_rig,
                                realtime_privileges=not args.no_rt)
    if metrics.get("final_state") != "DONE":
        print(f"sweep aborted ({metrics.get('abort_reason')}: {metrics.get('abort_detail')}); "
              f"run folder: {run_dir}", file=sys.stderr)
        return 1
    result = sw.analyse(run_dir, settings, cfg.test.rate_hz)
    plot = sw.plot_sweep(result, run_dir / "sweep.png")
    (run_dir / "sweep.json").write_text(__import__("json").dumps(sanitize(result), indent=2))
    if result["model_based_params"]:
        model_toml = tomlconfig.dumps({"compensation": {"name": "model_based",
                                                        "params": result["model_based_params"]}})
        (run_dir / "model_based.toml").write_text(
            "# 3-pole model of the closed loop identified by rths sweep; paste into a test file\n" + model_toml)
    if args.json:
        cliutil.print_json({"run_dir": str(run_dir), **result})
        return 0
    print(f"{'f Hz':>7} {'amplitude':>9} {'phase deg':>9} {'delay ms':>8} {'coherence':>9}")
    for r in result["bands"]:
        print(f"{r['freq_hz']:7.3g} {r['amplitude_ratio']:9.3f} {r['phase_deg']:9.1f} {r['delay_ms']:8.2f} "
              f"{r['coherence']:9.3f}")
    print(f"delay (cross-correlation over the sweep): {result['delay_ms_overall']:.2f} ms; "
          f"mean 0.5-5 Hz: {result['delay_ms_mean_0_5_to_5hz']:.2f} ms")
    if result["model_based_params"]:
        print(f"3-pole model for model_based: {run_dir / 'model_based.toml'}")
    print(f"plot: {plot}\nrun folder: {run_dir}")
    return 0


def _check_machine(args: argparse.Namespace):
    """``rths check``: kernel facts, speed calibration and the probe of the test's per-cycle work."""
    from pathlib import Path

    from rths_common.errors import ConfigError
    from controller.commands.machine_probe import machine_check
    from controller.config.testdef import load_test

    if not 0 < args.probe_duration <= 600:
        raise ConfigError(f"expected 0 < --probe-duration <= 600 s, got {args.probe_duration:g}",
                          source="command line", key="--probe-duration")
    cfg, base = None, None
    if not args.no_probe:
        if args.test:
            path = Path(args.test)
        else:
            from controller.commands.demo import DEMO_CASES, scenario_path

            path = scenario_path(DEMO_CASES[-1].scenario)  # the demo's OSI case: the vRTHS partition
        cfg, base = load_test(path, {"test.rate_hz": args.rate}), path.resolve().parent
    if not args.json and not args.no_probe:
        _say(f"probing the per-cycle work of '{cfg.test.name}' at {args.rate:g} Hz for "
             f"{args.probe_duration:g} s (nothing moves)")
    return machine_check(cfg, base, probe=not args.no_probe, duration_s=args.probe_duration,
                         realtime=not args.no_rt, cpu=args.cpu, calibrate=not args.no_calibration, dbc=args.dbc)


def cmd_check(args: argparse.Namespace) -> int:
    """Machine check, capability check of the interface, and (unless --no-rig) a dry run against the rig."""
    from controller.commands.buscheck import check_bus
    from rths_common.link import bus as busmod
    from controller.commands.machine_verdict import CANNOT

    _no_rt_hub(args)
    machine = _check_machine(args)
    machine_ok = machine.verdict is None or machine.verdict.level != CANNOT
    if not args.json:
        print("\n".join(machine.lines()))
    if args.no_bus:
        if args.json:
            cliutil.print_json({"machine": machine.as_dict(), "ok": machine_ok})
        return 0 if machine_ok else 1
    spec = cliutil.bus_spec_from_args(args)
    bus = busmod.open_bus(spec)
    try:
        chk = check_bus(spec, bus, rate_hz=args.rate, expected_bitrate=args.bitrate)
        result = {"bus": spec.describe(), "interface_check": chk.as_dict()}
        if not args.no_rig:
            result["dry_run"] = _dry_run(bus, args)
    finally:
        bus.shutdown()
    ok = chk.ok and result.get("dry_run", {"ok": True})["ok"] and machine_ok
    if args.json:
        cliutil.print_json({"machine": machine.as_dict(), **result, "ok": ok})
    else:
        print(f"bus: {result['bus']}")
        print(f"  state {chk.state or 'not reported'}, bitrate {chk.bitrate or 'not reported'}")
        for k, v in chk.details.items():
            if v not in (None, {}, []):
                print(f"  {k}: {v}")
        for n in chk.notes:
            print(f"  note: {n}")
        for p_ in chk.problems:
            print(f"  PROBLEM: {p_}")
        if "dry_run" in result:
            d = result["dry_run"]
            if d["problem"]:
                print(f"rig: PROBLEM: {d['problem']}")
            else:
                print(f"rig: answered after {d['rig_answered_after_s']:.2f} s, state {d['rig_state']}"
                      + (f" (fault {d['rig_first_fault']})" if d["rig_first_fault"] else "")
                      + f"; {d['feedback_valid']} valid feedback for {d['commands_sent']} null commands; "
                      f"position {d['measured_disp_m'] * 1e3:.3f} mm, force {d['measured_force_n']:.1f} N")
        if not machine_ok:
            print(f"NOT OK: this machine {machine.verdict.headline}")
        print("OK: the chain works; nothing was armed" if ok else "NOT OK")
    return 0 if ok else 1


def _dry_run(bus, args) -> dict:
    import tempfile
    from pathlib import Path

    from rths_common import tomlconfig
    from rths_common.link.codec import Link, load_database
    from controller.runtime.loop import ArrayTarget, ControlLoop
    from controller.runtime.telemetry import RunFolder
    from controller.config.testdef import TestConfig

    data: dict = {}
    tomlconfig.set_dotted(data, "test.rate_hz", args.rate)
    tomlconfig.set_dotted(data, "test.kind", "tracking")
    tomlconfig.set_dotted(data, "target", {"kind": "sine"})
    cfg = tomlconfig.from_mapping(TestConfig, data, source="rths check")
    with tempfile.TemporaryDirectory(prefix="rths_check_") as tmp:
        run = RunFolder(Path(tmp), [], 1000)
        try:
            loop = ControlLoop(bus, Link("RTHS", load_database(args.dbc)), cfg, ArrayTarget([0.0]), run)
            return loop.dry_run(args.duration)
        finally:
            run.close()


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rths_common.errors import ConfigError
    from controller.reports.report import build_report

    run_dir = Path(args.run_dir)
    if not (run_dir / "telemetry.schema.json").exists():
        raise ConfigError("not a run folder (no telemetry.schema.json)", source=str(run_dir))
    if not any((run_dir / f"can.{ext}").exists() for ext in ("blf", "asc")) and (run_dir / "frames.bin").exists():
        from controller.runtime.telemetry import export_can_log

        log_path = export_can_log(run_dir, "blf", _start_wall_time(run_dir))
        print(f"CAN log: {log_path} (rebuilt from frames.bin)")
    out = build_report(run_dir)
    print(f"report: {out}")
    return 0


def _start_wall_time(run_dir) -> float | None:
    import json

    try:
        return float(json.loads((run_dir / "run.json").read_text())["start_wall_time"])
    except (OSError, ValueError, KeyError):
        return None


# ---------------------------------------------------------------- hybrid: rths demo / benchmark / motion
# (controller/commands/demo.py, controller/commands/benchmark.py, controller/substructure/ground_motions.py)

def _say(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


def _quiet_runs(args) -> None:
    """Many runs in one command: their per-run state logs only with --debug (progress is ours)."""
    import logging

    if not args.debug:
        for name in ("controller.runtime.loop", "controller.commands.runner", "controller.runtime.timing",
                     "rths_common.realtime", "controller.config.hybrid_source", "rig_sim"):
            logging.getLogger(name).setLevel(logging.WARNING)


def _run_progress(args):
    """label -> (callback, close): a tqdm bar on a terminal, else a line every 10 s on stderr."""
    import time as _time

    def factory(label: str):
        if args.quiet:
            return None, lambda: None
        if sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=None, unit="cycle", desc=label[:24], leave=False, mininterval=0.25)
            last = [0]

            def progress(info: dict) -> None:
                bar.update(info["cycle"] - last[0])
                last[0] = info["cycle"]
                bar.set_postfix_str(f"{info['state']:8s} t={info['t_s']:6.1f} s", refresh=False)

            return progress, bar.close
        t_last = [_time.monotonic()]

        def progress(info: dict) -> None:
            now = _time.monotonic()
            if now - t_last[0] >= 10.0:
                t_last[0] = now
                _say(f"  {label}: {info['state']} t = {info['t_s']:.1f} s")

        return progress, lambda: None

    return factory


def cmd_demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    _quiet_runs(args)
    from controller.commands.demo import format_summary, run_demo

    spec = cliutil.bus_spec_from_args(args)
    bus_args = []
    for flag, value in (("--interface", args.interface), ("--channel", args.channel),
                        ("--bitrate", args.bitrate), ("--hub-port", args.hub_port),
                        ("--can-context", args.can_context)):
        if value is not None:
            bus_args += [flag, str(value)]
    for opt in args.bus_option or []:
        bus_args += ["--bus-option", opt]
    from controller.commands.demo import MachineCannotHold

    stop = cliutil.install_stop_handlers()
    say = (lambda s: None) if args.quiet else _say
    try:
        result = run_demo(Path(args.out) if args.out else None, spec=spec, bus_args=bus_args,
                          realtime_privileges=not args.no_rt, say=say, progress_factory=_run_progress(args),
                          stop=stop, cpu=args.cpu, rig_cpu=args.rig_cpu, probe=not args.no_probe,
                          probe_duration_s=args.probe_duration, force=args.force)
    except MachineCannotHold as err:
        if args.json:
            cliutil.print_json({"started": False, "machine": err.check.as_dict()})
        _say(f"error: {err}")
        return 1
    if args.json:
        cliutil.print_json(result.as_dict())
    else:
        print(f"virtual RTHS demo: vRTHS partition, El Centro 100 %, rig: {result.rig}")
        print(format_summary(result))
        for c in result.cases:
            print(f"run folder ({c['label']}): {c['run_dir']}")
        print(f"report: {result.report}")
        print(f"wall time: {result.wall_time_s:.0f} s")
    if stop.is_set():
        return cliutil.EXIT_INTERRUPTED
    return cliutil.EXIT_OK


def cmd_benchmark(args: argparse.Namespace) -> int:
    from pathlib import Path

    _quiet_runs(args)
    from controller.commands.benchmark import benchmark_markdown, run_benchmark

    stop = cliutil.install_stop_handlers()
    comps = [c.strip() for c in args.compensators.split(",") if c.strip()] if args.compensators else None
    params: dict = {}
    for key, value in cliutil.parse_key_values(args.set, "--set").items():
        name, dot, param = key.partition(".")
        if not dot or not param:
            from rths_common.errors import ConfigError

            raise ConfigError(f"expected COMPENSATOR.KEY=VALUE, got {key!r}", source="command line", key="--set")
        params.setdefault(name, {})[param] = value
    result = run_benchmark(compensators=comps, perturbed=args.perturbed, record=args.record,
                           scale=args.scale, out_dir=Path(args.out) if args.out else None, params=params,
                           say=(lambda s: None) if args.quiet else _say, stop=stop)
    if args.json:
        cliutil.print_json(result)
    else:
        print(benchmark_markdown(result))
        print(f"\nwall time: {result['wall_time_s']:.0f} s")
    return cliutil.EXIT_OK


def cmd_motion(args: argparse.Namespace) -> int:
    from rths_common.errors import ConfigError
    from controller.substructure.ground_motions import load_motion, summary

    for name in ("scale", "time_scale"):
        value = getattr(args, name)
        if not value > 0:
            raise ConfigError(f"expected --{name.replace('_', '-')} > 0, got {value:g}", source="command line",
                              key=name)
    motion = load_motion(args.file, units=args.units, scale=args.scale, time_scale=args.time_scale)
    info = summary(motion)
    if args.plot:
        from controller.substructure.plots import plot_motion

        info["plot"] = str(plot_motion(motion, args.plot))
    if args.json:
        cliutil.print_json(info)
    else:
        for key, value in info.items():
            print(f"{key:16s} {value:.6g}" if isinstance(value, float) else f"{key:16s} {value}")
    return cliutil.EXIT_OK

# ---------------------------------------------------------------- end hybrid


# ---------------------------------------------------------------- compare (controller/commands/compare.py)

def cmd_compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    _quiet_runs(args)
    from controller.commands import compare as cmp
    from rths_common.errors import ConfigError

    scenario = cmp.load_scenario(args.scenario)
    specs = None
    if args.compensators:
        specs = [cmp.parse_compensator_spec(s) for s in args.compensators.split(",") if s.strip()]
    seeds = None
    if args.seeds is not None:
        if args.seeds < 1:
            raise ConfigError(f"expected --seeds >= 1, got {args.seeds}", source="command line", key="seeds")
        seeds = list(range(args.seeds))
    bus_args: list[str] = []
    spec = None
    if args.realtime:
        spec = cliutil.bus_spec_from_args(args)
        if spec.interface == "rigsim":
            raise ConfigError("--realtime runs rig-sim as its own process on a real bus; drop -i rigsim",
                              source="command line", key="interface")
        for flag, value in (("--interface", args.interface), ("--channel", args.channel),
                            ("--bitrate", args.bitrate), ("--hub-port", args.hub_port),
                            ("--can-context", args.can_context)):
            if value is not None:
                bus_args += [flag, str(value)]
    if args.realtime:
        _no_rt_hub(args)
    stop = cliutil.install_stop_handlers()
    result = cmp.run_compare(scenario, specs=specs, seeds=seeds, out_dir=Path(args.out) if args.out else None,
                             realtime=args.realtime, bus_spec=spec, bus_args=bus_args,
                             realtime_privileges=args.realtime and not args.no_rt,
                             tuning="defaults" if args.no_tune else None, plots=not args.no_plots,
                             say=(lambda s: None) if args.quiet else _say,
                             progress_factory=_run_progress(args), stop=stop,
                             overrides=cliutil.parse_key_values(args.set, "--set"))
    if args.json:
        cliutil.print_json(result["rows"])
    else:
        print(cmp.compare_markdown(result))
        print(f"\nrun folders, compare.json, compare.md and plots: {result['out_dir']}")
    if stop.is_set():
        return cliutil.EXIT_INTERRUPTED
    return cliutil.EXIT_OK if all(r.get("all_done") for r in result["rows"]) else 1

# ---------------------------------------------------------------- end compare


def add_test_options(p: argparse.ArgumentParser) -> None:
    """Options of every command that runs a test on the rig (run, sweep, ...)."""
    cliutil.add_bus_arguments(p)
    cliutil.add_common_arguments(p)
    p.add_argument("--out", "-o", metavar="DIR", help="parent folder of the run folder (default ./runs)")
    p.add_argument("--rate", type=float, metavar="HZ", help="override [test] rate_hz")
    p.add_argument("--clock", choices=("realtime", "lockstep"), help="override [test] clock")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override any key, e.g. --set compensation.name=\"osi\" --set safety.max_disp_m=0.05")
    p.add_argument("--reset-rig", action="store_true", help="reset a latched rig FAULT before arming")
    p.add_argument("--no-rt", action="store_true", help="do not ask for SCHED_FIFO / pinning / mlockall")
    p.add_argument("--json", action="store_true", help="print the result (metrics, run_dir) as JSON")
    p.add_argument("--dbc", metavar="FILE.dbc", help="protocol DBC (default: the shipped rths.dbc)")


def add_machine_options(p: argparse.ArgumentParser, *, probe_default: bool, force: bool = True) -> None:
    """The machine check of check, demo and run (docs/machine.md)."""
    g = p.add_argument_group("machine check", "Kernel facts (preemption, RT throttling, steal time) and "
                             "a probe of the loop's real per-cycle work at the test's rate, nothing moving; "
                             "verdict OK / MARGINAL / CANNOT HOLD")
    if probe_default:
        g.add_argument("--no-probe", action="store_true", help="kernel facts only, no probe")
    else:
        g.add_argument("--probe", action="store_true",
                       help="probe the loop's per-cycle work first (2 s) and stop on CANNOT HOLD")
    g.add_argument("--probe-duration", type=float, default=2.0, metavar="S", help="probe length (default 2)")
    if force:
        g.add_argument("--force", action="store_true", help="run even if the verdict is CANNOT HOLD")
    g.add_argument("--cpu", type=int, metavar="N",
                   help="pin the real-time controller (and the probe) to this CPU (default: the last allowed)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent(__doc__.split("\n\n", 1)[1]) if __doc__ else None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "ping", help="round trips to the rig: sent, received, lost, latency percentiles, errors",
        description="Send N command frames at a fixed rate (valve at null: safe on a real rig) and "
                    "pair each feedback by its echoed counter. Exit status 1 if any frame was lost.")
    cliutil.add_bus_arguments(p)
    cliutil.add_common_arguments(p)
    p.add_argument("--count", "-n", type=int, default=1000, help="commands to send (default 1000)")
    p.add_argument("--rate", "-r", type=float, default=1000.0, metavar="HZ", help="default 1000")
    p.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="wait this long for the rig to answer before starting (default 10)")
    p.add_argument("--json", action="store_true", help="machine-readable result on stdout")
    p.add_argument("--allow-loss", action="store_true", help="exit 0 even if frames were lost")
    p.add_argument("--dbc", metavar="FILE.dbc", help="protocol DBC (default: the shipped rths.dbc)")
    p.set_defaults(func=cmd_ping)

    p = sub.add_parser(
        "run", help="run a test definition (TOML) against the rig; writes a run folder",
        description="Run a test: connect, arm the rig, ramp in, follow the target (tracking) or run the "
                    "hybrid simulation, ramp out; any fault aborts (hold, valve null, rig off). Writes a "
                    "run folder with config, telemetry, CAN log, metrics.json and report.html. Exit "
                    "status 0 if the test reached DONE, 1 if it aborted, 2 on bad input.")
    p.add_argument("test", metavar="TEST.toml", help="test definition")
    add_test_options(p)
    p.add_argument("--no-report", action="store_true", help="skip plots and report.html")
    add_machine_options(p, probe_default=False)
    p.add_argument("--fault", action="append", metavar="KIND[:k=v,...]",
                   help="inject a controller-side fault, repeatable (lockstep: deterministic): "
                        "stall:at_s=S,duration_s=S (no command, no feedback read for that long); "
                        "late_feedback:fraction=0.3,max_cycles=2,seed=N (feedback 1..max_cycles cycles "
                        "late); jitter:max_s=S,fraction=0.1,seed=N (cycles start up to max_s late); "
                        "late_feedback and jitter also take at_s, duration_s. at_s is test time")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "sweep", help="identify the closed loop with a chirp: amplitude, phase, delay per frequency",
        description="Run a logarithmic chirp through the displacement loop (no compensation) and report "
                    "the frequency response command -> measured per band, the delay, and a 3-pole model "
                    "for the model_based compensator (written as model_based.toml in the run folder).")
    p.add_argument("test", nargs="?", metavar="TEST.toml",
                   help="take control law, rate and safety settings from this test (default: defaults)")
    add_test_options(p)
    p.add_argument("--amplitude-mm", type=float, default=2.0, help="chirp amplitude in mm (default 2)")
    p.add_argument("--f0", type=float, default=0.2, help="start frequency, Hz (default 0.2)")
    p.add_argument("--f1", type=float, default=20.0, help="end frequency, Hz (default 20)")
    p.add_argument("--duration", type=float, default=40.0, help="sweep length, s (default 40)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "check", help="bench check: the interface (state, bitrate, error counters) and a dry run (nothing armed)",
        description="Check the chain before a test, without arming the rig: the interface's state, bitrate "
                    "and error counters where it reports them, then null commands for a few seconds and "
                    "what the rig answers (state, position, force, hydraulics, frame errors). Exit 0 if OK.")
    cliutil.add_bus_arguments(p)
    cliutil.add_common_arguments(p)
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="controller rate (default 1000)")
    p.add_argument("--duration", type=float, default=2.0, metavar="S", help="dry-run length (default 2)")
    p.add_argument("--no-rig", action="store_true", help="check the interface only")
    p.add_argument("--no-bus", action="store_true", help="check the machine only (no bus opened)")
    p.add_argument("--test", metavar="TEST.toml",
                   help="probe this test's per-cycle work (default: the demo's OSI case, vRTHS partition)")
    p.add_argument("--no-calibration", action="store_true",
                   help="skip the machine-speed calibration (pure-Python and numpy micro-benchmarks, ~3 s)")
    p.add_argument("--no-rt", action="store_true", help="probe without SCHED_FIFO / pinning / mlockall")
    add_machine_options(p, probe_default=True, force=False)
    p.add_argument("--json", action="store_true")
    p.add_argument("--dbc", metavar="FILE.dbc")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("report", help="rebuild plots and report.html of a run folder (also after a crash)")
    cliutil.add_common_arguments(p)
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.set_defaults(func=cmd_report)

    # ------------------------------------------------------------ hybrid: demo / benchmark / motion
    p = sub.add_parser(
        "demo", help="the seed's virtual substructure test, without and with OSI, and one comparison report",
        description="Start rig-sim (real time) on the embedded default bus, run the vRTHS partition "
                    "under El Centro (100 %) uncompensated and with the OSI compensation (one run folder "
                    "each), write DIR/report.html comparing them and print J1..J9 of both. The rig "
                    "process is stopped at the end. With -i rigsim the rig runs in-process (lockstep).")
    cliutil.add_bus_arguments(p)
    cliutil.add_common_arguments(p)
    p.add_argument("--out", "-o", metavar="DIR", help="output folder (default ./demo-<timestamp>)")
    p.add_argument("--no-rt", action="store_true",
                   help="no SCHED_FIFO / pinning / mlockall for the controller, the rig and a hub it starts")
    add_machine_options(p, probe_default=True)
    p.add_argument("--rig-cpu", type=int, metavar="N",
                   help="pin the rig (and a hub it starts) to this CPU (default: another one than --cpu)")
    p.add_argument("--json", action="store_true", help="machine-readable summary on stdout")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "benchmark", help="vRTHS benchmark: every compensator on the benchmark plant, J1..J9 table",
        description="The vRTHS benchmark (Silva et al. 2020): case-1 frame, El Centro at 40 %, the "
                    "benchmark plant (in-process rigsim, lockstep), nominal plus N seeded perturbed "
                    "plants, each compensator with its defaults. Prints a markdown J1..J9 table.",
        epilog="The plant's lag is about 26 ms. OSI's registered defaults (k_lag 16 = its identification "
               "delay) are the paper's; with the update interval short and the identification delay "
               "from seed Eq. 3 it reaches the noise floor: --compensators osi --set osi.k_lag=2 "
               "--set osi.id_delay=27 (docs/osi.md, 'Identification delay'). Anchors given the plant: "
               "--set ats.delay_s=0.025 etc. (docs/benchmarks.md).")
    cliutil.add_common_arguments(p)
    p.add_argument("--perturbed", type=int, default=0, metavar="N",
                   help="also N perturbed plants, seeds 1..N (default 0)")
    p.add_argument("--record", metavar="FILE", help="ground motion (.AT2 or two columns; default El Centro)")
    p.add_argument("--scale", type=float, default=0.4, help="record scale factor (default 0.4)")
    p.add_argument("--compensators", metavar="A,B", help="comma-separated subset (default: all registered)")
    p.add_argument("--set", action="append", metavar="COMP.KEY=VALUE",
                   help="a compensator parameter instead of its default, e.g. --set polynomial.delay_s=0.025")
    p.add_argument("--out", "-o", metavar="DIR", help="keep the run folders here (default: discarded)")
    p.add_argument("--json", action="store_true", help="machine-readable result on stdout")
    p.set_defaults(func=cmd_benchmark)

    p = sub.add_parser(
        "motion", help="read a ground-motion record and summarize it (PGA, duration, step), optional plot",
        description="Read 'elcentro', a PEER .AT2 file or a two-column file (time s, acceleration) and "
                    "print its summary. A bad line is an error naming file and line (exit status 2).")
    cliutil.add_common_arguments(p)
    p.add_argument("file", metavar="FILE", help="'elcentro', a .AT2 file or a two-column file")
    p.add_argument("--scale", type=float, default=1.0, help="amplitude scale factor (default 1)")
    p.add_argument("--time-scale", type=float, default=1.0, help="multiplies the time step (default 1)")
    p.add_argument("--units", choices=("g", "m/s2", "cm/s2"), default="g",
                   help="acceleration units of a two-column file (default g)")
    p.add_argument("--plot", metavar="PNG", help="also plot the record into this PNG")
    p.add_argument("--json", action="store_true", help="machine-readable summary on stdout")
    p.set_defaults(func=cmd_motion)
    # ------------------------------------------------------------ end hybrid

    # ------------------------------------------------------------ compare
    p = sub.add_parser(
        "compare", help="run a scenario with every compensator and print a J1/J2/J3 table",
        description="Run a compare scenario (a test definition plus a [compare] table naming its rig; "
                    "see docs/compare.md) once per compensator and seed: in-process rig on the lockstep "
                    "clock by default, rig-sim in real time with --realtime. With the scenario's "
                    "tuning = \"sweep\" (default) a sweep identifies the loop first and the anchors get "
                    "its delay and model. Prints a markdown table (J1, J2, J3, loop area, compute "
                    "time per step); keeps every run folder, compare.json, compare.md and overlay plots "
                    "in --out. Exit status 1 if a run aborted.")
    p.add_argument("scenario", metavar="SCENARIO.toml",
                   help="compare scenario (controller/config/scenarios/compare_*.toml)")
    cliutil.add_bus_arguments(p)
    cliutil.add_common_arguments(p)
    p.add_argument("--compensators", metavar="A,B:K=V",
                   help="comma-separated specs NAME[:KEY=VALUE...], e.g. none,osi,osi:k_lag=2,polynomial:order=1 (osi:k_lag=2 keeps the identification delay the sweep gives osi) "
                        "(default: the scenario's list, else every registered compensator)")
    p.add_argument("--seeds", type=int, metavar="N", help="rig noise seeds 0..N-1 (default: the scenario's)")
    p.add_argument("--realtime", action="store_true",
                   help="real time: start rig-sim per run on the bus (default: in-process lockstep)")
    p.add_argument("--no-tune", action="store_true", help="no identification sweep: every compensator "
                                                          "with its registered defaults")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a test key for every run")
    p.add_argument("--out", "-o", metavar="DIR", help="output folder (default ./compare-<scenario>-<time>)")
    p.add_argument("--no-rt", action="store_true", help="with --realtime: no SCHED_FIFO / pinning / mlockall")
    p.add_argument("--no-plots", action="store_true", help="skip the overlay plots")
    p.add_argument("--json", action="store_true", help="rows as JSON on stdout (one per compensator)")
    p.set_defaults(func=cmd_compare)
    # ------------------------------------------------------------ end compare
    return parser


def main(argv: list[str] | None = None) -> int:
    return cliutil.run_main(PROG, build_parser(), argv, lambda args: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
