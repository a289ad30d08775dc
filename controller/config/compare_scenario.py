"""A compare scenario (``rths compare``): a test definition without a compensator, plus ``[compare]``.

Loaded strictly (errors name the key and the file); ``controller/commands/compare.py`` runs it and
``docs/compare.md`` describes the keys.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rths_common.errors import ConfigError
from rths_common.tomlconfig import from_mapping, load_toml, param

__all__ = ["CompareSection", "CompensatorSpec", "Scenario", "load_scenario", "parse_compensator_spec",
           "default_specs"]


@dataclass(frozen=True)
class CompareSection:
    """``[compare]``: how ``rths compare`` runs a scenario."""

    rig: str = param("default", doc="rig: 'default', 'benchmark' or a rig TOML (relative to the scenario)")
    seeds: tuple[int, ...] = param((0,), ge=0, doc="rig noise seeds; one run per compensator and seed")
    compensators: tuple[str, ...] = param((), doc="compensator specs NAME[:KEY=VALUE...] "
                                                  "(default: every registered one with its defaults)")
    tuning: str = param("sweep", choices=("sweep", "defaults"),
                        doc="sweep: give the anchors the delay and model a sweep identifies; "
                            "defaults: registered defaults only")
    sweep_amplitude_m: float = param(0.002, unit="m", gt=0.0, le=0.05, doc="chirp amplitude of the sweep")
    sweep_f1_hz: float = param(20.0, unit="Hz", gt=0.0, le=200.0, doc="end frequency of the sweep")
    sweep_duration_s: float = param(40.0, unit="s", ge=5.0, le=600.0, doc="length of the sweep")
    event_s: float | None = param(None, unit="s", ge=0.0,
                                  doc="time of a plant change on the target's clock (RUNNING time): "
                                      "J2 over the 2 s after it and J2 from 2 s after it to the end")
    noise_rms_m: float = param(5.0e-6, unit="m", ge=0.0, le=0.01,
                               doc="displacement noise of the rig for the J2 floor (default rig LVDT "
                                   "chain 5 um; benchmark rig 1.6e-5), unless the rig file sets "
                                   "[transducer] noise_rms_m")
    steady_from_s: float | None = param(None, unit="s", ge=0.0,
                                        doc="also report J2 from this RUNNING time to the end")
    target: dict = param(default_factory=dict, doc="a scenario target table (kind = sdof_record) "
                                                   "used instead of [target]")
    params: dict = param(default_factory=dict,
                         doc="per-compensator parameter tables [compare.params.NAME]")


@dataclass(frozen=True)
class CompensatorSpec:
    """One row of the comparison: a registered compensator and parameter overrides."""

    name: str
    params: tuple[tuple[str, Any], ...] = ()
    label: str = ""

    @property
    def title(self) -> str:
        return self.label or self.name


def parse_compensator_spec(text: str) -> CompensatorSpec:
    """``NAME`` or ``NAME:KEY=VALUE[:KEY=VALUE...]`` (values are TOML literals) -> spec.

    Examples: ``osi``, ``osi:n_u=3:lambda=0.96``, ``polynomial:order=1``.
    """
    from controller.compensation import REGISTRY
    from rths_common.cliutil import parse_key_values

    name, *items = [p.strip() for p in str(text).split(":")]
    if name not in REGISTRY:
        raise ConfigError(f"unknown compensator {name!r}; registered: {', '.join(REGISTRY)}",
                          source="compensator spec", key=text)
    params = parse_key_values(items, f"compensator spec {text!r}")
    return CompensatorSpec(name, tuple(params.items()), label=str(text).strip() if items else name)


def default_specs() -> list[CompensatorSpec]:
    """Every registered compensator with its defaults, in registry order."""
    from controller.compensation import REGISTRY

    return [CompensatorSpec(n, (), n) for n in REGISTRY]


@dataclass(frozen=True)
class Scenario:
    """A loaded compare scenario: the test definition (without a compensator) and its ``[compare]``."""

    path: Path
    test_data: dict
    compare: CompareSection
    target_cfg: Any | None  # a controller.config.scenario_targets config, or None (the test has [target])

    @property
    def name(self) -> str:
        return str(self.test_data.get("test", {}).get("name", self.path.stem))

    def rig_channel(self) -> str:
        rig = self.compare.rig
        if rig in ("default", "benchmark"):
            return rig
        path = Path(rig)
        return str(path if path.is_absolute() else (self.path.parent / path).resolve())

    def rig_noise_rms_m(self) -> float:
        """Transducer noise for the J2 floor: the rig file's ``[transducer] noise_rms_m`` if it sets
        it, else ``[compare] noise_rms_m`` (the controller never imports the rig simulator)."""
        channel = self.rig_channel()
        if channel not in ("default", "benchmark"):
            try:
                value = load_toml(channel).get("transducer", {}).get("noise_rms_m")
            except (OSError, ConfigError):
                value = None
            if isinstance(value, (int, float)) and value >= 0:
                return float(value)
        return self.compare.noise_rms_m


def load_scenario(path: str | Path) -> Scenario:
    """Load a compare scenario strictly (errors name the key and the file)."""
    from controller.config.scenario_targets import scenario_target_from_mapping

    path = Path(path)
    data = load_toml(path)
    section = from_mapping(CompareSection, data.pop("compare", {}), source=str(path), prefix="compare")
    if "compensation" in data:
        raise ConfigError("a compare scenario has no [compensation] table: rths compare runs every "
                          "compensator (set their parameters in [compare.params.NAME])",
                          source=str(path), key="compensation")
    target_cfg = None
    if section.target:
        if data.get("target"):
            raise ConfigError("give either [target] or [compare.target], not both", source=str(path),
                              key="compare.target")
        target_cfg = scenario_target_from_mapping(section.target, source=str(path))
    elif not data.get("target") and data.get("test", {}).get("kind", "tracking") == "tracking":
        raise ConfigError("a tracking scenario needs a [target] or a [compare.target] table", source=str(path),
                          key="target")
    for name, table in section.params.items():
        parse_compensator_spec(name)
        if not isinstance(table, dict):
            raise ConfigError(f"expected a table of parameters, got {table!r}", source=str(path),
                              key=f"compare.params.{name}")
    return Scenario(path, data, section, target_cfg)
