"""Tracking-test target signals: displacement time series sampled at the control rate.

Kinds (the ``kind`` key of a ``[target]`` table, see :data:`TARGET_KINDS`):

``sine``      ``x(t) = A sin(2π f t + φ) + x_0``
``multisine`` ``x(t) = Σ_i A_i sin(2π f_i t + φ_i) + x_0``
``chirp``     ``x(t) = A sin(θ(t) + φ) + x_0`` with instantaneous frequency ``f(t) = θ'(t)/(2π)``
              linear ``f0 + (f1 − f0) t/T`` or logarithmic ``f0 (f1/f0)^(t/T)``
``ramp``      trapezoid 0 → A at ``rate`` (m/s), hold, back to 0 at the same rate (optional)
``file``      a two-column text/CSV file ``time_s, disp_m``, linearly resampled to the control rate

Every kind samples ``t_k = k·dt_s``, ``k = 0 … N`` (N + 1 samples, ``N = round(duration_s/dt_s)``), and
may be tapered: ``taper_s > 0`` multiplies the first and last ``taper_s`` seconds by a raised-cosine
(Hann) ramp ``w(τ) = ½(1 − cos(π τ / taper_s))`` so the test starts and ends at rest (``w = w' = 0``).

The generators are pure (arrays in, arrays out). The only file access is
:func:`read_displacement_file`; parsing is :func:`parse_displacement_text`, which works on a string.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from rths_common.errors import ConfigError, RecordError
from rths_common.tomlconfig import from_mapping, param

_STROKE_M = 1.0  # sanity bound for configured amplitudes (no actuator in scope has a 2 m stroke)


def _check_taper(taper_s: float, duration_s: float) -> None:
    if 2.0 * taper_s > duration_s:
        raise ConfigError(f"expected 2·taper_s <= duration_s = {duration_s:g} s, got taper_s = {taper_s:g}",
                          key="taper_s")


@dataclass(frozen=True)
class SineTarget:
    """A single sine."""

    amplitude_m: float = param(0.01, unit="m", ge=0.0, le=_STROKE_M, doc="amplitude A")
    frequency_hz: float = param(1.0, unit="Hz", gt=0.0, doc="frequency f")
    phase_rad: float = param(0.0, unit="rad", doc="phase φ at t = 0")
    offset_m: float = param(0.0, unit="m", ge=-_STROKE_M, le=_STROKE_M, doc="mean position x_0")
    duration_s: float = param(10.0, unit="s", gt=0.0, doc="length T (last sample at t = T)")
    taper_s: float = param(0.0, unit="s", ge=0.0, doc="raised-cosine fade in/out")

    def validate(self) -> None:
        _check_taper(self.taper_s, self.duration_s)


@dataclass(frozen=True)
class MultiSineTarget:
    """A sum of sines (parallel lists of equal length)."""

    amplitudes_m: tuple[float, ...] = param((0.01, 0.004), unit="m", ge=0.0, le=_STROKE_M,
                                            doc="amplitudes A_i")
    frequencies_hz: tuple[float, ...] = param((1.0, 3.3), unit="Hz", gt=0.0, doc="frequencies f_i")
    phases_rad: tuple[float, ...] | None = param(None, unit="rad", doc="phases φ_i (default all 0)")
    offset_m: float = param(0.0, unit="m", ge=-_STROKE_M, le=_STROKE_M, doc="mean position x_0")
    duration_s: float = param(10.0, unit="s", gt=0.0, doc="length T")
    taper_s: float = param(0.0, unit="s", ge=0.0, doc="raised-cosine fade in/out")

    def validate(self) -> None:
        n = len(self.amplitudes_m)
        if n == 0:
            raise ConfigError("expected at least one component, got an empty list", key="amplitudes_m")
        if len(self.frequencies_hz) != n:
            raise ConfigError(f"expected {n} frequencies (one per amplitude), got {len(self.frequencies_hz)}",
                              key="frequencies_hz")
        if self.phases_rad is not None and len(self.phases_rad) != n:
            raise ConfigError(f"expected {n} phases (one per amplitude), got {len(self.phases_rad)}",
                              key="phases_rad")
        _check_taper(self.taper_s, self.duration_s)


@dataclass(frozen=True)
class ChirpTarget:
    """A swept sine from f0 to f1 over the duration."""

    amplitude_m: float = param(0.005, unit="m", ge=0.0, le=_STROKE_M, doc="amplitude A")
    f0_hz: float = param(0.1, unit="Hz", gt=0.0, doc="frequency at t = 0")
    f1_hz: float = param(10.0, unit="Hz", gt=0.0, doc="frequency at t = T")
    duration_s: float = param(30.0, unit="s", gt=0.0, doc="sweep length T")
    method: str = param("linear", choices=("linear", "log"), doc="frequency law")
    phase_rad: float = param(0.0, unit="rad", doc="phase at t = 0")
    offset_m: float = param(0.0, unit="m", ge=-_STROKE_M, le=_STROKE_M, doc="mean position x_0")
    taper_s: float = param(0.0, unit="s", ge=0.0, doc="raised-cosine fade in/out")

    def validate(self) -> None:
        _check_taper(self.taper_s, self.duration_s)


@dataclass(frozen=True)
class RampTarget:
    """A trapezoid: ramp to the amplitude, hold, ramp back to zero."""

    amplitude_m: float = param(0.01, unit="m", ge=-_STROKE_M, le=_STROKE_M, doc="plateau position A")
    rate_m_per_s: float = param(0.005, unit="m/s", gt=0.0, doc="ramp speed")
    hold_s: float = param(2.0, unit="s", ge=0.0, doc="time on the plateau")
    return_to_zero: bool = param(True, doc="ramp back to zero after the hold")
    taper_s: float = param(0.0, unit="s", ge=0.0, doc="raised-cosine fade in/out")

    @property
    def duration_s(self) -> float:
        ramp_s = abs(self.amplitude_m) / self.rate_m_per_s
        return ramp_s * (2.0 if self.return_to_zero else 1.0) + self.hold_s

    def validate(self) -> None:
        if self.duration_s <= 0.0:
            raise ConfigError("expected a non-zero amplitude_m or hold_s (the ramp has no length)",
                              key="amplitude_m")
        _check_taper(self.taper_s, self.duration_s)


@dataclass(frozen=True)
class FileTarget:
    """A displacement record from a two-column text or CSV file (time_s, disp_m)."""

    path: str = param(doc="file path (relative paths are resolved against base_dir by the caller)")
    scale: float = param(1.0, gt=0.0, doc="factor applied to the displacement")
    taper_s: float = param(0.0, unit="s", ge=0.0, doc="raised-cosine fade in/out")


#: kind name -> configuration class.
TARGET_KINDS: dict[str, type] = {
    "sine": SineTarget,
    "multisine": MultiSineTarget,
    "chirp": ChirpTarget,
    "ramp": RampTarget,
    "file": FileTarget,
}


def from_kind_table(kinds: Mapping[str, type], data: Mapping[str, Any], *, source: str, prefix: str) -> Any:
    """Strictly build the configuration class that the table's ``kind`` names (an error names the kinds)."""
    data = dict(data)
    kind = data.pop("kind", None)
    if not isinstance(kind, str) or kind not in kinds:  # (a table as kind is refused here, not hashed)
        allowed = ", ".join(repr(k) for k in kinds)
        raise ConfigError(f"expected kind one of {allowed}, got {kind!r}", source=source, key=f"{prefix}.kind")
    return from_mapping(kinds[kind], data, source=source, prefix=prefix)


def target_from_mapping(data: Mapping[str, Any], *, source: str = "<config>", prefix: str = "target") -> Any:
    """Build a target configuration from a ``[target]`` table with a ``kind`` key."""
    return from_kind_table(TARGET_KINDS, data, source=source, prefix=prefix)


# --------------------------------------------------------------------------------------------------
# sampling


def _n_samples(duration_s: float, dt_s: float) -> int:
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"expected dt_s > 0 s, got {dt_s!r}", key="dt_s")
    return int(round(duration_s / dt_s)) + 1


def _times(duration_s: float, dt_s: float) -> np.ndarray:
    return np.arange(_n_samples(duration_s, dt_s), dtype=float) * dt_s


def apply_taper(x: np.ndarray, dt_s: float, taper_s: float) -> np.ndarray:
    """Multiply the first and last ``taper_s`` of ``x`` in place by a raised-cosine ramp; return x.

    ``w(τ) = ½(1 − cos(π τ/taper_s))`` for ``0 <= τ <= taper_s`` (τ measured from either end), 1 in the
    middle. ``w(0) = w'(0) = 0``: position and velocity start and end at zero (about the offset,
    which the callers add after tapering).
    """
    if taper_s <= 0.0 or x.size == 0:
        return x
    m = min(int(math.floor(taper_s / dt_s)) + 1, x.size)
    w = 0.5 * (1.0 - np.cos(np.pi * np.arange(m) * dt_s / taper_s))
    x[:m] *= w
    x[x.size - m:] *= w[::-1]
    return x


def sine_samples(cfg: SineTarget, dt_s: float) -> np.ndarray:
    """Samples of a :class:`SineTarget` at ``t_k = k dt_s`` [m]."""
    t = _times(cfg.duration_s, dt_s)
    x = cfg.amplitude_m * np.sin(2.0 * np.pi * cfg.frequency_hz * t + cfg.phase_rad)
    return apply_taper(x, dt_s, cfg.taper_s) + cfg.offset_m


def multisine_samples(cfg: MultiSineTarget, dt_s: float) -> np.ndarray:
    """Samples of a :class:`MultiSineTarget` [m]."""
    t = _times(cfg.duration_s, dt_s)
    x = np.zeros_like(t)
    phases = cfg.phases_rad if cfg.phases_rad is not None else (0.0,) * len(cfg.amplitudes_m)
    for a, f, p in zip(cfg.amplitudes_m, cfg.frequencies_hz, phases):
        x += a * np.sin(2.0 * np.pi * f * t + p)
    return apply_taper(x, dt_s, cfg.taper_s) + cfg.offset_m


def chirp_phase_rad(cfg: ChirpTarget, t_s: np.ndarray) -> np.ndarray:
    """θ(t) of the chirp (without the constant phase), so that θ'(t) = 2π f(t).

    Linear: θ = 2π (f0 t + (f1 − f0) t²/(2T)).  Log: θ = 2π f0 T/ln(f1/f0) · ((f1/f0)^(t/T) − 1)
    (the linear formula when f1 = f0).
    """
    f0, f1, T = cfg.f0_hz, cfg.f1_hz, cfg.duration_s
    if cfg.method == "log" and f1 != f0:
        k = math.log(f1 / f0)
        return 2.0 * np.pi * f0 * T / k * np.expm1(k * t_s / T)
    return 2.0 * np.pi * (f0 * t_s + 0.5 * (f1 - f0) * t_s * t_s / T)


def chirp_frequency_hz(cfg: ChirpTarget, t_s: np.ndarray) -> np.ndarray:
    """Instantaneous frequency f(t) [Hz] of the chirp."""
    f0, f1, T = cfg.f0_hz, cfg.f1_hz, cfg.duration_s
    if cfg.method == "log":
        return f0 * (f1 / f0) ** (t_s / T)
    return f0 + (f1 - f0) * t_s / T


def chirp_samples(cfg: ChirpTarget, dt_s: float) -> np.ndarray:
    """Samples of a :class:`ChirpTarget` [m]."""
    t = _times(cfg.duration_s, dt_s)
    x = cfg.amplitude_m * np.sin(chirp_phase_rad(cfg, t) + cfg.phase_rad)
    return apply_taper(x, dt_s, cfg.taper_s) + cfg.offset_m


def ramp_samples(cfg: RampTarget, dt_s: float) -> np.ndarray:
    """Samples of a :class:`RampTarget` [m]: ``sign(A) · min(rate t, |A|, rate (T − t))``."""
    t = _times(cfg.duration_s, dt_s)
    a = abs(cfg.amplitude_m)
    x = np.minimum(cfg.rate_m_per_s * t, a)
    if cfg.return_to_zero:
        x = np.minimum(x, np.maximum(cfg.rate_m_per_s * (cfg.duration_s - t), 0.0))
    x = math.copysign(1.0, cfg.amplitude_m) * x
    return apply_taper(x, dt_s, cfg.taper_s)


def resample(time_s: np.ndarray, disp_m: np.ndarray, dt_s: float) -> np.ndarray:
    """Linear interpolation of a record onto ``t_k = t_0 + k dt_s`` up to its last time."""
    duration_s = float(time_s[-1] - time_s[0])
    t = _times(duration_s, dt_s)
    t = t[t <= duration_s + 1e-9 * max(1.0, duration_s)]
    return np.interp(t, time_s - time_s[0], disp_m)


def file_samples(cfg: FileTarget, dt_s: float, *, record: tuple[np.ndarray, np.ndarray] | None = None,
                 base_dir: str | Path | None = None) -> np.ndarray:
    """Samples of a :class:`FileTarget` [m], resampled to ``dt_s``, scaled and tapered.

    ``record`` = ``(time_s, disp_m)`` already parsed (pure path); otherwise the file is read with
    :func:`read_displacement_file`, relative to ``base_dir`` if given.
    """
    if record is None:
        path = Path(cfg.path)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        record = read_displacement_file(path)
    time_s, disp_m = record
    x = resample(time_s, disp_m, dt_s) * cfg.scale
    if 2.0 * cfg.taper_s > (x.size - 1) * dt_s:
        raise ConfigError(f"expected 2·taper_s <= record length {(x.size - 1) * dt_s:g} s, "
                          f"got taper_s = {cfg.taper_s:g}", key="taper_s")
    return apply_taper(x, dt_s, cfg.taper_s)


_GENERATORS: dict[type, Callable[..., np.ndarray]] = {
    SineTarget: sine_samples,
    MultiSineTarget: multisine_samples,
    ChirpTarget: chirp_samples,
    RampTarget: ramp_samples,
}


def generate(cfg: Any, dt_s: float, *, base_dir: str | Path | None = None) -> np.ndarray:
    """Samples of any registered target configuration at ``t_k = k dt_s`` [m] (a new array)."""
    if isinstance(cfg, FileTarget):
        return file_samples(cfg, dt_s, base_dir=base_dir)
    try:
        fn = _GENERATORS[type(cfg)]
    except KeyError:
        raise ConfigError(f"expected a target configuration ({', '.join(c.__name__ for c in TARGET_KINDS.values())}), "
                          f"got {type(cfg).__name__}") from None
    return fn(cfg, dt_s)


# --------------------------------------------------------------------------------------------------
# displacement records: parsing (pure) and reading (the only I/O here)

_SPLIT = re.compile(r"[,;\s]+")


def parse_displacement_text(text: str, *, source: str = "<text>") -> tuple[np.ndarray, np.ndarray]:
    """Parse a two-column record ``time_s, disp_m`` into two float arrays.

    Columns are separated by commas, semicolons or white space. Blank lines and lines starting with
    ``#`` or ``%`` are skipped; a single non-numeric header line before the first data line is
    allowed. Times must be finite and strictly increasing; at least two data lines are needed.

    Raises
    ------
    RecordError
        Naming the source and the line: a wrong column count, a value that is not a finite number,
        a time that does not increase, or too few lines.
    """
    times: list[float] = []
    disps: list[float] = []
    header_allowed = True
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line[0] in "#%":
            continue
        fields = [f for f in _SPLIT.split(line) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if header_allowed:
                header_allowed = False
                continue
            raise RecordError(f"{source}, line {lineno}: expected two numbers (time_s, disp_m), "
                              f"got {line!r}") from None
        header_allowed = False
        if len(values) != 2:
            raise RecordError(f"{source}, line {lineno}: expected 2 columns (time_s, disp_m), "
                              f"got {len(values)}: {line!r}")
        t, d = values
        if not (math.isfinite(t) and math.isfinite(d)):
            raise RecordError(f"{source}, line {lineno}: expected finite numbers, got {line!r}")
        if times and not t > times[-1]:
            raise RecordError(f"{source}, line {lineno}: expected time_s > {times[-1]!r} "
                              f"(strictly increasing), got {t!r}")
        times.append(t)
        disps.append(d)
    if len(times) < 2:
        raise RecordError(f"{source}: expected at least 2 data lines (time_s, disp_m), got {len(times)}")
    return np.asarray(times, dtype=float), np.asarray(disps, dtype=float)


def read_displacement_file(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read and parse a two-column displacement record; errors name the file (and the line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise RecordError(f"{path}: file not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise RecordError(f"{path}: cannot read: {err}") from err
    return parse_displacement_text(text, source=str(path))


__all__ = [
    "SineTarget", "MultiSineTarget", "ChirpTarget", "RampTarget", "FileTarget", "TARGET_KINDS",
    "target_from_mapping", "generate", "apply_taper", "sine_samples", "multisine_samples",
    "chirp_samples", "chirp_phase_rad", "chirp_frequency_hz", "ramp_samples", "file_samples",
    "resample", "parse_displacement_text", "read_displacement_file",
]
