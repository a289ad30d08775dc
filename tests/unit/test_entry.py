"""The console entry points end a Ctrl-C during their (slow) imports like a later one: exit 130 and
one line, no traceback (rths_common/entry.py)."""
from __future__ import annotations

import sys

from rths_common.entry import EXIT_INTERRUPTED, run_guarded


def test_ctrl_c_while_the_program_imports_exits_130_with_one_line(tmp_path, monkeypatch, capsys):
    (tmp_path / "slow_cli.py").write_text("raise KeyboardInterrupt  # what a SIGINT during 'import numpy' raises\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert run_guarded("rths", "slow_cli", []) == EXIT_INTERRUPTED == 130
    assert capsys.readouterr().err == "rths: interrupted\n"
    sys.modules.pop("slow_cli", None)


def test_a_loaded_program_gets_its_arguments_and_its_exit_status(tmp_path, monkeypatch):
    (tmp_path / "fine_cli.py").write_text("def main(argv):\n    return len(argv)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert run_guarded("rths", "fine_cli", ["a", "b", "c"]) == 3
    sys.modules.pop("fine_cli", None)
