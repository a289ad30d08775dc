"""No program a test started outlives its test (tests/conftest.py): the next test finds it ended.
The two tests run in file order; the second reads what the first left."""
from __future__ import annotations

import subprocess
import sys

from tests.conftest import track

_LEFT: list[subprocess.Popen] = []


def test_a_test_that_leaves_a_program_running():
    _LEFT.append(track(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])))
    assert _LEFT[0].poll() is None


def test_finds_it_ended_by_the_fixture():
    assert _LEFT and _LEFT[0].poll() is not None
