"""``rig-sim``: the servo-hydraulic rig simulator as a CAN node, and offline tools without a bus.

Examples::

    rig-sim run                                  # default rig, embedded default bus, real time
    rig-sim run --clock lockstep --rate 1000     # deterministic, as fast as the controller drives it
    rig-sim run --config my_rig.toml --fault corrupt:rate=0.01 --fault supply_loss:at=5
    rig-sim run -i socketcan -c vcan0 --wire-bitrate 1000000
    rig-sim describe --json                      # hydraulic natural frequency, max velocity, force ...
    rig-sim step --volts 1 --duration 0.2        # open-loop valve step, plot
    rig-sim frf --kp 8                           # closed P-loop frequency response, plot
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import textwrap
from pathlib import Path

from rths_common import cliutil
from rths_common.errors import ConfigError
from rths_common.jsonsafe import sanitize
from rths_common.tomlconfig import load_toml

log = logging.getLogger("rig_sim")

PROG = "rig-sim"


def _load_config(path: str | None):
    from rig_sim import config as rigcfg

    return rigcfg.load_rig_config(path) if path else rigcfg.default_rig_config()


def _collect_faults(args: argparse.Namespace):
    from rig_sim.faults import faults_from_toml, parse_fault

    faults = [parse_fault(text) for text in args.fault or []]
    if args.faults_file:
        data = load_toml(args.faults_file)
        unknown = set(data) - {"faults"}
        if unknown:
            raise ConfigError(f"unknown key(s) {', '.join(sorted(unknown))}; allowed: faults",
                              source=args.faults_file)
        faults += faults_from_toml(data.get("faults", []), args.faults_file)
    return faults


def _node_settings(args: argparse.Namespace, cfg):
    from rig_sim.config import valve_hold_s
    from rig_sim.node import NodeSettings

    safety = cfg.safety
    try:
        return NodeSettings(
            clock=args.clock, period_s=1.0 / args.rate,
            watchdog_timeout_s=args.watchdog if args.watchdog is not None else safety.watchdog_timeout_s,
            valve_hold_s=args.valve_hold if args.valve_hold is not None else valve_hold_s(cfg),
            stroke_limit_m=safety.stroke_limit_m, force_limit_n=safety.force_limit_n,
            min_supply_pressure_pa=safety.min_supply_pressure_pa, wire_bitrate=args.wire_bitrate)
    except ConfigError as err:  # name the option the user typed, not the internal field
        flag = {"watchdog_timeout_s": "--watchdog", "wire_bitrate": "--wire-bitrate",
                "period_s": "--rate", "valve_hold_s": "--valve-hold"}.get(err.key or "", err.key)
        raise ConfigError(err.message.replace(str(err.key), str(flag)), source="command line",
                          key=flag) from None


def report_summary(report) -> dict:
    """The exit summary of ``rig-sim run`` (what ``--report FILE.json`` holds)."""
    ratio = report.sim_time_s / report.wall_time_s if report.wall_time_s > 0 else None
    return {
        "state": report.state, "first_fault": report.first_fault, "clock": report.clock,
        "commands_valid": report.commands_valid, "commands_rejected": report.commands_rejected,
        "feedback_sent": report.feedback_sent, "hydraulics_sent": report.hydraulics_sent,
        "status_sent": report.status_sent, "sim_time_s": report.sim_time_s,
        "wall_time_s": report.wall_time_s, "realtime_factor": ratio,
        "catch_up_clipped": report.catch_up_clipped, "max_lag_s": report.max_lag_s,
        "max_lag_at_s": report.max_lag_at_s,
        "cpu_time_s": report.cpu_time_s, "bus_load": report.bus_load,
        "bus_load_peak_1s": report.bus_load_peak_1s, "bus_load_1s": report.bus_load_1s,
        "watchdog_silence_s": report.watchdog_silence_s,
        "valve_current_a": report.valve_current_a, "spool_norm": report.spool_norm,
        "faults_injected": report.faults_injected, "valve_holds": report.valve_holds,
        "valve_holds_waived": report.valve_holds_waived,
        "tick_gaps": report.tick_gaps, "max_tick_gap": report.max_tick_gap, "frames": report.link,
        "session_refusals": report.session_refusals,
        "transitions": report.transitions,
    }


def cmd_run(args: argparse.Namespace) -> int:
    import threading

    from rig_sim.faults import FaultPlan
    from rig_sim.node import RigNode
    from rig_sim.plant import build_plant
    from rths_common.link import bus as busmod
    from rths_common.link.codec import Link, load_database

    # Everything the user can get wrong is checked before the bus is opened: nothing starts on error.
    if not args.rate > 0:
        raise ConfigError(f"expected --rate > 0 Hz, got {args.rate:g}", source="command line", key="--rate")
    if args.cpu is not None and args.cpu < 0:
        raise ConfigError(f"expected --cpu >= 0, got {args.cpu}", source="command line", key="--cpu")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"expected --duration > 0 s, got {args.duration:g}", source="command line",
                          key="--duration")
    cfg = _load_config(args.config)
    faults = _collect_faults(args)
    db = load_database(args.dbc)
    seed = args.seed if args.seed is not None else cfg.sim.seed
    if seed < 0:
        raise ConfigError(f"expected --seed >= 0, got {seed}", source="command line", key="--seed")
    plant = build_plant(cfg, seed=seed)
    settings = _node_settings(args, cfg)
    spec = cliutil.bus_spec_from_args(args)
    stop = cliutil.install_stop_handlers()
    bus = busmod.open_bus(spec)  # first: a hub it starts must not inherit the rig's pinning
    # Real time by default (docs/machine.md): SCHED_FIFO below the controller's priority, pinned to
    # the first allowed CPU; the controller spins on the last one, so they never share a CPU (the
    # kernel throttles a CPU whose real-time tasks use more than 95 % of it). The rig blocks in recv
    # between frames. Lockstep does not depend on timing: no privileges asked.
    from rths_common.realtime import RIG_PRIORITY, enter_realtime, not_requested

    if args.clock != "realtime":
        rt = not_requested("rig", "lockstep clock")
    elif args.no_rt:
        rt = not_requested("rig", "--no-rt")
    else:
        rt = enter_realtime(priority=RIG_PRIORITY, cpu=args.cpu, role="rig")
    timer = None
    try:
        node = RigNode(bus, Link("RIG", db), plant, settings, FaultPlan(faults, seed=seed))
        for f in faults:
            log.info("fault planned: %s", f.describe())
        # One line on stdout that scripts and tests wait for.
        print(f"{PROG}: ready on {spec.describe()}, clock {args.clock}, rig '{cfg.profile.name}'; "
              f"{rt.summary()}", flush=True)
        if args.duration:
            timer = threading.Timer(args.duration, stop.set)
            timer.daemon = True  # a SIGTERM before the end must not wait for the timer
            timer.start()
        report = node.run(stop)
    finally:
        if timer is not None:
            timer.cancel()
        bus.shutdown()
        if rt.requested:  # (matters when main() runs inside another program, e.g. a test)
            from rths_common.realtime import leave_realtime

            leave_realtime()
    summary = report_summary(report)
    summary["realtime"] = rt.as_dict()
    if args.report:
        try:
            Path(args.report).write_text(json.dumps(sanitize(summary), indent=2))
        except OSError as err:
            raise ConfigError(f"cannot write the report: {err}", source=args.report, key="--report") from err
    log.info("stopped: state %s (first fault %s), %d commands, rig time %.3f s over %.3f s wall",
             report.state, report.first_fault, report.commands_valid, report.sim_time_s,
             report.wall_time_s)
    return cliutil.EXIT_OK


def cmd_describe(args: argparse.Namespace) -> int:
    from rig_sim.derived import derived_figures

    cfg = _load_config(args.config)
    figures = derived_figures(cfg)
    if args.json:
        cliutil.print_json(figures)
        return 0
    print(f"rig '{cfg.profile.name}' ({cfg.profile.kind})")
    for key, value in figures.items():
        print(f"  {key:40s} {value:.6g}" if isinstance(value, float) else f"  {key:40s} {value}")
    return 0


def cmd_check_config(args: argparse.Namespace) -> int:
    cfg = _load_config(args.config)
    print(f"{args.config}: OK (rig '{cfg.profile.name}', {cfg.profile.kind})")
    return 0


def cmd_step(args: argparse.Namespace) -> int:
    from rig_sim import offline

    cfg = _load_config(args.config)
    result = offline.valve_step(cfg, args.volts, args.duration)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    offline.plot_step(result, out / "valve_step.png")
    summary = offline.step_summary(result)
    if args.json:
        cliutil.print_json(summary)
    else:
        for k, v in summary.items():
            print(f"  {k:40s} {v:.6g}" if isinstance(v, float) else f"  {k:40s} {v}")
        print(f"plot: {out / 'valve_step.png'}")
    return 0


def cmd_frf(args: argparse.Namespace) -> int:
    from rig_sim import offline

    cfg = _load_config(args.config)
    freqs = [float(f) for f in args.freqs.split(",")] if args.freqs else None
    result = offline.closed_loop_frf(cfg, args.kp, freqs_hz=freqs, rate_hz=args.rate)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    offline.plot_frf(result, out / "closed_loop_frf.png")
    rows = offline.frf_rows(result)
    if args.json:
        cliutil.print_json(rows)
    else:
        print(f"{'f Hz':>8} {'amplitude':>10} {'phase deg':>10} {'delay ms':>9}")
        for r in rows:
            print(f"{r['freq_hz']:8.3g} {r['amplitude_ratio']:10.4f} {r['phase_deg']:10.2f} "
                  f"{r['delay_ms']:9.2f}")
        print(f"plot: {out / 'closed_loop_frf.png'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent(__doc__.split("\n\n", 1)[1]) if __doc__ else None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("run", help="serve as the rig on a CAN bus until SIGINT/SIGTERM",
                       description="Serve as the rig on a CAN bus. Prints one 'ready' line, then answers "
                                   "every RTHS_Command. Ctrl-C or SIGTERM: valve to null, last status, exit.")
    cliutil.add_bus_arguments(p)
    cliutil.add_common_arguments(p)
    p.add_argument("--config", metavar="RIG.toml", help="rig configuration (default: the shipped rig)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime: physics against the wall clock; lockstep: one controller period per "
                        "command (deterministic)")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                   help="controller rate the rig expects (lockstep step, hydraulics cadence); default 1000")
    p.add_argument("--watchdog", type=float, metavar="S",
                   help="override [safety] watchdog_timeout_s: no valid command this long -> FAULT")
    p.add_argument("--valve-hold", type=float, metavar="S",
                   help="override [safety] valve_hold_s: no valid command this long -> valve null, "
                        "still RUNNING (0 = hold the last command until the watchdog)")
    p.add_argument("--fault", action="append", metavar="KIND[:k=v,...]",
                   help="inject a fault, repeatable. KIND: drop, delay, duplicate, corrupt, "
                        "freeze_counter, stuck_sensor, noisy_sensor, supply_loss; keys: at, duration, "
                        "rate, delay, noise (e.g. corrupt:rate=0.01, supply_loss:at=5)")
    p.add_argument("--faults-file", metavar="FAULTS.toml", help="[[faults]] tables (kind, at_s, ...)")
    p.add_argument("--seed", type=int, help="seed for noise and fault rates (default: [sim] seed)")
    p.add_argument("--wire-bitrate", type=int, metavar="BIT_PER_S",
                   help="emulate CAN wire time at this bitrate (delay each frame by its worst-case "
                        "length) and report bus load")
    p.add_argument("--duration", type=float, metavar="S", help="stop by itself after this wall time")
    p.add_argument("--report", metavar="FILE.json", help="write the exit summary here")
    p.add_argument("--dbc", metavar="FILE.dbc", help="protocol DBC (default: the shipped rths.dbc)")
    p.add_argument("--no-rt", action="store_true",
                   help="normal priority; default (real-time clock): SCHED_FIFO 40 pinned to the first "
                        "allowed CPU, mlockall, where permitted (the ready line says what was granted)")
    p.add_argument("--rt", action="store_true", help=argparse.SUPPRESS)  # the default now; kept for scripts
    p.add_argument("--cpu", type=int, metavar="N",
                   help="pin the real-time rig to this CPU (default: the first allowed; the controller "
                        "takes the last)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("describe", help="derived figures of a rig configuration")
    cliutil.add_common_arguments(p)
    p.add_argument("--config", metavar="RIG.toml")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_describe)

    p = sub.add_parser("check-config", help="load and validate a rig configuration, change nothing")
    cliutil.add_common_arguments(p)
    p.add_argument("config", metavar="RIG.toml")
    p.set_defaults(func=cmd_check_config)

    p = sub.add_parser("step", help="offline: open-loop valve step (no bus), with plot")
    cliutil.add_common_arguments(p)
    p.add_argument("--config", metavar="RIG.toml")
    p.add_argument("--volts", type=float, default=1.0, help="valve command step, V (default 1)")
    p.add_argument("--duration", type=float, default=0.2, help="seconds (default 0.2)")
    p.add_argument("--out", default="rig_step", help="folder for the plot (default ./rig_step)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_step)

    p = sub.add_parser("frf", help="offline: closed P-loop frequency response (no bus), with plot")
    cliutil.add_common_arguments(p)
    p.add_argument("--config", metavar="RIG.toml")
    p.add_argument("--kp", type=float, default=8.0, help="P gain, V/V at the transducer (default 8)")
    p.add_argument("--rate", type=float, default=1000.0, help="controller rate, Hz (default 1000)")
    p.add_argument("--freqs", metavar="F1,F2,...", help="test frequencies in Hz (default: a log grid)")
    p.add_argument("--out", default="rig_frf", help="folder for the plot (default ./rig_frf)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_frf)
    return parser


def main(argv: list[str] | None = None) -> int:
    return cliutil.run_main(PROG, build_parser(), argv, lambda args: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
