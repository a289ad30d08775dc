"""Run-folder records packed with struct are the bytes numpy's assignment writes."""
from __future__ import annotations

import math
import random

import numpy as np

from controller.runtime.telemetry import BASE_COLUMNS, FRAME_DTYPE, ChunkWriter, RunFolder, read_frames, telemetry_dtype


def _numpy_bytes(dtype: np.dtype, rows: list[tuple]) -> bytes:
    ref = np.zeros(len(rows), dtype=dtype)
    with np.errstate(all="ignore"):
        for i, r in enumerate(rows):
            ref[i] = r
    return ref.tobytes()


def test_telemetry_rows_packed_by_struct_equal_numpy_assignment(tmp_path):
    dtype = telemetry_dtype([f"law_{i}" for i in range(7)] + [f"comp_{i}" for i in range(12)])
    w = ChunkWriter(tmp_path / "t.bin", dtype, chunk=64)
    assert w._packer is not None  # the fast path is the one in use for the telemetry schema
    rng = random.Random(3)
    specials = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e-46, 3.4028235e38, 1e39, -1e300]
    rows = []
    for k in range(300):
        floats = [rng.choice(specials) if rng.random() < 0.2 else rng.uniform(-1e4, 1e4) * 10 ** rng.randint(-40, 30)
                  for _ in range(len(dtype.names))]
        row = [k, k * 1e-3, rng.randrange(7), *floats[3:8], floats[8], rng.random() < 0.5, floats[10],
               floats[11], rng.choice([-1, 0, 1, 2, 3]), floats[13], *floats[len(BASE_COLUMNS):]]
        rows.append(tuple(row))
        with np.errstate(all="ignore"):  # f4 beyond float32 (1e39, -1e300) goes through numpy: inf
            w.append(tuple(row))
    w.close()
    assert (tmp_path / "t.bin").read_bytes() == _numpy_bytes(dtype, rows)


def test_frame_records_equal_numpy_assignment(tmp_path):
    class Msg:
        def __init__(self, arb, data):
            self.arbitration_id, self.data = arb, data

    run = RunFolder(tmp_path / "run", [], chunk_cycles=4)  # frame chunk 256: several flushes
    rng = random.Random(5)
    want = []
    for k in range(700):
        data = bytearray(rng.randrange(256) for _ in range(rng.choice([0, 3, 8, 12])))
        # python-can keeps data as a bytearray; a caller may set bytes, a list or a view
        kind = rng.choice([bytearray, bytearray, bytes, list, memoryview])
        msg = Msg(rng.choice([0x100, 0x180, 0x7FF]), kind(data))
        t, rx = k * 1e-4 + rng.random() * 1e-5, rng.random() < 0.5
        run.frame(t, msg, rx=rx)
        d = bytes(data[:8])
        want.append((t, msg.arbitration_id, len(d), rx, tuple(d + bytes(8 - len(d)))))
    run.close()
    got = read_frames(tmp_path / "run")
    assert got.tobytes() == _numpy_bytes(FRAME_DTYPE, want)
