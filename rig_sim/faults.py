"""Fault injection plan for the rig simulator: what goes wrong, when, and how often.

A fault is written ``KIND[:key=value,...]`` on the command line (``--fault corrupt:rate=0.01``,
``--fault supply_loss:at=5``) or as ``[[faults]]`` tables in a TOML file. Keys:

``at``        start, seconds of rig time (default 0)
``duration``  seconds it lasts (default: to the end)
``rate``      for frame faults, the probability per frame (default 1: every frame while active)
``delay``     for ``delay``, seconds each frame is held back (default 0.005)
``noise``     for ``noisy_sensor``, added Gaussian noise rms in metres (default 0.5e-3)

A key that does not apply to the kind (``noise`` for ``drop``, ``duration`` for ``supply_loss``, which
stays lost) is an error. In ``[[faults]]`` tables the keys carry their unit: ``at_s``, ``duration_s``,
``rate``, ``delay_s``, ``noise_m``.

Frame faults act on the rig's outgoing ``RIG_Feedback`` frames, so they are observable on the wire:
``drop``, ``delay``, ``duplicate``, ``corrupt`` (one random byte flipped, so the CRC fails),
``freeze_counter`` (the alive counter stops). Sensor faults: ``stuck_sensor`` (displacement reading
freezes), ``noisy_sensor``. Plant fault: ``supply_loss`` (supply pressure falls to return pressure).
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from rths_common.errors import ConfigError

FRAME_FAULTS = ("drop", "delay", "duplicate", "corrupt", "freeze_counter")
SENSOR_FAULTS = ("stuck_sensor", "noisy_sensor")
PLANT_FAULTS = ("supply_loss",)
KINDS = FRAME_FAULTS + SENSOR_FAULTS + PLANT_FAULTS
_KEYS = {"at": "at_s", "duration": "duration_s", "rate": "rate", "delay": "delay_s", "noise": "noise_m"}
# the keys that mean something for each kind (anything else is refused, not silently ignored)
_APPLIES = {kind: ("at", "duration", "rate") for kind in FRAME_FAULTS}
_APPLIES["delay"] = ("at", "duration", "rate", "delay")
_APPLIES.update({"stuck_sensor": ("at", "duration"), "noisy_sensor": ("at", "duration", "noise"),
                 "supply_loss": ("at",)})  # a lost supply stays lost: no duration


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    at_s: float = 0.0
    duration_s: float = math.inf
    rate: float = 1.0
    delay_s: float = 0.005
    noise_m: float = 0.5e-3

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s

    def describe(self) -> str:
        end = "" if math.isinf(self.duration_s) else f" for {self.duration_s:g} s"
        rate = f" on {self.rate:.3%} of frames" if self.kind in FRAME_FAULTS and self.rate < 1 else ""
        return f"{self.kind} from t = {self.at_s:g} s{end}{rate}"


def _check(spec: FaultSpec, source: str) -> FaultSpec:
    if spec.kind not in KINDS:
        raise ConfigError(f"unknown fault kind {spec.kind!r}; allowed: {', '.join(KINDS)}", source=source,
                          key="fault")
    if not spec.at_s >= 0:
        raise ConfigError(f"expected at >= 0 s, got {spec.at_s}", source=source, key=f"{spec.kind}.at")
    if not spec.duration_s > 0:
        raise ConfigError(f"expected duration > 0 s, got {spec.duration_s}", source=source,
                          key=f"{spec.kind}.duration")
    if not 0 < spec.rate <= 1:
        raise ConfigError(f"expected 0 < rate <= 1, got {spec.rate}", source=source, key=f"{spec.kind}.rate")
    if not 0 <= spec.delay_s <= 1:
        raise ConfigError(f"expected 0 <= delay <= 1 s, got {spec.delay_s}", source=source,
                          key=f"{spec.kind}.delay")
    if not spec.noise_m >= 0:
        raise ConfigError(f"expected noise >= 0 m, got {spec.noise_m}", source=source,
                          key=f"{spec.kind}.noise")
    return spec


def _check_applies(kind: str, keys: Iterable[str], source: str, where: str, *, toml: bool = False) -> None:
    """Refuse a key that means nothing for ``kind`` (``keys`` in command-line spelling)."""
    if kind not in KINDS:
        raise ConfigError(f"unknown fault kind {kind!r}; allowed: {', '.join(KINDS)}", source=source,
                          key=where)
    spell = (lambda k: _KEYS[k]) if toml else (lambda k: k)
    extra = [spell(k) for k in keys if k not in _APPLIES[kind]]
    if extra:
        raise ConfigError(f"{', '.join(extra)} does not apply to {kind}; allowed: "
                          f"{', '.join(spell(k) for k in _APPLIES[kind])}", source=source, key=where)


def parse_fault(text: str, source: str = "--fault") -> FaultSpec:
    """Parse ``KIND[:key=value,...]``."""
    kind, _, rest = text.strip().partition(":")
    kwargs: dict[str, float] = {}
    seen = []
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or key not in _KEYS:
            raise ConfigError(f"expected key=value with key in {', '.join(_KEYS)}, got {item!r}",
                              source=source, key=kind)
        seen.append(key)
        try:
            kwargs[_KEYS[key]] = float(value)
        except ValueError:
            raise ConfigError(f"expected a number for {key}, got {value!r}", source=source,
                              key=f"{kind}.{key}") from None
    _check_applies(kind, seen, source, "fault")
    return _check(FaultSpec(kind, **kwargs), source)


def faults_from_toml(items: Iterable[Mapping[str, Any]], source: str) -> list[FaultSpec]:
    """``[[faults]]`` tables: ``kind = "corrupt"``, ``rate = 0.01``, ``at_s``, ``duration_s`` ..."""
    out = []
    allowed = {"kind", "at_s", "duration_s", "rate", "delay_s", "noise_m"}
    for i, item in enumerate(items):
        unknown = set(item) - allowed
        if unknown:
            raise ConfigError(f"unknown key(s) {', '.join(sorted(unknown))}; allowed: "
                              f"{', '.join(sorted(allowed))}", source=source, key=f"faults[{i}]")
        if "kind" not in item:
            raise ConfigError("required key 'kind' is missing", source=source, key=f"faults[{i}]")
        inverse = {v: k for k, v in _KEYS.items()}
        _check_applies(str(item["kind"]), [inverse[k] for k in item if k != "kind"], source, f"faults[{i}]",
                       toml=True)
        try:
            spec = FaultSpec(**{k: (v if k == "kind" else float(v)) for k, v in item.items()})
        except (TypeError, ValueError) as err:
            raise ConfigError(str(err), source=source, key=f"faults[{i}]") from None
        out.append(_check(spec, source))
    return out


class FaultPlan:
    """The active faults at a given rig time, with a seeded random source for rates."""

    def __init__(self, faults: Iterable[FaultSpec] = (), seed: int = 0):
        self.faults = tuple(faults)
        self._rng = random.Random(seed)
        self.injected = {k: 0 for k in KINDS}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def frame_fault(self, t_s: float) -> FaultSpec | None:
        """The frame fault to apply to the next outgoing feedback frame, if any (counts it)."""
        for f in self.faults:
            if f.kind in FRAME_FAULTS and f.active(t_s) and (f.rate >= 1 or self._rng.random() < f.rate):
                self.injected[f.kind] += 1
                return f
        return None

    def sensor(self, t_s: float, kind: str) -> FaultSpec | None:
        for f in self.faults:
            if f.kind == kind and f.active(t_s):
                return f
        return None

    def gauss(self, sigma: float) -> float:
        return self._rng.gauss(0.0, sigma)

    def corrupt_index(self, length: int) -> tuple[int, int]:
        """(byte index, non-zero xor mask) for a corruption."""
        return self._rng.randrange(length), self._rng.randrange(1, 256)
