#!/usr/bin/env python3
"""Mutation testing with mutmut over OSI, its kernels, the safety monitor and the link codec: one command.

    python tools/mutation_mutmut.py [--max-children N] [--sample N [--seed S]] [--report-only] [--survivors]
                                    [MUTANT_GLOB ...]

Runs ``nice -n 19 mutmut run`` from the repository root with ``RTHS_JIT=0`` (so that the Python source
that mutmut mutates is what runs: with numba on, OSI calls the compiled kernels, which are built from
the unmutated source), then prints the kill rate per module from ``mutmut results --all true``. What is
mutated, and which tests may run, is configured in pyproject.toml (``[tool.mutmut]``): the fast unit and
contract tests of these modules only, never the real-time or reliability suites; mutmut runs for each
mutant only those of them that executed the mutated function during its first pass. Results are kept in
``mutants/`` (git-ignored): a second run checks only mutants not yet checked, ``--report-only`` just
prints the table. See docs/mutation.md for the last run's figures and every survivor.

``--sample N`` checks, of each module with more than N mutants, N drawn at random (seeded), so that a
kill rate with a known sampling error can be had in an hour on the project's VM; the full run of all
~1,900 mutants takes several hours there (docs/mutation.md). The table counts only checked mutants.

A mutant is *killed* when a test fails (mutmut exit 1 or 3) and counted *caught* also when it timed out
(an endless loop is a failure a user sees). "no tests" (no selected test reached the function) counts
as not caught.
"""
from __future__ import annotations

import argparse
import math
import os
import random
import re
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_NAME = re.compile(r"^\s*(?P<name>\S+?): (?P<status>.+?)\s*$")
_MODULE = re.compile(r"^(?P<module>.+?)\.x(?:ǁ|_)")
CAUGHT = ("killed", "timeout")


def _mutmut(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("mutmut")), *args]


def statuses() -> dict[str, dict[str, str]]:
    """Per module: the status of each mutant mutmut generated (``not checked`` included)."""
    proc = subprocess.run(_mutmut("results", "--all", "true"), cwd=ROOT, capture_output=True, text=True,
                          check=True)
    by_module: dict[str, dict[str, str]] = defaultdict(dict)
    for line in proc.stdout.splitlines():
        m = _NAME.match(line)
        if not m:
            continue
        mod = _MODULE.match(m["name"])
        by_module[mod["module"] if mod else m["name"]][m["name"]] = m["status"]
    return by_module


def results() -> dict[str, Counter]:
    """Per module: how many mutants ended in each status (those not checked left out)."""
    return {mod: Counter(s for s in names.values() if s != "not checked") for mod, names in statuses().items()}


def sample(n: int, seed: int) -> list[str]:
    """Up to ``n`` mutant names per module, drawn at random with ``seed`` (every one where there are fewer)."""
    rng = random.Random(seed)
    chosen: list[str] = []
    for mod in sorted(by_module := statuses()):
        names = sorted(by_module[mod])
        chosen += names if len(names) <= n else rng.sample(names, n)
    return chosen


def survivors() -> list[str]:
    proc = subprocess.run(_mutmut("results"), cwd=ROOT, capture_output=True, text=True, check=True)
    return [m["name"] + ": " + m["status"] for line in proc.stdout.splitlines() if (m := _NAME.match(line))]


def table(by_module: dict[str, Counter]) -> str:
    rows = ["| module | checked | killed | timeout | survived | no tests | other | caught (95 % interval) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]
    total: Counter = Counter()
    for module in sorted(by_module):
        c = by_module[module]
        total.update(c)
        rows.append(_row(f"`{module}`", c))
    rows.append(_row("**all**", total))
    return "\n".join(rows)


def _row(label: str, c: Counter) -> str:
    n = sum(c.values())
    caught = sum(c[s] for s in CAUGHT)
    other = n - caught - c["survived"] - c["no tests"]
    rate = f"{100.0 * caught / n:.1f} % ({_wilson(caught, n)})" if n else "-"
    return (f"| {label} | {n} | {c['killed']} | {c['timeout']} | {c['survived']} | {c['no tests']} | {other} "
            f"| {rate} |")


def _wilson(k: int, n: int, z: float = 1.96) -> str:
    """Wilson score interval of a proportion k/n: what a sampled kill rate says of the whole module."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return f"{100 * (centre - half):.0f}-{100 * min(1.0, centre + half):.0f} %"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-children", type=int, default=2, help="mutants tested at once (default 2)")
    parser.add_argument("--sample", type=int, help="check at most this many mutants per module, drawn at random")
    parser.add_argument("--seed", type=int, default=13, help="seed of --sample (default 13)")
    parser.add_argument("--report-only", action="store_true", help="print the table of the last run only")
    parser.add_argument("--survivors", action="store_true", help="also list every mutant not killed")
    parser.add_argument("mutants", nargs="*", help="mutmut name globs, e.g. 'controller.runtime.safety*'")
    args = parser.parse_args(argv)
    seconds = None
    if args.sample is not None and not args.report_only:
        if not statuses():
            print("no mutants generated yet: run once without --sample (mutmut generates them first)",
                  file=sys.stderr)
            return 2
        args.mutants = [*args.mutants, *sample(args.sample, args.seed)]
    if not args.report_only:
        env = dict(os.environ, RTHS_JIT="0")
        t0 = time.monotonic()
        proc = subprocess.run(["nice", "-n", "19", *_mutmut("run", "--max-children", str(args.max_children),
                                                            *args.mutants)], cwd=ROOT, env=env)
        seconds = time.monotonic() - t0
        if proc.returncode != 0:
            print(f"mutmut run failed (exit {proc.returncode})", file=sys.stderr)
            return proc.returncode
    print(table(results()))
    if seconds is not None:
        print(f"\nmutmut run: {seconds:.0f} s")
    if args.survivors:
        print("\n" + "\n".join(survivors()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
