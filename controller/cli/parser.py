"""The ``rths`` command line: subcommands and their options (shared ones as argparse parents)."""
from __future__ import annotations

import argparse

from controller.cli import bench, monitor, run, suites
from controller.cli.common import PROG
from rths_common import cliutil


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


def _parent(*parents: argparse.ArgumentParser) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(add_help=False, parents=list(parents))


def _parents() -> dict[str, argparse.ArgumentParser]:
    """The options several subcommands share, each defined once (argparse parents)."""
    bus, common, json_out, dbc, no_rt = _parent(), _parent(), _parent(), _parent(), _parent()
    cliutil.add_bus_arguments(bus)
    cliutil.add_common_arguments(common)
    json_out.add_argument("--json", action="store_true", help="machine-readable result on stdout (JSON)")
    dbc.add_argument("--dbc", metavar="FILE.dbc", help="protocol DBC (default: the shipped rths.dbc)")
    no_rt.add_argument("--no-rt", action="store_true", help="do not ask for SCHED_FIFO / pinning / mlockall")
    test = _parent(bus, common, json_out, dbc, no_rt)  # every command that runs a test on the rig
    test.add_argument("--out", "-o", metavar="DIR", help="parent folder of the run folder (default ./runs)")
    test.add_argument("--rate", type=float, metavar="HZ", help="override [test] rate_hz")
    test.add_argument("--clock", choices=("realtime", "lockstep"), help="override [test] clock")
    test.add_argument("--set", action="append", metavar="KEY=VALUE",
                      help="override any key, e.g. --set compensation.name=\"osi\" --set safety.max_disp_m=0.05")
    test.add_argument("--reset-rig", action="store_true", help="reset a latched rig FAULT before arming")
    return {"bus": bus, "common": common, "json": json_out, "dbc": dbc, "no_rt": no_rt, "test": test}


def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     description=description)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    par = _parents()
    bus_common = [par["bus"], par["common"]]

    p = sub.add_parser(
        "ping", help="round trips to the rig: sent, received, lost, latency percentiles, errors",
        description="Send N command frames at a fixed rate (valve at null: safe on a real rig) and "
                    "pair each feedback by its echoed counter. Exit status 1 if any frame was lost.",
        parents=[*bus_common, par["json"], par["dbc"]])
    p.add_argument("--count", "-n", type=int, default=1000, help="commands to send (default 1000)")
    p.add_argument("--rate", "-r", type=float, default=1000.0, metavar="HZ", help="default 1000")
    p.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="wait this long for the rig to answer before starting (default 10)")
    p.add_argument("--allow-loss", action="store_true", help="exit 0 even if frames were lost")
    p.set_defaults(func=bench.cmd_ping)

    p = sub.add_parser(
        "run", help="run a test definition (TOML) against the rig; writes a run folder",
        description="Run a test: connect, arm the rig, ramp in, follow the target (tracking) or run the "
                    "hybrid simulation, ramp out; any fault aborts (hold, valve null, rig off). Writes a "
                    "run folder with config, telemetry, CAN log, metrics.json and report.html. Exit "
                    "status 0 if the test reached DONE, 1 if it aborted, 2 on bad input.",
        parents=[par["test"]])
    p.add_argument("test", metavar="TEST.toml", help="test definition")
    p.add_argument("--no-report", action="store_true", help="skip plots and report.html")
    add_machine_options(p, probe_default=False)
    p.add_argument("--fault", action="append", metavar="KIND[:k=v,...]",
                   help="inject a controller-side fault, repeatable (lockstep: deterministic): "
                        "stall:at_s=S,duration_s=S (no command, no feedback read for that long); "
                        "late_feedback:fraction=0.3,max_cycles=2,seed=N (feedback 1..max_cycles cycles "
                        "late); jitter:max_s=S,fraction=0.1,seed=N (cycles start up to max_s late); "
                        "throttle:stall_s=S,period_s=0.1 (a stall every period, as a VM under a host "
                        "CPU quota); late_feedback, jitter and throttle also take at_s, duration_s. "
                        "at_s is test time")
    p.set_defaults(func=run.cmd_run)

    p = sub.add_parser(
        "sweep", help="identify the closed loop with a chirp: amplitude, phase, delay per frequency",
        description="Run a logarithmic chirp through the displacement loop (no compensation) and report "
                    "the frequency response command -> measured per band, the delay, and a 3-pole model "
                    "for the model_based compensator (written as model_based.toml in the run folder).",
        parents=[par["test"]])
    p.add_argument("test", nargs="?", metavar="TEST.toml",
                   help="take control law, rate and safety settings from this test (default: defaults)")
    p.add_argument("--amplitude-mm", type=float, default=2.0, help="chirp amplitude in mm (default 2)")
    p.add_argument("--f0", type=float, default=0.2, help="start frequency, Hz (default 0.2)")
    p.add_argument("--f1", type=float, default=20.0, help="end frequency, Hz (default 20)")
    p.add_argument("--duration", type=float, default=40.0, help="sweep length, s (default 40)")
    p.set_defaults(func=run.cmd_sweep)

    p = sub.add_parser(
        "check", help="bench check: the interface (state, bitrate, error counters) and a dry run (nothing armed)",
        description="Check the chain before a test, without arming the rig: the interface's state, bitrate "
                    "and error counters where it reports them, then null commands for a few seconds and "
                    "what the rig answers (state, position, force, hydraulics, frame errors). Exit 0 if OK.",
        parents=[*bus_common, par["json"], par["dbc"]])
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
    p.set_defaults(func=bench.cmd_check)

    p = sub.add_parser("report", help="rebuild plots and report.html of a run folder (also after a crash)",
                       parents=[par["common"]])
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.set_defaults(func=run.cmd_report)

    p = sub.add_parser(
        "monitor", parents=[par["common"]],
        help="live page of a running test on 127.0.0.1 (STOP = Ctrl-C's ramp-out); with RUN_DIR a finished run",
        description="Serves one page on 127.0.0.1: target vs measured, error with running J1/J2, valve and "
                    "force, OSI health, frame counters, loop timing, floors and phase plane. Tests started "
                    "while it runs (rths run, rths demo) publish to it without waiting (RTHS_MONITOR=0 turns "
                    "that off). Prints a URL with an access token; every request needs it.")
    p.add_argument("run_dir", metavar="RUN_DIR", nargs="?", help="a run folder: replay it with a time slider")
    p.add_argument("--port", type=int, default=8765, help="HTTP port on 127.0.0.1 (0: any free one)")
    p.add_argument("--file", help="discovery file (default $RTHS_MONITOR_FILE or ~/.rths/monitor.json)")
    p.add_argument("--nice", type=int, default=10,
                   help="lower the monitor's priority by this much (default 10: the loop and rig come first)")
    p.set_defaults(func=monitor.cmd_monitor)

    p = sub.add_parser(
        "demo", help="the seed's virtual substructure test: uncompensated, OSI as published, and ours",
        description="Start rig-sim (real time) on the embedded default bus, run the vRTHS partition "
                    "under El Centro (100 %) three times: uncompensated, with OSI as published (seed "
                    "Eq. 3, no identification delay) and with OSI with the identification delay (ours); "
                    "one run folder each, DIR/report.html comparing them (what differs between the "
                    "cases and what each difference does), and J1..J9 of all three on the terminal. "
                    "Before anything moves, a machine check says whether this machine holds the rate. "
                    "The rig process is stopped at the end. With -i rigsim the rig runs in-process "
                    "(lockstep: fast, deterministic).",
        parents=[*bus_common, par["json"]])
    p.add_argument("--out", "-o", metavar="DIR", help="output folder (default ./demo-<timestamp>)")
    p.add_argument("--no-rt", action="store_true",
                   help="no SCHED_FIFO / pinning / mlockall for the controller, the rig and a hub it starts")
    add_machine_options(p, probe_default=True)
    p.add_argument("--rig-cpu", type=int, metavar="N",
                   help="pin the rig (and a hub it starts) to this CPU (default: another one than --cpu)")
    p.set_defaults(func=suites.cmd_demo)

    p = sub.add_parser(
        "benchmark", help="vRTHS benchmark: every compensator on the benchmark plant, J1..J9 table",
        description="The vRTHS benchmark (Silva et al. 2020): case-1 frame, El Centro at 40 %, the "
                    "benchmark plant (in-process rigsim, lockstep), nominal plus N seeded perturbed "
                    "plants, each compensator with its defaults. Prints a markdown J1..J9 table.",
        epilog="The plant's lag is about 26 ms. OSI runs with its registered defaults (k_lag 2, identification "
               "delay from lag_s 15 ms); seed Eq. 3 for this plant is --set osi.lag_s=0.0263, the paper's own "
               "setting --set osi.k_lag=27 --set osi.id_delay=27 (docs/osi.md). Anchors given the plant: "
               "--set ats.delay_s=0.025 etc. The J2 of each: docs/osi.md, \"Registered defaults\", and "
               "docs/benchmarks.md.",
        parents=[par["common"], par["json"]])
    p.add_argument("--perturbed", type=int, default=0, metavar="N",
                   help="also N perturbed plants, seeds 1..N (default 0)")
    p.add_argument("--record", metavar="FILE", help="ground motion (.AT2 or two columns; default El Centro)")
    p.add_argument("--scale", type=float, default=0.4, help="record scale factor (default 0.4)")
    p.add_argument("--compensators", metavar="A,B", help="comma-separated subset (default: all registered)")
    p.add_argument("--set", action="append", metavar="COMP.KEY=VALUE",
                   help="a compensator parameter instead of its default, e.g. --set polynomial.delay_s=0.025")
    p.add_argument("--out", "-o", metavar="DIR", help="keep the run folders here (default: discarded)")
    p.set_defaults(func=suites.cmd_benchmark)

    p = sub.add_parser(
        "motion", help="read a ground-motion record and summarize it (PGA, duration, step), optional plot",
        description="Read 'elcentro', a PEER .AT2 file or a two-column file (time s, acceleration) and "
                    "print its summary. A bad line is an error naming file and line (exit status 2).",
        parents=[par["common"], par["json"]])
    p.add_argument("file", metavar="FILE", help="'elcentro', a .AT2 file or a two-column file")
    p.add_argument("--scale", type=float, default=1.0, help="amplitude scale factor (default 1)")
    p.add_argument("--time-scale", type=float, default=1.0, help="multiplies the time step (default 1)")
    p.add_argument("--units", choices=("g", "m/s2", "cm/s2"), default="g",
                   help="acceleration units of a two-column file (default g)")
    p.add_argument("--plot", metavar="PNG", help="also plot the record into this PNG")
    p.set_defaults(func=bench.cmd_motion)

    p = sub.add_parser(
        "compare", help="run a scenario with every compensator and print a J1/J2/J3 table",
        description="Run a compare scenario (a test definition plus a [compare] table naming its rig; "
                    "see docs/compare.md) once per compensator and seed: in-process rig on the lockstep "
                    "clock by default, rig-sim in real time with --realtime. With the scenario's "
                    "tuning = \"sweep\" (default) a sweep identifies the loop first and the anchors get "
                    "its delay and model. Prints a markdown table (J1, J2, J3, loop area, compute "
                    "time per step); keeps every run folder, compare.json, compare.md and overlay plots "
                    "in --out. Exit status 1 if a run aborted. --json prints the rows (one per compensator).",
        parents=[*bus_common, par["json"]])
    p.add_argument("scenario", metavar="SCENARIO.toml",
                   help="compare scenario (controller/config/scenarios/compare_*.toml)")
    p.add_argument("--compensators", metavar="A,B:K=V",
                   help="comma-separated specs NAME[:KEY=VALUE...], e.g. "
                        "none,osi,osi:k_lag=15:id_delay=15,polynomial:order=1 (osi gets the sweep's lag as "
                        "lag_s; a spec's own keys win) "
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
    p.set_defaults(func=suites.cmd_compare)
    return parser
