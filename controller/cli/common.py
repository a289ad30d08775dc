"""What the ``rths`` subcommands' shells share: messages on stderr, quiet logs for many runs, progress,
and the bus options handed on to a rig process they start."""
from __future__ import annotations

import argparse
import sys

PROG = "rths"


def say(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


def no_rt_hub(args: argparse.Namespace) -> None:
    """With --no-rt, a loopback hub this program starts runs at normal priority too (the hub reads
    RTHS_HUB_RT from the environment it inherits). ``rths`` restores the variable when the command
    ends (controller/cli/__init__.py), so that a ``main()`` called in-process leaves no trace."""
    import os

    if getattr(args, "no_rt", False):
        os.environ["RTHS_HUB_RT"] = "0"


def quiet_runs(args) -> None:
    """Many runs in one command: their per-run state logs only with --debug (progress is ours)."""
    import logging

    if not args.debug:
        for name in ("controller.runtime.loop", "controller.commands.runner", "controller.runtime.timing",
                     "rths_common.realtime", "controller.config.hybrid_source", "rig_sim"):
            logging.getLogger(name).setLevel(logging.WARNING)


def run_progress(args):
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

        def progress_line(info: dict) -> None:
            now = _time.monotonic()
            if now - t_last[0] >= 10.0:
                t_last[0] = now
                say(f"  {label}: {info['state']} t = {info['t_s']:.1f} s")

        return progress_line, lambda: None

    return factory



def child_bus_args(args: argparse.Namespace, *, bus_options: bool) -> list[str]:
    """The bus options of this command line, as arguments for a ``rig-sim run`` it starts (with
    ``bus_options``, the ``--bus-option`` entries too)."""
    out: list[str] = []
    for flag, value in (("--interface", args.interface), ("--channel", args.channel),
                        ("--bitrate", args.bitrate), ("--hub-port", args.hub_port),
                        ("--can-context", args.can_context)):
        if value is not None:
            out += [flag, str(value)]
    for opt in (args.bus_option or []) if bus_options else []:
        out += ["--bus-option", opt]
    return out
