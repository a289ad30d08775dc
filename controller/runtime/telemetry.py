"""The run folder, written as the test goes so that a killed or aborted test leaves readable data.

Layout of a run folder::

    config.toml          the resolved test configuration (CLI > environment > file > defaults)
    run.json             what ran: bus, rig, realtime setup, versions, start time
    telemetry.bin        per-cycle records, raw little-endian, appended in chunks (one per second)
    telemetry.schema.json  the numpy dtype of one record (so the .bin is readable without this code)
    frames.bin           every CAN frame sent and received (raw, appended with the telemetry chunks)
    can.blf | can.asc    the same frames through python-can's Logger (written at the end, or by
                         ``rths report`` from frames.bin after a crash)
    events.jsonl         state changes, indications, faults (one JSON object per line, flushed)
    metrics.json         J1..J3 (J1..J9 for hybrid tests), timing, frame counters, faults, final state
    plots/*.png, report.html

The hot path only copies numbers into a preallocated chunk; a full chunk is written with one
``write`` of its bytes and flushed, which takes microseconds. A reader truncates a partial last record.
"""
from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from rths_common.errors import OutputError
from rths_common.jsonsafe import sanitize

TELEMETRY_BIN = "telemetry.bin"
TELEMETRY_SCHEMA = "telemetry.schema.json"
FRAMES_BIN = "frames.bin"
EVENTS = "events.jsonl"

# Fixed columns; compensator and control-law diagnostics are appended per run (their keys are fixed
# per class, so the schema is fixed for the run).
BASE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("cycle", "<i8"), ("t_s", "<f8"), ("state", "<i1"), ("target_m", "<f8"), ("command_m", "<f8"),
    ("measured_m", "<f8"), ("force_n", "<f8"), ("valve_v", "<f8"), ("feedback_age_s", "<f8"),
    ("feedback_new", "<i1"), ("period_us", "<f4"), ("lateness_us", "<f4"), ("rig_state", "<i1"),
    ("compute_us", "<f4"),
)
FRAME_DTYPE = np.dtype([("t_s", "<f8"), ("id", "<u4"), ("dlc", "u1"), ("rx", "u1"), ("data", "u1", (8,))])
_FRAME_STRUCT = struct.Struct("<dIBB8s")
_FRAME_SIZE = _FRAME_STRUCT.size


def telemetry_dtype(extra: Iterable[str]) -> np.dtype:
    return np.dtype(list(BASE_COLUMNS) + [(name, "<f8") for name in extra])


# struct codes of the numpy field types used in records (little-endian, no padding: numpy's packed
# structured layout); a dtype with another field type is filled through numpy only.
_STRUCT_CODES = {"<i8": "q", "<f8": "d", "|i1": "b", "<f4": "f", "<u4": "I", "|u1": "B"}


def record_struct(dtype: np.dtype) -> struct.Struct | None:
    """The :class:`struct.Struct` that packs one record of ``dtype`` from a flat tuple, or ``None``
    where a field has no struct code (a sub-array, another type)."""
    codes = []
    for name in dtype.names:
        field_type = dtype.fields[name][0]
        if field_type.subdtype is not None or field_type.str not in _STRUCT_CODES:
            return None
        codes.append(_STRUCT_CODES[field_type.str])
    packer = struct.Struct("<" + "".join(codes))
    return packer if packer.size == dtype.itemsize else None


class ChunkWriter:
    """Preallocated chunk of records, appended to a raw file when full (and on close)."""

    def __init__(self, path: Path, dtype: np.dtype, chunk: int):
        self.dtype = dtype
        self.buf = np.zeros(chunk, dtype=dtype)
        self.size = chunk  # records per chunk
        self.n = 0
        self.total = 0
        self._fh = open(path, "ab", buffering=0)
        self.error: OSError | None = None  # the first write that failed (the run goes on, see flush)
        self.lost = 0                      # records not written because of it
        self._packer = record_struct(dtype)
        self._raw = memoryview(self.buf).cast("B")

    def row(self) -> np.void:
        """The next record to fill in place (flushes first if the chunk is full)."""
        if self.n == len(self.buf):
            self.flush()
        r = self.buf[self.n]
        self.n += 1
        return r

    def append(self, values: tuple) -> None:
        """Append one record given as a flat tuple in column order.

        Packed with :mod:`struct` into the chunk's bytes (the same bytes as numpy's assignment, about
        half its cost); a value struct refuses (a float32 beyond its range, an int8 beyond ±127) goes
        through numpy's assignment, which decides as before."""
        if self.n == self.size:
            self.flush()
        packer = self._packer
        if packer is None:
            self.buf[self.n] = values
        else:
            try:
                packer.pack_into(self._raw, self.n * packer.size, *values)
            except (struct.error, OverflowError, TypeError):
                self.buf[self.n] = values
        self.n += 1

    def flush(self) -> None:
        """Append the chunk to the file. A write that fails (disk full, I/O error) never raises here:
        the loop must be able to ramp out. The error is kept (:attr:`error`), the file keeps what was
        written before it, and later records are counted in :attr:`lost` instead of written."""
        if self.n:
            if self.error is None:
                try:
                    self._fh.write(self.buf[: self.n].tobytes())
                    self.total += self.n
                except OSError as err:
                    self.error = err
                    self.lost += self.n
            else:
                self.lost += self.n
            self.n = 0

    def close(self) -> None:
        self.flush()
        try:
            self._fh.close()
        except OSError as err:
            self.error = self.error or err


class RunFolder:
    """Creates and fills one run folder (see the module docstring)."""

    def __init__(self, path: Path, extra_columns: Sequence[str], chunk_cycles: int):
        self.path = Path(path)
        self.dtype = telemetry_dtype(extra_columns)
        try:  # before anything moves: a folder that cannot be written is an error, not a traceback
            self.path.mkdir(parents=True, exist_ok=True)
            (self.path / "plots").mkdir(exist_ok=True)
            (self.path / TELEMETRY_SCHEMA).write_text(json.dumps(
                {"descr": [(n, self.dtype.fields[n][0].str) for n in self.dtype.names],
                 "itemsize": self.dtype.itemsize, "byteorder": "little"}, indent=1))
            self.telemetry = ChunkWriter(self.path / TELEMETRY_BIN, self.dtype, chunk_cycles)
            self.frames = ChunkWriter(self.path / FRAMES_BIN, FRAME_DTYPE, max(256, chunk_cycles * 4))
            self._events = open(self.path / EVENTS, "a", buffering=1)
        except OSError as err:
            raise OutputError(f"cannot create the run folder {self.path}: {err.strerror or err}") from err
        self._events_error: OSError | None = None
        self._t0 = time.time()

    @property
    def write_error(self) -> OSError | None:
        """The first write to the run folder that failed during the run (None: all written)."""
        return self.telemetry.error or self.frames.error or self._events_error

    def write_text(self, name: str, text: str) -> None:
        (self.path / name).write_text(text)

    def write_json(self, name: str, data: Any) -> None:
        tmp = self.path / (name + ".tmp")
        tmp.write_text(json.dumps(sanitize(data), indent=2))
        tmp.replace(self.path / name)  # atomic: a reader never sees half a file

    def event(self, kind: str, **fields: Any) -> None:
        rec = {"wall_time": round(time.time(), 6), "kind": kind, **fields}
        if self._events_error is None:
            try:
                self._events.write(json.dumps(sanitize(rec)) + "\n")
            except OSError as err:  # as ChunkWriter.flush: kept, never raised mid-run
                self._events_error = err

    def frame(self, t_s: float, msg, rx: bool) -> None:
        data = msg.data
        n = len(data)
        frames = self.frames
        if frames.n == frames.size:
            frames.flush()
        # FRAME_DTYPE's bytes: t_s, id, dlc, rx, 8 data bytes (the "8s" code pads with zeros or cuts;
        # it takes bytes and bytearray as they are, anything else as bytes of its first 8 items)
        try:
            _FRAME_STRUCT.pack_into(frames._raw, frames.n * _FRAME_SIZE, t_s, msg.arbitration_id,
                                    n if n < 8 else 8, 1 if rx else 0, data)
        except struct.error:
            data = bytes(data[:8])
            _FRAME_STRUCT.pack_into(frames._raw, frames.n * _FRAME_SIZE, t_s, msg.arbitration_id,
                                    len(data), 1 if rx else 0, data)
        frames.n += 1

    def flush(self) -> None:
        self.telemetry.flush()
        self.frames.flush()

    def close(self) -> None:
        self.telemetry.close()
        self.frames.close()
        try:
            self._events.close()
        except OSError as err:
            self._events_error = self._events_error or err


def read_schema(run_dir: Path) -> np.dtype:
    spec = json.loads((Path(run_dir) / TELEMETRY_SCHEMA).read_text())
    return np.dtype([(name, fmt) for name, fmt in spec["descr"]])


def read_telemetry(run_dir: Path) -> np.ndarray:
    """All complete records of a run folder (a partial trailing record is dropped)."""
    run_dir = Path(run_dir)
    dtype = read_schema(run_dir)
    raw = (run_dir / TELEMETRY_BIN).read_bytes()
    n = len(raw) // dtype.itemsize
    return np.frombuffer(raw[: n * dtype.itemsize], dtype=dtype)


def read_frames(run_dir: Path) -> np.ndarray:
    raw = (Path(run_dir) / FRAMES_BIN).read_bytes()
    n = len(raw) // FRAME_DTYPE.itemsize
    return np.frombuffer(raw[: n * FRAME_DTYPE.itemsize], dtype=FRAME_DTYPE)


def read_events(run_dir: Path) -> list[dict[str, Any]]:
    out = []
    path = Path(run_dir) / EVENTS
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by a kill
            break
    return out


def fault_events(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The events that are faults: the controller entering ABORT and the rig reporting FAULT.

    The loop writes state changes as kind ``state`` and rig state changes as kind ``rig_state``; a
    fault is one of those with state ABORT or rig_state FAULT (metrics.json and the report of a
    killed run both select them here)."""
    return [e for e in events if e.get("kind") in ("state", "rig_state")
            and (e.get("state") == "ABORT" or e.get("rig_state") == "FAULT")]


def export_can_log(run_dir: Path, fmt: str = "blf", start_wall_time: float | None = None) -> Path | None:
    """Write frames.bin through python-can's Logger as can.blf or can.asc."""
    import can

    if fmt == "none":
        return None
    frames = read_frames(run_dir)
    out = Path(run_dir) / f"can.{fmt}"
    t0 = start_wall_time if start_wall_time is not None else 0.0
    with can.Logger(str(out)) as logger:
        for f in frames:
            n = int(f["dlc"])
            logger.on_message_received(can.Message(
                timestamp=t0 + float(f["t_s"]), arbitration_id=int(f["id"]), is_extended_id=False,
                data=bytes(f["data"][:n]), is_rx=bool(f["rx"]), channel=0))
    return out
