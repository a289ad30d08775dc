"""``rths ping``, ``rths check``, ``rths motion``: the bus, the machine and a record, before a test."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from controller.cli import common
from rths_common import cliutil


def cmd_ping(args: argparse.Namespace) -> int:
    from controller.commands.ping import ping, wait_for_rig
    from rths_common.errors import ConfigError
    from rths_common.link import bus as busmod
    from rths_common.link.codec import Link, load_database

    if args.count < 1:
        raise ConfigError(f"expected --count >= 1, got {args.count}", source="command line", key="count")
    if not 0 < args.rate <= 10000:
        raise ConfigError(f"expected 0 < --rate <= 10000 Hz, got {args.rate:g}", source="command line",
                          key="rate")
    if not 0 <= args.wait <= 3600:
        raise ConfigError(f"expected 0 <= --wait <= 3600 s, got {args.wait:g}", source="command line", key="wait")
    db = load_database(args.dbc)
    spec = cliutil.bus_spec_from_args(args)
    if spec.bitrate:  # a command and its feedback per period must fit on the wire
        from rths_common.link.wire import bus_load

        load = bus_load(2 * args.rate, spec.bitrate)
        if load > 1.0:
            top = args.rate / load
            raise ConfigError(f"expected --rate <= {top:.0f} Hz at {spec.bitrate} bit/s (a command and its "
                              f"feedback per period, 8-byte frames), got {args.rate:g} Hz: "
                              f"{100 * load:.0f} % bus load", source="command line", key="rate")
    stop = cliutil.install_stop_handlers()
    bus = busmod.open_bus(spec)
    try:
        link = Link("RTHS", db)
        wait_for_rig(bus, link, args.wait)
        if not args.json and not args.quiet:  # like ping(8): say what starts, and how to stop it
            print(f"ping: the rig answers on {spec.describe()}; {args.count} round trips at {args.rate:g} Hz "
                  f"(Ctrl-C stops and prints the figures so far)", flush=True)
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


def _check_machine(args: argparse.Namespace):
    """``rths check``: kernel facts, speed calibration and the probe of the test's per-cycle work."""
    from pathlib import Path

    from controller.commands.machine_probe import machine_check
    from controller.config.testdef import load_test
    from rths_common.errors import ConfigError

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
        assert cfg is not None  # loaded above whenever there is a probe
        common.say(f"probing the per-cycle work of '{cfg.test.name}' at {args.rate:g} Hz for "
                   f"{args.probe_duration:g} s (nothing moves)")
    return machine_check(cfg, base, probe=not args.no_probe, duration_s=args.probe_duration,
                         realtime=not args.no_rt, cpu=args.cpu, calibrate=not args.no_calibration, dbc=args.dbc)


def cmd_check(args: argparse.Namespace) -> int:
    """Machine check, capability check of the interface, and (unless --no-rig) a dry run against the rig."""
    from controller.commands.buscheck import check_bus
    from controller.commands.machine_verdict import CANNOT
    from rths_common.link import bus as busmod

    common.no_rt_hub(args)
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
        result: dict[str, Any] = {"bus": spec.describe(), "interface_check": chk.as_dict()}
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

    import numpy as np

    from controller.config.testdef import TestConfig
    from controller.runtime.loop import ArrayTarget, ControlLoop
    from controller.runtime.telemetry import RunFolder
    from rths_common import tomlconfig
    from rths_common.link.codec import Link, load_database

    data: dict = {}
    tomlconfig.set_dotted(data, "test.rate_hz", args.rate)
    tomlconfig.set_dotted(data, "test.kind", "tracking")
    tomlconfig.set_dotted(data, "target", {"kind": "sine"})
    cfg = tomlconfig.from_mapping(TestConfig, data, source="rths check")
    with tempfile.TemporaryDirectory(prefix="rths_check_") as tmp:
        run = RunFolder(Path(tmp), [], 1000)
        try:
            loop = ControlLoop(bus, Link("RTHS", load_database(args.dbc)), cfg, ArrayTarget(np.zeros(1)), run)
            return loop.dry_run(args.duration)
        finally:
            run.close()


def cmd_motion(args: argparse.Namespace) -> int:
    from controller.substructure.ground_motions import load_motion, summary
    from rths_common.errors import ConfigError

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
