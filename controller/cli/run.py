"""``rths run``, ``rths sweep``, ``rths report``: one test against the rig, and its run folder."""
from __future__ import annotations

import argparse
import sys

from controller.cli import common
from controller.reports.numbers import fmt_number
from rths_common import cliutil
from rths_common.jsonsafe import sanitize


def cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from controller.commands.runner import run_test
    from controller.config.testdef import load_test

    overrides = cliutil.parse_key_values(args.set, "--set")
    origins = {k: "command line (--set)" for k in overrides}
    if args.rate is not None:
        overrides["test.rate_hz"] = args.rate
        origins["test.rate_hz"] = "command line (--rate)"
    if args.clock is not None:
        overrides["test.clock"] = args.clock
        origins["test.clock"] = "command line (--clock)"
    if args.bitrate is not None:
        overrides["test.bitrate_bit_per_s"] = args.bitrate
        origins["test.bitrate_bit_per_s"] = "command line (--bitrate)"
    if args.no_report:
        overrides["output.report"] = False
    cfg = load_test(args.test, overrides, faults=args.fault or (), origins=origins)
    spec = cliutil.bus_spec_from_args(args)
    common.no_rt_hub(args)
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


def _probe_or_stop(cfg, base_dir, args):
    """``rths run --probe``: the machine check of this test; None (after saying why) on CANNOT HOLD
    without --force."""
    from controller.commands.machine_probe import machine_check
    from controller.commands.machine_verdict import CANNOT

    check = machine_check(cfg, base_dir, duration_s=args.probe_duration, realtime=not args.no_rt, cpu=args.cpu,
                          dbc=args.dbc)
    if not args.quiet:
        for line in check.lines():
            common.say(line)
    if check.verdict.level == CANNOT and not args.force:
        common.say(f"error: this machine {check.verdict.headline}: {'; '.join(check.verdict.reasons)}. "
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
    from controller.commands.runner import run_test
    from controller.config.testdef import TestConfig, load_test
    from rths_common import tomlconfig
    from rths_common.errors import ConfigError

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


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from controller.reports.report import build_report
    from rths_common.errors import ConfigError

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
