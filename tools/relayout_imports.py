#!/usr/bin/env python3
"""Rewrite module paths of the old flat layout to the rooms of issue 12, in place.

For work begun before the layout change: after merging such a branch, its new lines still say
``from controller.loop import ...`` or ``controller/scenarios/...``. This rewrites, in the files
given (default: every tracked ``.py``, ``.md`` and ``.toml`` file):

* ``controller.X`` / ``controller/X.py`` of a moved module to its room (``controller.runtime.loop``,
  ``rths_common.errors``, ``rths_common.link.codec``, ...), ``controller/scenarios`` to
  ``controller/config/scenarios``;
* ``from controller import a, b`` into one line per room;
* ``from controller.timing import ...`` into the deadline clock (``controller.runtime.timing``) and
  the real-time placement (``rths_common.realtime``).

Paths already in the new layout are left alone, so a second run changes nothing. What it cannot
decide (``from controller import timing``, ``timing.X`` attribute uses, prose naming
``controller/timing.py``) it lists for a person.

    python tools/relayout_imports.py [FILE ...]
"""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOMS = {
    "rths_common": "errors tomlconfig jit cliutil link",
    "controller.runtime": "loop safety telemetry faultinject",
    "controller.config": "testdef targets scenario_targets hybrid_source",
    "controller.commands": "runner demo compare benchmark sweep ping buscheck machine_probe machine_verdict machine",
    "controller.reports": "report_stalls report plots metrics ridethrough",
}
ROOM = {m: room for room, mods in ROOMS.items() for m in mods.split()}
CLOCK_NAMES = {"DeadlineClock", "default_spin_margin_s", "SPIN_SHARE", "MIN_SLEEP_SHARE", "WAKE_SLACK_S"}

_ALT = "|".join(sorted(ROOM, key=len, reverse=True))
DOTTED = re.compile(rf"(?<![\w.])controller\.({_ALT})(?!\w)")
SLASHED = re.compile(rf"(?<![\w./])controller/({_ALT})(?=\.py\b|/)")
SCENARIOS = re.compile(r"(?<![\w./])controller/scenarios\b")
FROM_PACKAGE = re.compile(r"^([ \t]*)from controller import ([^(\n]+)$", re.M)
FROM_TIMING = re.compile(r"^([ \t]*)from controller\.timing import ([^(\n]+)$", re.M)
BY_HAND = re.compile(r"controller[./]timing\b|from controller import [^\n]*\btiming\b")


def _split(rest: str) -> tuple[list[str], str]:
    comment = ""
    if "#" in rest:
        rest, comment = rest.split("#", 1)
        comment = "  #" + comment
    return [s.strip() for s in rest.split(",") if s.strip()], comment


def _from_package(m: re.Match) -> str:
    indent, (items, comment) = m.group(1), _split(m.group(2))
    if any(it.split(" as ")[0].strip() == "timing" for it in items):
        return m.group(0)
    groups: dict[str, list[str]] = {}
    for it in items:
        groups.setdefault(ROOM.get(it.split(" as ")[0].strip(), "controller"), []).append(it)
    lines = [f"{indent}from {pkg} import {', '.join(its)}" for pkg, its in groups.items()]
    return "\n".join(lines) + comment


def _from_timing(m: re.Match) -> str:
    indent, (items, comment) = m.group(1), _split(m.group(2))
    clock = [it for it in items if it.split(" as ")[0].strip() in CLOCK_NAMES]
    rest = [it for it in items if it not in clock]
    lines = ([f"{indent}from controller.runtime.timing import {', '.join(clock)}"] if clock else []) + \
            ([f"{indent}from rths_common.realtime import {', '.join(rest)}"] if rest else [])
    return "\n".join(lines) + comment


def rewrite(text: str, python: bool) -> str:
    if python:
        text = FROM_TIMING.sub(_from_timing, text)
        text = FROM_PACKAGE.sub(_from_package, text)
    text = DOTTED.sub(lambda m: f"{ROOM[m.group(1)]}.{m.group(1)}", text)
    text = SLASHED.sub(lambda m: f"{ROOM[m.group(1)].replace('.', '/')}/{m.group(1)}", text)
    return SCENARIOS.sub("controller/config/scenarios", text)


def main(argv: list[str] | None = None) -> int:
    files = (argv if argv is not None else sys.argv[1:]) or subprocess.run(
        ["git", "ls-files", "*.py", "*.md", "*.toml"], capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        path = Path(name)
        if path.resolve() == Path(__file__).resolve():
            continue
        old = path.read_text()
        new = rewrite(old, path.suffix == ".py")
        if new != old:
            path.write_text(new)
            print(f"rewrote {name}")
        for k, line in enumerate(new.splitlines(), 1):
            if BY_HAND.search(line):
                print(f"{name}:{k}: by hand: {line.strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
