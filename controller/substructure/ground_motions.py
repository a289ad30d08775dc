"""Ground-motion records: the vendored El Centro 1940 NS record, PEER ``.AT2`` and two-column files.

Parsing works on lines of text (:func:`parse_at2`, :func:`parse_two_column`) and is kept apart from
opening files (:func:`read_at2`, :func:`read_two_column`, :func:`load_motion`), so the parsers are
tested on strings. Everything else here (transforms, resampling, summary) is pure arithmetic.

A :class:`GroundMotion` holds uniformly sampled ground acceleration in m/s² (1 g = 9.80665 m/s²).
A record whose first sample is at ``start_s > 0`` is taken to be at rest at ``t = 0``
(acceleration 0), as the El Centro digitization states ("the first value is at 0.02 s and the
acceleration at t = 0 is zero"); :func:`resample` fills ``[0, start_s]`` by linear interpolation
from that zero.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Iterable

import numpy as np

from rths_common.errors import RecordError

__all__ = ["G_M_PER_S2", "GroundMotion", "parse_at2", "parse_two_column", "read_at2",
           "read_two_column", "load_motion", "transform", "resample", "summary", "ELCENTRO"]

#: Standard gravity (m/s²) used to convert records given in g.
G_M_PER_S2 = 9.80665
#: Name of the vendored record for :func:`load_motion`.
ELCENTRO = "elcentro"
_ELCENTRO_FILE = "elcentro_ns_1940.csv"
_UNITS = {"g": G_M_PER_S2, "m/s2": 1.0, "m/s^2": 1.0, "cm/s2": 0.01, "cm/s^2": 0.01}
# relative tolerance on each time step of a two-column file (files print times with few digits)
_DT_RTOL = 1e-3


@dataclass(frozen=True, eq=False)
class GroundMotion:
    """Uniformly sampled ground acceleration.

    Attributes
    ----------
    acc_m_per_s2:
        Samples (m/s²), read-only; sample k is at ``start_s + k·dt_s``.
    dt_s:
        Sampling interval.
    start_s:
        Time of the first sample (the record is at rest at ``t = 0``).
    name, source:
        A short name and where the data came from (a file path or ``package:...``).
    """

    acc_m_per_s2: np.ndarray
    dt_s: float
    start_s: float = 0.0
    name: str = ""
    source: str = ""
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        acc = np.array(self.acc_m_per_s2, dtype=float).reshape(-1)
        if acc.size == 0:
            raise RecordError(f"{self.source or self.name}: no samples")
        if not np.all(np.isfinite(acc)):
            raise RecordError(f"{self.source or self.name}: non-finite sample at index "
                              f"{int(np.flatnonzero(~np.isfinite(acc))[0])}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise RecordError(f"{self.source or self.name}: expected dt_s > 0, got {self.dt_s!r}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise RecordError(f"{self.source or self.name}: expected start_s >= 0, got {self.start_s!r}")
        acc.setflags(write=False)
        object.__setattr__(self, "acc_m_per_s2", acc)
        object.__setattr__(self, "dt_s", float(self.dt_s))
        object.__setattr__(self, "start_s", float(self.start_s))

    @property
    def n_points(self) -> int:
        return int(self.acc_m_per_s2.size)

    @property
    def time_s(self) -> np.ndarray:
        """Sample times ``start_s + k·dt_s``."""
        return self.start_s + self.dt_s * np.arange(self.n_points)

    @property
    def duration_s(self) -> float:
        """Time of the last sample (the record spans ``[0, duration_s]``)."""
        return self.start_s + self.dt_s * (self.n_points - 1)

    @property
    def pga_m_per_s2(self) -> float:
        return float(np.abs(self.acc_m_per_s2).max())


# --------------------------------------------------------------------------------- parsing

def _unit_factor(units: str, source: str) -> float:
    try:
        return _UNITS[units.lower().replace(" ", "")]
    except KeyError:
        allowed = ", ".join(sorted(_UNITS))
        raise RecordError(f"{source}: expected units one of {allowed}, got {units!r}") from None


def _float(token: str, source: str, line_no: int) -> float:
    try:
        value = float(token.replace("D", "E").replace("d", "e"))
    except ValueError:
        raise RecordError(f"{source}, line {line_no}: expected a number, got {token!r}") from None
    if not math.isfinite(value):
        raise RecordError(f"{source}, line {line_no}: expected a finite number, got {token!r}")
    return value


_NPTS_DT = re.compile(r"NPTS\s*=\s*(\d+)\s*,?\s*DT\s*=\s*([-+0-9.EeDd]+)", re.IGNORECASE)
_OLD_NPTS_DT = re.compile(r"^\s*(\d+)\s+([-+0-9.EeDd]+)\s+NPTS", re.IGNORECASE)


def parse_at2(lines: Iterable[str], *, source: str = "<AT2>", name: str | None = None) -> GroundMotion:
    """Parse a PEER NGA(-West2) ``.AT2`` acceleration record (values in g).

    The format: four header lines (title; event, date, station, component; ``ACCELERATION TIME
    SERIES IN UNITS OF G``; ``NPTS=  5372, DT=   .0100 SEC``), then the samples, several per line.
    The older ``5372  0.0100  NPTS, DT`` fourth line is accepted too.

    Raises
    ------
    RecordError
        Missing or malformed header, units other than g, an unparseable or non-finite value, or a
        sample count different from NPTS; the message names ``source`` and the line number.
    """
    lines = list(lines)
    if len(lines) < 4:
        raise RecordError(f"{source}, line {len(lines)}: expected 4 header lines (PEER .AT2), "
                          f"got {len(lines)} lines")
    if not re.search(r"UNITS\s+OF\s+G\b", lines[2], re.IGNORECASE):
        raise RecordError(f"{source}, line 3: expected 'UNITS OF G' (acceleration in g), "
                          f"got {lines[2].strip()!r}")
    m = _NPTS_DT.search(lines[3]) or _OLD_NPTS_DT.search(lines[3])
    if not m:
        raise RecordError(f"{source}, line 4: expected 'NPTS= <n>, DT= <s> SEC', "
                          f"got {lines[3].strip()!r}")
    npts = int(m.group(1))
    dt_s = _float(m.group(2), source, 4)
    if npts <= 0 or dt_s <= 0:
        raise RecordError(f"{source}, line 4: expected NPTS > 0 and DT > 0, got {npts}, {dt_s}")
    values = np.empty(npts)
    count = 0
    last_line = 4
    for line_no, line in enumerate(lines[4:], start=5):
        tokens = line.split()
        if not tokens:
            continue
        last_line = line_no
        for tok in tokens:
            if count >= npts:
                raise RecordError(f"{source}, line {line_no}: more values than NPTS = {npts}")
            values[count] = _float(tok, source, line_no)
            count += 1
    if count != npts:
        raise RecordError(f"{source}, line {last_line}: expected NPTS = {npts} values, got {count}")
    title = lines[1].strip()
    with np.errstate(over="ignore"):  # a value beyond 1.8e308/9.81 becomes inf: GroundMotion names it
        acc = values * G_M_PER_S2
    return GroundMotion(acc, dt_s, start_s=0.0,
                        name=name if name is not None else title, source=source)


def parse_two_column(lines: Iterable[str], *, units: str = "g", source: str = "<two-column>",
                     name: str = "") -> GroundMotion:
    """Parse a two-column record: time (s) and acceleration (``units``: g, m/s2 or cm/s2).

    Columns are separated by whitespace, a comma or a semicolon. ``#`` starts a comment; blank
    lines are skipped; one header line (no number in it) is allowed before the first data line.
    The time must start at ``>= 0``, increase, and be uniform: every step within 0.1 % of the
    median step; ``dt_s`` is then the mean step (first to last time over the count).

    Raises
    ------
    RecordError
        Unparseable line, wrong column count, NaN/inf, non-monotonic or non-uniform time; the
        message names ``source`` and the line number.
    """
    factor = _unit_factor(units, source)
    times: list[float] = []
    accs: list[float] = []
    line_nos: list[int] = []
    header_allowed = True
    for line_no, raw in enumerate(lines, start=1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        tokens = [t for t in re.split(r"[\s,;]+", text) if t]
        if header_allowed and not any(re.search(r"\d", t) and _is_number(t) for t in tokens):
            header_allowed = False
            continue
        header_allowed = False
        if len(tokens) != 2:
            raise RecordError(f"{source}, line {line_no}: expected 2 columns (time, acceleration), "
                              f"got {len(tokens)}: {text!r}")
        t = _float(tokens[0], source, line_no)
        a = _float(tokens[1], source, line_no)
        if times and not t > times[-1]:
            raise RecordError(f"{source}, line {line_no}: time must increase, got {t!r} after "
                              f"{times[-1]!r}")
        times.append(t)
        accs.append(a)
        line_nos.append(line_no)
    if len(times) < 2:
        raise RecordError(f"{source}: expected at least 2 data lines, got {len(times)}")
    t_arr = np.asarray(times)
    if t_arr[0] < 0:
        raise RecordError(f"{source}, line {line_nos[0]}: expected time >= 0, got {t_arr[0]!r}")
    steps = np.diff(t_arr)
    typical = float(np.median(steps))
    bad = np.flatnonzero(np.abs(steps - typical) > _DT_RTOL * typical)
    if bad.size:
        i = int(bad[0])
        raise RecordError(f"{source}, line {line_nos[i + 1]}: non-uniform time step: expected "
                          f"{typical:.6g} s, got {steps[i]:.6g} s")
    dt_s = (t_arr[-1] - t_arr[0]) / (t_arr.size - 1)
    with np.errstate(over="ignore"):  # an overflow becomes inf, which GroundMotion reports by index
        acc = np.asarray(accs) * factor
    return GroundMotion(acc, dt_s, start_s=float(t_arr[0]), name=name,
                        source=source)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------------- files

def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8", errors="strict").splitlines()
    except FileNotFoundError as err:
        raise RecordError(f"{path}: file not found") from err
    except IsADirectoryError as err:
        raise RecordError(f"{path}: is a directory, expected a record file") from err
    except UnicodeDecodeError as err:
        raise RecordError(f"{path}: not a text file ({err})") from err
    except OSError as err:
        raise RecordError(f"{path}: cannot read ({err})") from err


def read_at2(path: str | Path) -> GroundMotion:
    """Read a PEER ``.AT2`` file (see :func:`parse_at2`)."""
    path = Path(path)
    return parse_at2(_read_lines(path), source=str(path), name=path.stem)


def read_two_column(path: str | Path, *, units: str = "g") -> GroundMotion:
    """Read a two-column time/acceleration file (see :func:`parse_two_column`)."""
    path = Path(path)
    return parse_two_column(_read_lines(path), units=units, source=str(path), name=path.stem)


def _elcentro() -> GroundMotion:
    ref = resources.files("controller.substructure").joinpath("data", _ELCENTRO_FILE)
    lines = ref.read_text(encoding="utf-8").splitlines()
    motion = parse_two_column(lines, units="g", source=f"package:controller/substructure/data/{_ELCENTRO_FILE}",
                              name="El Centro 1940 NS")
    return motion


def load_motion(spec: str | Path = ELCENTRO, *, units: str = "g", scale: float = 1.0,
                time_scale: float = 1.0, pad_s: float = 0.0, dt_s: float | None = None) -> GroundMotion:
    """A ground motion by name or path, with the usual options applied.

    Parameters
    ----------
    spec:
        ``"elcentro"`` (the vendored 1940 El Centro NS record), a ``.AT2`` path, or a two-column
        file path.
    units:
        Units of a two-column file's acceleration column (``g``, ``m/s2``, ``cm/s2``).
    scale, time_scale, pad_s:
        See :func:`transform`.
    dt_s:
        If given, :func:`resample` to this step.
    """
    if str(spec).lower() == ELCENTRO:
        motion = _elcentro()
    else:
        path = Path(spec)
        motion = read_at2(path) if path.suffix.lower() == ".at2" else read_two_column(path, units=units)
    motion = transform(motion, scale=scale, time_scale=time_scale, pad_s=pad_s)
    if dt_s is not None:
        motion = resample(motion, dt_s)
    return motion


# --------------------------------------------------------------------------------- transforms

def transform(motion: GroundMotion, *, scale: float = 1.0, time_scale: float = 1.0,
              pad_s: float = 0.0) -> GroundMotion:
    """Scale amplitude, scale time, append zeros.

    Parameters
    ----------
    scale:
        Factor on the acceleration (0.4 = the benchmark's 40 %).
    time_scale:
        Factor on every time (dt and start): 1/√λ compresses a record for a 1:λ length-scale
        model under Froude similitude.
    pad_s:
        Seconds of zero acceleration appended after the last sample (free vibration at the end;
        the benchmark appends about 10 s). Rounded up to whole steps.
    """
    for value, key in ((scale, "scale"), (time_scale, "time_scale"), (pad_s, "pad_s")):
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise RecordError(f"expected a finite {key}, got {value!r}")
    if time_scale <= 0:
        raise RecordError(f"expected time_scale > 0, got {time_scale!r}")
    if pad_s < 0:
        raise RecordError(f"expected pad_s >= 0, got {pad_s!r}")
    if scale == 1.0 and time_scale == 1.0 and pad_s == 0.0:
        return motion
    acc = motion.acc_m_per_s2 * scale
    dt_s = motion.dt_s * time_scale
    n_pad = int(math.ceil(pad_s / dt_s - 1e-9)) if pad_s > 0 else 0
    if n_pad:
        acc = np.concatenate([acc, np.zeros(n_pad)])
    notes = motion.notes + (f"scale {scale:g}, time scale {time_scale:g}, {n_pad * dt_s:g} s of zeros",)
    return replace(motion, acc_m_per_s2=acc, dt_s=dt_s, start_s=motion.start_s * time_scale,
                   notes=notes)


def resample(motion: GroundMotion, dt_s: float) -> GroundMotion:
    """Resample to ``dt_s`` by linear interpolation, starting at ``t = 0``.

    The result has samples at ``k·dt_s`` for ``k = 0 .. floor(duration/dt_s)``; before the record's
    first sample it interpolates from the rest value 0 at ``t = 0``. Linear interpolation is the
    same input assumption as the first-order hold of the reference solution.
    """
    if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
        raise RecordError(f"expected resampling dt_s > 0, got {dt_s!r}")
    if motion.start_s == 0.0 and abs(dt_s - motion.dt_s) <= 1e-12 * motion.dt_s:
        return motion
    n = int(math.floor(motion.duration_s / dt_s + 1e-9)) + 1
    t_new = dt_s * np.arange(n)
    t_old = motion.time_s
    acc_old = motion.acc_m_per_s2
    if motion.start_s > 0:
        t_old = np.concatenate([[0.0], t_old])
        acc_old = np.concatenate([[0.0], acc_old])
    acc = np.interp(t_new, t_old, acc_old)
    return replace(motion, acc_m_per_s2=acc, dt_s=float(dt_s), start_s=0.0,
                   notes=motion.notes + (f"resampled to {dt_s:g} s (linear)",))


def summary(motion: GroundMotion) -> dict:
    """Name, source, points, dt, duration and PGA of a record (for ``rths motion FILE``)."""
    acc = motion.acc_m_per_s2
    i = int(np.argmax(np.abs(acc)))
    pga = float(abs(acc[i]))
    return {
        "name": motion.name,
        "source": motion.source,
        "n_points": motion.n_points,
        "dt_s": motion.dt_s,
        "start_s": motion.start_s,
        "duration_s": motion.duration_s,
        "pga_m_per_s2": pga,
        "pga_g": pga / G_M_PER_S2,
        "time_of_pga_s": motion.start_s + i * motion.dt_s,
        "rms_m_per_s2": float(np.sqrt(np.mean(acc ** 2))),
        "notes": list(motion.notes),
    }
