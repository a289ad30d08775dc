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
    rths monitor                                 # live page of the tests started while it runs (STOP)

Without --interface the programs use python-can's configuration, else vcan0, else the host bus (hostbus).
Each command has --help.
"""
from __future__ import annotations

import os
import sys
import textwrap

from controller.cli.common import PROG
from rths_common import cliutil

__all__ = ["PROG", "main"]


def main(argv: list[str] | None = None) -> int:
    from controller.cli.parser import build_parser
    from rths_common.link.hub import RT_ENV

    parser = build_parser(textwrap.dedent(__doc__.split("\n\n", 1)[1]) if __doc__ else None)
    # --no-rt tells the hubs this command starts through the environment (cli.common.no_rt_hub); a
    # main() called in-process (tests, a notebook) must not hand that to the commands after it
    hub_rt_before = os.environ.get(RT_ENV)
    try:
        return cliutil.run_main(PROG, parser, argv, lambda args: args.func(args))
    finally:
        if hub_rt_before is None:
            os.environ.pop(RT_ENV, None)
        else:
            os.environ[RT_ENV] = hub_rt_before


if __name__ == "__main__":
    sys.exit(main())
