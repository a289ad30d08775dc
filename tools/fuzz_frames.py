#!/usr/bin/env python3
"""Flood a CAN bus with random and malformed frames, seeded and bounded, and say what was sent.

Used by the reliability suite (tests/reliability/test_fuzz_frames.py) and by people who want to see a
controller and a rig survive a hostile bus:

    python tools/fuzz_frames.py --count 20000                         # embedded default bus (host bus here)
    python tools/fuzz_frames.py -i hub --hub-port 55001 --count 1000000 --seconds 200
    python tools/fuzz_frames.py -i socketcan -c vcan0 --mix bad_crc=1 --targets rig --rate 2000

Every frame is of one *kind*, and each kind is built so that its class at each receiving node is known
by construction (``docs/protocol.md``, "Classification of received frames"):

============== ===================================================== ======================================
kind           frame                                                 class at the receiver
============== ===================================================== ======================================
random_std     11-bit ID that the DBC does not define, 0-8 random    ``unknown_id`` (both nodes)
               bytes
random_ext     29-bit (extended) ID, any value, 0-8 random bytes     ``unknown_id`` (both)
remote         remote-request frame, any ID (protocol IDs too)       ``unknown_id`` (both)
error          error frame                                           ``unknown_id`` (both)
fd             CAN FD frame, 0-64 bytes, any ID (protocol IDs too)   ``unknown_id`` (both)
bad_crc        protocol ID, 8 bytes: a correct frame with one byte   ``crc_error`` at the receiver of that
               changed (CRC-8 detects every single-byte error)       message, ``not_for_us`` at its sender
wrong_length   protocol ID, 0-7 or 9-64 random bytes, or a DLC that  ``wrong_length`` / ``not_for_us``
               disagrees with the data (software buses carry them)
out_of_range   protocol ID, correct CRC, one signal raw value        ``out_of_range`` / ``not_for_us``
               outside its DBC min/max or value table
============== ===================================================== ======================================

No kind can be classified ``valid``: the flooder never sends a frame a receiver could use (random
bytes on a protocol ID would pass the 8-bit CRC one time in 256, so it does not send those).

``--messages A,B`` limits them to the named messages. ``--targets rig`` limits the protocol-ID kinds to
the frames the rig receives (RTHS_Command, RTHS_Control), ``controller`` to those the controller receives
(RIG_*), ``both`` (default) to all five.
Stops after ``--count`` frames or ``--seconds`` s, whichever comes first, or on SIGINT/SIGTERM, and
prints one JSON object: frames sent per kind and the expected class counts per receiving node
(``expected.RIG``, ``expected.RTHS``), which a test compares with the receivers' counters.

Pacing: ``--rate`` frames per second (default 7400, the capacity of a 1 Mbit/s bus with 8-byte frames);
frames due are sent in bursts every millisecond. ``--rate 0`` sends as fast as the bus takes them.
"""
from __future__ import annotations

import argparse
import json
import random
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import can  # noqa: E402

from rths_common.link import codec  # noqa: E402

KINDS = ("random_std", "random_ext", "remote", "error", "fd", "bad_crc", "wrong_length", "out_of_range")
PROTOCOL_KINDS = ("bad_crc", "wrong_length", "out_of_range")
DEFAULT_MIX = {"random_std": 0.55, "random_ext": 0.15, "remote": 0.05, "error": 0.02, "fd": 0.05,
               "bad_crc": 0.06, "wrong_length": 0.06, "out_of_range": 0.06}
NODES = ("RIG", "RTHS")
BUS_SPEED_FPS = 7400  # 1 Mbit/s / 135 bits per worst-case 8-byte frame (rths_common/link/wire.py)


@dataclass
class _Proto:
    """What the flooder needs to know about one protocol message."""

    name: str
    frame_id: int
    sender: str
    msg: Any
    data_ids: tuple[int, ...]
    # (signal, out-of-range raw intervals [(lo, hi), ...]) for signals that have any
    out_of_range: list[tuple[str, list[tuple[int, int]]]] = field(default_factory=list)
    baseline_raw: dict[str, int] = field(default_factory=dict)


def _raw_limits(sig) -> tuple[int, int]:
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _in_range(sig, raw: int) -> bool:
    """The receiver's rule (docs/protocol.md): DBC min/max with half an LSB of slack, value table."""
    phys = raw * float(sig.scale) + float(sig.offset)
    slack = 0.5 * abs(float(sig.scale))
    if sig.minimum is not None and phys < float(sig.minimum) - slack:
        return False
    if sig.maximum is not None and phys > float(sig.maximum) + slack:
        return False
    if sig.choices and raw not in {int(k) for k in sig.choices}:
        return False
    return True


def _bad_intervals(sig) -> list[tuple[int, int]]:
    """Raw intervals whose physical value is outside the DBC range (value-table holes are found by
    scanning small signals only)."""
    lo_raw, hi_raw = _raw_limits(sig)
    out: list[tuple[int, int]] = []
    if hi_raw - lo_raw < 4096:  # small signal: scan every raw value
        bad = [r for r in range(lo_raw, hi_raw + 1) if not _in_range(sig, r)]
        out = [(r, r) for r in bad]
        return out
    scale, offset = float(sig.scale), float(sig.offset)
    slack = 0.5 * abs(scale)
    if sig.minimum is not None and scale > 0:
        edge = int((float(sig.minimum) - slack - offset) // scale)  # largest raw that may be below
        while edge >= lo_raw and _in_range(sig, edge):
            edge -= 1
        if edge >= lo_raw:
            out.append((lo_raw, edge))
    if sig.maximum is not None and scale > 0:
        edge = int(-((-(float(sig.maximum) + slack - offset)) // scale))
        while edge <= hi_raw and _in_range(sig, edge):
            edge += 1
        if edge <= hi_raw:
            out.append((edge, hi_raw))
    return out


def protocol_table(db) -> list[_Proto]:
    table = []
    for name, sender in codec.SENDER.items():
        msg = db.get_message_by_name(name)
        p = _Proto(name, msg.frame_id, sender, msg, codec._data_ids(msg) or (0,) * 16)
        for sig in msg.signals:
            if sig.name in (codec.E2E_CRC, codec.E2E_COUNTER):
                continue
            # baseline: the in-range raw value nearest zero
            lo_raw, hi_raw = _raw_limits(sig)
            cands = sorted(range(max(lo_raw, -64), min(hi_raw, 64) + 1), key=abs)
            p.baseline_raw[sig.name] = next(r for r in cands if _in_range(sig, r))
            bad = _bad_intervals(sig)
            if bad:
                p.out_of_range.append((sig.name, bad))
        table.append(p)
    return table


class Fuzzer:
    """Builds frames of the given kinds with a seeded random source, and keeps the tally."""

    def __init__(self, db, *, seed: int = 0, mix: dict[str, float] | None = None, targets: str = "both",
                 messages: tuple[str, ...] | None = None):
        self.rng = random.Random(seed)
        mix = dict(DEFAULT_MIX if mix is None else mix)
        unknown = set(mix) - set(KINDS)
        if unknown:
            raise ValueError(f"unknown kind(s) {', '.join(sorted(unknown))}; allowed: {', '.join(KINDS)}")
        if targets not in ("both", "rig", "controller"):
            raise ValueError(f"expected targets both, rig or controller, got {targets!r}")
        self.kinds = [k for k in KINDS if mix.get(k, 0) > 0]
        if not self.kinds:
            raise ValueError("the mix gives no kind a positive weight")
        self.weights = [mix[k] for k in self.kinds]
        table = protocol_table(db)
        receiver = {"rig": "RIG", "controller": "RTHS"}.get(targets)
        self.proto = [p for p in table if (receiver is None or p.sender != receiver)
                      and (messages is None or p.name in messages)]
        if not self.proto and any(k in PROTOCOL_KINDS for k in self.kinds):
            raise ValueError(f"no protocol message left for the malformed kinds (targets {targets}, "
                             f"messages {messages})")
        self.proto_ids = frozenset(p.frame_id for p in table)
        self.sent = {k: 0 for k in KINDS}
        self.expected = {n: {c: 0 for c in codec.FRAME_CLASSES} for n in NODES}
        self._pending: tuple[str, _Proto | None, str] | None = None

    def _random_std_id(self) -> int:
        while True:
            fid = self.rng.randrange(0x800)
            if fid not in self.proto_ids:
                return fid

    def _any_id(self) -> int:
        return self.rng.choice(sorted(self.proto_ids)) if self.rng.random() < 0.3 else self.rng.randrange(0x800)

    def _bytes(self, n: int) -> bytes:
        return bytes(self.rng.getrandbits(8) for _ in range(n))

    def _count(self, kind: str, proto: _Proto | None, cls: str) -> None:
        self._pending = (kind, proto, cls)

    def commit(self) -> None:
        """Tally the frame last built by :meth:`next_frame` (call once the bus has taken it)."""
        kind, proto, cls = self._pending
        self.sent[kind] += 1
        for node in NODES:
            self.expected[node][codec.NOT_FOR_US if proto is not None and proto.sender == node else cls] += 1

    def _valid_payload(self, p: _Proto, raw: dict[str, int]) -> bytes:
        data = dict(raw)
        data[codec.E2E_CRC] = 0
        data[codec.E2E_COUNTER] = self.rng.randrange(16)
        payload = p.msg.encode(data, scaling=False, strict=False, padding=False)
        return bytes(codec.apply_e2e(payload, p.data_ids))

    def next_frame(self) -> can.Message:
        kind = self.rng.choices(self.kinds, self.weights)[0]
        rng = self.rng
        if kind in PROTOCOL_KINDS:
            p = rng.choice(self.proto)
            if kind == "bad_crc":
                data = bytearray(self._valid_payload(p, p.baseline_raw))
                data[rng.randrange(8)] ^= rng.randrange(1, 256)
                msg = can.Message(arbitration_id=p.frame_id, data=bytes(data), is_extended_id=False)
                self._count(kind, p, codec.CRC_ERROR)
            elif kind == "wrong_length":
                choice = rng.randrange(3)
                if choice == 0:
                    msg = can.Message(arbitration_id=p.frame_id, data=self._bytes(rng.randrange(8)),
                                      is_extended_id=False)
                elif choice == 1:  # more than 8 bytes on a classical frame: only software buses
                    msg = can.Message(arbitration_id=p.frame_id, data=self._bytes(rng.randrange(9, 65)),
                                      is_extended_id=False, check=False)
                else:  # 8 correct bytes, but a DLC that disagrees
                    msg = can.Message(arbitration_id=p.frame_id, data=self._valid_payload(p, p.baseline_raw),
                                      is_extended_id=False, dlc=rng.choice((0, 1, 7, 9, 15)), check=False)
                self._count(kind, p, codec.WRONG_LENGTH)
            else:
                if not p.out_of_range:  # no signal of this message can be out of range: a bad CRC instead
                    return self.next_frame()
                raw = dict(p.baseline_raw)
                sig, intervals = rng.choice(p.out_of_range)
                lo, hi = rng.choice(intervals)
                raw[sig] = rng.randint(lo, hi)
                msg = can.Message(arbitration_id=p.frame_id, data=self._valid_payload(p, raw),
                                  is_extended_id=False)
                self._count(kind, p, codec.OUT_OF_RANGE)
            return msg
        if kind == "random_std":
            msg = can.Message(arbitration_id=self._random_std_id(), data=self._bytes(rng.randrange(9)),
                              is_extended_id=False)
        elif kind == "random_ext":
            msg = can.Message(arbitration_id=rng.randrange(1 << 29), data=self._bytes(rng.randrange(9)),
                              is_extended_id=True)
        elif kind == "remote":
            msg = can.Message(arbitration_id=self._any_id(), is_remote_frame=True, dlc=rng.randrange(9),
                              is_extended_id=False)
        elif kind == "error":
            msg = can.Message(arbitration_id=self._any_id(), is_error_frame=True, data=self._bytes(8),
                              is_extended_id=False, check=False)
        else:  # fd
            n = rng.choice((0, 1, 8, 12, 16, 20, 24, 32, 48, 64))
            msg = can.Message(arbitration_id=self._any_id(), data=self._bytes(n), is_fd=True,
                              is_extended_id=False)
        self._count(kind, None, codec.UNKNOWN_ID)
        return msg


def flood(bus: can.BusABC, fuzzer: Fuzzer, *, count: int, seconds: float, rate_fps: float,
          stop: threading.Event | None = None) -> dict[str, Any]:
    """Send up to ``count`` frames within ``seconds`` at ``rate_fps`` (0: as fast as possible)."""
    stop = stop or threading.Event()
    t0 = time.perf_counter()
    end = t0 + seconds
    sent = errors = 0
    while sent < count and not stop.is_set():
        now = time.perf_counter()
        if now >= end:
            break
        due = count if rate_fps <= 0 else min(count, int((now - t0) * rate_fps) + 1)
        if due <= sent:
            time.sleep(min(0.001, max(0.0, (sent + 1) / rate_fps - (now - t0))))
            continue
        for _ in range(min(due - sent, 64)):
            msg = fuzzer.next_frame()
            try:
                bus.send(msg)
            except (can.CanError, OSError, ValueError, TypeError) as err:  # refused: not tallied
                errors += 1
                if errors <= 3:
                    print(f"fuzz_frames: send failed: {err}", file=sys.stderr)
                continue
            fuzzer.commit()
            sent += 1
    elapsed = time.perf_counter() - t0
    return {"sent_total": sent, "send_errors": errors, "elapsed_s": elapsed,
            "rate_fps": sent / elapsed if elapsed > 0 else None, "sent_by_kind": dict(fuzzer.sent),
            "expected": {n: dict(v) for n, v in fuzzer.expected.items()}}


def _parse_mix(text: str | None) -> dict[str, float] | None:
    if not text:
        return None
    out = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        out[key.strip()] = float(value)
    return out


def main(argv: list[str] | None = None) -> int:
    from rths_common import cliutil
    from rths_common.errors import RthsError
    from rths_common.link import bus as busmod

    parser = argparse.ArgumentParser(prog="fuzz_frames.py", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    cliutil.add_bus_arguments(parser)
    parser.add_argument("--count", type=int, default=20_000, help="frames to send (default 20000)")
    parser.add_argument("--seconds", type=float, default=60.0, help="stop after this long (default 60)")
    parser.add_argument("--rate", type=float, default=BUS_SPEED_FPS,
                        help=f"frames per second (default {BUS_SPEED_FPS}: 1 Mbit/s bus speed; 0: unpaced)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mix", metavar="KIND=W,...",
                        help=f"weights per kind (default {','.join(f'{k}={v:g}' for k, v in DEFAULT_MIX.items())})")
    parser.add_argument("--targets", choices=("both", "rig", "controller"), default="both",
                        help="which node's protocol frames the malformed kinds imitate")
    parser.add_argument("--messages", metavar="NAME,...",
                        help="limit the malformed kinds to these messages (e.g. RTHS_Control,RIG_Status)")
    parser.add_argument("--dbc", metavar="FILE.dbc")
    parser.add_argument("--delay", type=float, default=0.0, help="wait this long after connecting")
    args = parser.parse_args(argv)
    if args.count < 0 or not args.seconds > 0:
        parser.error("expected --count >= 0 and --seconds > 0")
    try:
        fuzzer = Fuzzer(codec.load_database(args.dbc), seed=args.seed, mix=_parse_mix(args.mix),
                        targets=args.targets,
                        messages=tuple(args.messages.split(",")) if args.messages else None)
        bus = busmod.open_bus(cliutil.bus_spec_from_args(args))
    except (RthsError, ValueError) as err:
        print(f"fuzz_frames: error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print("fuzz_frames: ready", file=sys.stderr, flush=True)
    try:
        if args.delay > 0:
            stop.wait(args.delay)
        result = flood(bus, fuzzer, count=args.count, seconds=args.seconds, rate_fps=args.rate, stop=stop)
    finally:
        bus.shutdown()
    result["seed"] = args.seed
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
