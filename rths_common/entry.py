"""Console entry points that answer Ctrl-C while they are still loading.

Importing numpy, scipy, cantools and python-can takes 1-2 s here, and more than 10 s on a loaded
2-core machine. A SIGINT in that window would end in a KeyboardInterrupt traceback from deep inside
an import, before ``cliutil.run_main`` has its handler in place. These entry points import nothing
heavy themselves: they load the real ``main`` inside a handler, so an early Ctrl-C ends the way a
later one does (one line on stderr, exit status 130).
"""
from __future__ import annotations

import importlib
import sys
from typing import Callable

EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it


def run_guarded(prog: str, module: str, argv: list[str] | None = None) -> int:
    """Import ``module`` and call its ``main(argv)``; Ctrl-C during the import exits 130 quietly."""
    try:
        real_main: Callable[[list[str] | None], int] = importlib.import_module(module).main
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return real_main(argv)


def rths() -> int:
    return run_guarded("rths", "controller.cli")


def rig_sim() -> int:
    return run_guarded("rig-sim", "rig_sim.cli")
