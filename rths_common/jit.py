"""Machine-code kernels for the numerical cores, compiled with numba when it is there.

Why: on the project's 2-core VM a numpy call on an 18-element array costs 1.5–5 µs, whatever it
computes, and a cycle of the OSI compensation made about 25 of them (its covariance update 47 µs
median in a hot loop, 60–200 µs inside the real-time loop). The same arithmetic compiled by numba
takes 3 µs. The kernels are plain Python functions over arrays and floats (numba's subset), so the
same source is readable, debuggable and runnable without numba.

Rules:

* ``RTHS_JIT=0`` in the environment switches compilation off (every kernel then runs the numpy code
  it replaces: the fallback, also used where numba is not installed). Any other value, or none,
  means on when numba imports.
* Kernels are compiled eagerly for the signature given (or loaded from numba's on-disk cache beside
  the source, ``cache=True``), when the object that uses them is built — never in the middle of a
  real-time cycle.
* numba is imported only when the first kernel is asked for: ``rths --help`` and the tools that need
  no kernel do not pay its import (~0.7 s here).
* Kernels generated at run time (the rig plant's fused RK4 loop, one source per plant
  configuration) go through :func:`source_kernel`: the text is written once to a per-user cache
  directory under its hash, so that numba's on-disk cache (which needs a source file) works for
  them too.

A compiled kernel does not give the same bits as the numpy code it replaces: numpy's dot products go
through OpenBLAS, whose kernels sum in SIMD lanes, the compiled loops sum in index order. Both paths
are tested against each other (tests/unit/test_jit_kernels.py) to a tolerance set by the float64
rounding of the sums involved; lockstep results are reproducible bit for bit on one path.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.util
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

log = logging.getLogger(__name__)

ENV = "RTHS_JIT"
CACHE_ENV = "RTHS_CACHE_DIR"


def requested() -> bool:
    """False when the environment switches compilation off (``RTHS_JIT=0``/``off``/``no``/``false``)."""
    return os.environ.get(ENV, "1").strip().lower() not in ("0", "off", "no", "false")


@functools.lru_cache(maxsize=1)
def _numba() -> Any | None:
    if not requested():
        return None
    try:
        import numba
    except ImportError as err:  # not installed for this platform: the numpy fallback runs
        log.info("numba not available (%s): numerical kernels run as numpy code", err)
        return None
    return numba


def available() -> bool:
    """True when kernels are compiled (numba imports and ``RTHS_JIT`` does not switch it off)."""
    return _numba() is not None


def status() -> str:
    """One line for run.json and ``rths check``: which path the numerical kernels take."""
    nb = _numba()
    if nb is not None:
        return f"compiled (numba {nb.__version__})"
    return "numpy (RTHS_JIT=0)" if not requested() else "numpy (numba not installed)"


_compiled: dict[tuple[Callable, str], Callable] = {}
_off_depth = 0


@contextlib.contextmanager
def off() -> Iterator[None]:
    """Objects built inside run their numpy code (tests compare both paths in one process)."""
    global _off_depth
    _off_depth += 1
    try:
        yield
    finally:
        _off_depth -= 1


def kernel(py_func: Callable, signature: str) -> Callable | None:
    """``py_func`` compiled for ``signature`` (numba's string form), or None when compilation is off.

    Compiled once per process and signature; numba's cache makes later processes load it instead
    of compiling (the first ever call compiles, a few seconds)."""
    nb = _numba()
    if nb is None or _off_depth:
        return None
    key = (py_func, signature)
    fn = _compiled.get(key)
    if fn is None:
        fn = nb.njit(signature, cache=True, nogil=True, error_model="numpy")(py_func)
        _compiled[key] = fn
    return fn


_from_source: dict[tuple[str, str, str], Callable] = {}


def cache_dir() -> Path:
    """Per-user directory of generated kernel sources and their numba cache: ``$RTHS_CACHE_DIR``,
    else ``$XDG_CACHE_HOME/rths/kernels``, else ``~/.cache/rths/kernels``."""
    given = os.environ.get(CACHE_ENV)
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rths" / "kernels"


def source_kernel(source: str, name: str, signature: str) -> Callable | None:
    """Function ``name`` of the generated module text ``source``, compiled for ``signature``, or
    None when compilation is off (the caller then executes ``source`` itself).

    For kernels generated at run time (the rig plant's fused loop, specialised per configuration):
    numba's on-disk cache needs a source file, so the text is written once to :func:`cache_dir`
    under a name made of its SHA-256 and imported from there; numba keeps its cache beside it. One
    configuration then compiles once per machine and numba version, whichever process comes first;
    another text (another configuration, an edited generator) is another file. The file is created
    atomically (written aside, then hard-linked into place, which fails if another process was
    first) and never rewritten, since numba's cache index is keyed by the file's time stamp.
    Where the directory cannot be written the kernel is compiled without the on-disk cache."""
    nb = _numba()
    if nb is None or _off_depth:
        return None
    digest = hashlib.sha256(source.encode()).hexdigest()[:24]
    key = (digest, name, signature)
    fn = _from_source.get(key)
    if fn is not None:
        return fn
    path = None
    try:
        path = _source_file(cache_dir(), f"rths_kernel_{digest}.py", source)
    except OSError as err:
        log.warning("kernel cache %s not writable (%s): compiling without the on-disk cache",
                    cache_dir(), err)
    if path is not None:
        mod_name = path.stem
        module = sys.modules.get(mod_name)
        if module is None or getattr(module, "__file__", None) != str(path):  # another cache_dir's
            spec = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            sys.modules[mod_name] = module
        py_func = getattr(module, name)
    else:
        namespace: dict[str, Any] = {}
        exec(compile(source, f"<generated kernel {digest}>", "exec"), namespace)  # noqa: S102
        py_func = namespace[name]
    fn = nb.njit(signature, cache=path is not None, nogil=True, error_model="numpy")(py_func)
    _from_source[key] = fn
    return fn


def _source_file(directory: Path, filename: str, source: str) -> Path:
    """``directory/filename`` holding exactly ``source``, created if absent (safe when several
    processes do it at once: each writes a private file and links it into place)."""
    path = directory / filename
    try:
        if path.read_text(encoding="utf-8") == source:
            return path
        damaged = True  # same name, other text: a truncated or edited file; replace it
    except FileNotFoundError:
        damaged = False
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=".py")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(source)
            f.flush()
            os.fsync(f.fileno())
        if damaged:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:  # another process was first: its file has the same text
                pass
            except OSError:  # a file system without hard links
                if not path.exists():
                    os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
