#!/usr/bin/env python3
"""An ordinary background load (issue 11, item 5): one CPU-bound and one file-I/O-heavy process.

Both run at normal priority (SCHED_OTHER, nice 0) for ``--duration`` seconds and then stop by
themselves; the file-I/O process writes, fsyncs, reads back and deletes files in its own temporary
folder, never holding more than ``--io-mib`` MiB, and removes the folder at the end (also on
SIGTERM/SIGINT). It prints its PIDs on start and a one-line summary at the end.

    python tools/load_generator.py --duration 300 &        # beside a demo or a benchmark
    python tools/load_generator.py --duration 3 --io-mib 8  # a short check

Work: the CPU process runs a pure-Python integer loop without sleeping; the I/O process writes
1 MiB blocks with ``os.fsync`` every 4 MiB, reads each file back, then deletes it, in a loop.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

BLOCK = 1 << 20
FILE_MIB = 16
FSYNC_EVERY_MIB = 4


def _install_stop(stop):
    def handler(*_):
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def cpu_worker(deadline: float, stop, results) -> None:
    _install_stop(stop)
    n = 0
    total = 0
    while not stop.is_set() and time.monotonic() < deadline:
        for i in range(100_000):
            total += i * i
        n += 1
    results.put({"cpu_rounds": n})


def io_worker(deadline: float, stop, results, io_mib: int, parent_dir: str | None) -> None:
    _install_stop(stop)
    folder = Path(tempfile.mkdtemp(prefix="rths_load_", dir=parent_dir))
    block = os.urandom(BLOCK)
    files = max(1, io_mib // FILE_MIB)
    per_file = min(FILE_MIB, io_mib)
    written = read = 0
    try:
        k = 0
        while not stop.is_set() and time.monotonic() < deadline:
            path = folder / f"load_{k % files}.bin"
            with open(path, "wb") as fh:
                for m in range(per_file):
                    if stop.is_set() or time.monotonic() >= deadline:
                        break
                    fh.write(block)
                    written += BLOCK
                    if (m + 1) % FSYNC_EVERY_MIB == 0:
                        fh.flush()
                        os.fsync(fh.fileno())
                fh.flush()
                os.fsync(fh.fileno())
            with open(path, "rb") as fh:
                while chunk := fh.read(BLOCK):
                    read += len(chunk)
            path.unlink()
            k += 1
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        results.put({"io_dir": str(folder), "io_written_mib": written / BLOCK, "io_read_mib": read / BLOCK})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, metavar="S",
                    help="stop by itself after this many seconds (default 600)")
    ap.add_argument("--io-mib", type=int, default=64, metavar="MIB",
                    help="most data the I/O process holds on disk at once (default 64)")
    ap.add_argument("--dir", metavar="DIR", help="parent of the temporary folder (default: the system's)")
    ap.add_argument("--no-cpu", action="store_true", help="no CPU-bound process")
    ap.add_argument("--no-io", action="store_true", help="no file-I/O process")
    args = ap.parse_args(argv)
    if not 0 < args.duration <= 86400:
        ap.error(f"expected 0 < --duration <= 86400 s, got {args.duration:g}")
    if not 1 <= args.io_mib <= 4096:
        ap.error(f"expected 1 <= --io-mib <= 4096, got {args.io_mib}")
    ctx = mp.get_context("spawn")  # fresh interpreters: no state of ours, normal priority
    stop = ctx.Event()
    results = ctx.Queue()
    deadline = time.monotonic() + args.duration
    procs = []
    if not args.no_cpu:
        procs.append(("cpu", ctx.Process(target=cpu_worker, args=(deadline, stop, results), daemon=True)))
    if not args.no_io:
        procs.append(("file-io", ctx.Process(target=io_worker, daemon=True,
                                             args=(deadline, stop, results, args.io_mib, args.dir))))
    _install_stop(stop)
    for _, p in procs:
        p.start()
    print(f"load_generator: pid {os.getpid()}; " + ", ".join(f"{name} pid {p.pid}" for name, p in procs)
          + f"; {args.duration:g} s", flush=True)
    t0 = time.monotonic()
    for _, p in procs:
        while p.is_alive():
            p.join(timeout=0.2)
            if stop.is_set() or time.monotonic() > deadline + 10:  # a worker stuck in I/O: end it
                p.join(timeout=5)
                if p.is_alive():
                    p.terminate()
                    p.join(timeout=5)
    counts: dict = {}
    for _ in procs:
        try:
            counts.update(results.get(timeout=1.0))
        except queue.Empty:  # a worker that was ended did not report
            break
    print(f"load_generator: stopped after {time.monotonic() - t0:.1f} s; CPU rounds "
          f"{counts.get('cpu_rounds', 0)}, written {counts.get('io_written_mib', 0):.0f} MiB, read "
          f"{counts.get('io_read_mib', 0):.0f} MiB", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
