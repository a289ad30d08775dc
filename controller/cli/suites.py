"""``rths demo``, ``rths benchmark``, ``rths compare``: many runs in one command, one table or report."""
from __future__ import annotations

import argparse

from controller.cli import common
from rths_common import cliutil


def cmd_demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    common.quiet_runs(args)
    from controller.commands.demo import format_summary, run_demo
    from controller.commands.demo_bus import private_bus

    spec = cliutil.bus_spec_from_args(args)
    bus_args = common.child_bus_args(args, bus_options=True)
    # a bus of its own unless the user named one (then each rig starts only on a quiet bus)
    spec, bus_args, private = private_bus(spec, bus_args, channel_given=args.channel is not None,
                                          port_given=args.hub_port is not None)
    from controller.commands.demo import MachineCannotHold

    stop = cliutil.install_stop_handlers()
    say = (lambda s: None) if args.quiet else common.say
    try:
        result = run_demo(Path(args.out) if args.out else None, spec=spec, bus_args=bus_args,
                          realtime_privileges=not args.no_rt, say=say, progress_factory=common.run_progress(args),
                          stop=stop, cpu=args.cpu, rig_cpu=args.rig_cpu, probe=not args.no_probe,
                          probe_duration_s=args.probe_duration, force=args.force, check_bus=not private)
    except MachineCannotHold as err:
        if args.json:
            cliutil.print_json({"started": False, "machine": err.check.as_dict()})
        common.say(f"error: {err}")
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
    aborted = [c for c in result.cases if c["final_state"] != "DONE"]
    if aborted:  # a demo whose case aborted did not show what it is for: not a success
        common.say("error: " + "; ".join(f"case {c['label']!r} aborted ({c['abort_reason']}: {c['abort_detail']})"
                                         for c in aborted))
        return 1
    return cliutil.EXIT_OK


def cmd_benchmark(args: argparse.Namespace) -> int:
    from pathlib import Path

    common.quiet_runs(args)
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
                           say=(lambda s: None) if args.quiet else common.say, stop=stop)
    if args.json:
        cliutil.print_json(result)
    else:
        print(benchmark_markdown(result))
        print(f"\nwall time: {result['wall_time_s']:.0f} s")
    return cliutil.EXIT_OK


def cmd_compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    common.quiet_runs(args)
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
        bus_args = common.child_bus_args(args, bus_options=False)
    if args.realtime:
        common.no_rt_hub(args)
    stop = cliutil.install_stop_handlers()
    result = cmp.run_compare(scenario, specs=specs, seeds=seeds, out_dir=Path(args.out) if args.out else None,
                             realtime=args.realtime, bus_spec=spec, bus_args=bus_args,
                             realtime_privileges=args.realtime and not args.no_rt,
                             tuning="defaults" if args.no_tune else None, plots=not args.no_plots,
                             say=(lambda s: None) if args.quiet else common.say,
                             progress_factory=common.run_progress(args), stop=stop,
                             overrides=cliutil.parse_key_values(args.set, "--set"))
    if args.json:
        cliutil.print_json(result["rows"])
    else:
        print(cmp.compare_markdown(result))
        print(f"\nrun folders, compare.json, compare.md and plots: {result['out_dir']}")
    if stop.is_set():
        return cliutil.EXIT_INTERRUPTED
    return cliutil.EXIT_OK if all(r.get("all_done") for r in result["rows"]) else 1
