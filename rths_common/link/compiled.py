"""A frame codec compiled once from cantools' model of a DBC message, bit-exact to cantools.

cantools' strict ``Message.encode`` / ``decode`` build several dicts, bitstruct formats and a reversed
copy of the payload per call (~15-20 µs here). For the messages it can handle, :class:`CompiledMessage`
turns the cantools ``Message``/``Signal`` objects (start bit, length, byte order, signedness, scale,
offset, minimum, maximum, value table) into two straight-line Python functions, generated once: decode
is one ``int.from_bytes`` plus one shift and mask per signal, encode one scale, range check and shift per
signal; the E2E CRC is a table look-up (:mod:`rths_common.link.e2e_table`). The generated text holds only
integer literals and ``repr`` of signal names; every cantools number (scale, offset, bounds) is passed
as an object, so types and bits are cantools' own. ``CompiledMessage.source`` shows the code.

It handles 8-byte, non-container, non-multiplexed messages whose signals are all little-endian integers
with an identity, linear or linear-integer conversion (with or without a value table), finite and
non-zero scale, inside the frame and not overlapping. :func:`unsupported_reason` names what else it met;
the link then uses cantools for that message.

Semantics copied from cantools 45 (``conversion.py``, ``message.py``) and tested against it:

* physical -> raw: ``round(v)`` (identity), ``round((v - offset) / scale)`` (linear), and for an integer
  scale and offset ``divmod`` first so that exact multiples stay exact (linear-integer);
* strict range check: a raw value in the value table passes; otherwise ``minimum - |scale|·1e-6 <= v <=
  maximum + |scale|·1e-6``; then the raw value must fit the signal's bits;
* raw -> physical: the raw ``int`` itself (identity) or ``raw * scale + offset``.

The encoder never raises: on anything it does not accept (a missing, extra or non-numeric value, NaN,
out of range) it returns ``None`` and the caller asks cantools, which is the definition of the outcome
(the same exception, or, for an input that only looks irregular, the same bytes).
"""
from __future__ import annotations

import functools
import math
from typing import Any, Callable, Iterable, Mapping

from cantools.database.conversion import (
    BaseConversion,
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
    NamedSignalConversion,
)

from rths_common.link.e2e_table import FRAME_BYTES, profile2_crc8, profile2_tables

_KINDS = (IdentityConversion, LinearConversion, LinearIntegerConversion)
_NUMBER = (int, float)  # what cantools encodes as a number (bool included; str and others are not)
_NOT_ENCODED = (KeyError, TypeError, ValueError, OverflowError, ZeroDivisionError)


def _const(consts: dict[str, Any], name: str, value: Any) -> str:
    """Source text for a cantools number: its literal if ``repr`` gives back the same type and value
    (every finite int and float), else a name bound to the object itself in ``consts``."""
    if type(value) in (int, float) and math.isfinite(value):
        text = repr(value)
        if type(value)(text) == value:
            return text
    consts[name] = value
    return name


def plain_conversion(conversion: BaseConversion) -> BaseConversion:
    """The numeric conversion of a signal without its value table, built the way cantools builds the
    one it delegates to inside ``NamedSignalConversion``."""
    if isinstance(conversion, NamedSignalConversion):
        return BaseConversion.factory(scale=conversion.scale, offset=conversion.offset, choices=None,
                                      is_float=conversion.is_float)
    return conversion


def raw_range(sig: Any) -> tuple[int, int]:
    """The raw integers a signal's bits can hold."""
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def refusal(sig: Any, value: Any) -> str | None:
    """Why cantools' strict encoding refuses ``value`` for ``sig`` (``None``: it accepts it, or the value
    is not a number, which cantools reports itself)."""
    if value is None or not isinstance(value, _NUMBER):
        return None
    try:
        raw = sig.conversion.numeric_scaled_to_raw(value)
    except (ValueError, OverflowError, ZeroDivisionError):
        return f"signal {sig.name} = {value!r} has no raw value"
    choices = sig.conversion.choices
    if not (choices and raw in choices):
        slack = abs(sig.conversion.scale) * 1e-6
        if (sig.minimum is not None and value < sig.minimum - slack) or \
                (sig.maximum is not None and value > sig.maximum + slack):
            return f"signal {sig.name} = {value!r} is outside its DBC range [{sig.minimum}, {sig.maximum}]"
    rmin, rmax = raw_range(sig)
    if not sig.conversion.is_float and not rmin <= raw <= rmax:
        return (f"signal {sig.name} = {value!r} is raw {raw}, outside its {sig.length}-bit raw range "
                f"[{rmin}, {rmax}]")
    return None


def describe_bad_value(msg: Any, values: Mapping[str, Any]) -> str | None:
    """For an error message: the first signal whose value in ``values`` strict encoding refuses, with
    the value and the range (``None`` if no single value is to blame, e.g. a missing signal)."""
    for sig in msg.signals:
        reason = refusal(sig, values.get(sig.name))
        if reason is not None:
            return reason
    return None


def unsupported_reason(msg: Any, crc_signal: str | None = None,
                       counter_signal: str | None = None) -> str | None:
    """Why :class:`CompiledMessage` cannot compile ``msg`` (``None`` if it can)."""
    if msg.is_container:
        return "container message"
    if msg.length != FRAME_BYTES:
        return f"length {msg.length}, not {FRAME_BYTES} bytes"
    if msg.is_multiplexed():
        return "multiplexed"
    names = {sig.name for sig in msg.signals}
    missing = [n for n in (crc_signal, counter_signal) if n is not None and n not in names]
    if missing:
        return f"no E2E signal {', '.join(missing)}"
    used = 0
    for sig in msg.signals:
        conv = sig.conversion
        if sig.byte_order != "little_endian":
            return f"signal {sig.name} is {sig.byte_order}"
        if conv.is_float:
            return f"signal {sig.name} is a float"
        if type(plain_conversion(conv)) not in _KINDS:
            return f"signal {sig.name} has a {type(conv).__name__}"
        numbers = [conv.scale, conv.offset] + [b for b in (sig.minimum, sig.maximum) if b is not None]
        if conv.scale == 0 or not all(isinstance(x, _NUMBER) and math.isfinite(x) for x in numbers):
            return f"signal {sig.name} has a zero or non-finite scale, offset or bound"
        if sig.length < 1 or sig.start < 0 or sig.start + sig.length > 8 * FRAME_BYTES:
            return f"signal {sig.name} (start {sig.start}, length {sig.length}) is not inside the frame"
        bits = ((1 << sig.length) - 1) << sig.start
        if used & bits:
            return f"signal {sig.name} overlaps another signal"
        used |= bits
        if sig.name == crc_signal and refusal(sig, 0) is not None:
            return f"the E2E CRC signal {sig.name} cannot be encoded as 0"
    return None


class CompiledMessage:
    """Encoder, E2E check and range-checked decoder of one message (see the module docstring).

    Parameters
    ----------
    msg:
        The cantools message.
    data_id:
        Its AUTOSAR E2E profile 2 DataIDList (16 data IDs, indexed by the alive counter), or one data ID.
    rx_ranges:
        ``(signal, lo, hi, choices)`` per signal the receiver checks: a decoded value outside
        ``[lo, hi]``, or (with a value table) whose ``int`` is not in ``choices``, rejects the frame.
    crc_signal, counter_signal:
        The E2E signals: the CRC is encoded as 0 (it goes into byte 0 afterwards), the counter gets the
        ``counter`` argument of :meth:`encode`; every other signal comes from the ``values`` mapping.
    """

    def __init__(self, msg: Any, data_id: Any, rx_ranges: Iterable[tuple[str, float, float, Any]],
                 crc_signal: str, counter_signal: str):
        reason = unsupported_reason(msg, crc_signal, counter_signal)
        if reason is not None:
            raise ValueError(f"message {msg.name} cannot be compiled: {reason}")
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.crc = profile2_crc8(data_id)
        base, tables = profile2_tables(data_id)
        consts: dict[str, Any] = {"_from_bytes": int.from_bytes, "_NUMBER": _NUMBER,
                                  "_NOT_ENCODED": _NOT_ENCODED, "_e2e_base": base,
                                  **{f"_e2e_t{i + 1}": t for i, t in enumerate(tables)}}
        enc = _encoder_lines(msg, crc_signal, counter_signal, consts)
        dec = _decoder_lines(msg, {r[0]: r[1:] for r in rx_ranges}, consts)
        self.source = "\n".join(enc + [""] + dec) + "\n"
        exec(_compile(self.source, f"<codec compiled from DBC message {msg.name}>"), consts)
        #: ``encode(values, counter) -> bytearray | None``: the protected payload (CRC in byte 0), or
        #: ``None`` if cantools must decide (see the module docstring)
        self.encode: Callable[[Mapping[str, Any], int], bytearray | None] = consts["encode"]
        #: ``decode(data) -> dict | None``: every signal's physical value (as cantools'
        #: ``decode(scaling=True, decode_choices=False)``), or ``None`` if one is outside ``rx_ranges``;
        #: ``data`` must be 8 bytes
        self.decode: Callable[[bytes | bytearray], dict[str, int | float] | None] = consts["decode"]
        self._msg, self._crc_signal, self._counter_signal = msg, crc_signal, counter_signal
        self._rx_bounds = {r[0]: r[1:] for r in rx_ranges}
        self._consts = consts

    def value_signals(self) -> tuple[str, ...]:
        """The signals :meth:`encode` takes from its ``values`` (all but the E2E ones), in DBC order."""
        return tuple(s.name for s in self._msg.signals if s.name not in (self._crc_signal, self._counter_signal))

    def positional_encoder(self, signals: Iterable[str]) -> Callable[..., bytearray | None]:
        """``encode(counter, *values)`` with the values of ``signals`` in that order (each signal of
        :meth:`value_signals` exactly once): the bytes of :meth:`encode` without building a dict."""
        signals = tuple(signals)
        if sorted(signals) != sorted(self.value_signals()):
            raise ValueError(f"message {self.name}: expected each of {', '.join(self.value_signals())} "
                             f"once, got {', '.join(signals) or 'none'}")
        consts = dict(self._consts)
        lines = _encoder_lines(self._msg, self._crc_signal, self._counter_signal, consts, args=signals)
        exec(_compile("\n".join(lines) + "\n", f"<positional codec of DBC message {self.name}>"), consts)
        return consts["encode"]

    def tuple_decoder(self, signals: Iterable[str]) -> Callable[[bytes | bytearray], tuple | bool | None]:
        """``decode(data) -> tuple | False | None``: first the E2E CRC (``False``: not :meth:`crc_ok`),
        then the values of ``signals`` in that order, with every signal checked as :meth:`decode`
        checks it (``None`` where :meth:`decode` gives ``None``); ``data`` must be 8 bytes."""
        signals = tuple(signals)
        names = [s.name for s in self._msg.signals]
        unknown = [s for s in signals if s not in names]
        if unknown or not signals:
            raise ValueError(f"message {self.name}: expected signals of {', '.join(names)}, got "
                             f"{', '.join(signals) or 'none'}")
        consts = dict(self._consts)
        lines = _decoder_lines(self._msg, self._rx_bounds, consts, returns=signals)
        lines[1:1] = [f"    if {_CRC_EXPRESSION} != data[0]:", "        return False"]
        exec(_compile("\n".join(lines) + "\n", f"<tuple codec of DBC message {self.name}>"), consts)
        return consts["decode"]

    def crc_ok(self, data: bytes | bytearray) -> bool:
        """``check_profile2_crc(data, data_ids[data[1] & 0xF])`` for an 8-byte payload."""
        return self.crc(data) == data[0]


# profile2_crc8 of ``data``, inline (the tables of e2e_table.profile2_tables, bound per message)
_CRC_EXPRESSION = "(_e2e_base ^ " + " ^ ".join(f"_e2e_t{i}[data[{i}]]" for i in range(1, FRAME_BYTES)) + ")"


@functools.lru_cache(maxsize=256)
def _compile(source: str, filename: str) -> Any:
    """Python's compiler is most of a link's start-up time (ms per message); links made from one DBC
    share the code object (the numbers that are not literals live in each codec's own namespace)."""
    return compile(source, filename, "exec")


def _encoder_lines(msg: Any, crc_signal: str, counter_signal: str, consts: dict[str, Any],
                   args: tuple[str, ...] | None = None) -> list[str]:
    """``encode(values, counter)``, or with ``args`` (signal names) ``encode(counter, a0, a1, ...)``."""
    n_values = sum(1 for s in msg.signals if s.name not in (crc_signal, counter_signal))
    crc = next(s for s in msg.signals if s.name == crc_signal)
    crc_raw = crc.conversion.numeric_scaled_to_raw(0)  # the CRC signal is encoded as 0 (checked encodable)
    if args is None:
        out = ["def encode(values, counter):", "    try:", f"        if len(values) != {n_values}:",
               "            return None", "        get = values.get"]
    else:
        out = [f"def encode(counter{''.join(f', a{k}' for k in range(len(args)))}):", "    try:"]
    out.append(f"        w = {(crc_raw & ((1 << crc.length) - 1)) << crc.start}")
    for i, sig in enumerate(msg.signals):
        if sig.name == crc_signal:
            continue
        conv = plain_conversion(sig.conversion)
        scale, offset = _const(consts, f"_s{i}", conv.scale), _const(consts, f"_o{i}", conv.offset)
        if sig.name == counter_signal:
            src = "counter"
        else:
            src = f"get({sig.name!r})" if args is None else f"a{args.index(sig.name)}"
        out += [f"        v = {src}",
                "        if v.__class__ is not float and v.__class__ is not int"
                " and not isinstance(v, _NUMBER):",
                "            return None"]
        if isinstance(conv, IdentityConversion):
            out.append("        r = v if v.__class__ is int else round(v)")
        elif isinstance(conv, LinearConversion):
            out.append(f"        r = round((v - {offset}) / {scale})")
        else:
            out += [f"        r = v - {offset}", f"        q, m = divmod(r, {scale})",
                    f"        r = round(q if m == 0 else r / {scale})"]
        slack = abs(sig.conversion.scale) * 1e-6  # cantools' own tolerance in strict mode
        tests = []
        if sig.minimum is not None:
            tests.append(f"v < {_const(consts, f'_lo{i}', sig.minimum - slack)}")
        if sig.maximum is not None:
            tests.append(f"v > {_const(consts, f'_hi{i}', sig.maximum + slack)}")
        if tests:
            cond = " or ".join(tests)
            if sig.conversion.choices:
                consts[f"_c{i}"] = frozenset(sig.conversion.choices)
                cond = f"r not in _c{i} and ({cond})"
            out += [f"        if {cond}:", "            return None"]
        rmin, rmax = raw_range(sig)
        mask = (1 << sig.length) - 1
        bits = f"(r & {mask:#x})" if sig.is_signed else "r"
        if not _raw_always_fits(sig, conv):
            out += [f"        if not {rmin} <= r <= {rmax}:", "            return None"]
        out.append(f"        w |= {bits} << {sig.start}" if sig.start else f"        w |= {bits}")
    out += ["    except _NOT_ENCODED:", "        return None",
            f"    data = bytearray(w.to_bytes({FRAME_BYTES}, 'little'))", f"    data[0] = {_CRC_EXPRESSION}",
            "    return data"]
    return out


def _raw_always_fits(sig: Any, conv: BaseConversion) -> bool:
    """True if every value that passes the strict range test has a raw value inside the signal's bits,
    so that the encoder needs no raw check. The physical -> raw map (IEEE subtraction and division, then
    ``round``) is monotonic, so the raw values of the two extreme values that pass bound all the others;
    value-table entries pass whatever their value and must fit themselves. Where that argument needs
    exact floats (physical or raw values beyond 2**52) or a bound is missing, the check stays."""
    if sig.minimum is None or sig.maximum is None:
        return False
    slack = abs(sig.conversion.scale) * 1e-6
    ends = (sig.minimum - slack, sig.maximum + slack)
    if not all(math.isfinite(v) and abs(v) < 2 ** 52 for v in ends):
        return False
    try:
        raws = [conv.numeric_scaled_to_raw(v) for v in ends]
    except (ValueError, OverflowError, ZeroDivisionError):
        return False
    rmin, rmax = raw_range(sig)
    choices = sig.conversion.choices or {}
    return all(rmin <= r <= rmax and abs(r) < 2 ** 52 for r in raws) and \
        all(isinstance(k, int) and rmin <= k <= rmax for k in choices)


def _decoder_lines(msg: Any, bounds: Mapping[str, tuple[float, float, Any]],
                   consts: dict[str, Any], returns: tuple[str, ...] | None = None) -> list[str]:
    """``decode(data)`` returning a dict of every signal, or with ``returns`` a tuple of those."""
    out = ["def decode(data):", "    w = _from_bytes(data, 'little')"]
    for i, sig in enumerate(msg.signals):
        start_line = len(out)
        conv = plain_conversion(sig.conversion)
        mask = (1 << sig.length) - 1
        out.append(f"    v{i} = (w >> {sig.start}) & {mask:#x}" if sig.start else f"    v{i} = w & {mask:#x}")
        if sig.is_signed:
            out += [f"    if v{i} > {mask >> 1}:", f"        v{i} -= {mask + 1}"]
        if not isinstance(conv, IdentityConversion):
            scale, offset = _const(consts, f"_s{i}", conv.scale), _const(consts, f"_o{i}", conv.offset)
            out.append(f"    v{i} = v{i} * {scale} + {offset}")
        lo, hi, choices = bounds.get(sig.name, (-math.inf, math.inf, None))
        if returns is not None and sig.name not in returns and (lo, hi, choices) == (-math.inf, math.inf, None):
            del out[start_line:]  # neither returned nor checked (the E2E signals): not decoded at all
            continue
        # the values are finite (int times a finite scale), so an infinite bound is no test
        tests = []
        if lo != -math.inf:
            tests.append(f"v{i} < {_const(consts, f'_rlo{i}', lo)}")
        if hi != math.inf:
            tests.append(f"v{i} > {_const(consts, f'_rhi{i}', hi)}")
        if choices is not None:
            consts[f"_rc{i}"] = choices
            tests.append(f"v{i} not in _rc{i}" if isinstance(conv, IdentityConversion)
                         else f"int(v{i}) not in _rc{i}")
        if tests:
            out += [f"    if {' or '.join(tests)}:", "        return None"]
    if returns is None:
        out.append("    return {" + ", ".join(f"{s.name!r}: v{i}" for i, s in enumerate(msg.signals)) + "}")
    else:
        index = {s.name: i for i, s in enumerate(msg.signals)}
        out.append("    return (" + "".join(f"v{index[name]}, " for name in returns) + ")")
    return out
