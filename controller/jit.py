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

A compiled kernel does not give the same bits as the numpy code it replaces: numpy's dot products go
through OpenBLAS, whose kernels sum in SIMD lanes, the compiled loops sum in index order. Both paths
are tested against each other (tests/unit/test_jit_kernels.py) to a tolerance set by the float64
rounding of the sums involved; lockstep results are reproducible bit for bit on one path.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os
from typing import Any, Callable, Iterator

log = logging.getLogger(__name__)

ENV = "RTHS_JIT"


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
