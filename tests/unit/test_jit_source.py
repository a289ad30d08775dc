"""Kernels generated at run time (rths_common.jit.source_kernel): file-backed, cached, race-safe.

numba's on-disk cache needs a source file; the generated text goes to a per-user directory under a
name made of its hash. What a user relies on: the kernel computes what the text says, the second
process loads machine code instead of compiling, two processes starting at once both succeed and
leave one intact file, a damaged file is replaced, and an unwritable directory only costs speed.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from rths_common import jit

SOURCE = "import math\n\n\ndef hyp(a, b):\n    return math.sqrt(a * a + b * b)\n"
SIG = "float64(float64, float64)"

pytestmark = pytest.mark.skipif(not jit.available(), reason=f"numerical kernels are {jit.status()}")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "kernels"
    monkeypatch.setenv(jit.CACHE_ENV, str(d))
    monkeypatch.setattr(jit, "_from_source", {})  # no kernel of another test's directory
    return d


def _only_source(d: Path) -> Path:
    files = sorted(p.name for p in d.iterdir() if p.is_file())
    assert len(files) == 1 and files[0].startswith("rths_kernel_") and files[0].endswith(".py"), files
    return d / files[0]


def test_kernel_is_compiled_from_a_file_holding_exactly_the_text(cache):
    fn = jit.source_kernel(SOURCE, "hyp", SIG)
    assert fn(3.0, 4.0) == 5.0
    assert _only_source(cache).read_text() == SOURCE
    assert fn.signatures and fn.py_func is not fn  # a numba dispatcher, not the Python function
    assert list((cache / "__pycache__").glob("*.nbi")), "numba's cache index beside the source"
    assert jit.source_kernel(SOURCE, "hyp", SIG) is fn  # once per process


def test_another_process_loads_machine_code_instead_of_compiling(cache):
    jit.source_kernel(SOURCE, "hyp", SIG)
    code = textwrap.dedent(f"""
        from rths_common import jit
        fn = jit.source_kernel({SOURCE!r}, "hyp", {SIG!r})
        assert fn(6.0, 8.0) == 10.0
        print(sum(fn.stats.cache_hits.values()), sum(fn.stats.cache_misses.values()))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, jit.CACHE_ENV: str(cache)})
    assert out.stdout.split() == ["1", "0"]


def test_two_processes_at_once_both_succeed_and_leave_one_intact_file(cache):
    code = textwrap.dedent(f"""
        from rths_common import jit
        assert jit.source_kernel({SOURCE!r}, "hyp", {SIG!r})(5.0, 12.0) == 13.0
    """)
    env = {**os.environ, jit.CACHE_ENV: str(cache)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert _only_source(cache).read_text() == SOURCE  # and no temporary file left behind


def test_a_file_that_appears_meanwhile_is_kept_not_rewritten(cache, monkeypatch):
    """The race itself: another process creates the file between our look and our write. Its file
    stays (numba's cache index is keyed by the file's time stamp), ours is discarded."""
    name = "rths_kernel_race.py"
    cache.mkdir(parents=True)
    theirs = cache / name
    real_read = Path.read_text

    def read_after_the_other_wrote(self, *args, **kwargs):
        if self == theirs and not theirs.exists():
            theirs.write_text(SOURCE)
            os.utime(theirs, ns=(1_000_000_000, 1_000_000_000))
            raise FileNotFoundError(self)
        return real_read(self, *args, **kwargs)

    monkeypatch.setattr(Path, "read_text", read_after_the_other_wrote)
    path = jit._source_file(cache, name, SOURCE)
    assert path == theirs and path.stat().st_mtime_ns == 1_000_000_000 and path.read_text() == SOURCE
    assert sorted(p.name for p in cache.iterdir()) == [name]


def test_a_damaged_file_is_replaced(cache):
    cache.mkdir(parents=True)
    fn = jit.source_kernel(SOURCE, "hyp", SIG)
    path = _only_source(cache)
    path.write_text(SOURCE[:20])  # truncated
    jit._from_source.clear()
    fn = jit.source_kernel(SOURCE, "hyp", SIG)
    assert fn(3.0, 4.0) == 5.0 and path.read_text() == SOURCE


def test_an_unwritable_cache_directory_compiles_without_the_disk_cache(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(jit.CACHE_ENV, str(blocker / "kernels"))
    monkeypatch.setattr(jit, "_from_source", {})
    fn = jit.source_kernel(SOURCE, "hyp", SIG)
    assert fn(3.0, 4.0) == 5.0 and fn.signatures
    assert "not writable" in caplog.text


def test_rtths_jit_0_gives_no_kernel(cache, monkeypatch):
    monkeypatch.setenv(jit.ENV, "0")
    jit._numba.cache_clear()
    try:
        assert jit.source_kernel(SOURCE, "hyp", SIG) is None
        assert not cache.exists()
    finally:
        monkeypatch.delenv(jit.ENV)
        jit._numba.cache_clear()


def test_jit_off_gives_no_kernel_and_the_plant_its_python_loop(cache):
    from rig_sim.config import default_rig_config
    from rig_sim.plant import HydraulicPlant

    with jit.off():
        assert jit.source_kernel(SOURCE, "hyp", SIG) is None
        assert HydraulicPlant(default_rig_config())._fused.compiled is False
    assert HydraulicPlant(default_rig_config())._fused.compiled is True
