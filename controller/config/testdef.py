"""Test definitions: one TOML file per test, loaded strictly into frozen dataclasses.

A tracking test::

    [test]
    kind = "tracking"
    name = "sine 1 Hz 10 mm"
    rate_hz = 1000

    [target]
    kind = "sine"
    amplitude_m = 0.010
    frequency_hz = 1.0
    duration_s = 20.0

    [control]
    law = "mcs_pid"

    [compensation]
    name = "none"

Precedence: command line > environment (``RTHS_RATE_HZ``, ``RTHS_CLOCK``) > file > defaults, resolved
once by :func:`load_test` and written into the run folder as ``config.toml``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from controller.control.law import ControlConfig
from controller.runtime.timing import SPIN_SHARE
from rths_common.errors import ConfigError
from rths_common.link.wire import bus_load, protocol_frames_per_s
from rths_common.tomlconfig import from_mapping, load_toml, param, set_dotted

TEST_KINDS = ("tracking", "hybrid")
CLOCKS = ("realtime", "lockstep")
ACTIONS = ("indicate", "hold", "stop")
MAX_BUS_LOAD = 0.8
# 1 h: 3.6e6 samples (29 MB per array) at 1 kHz, 290 MB at the 10 kHz maximum rate
MAX_TARGET_DURATION_S = 3600.0


@dataclass(frozen=True)
class TestSection:
    kind: str = param("tracking", choices=TEST_KINDS, doc="tracking: follow a target; hybrid: RTHS")
    name: str = param("unnamed test", doc="shown in the report")
    rate_hz: float = param(1000.0, unit="Hz", gt=0.0, le=10000.0, doc="controller rate (1 kHz; 2 kHz works)")
    clock: str = param("realtime", choices=CLOCKS,
                       doc="realtime: absolute deadlines; lockstep: one rig period per command")
    bitrate_bit_per_s: int = param(1_000_000, unit="bit/s", gt=0,
                                   doc="CAN bitrate, for the bus-load check before anything moves")
    seed: int = param(0, ge=0, doc="seed for everything random on the controller side")
    echo_wait_s: float = param(0.0, unit="s", ge=0.0, le=0.005,
                               doc="real time: when the echo of the last command has not arrived at "
                                   "the start of a cycle, wait up to this long for it (0 = take what "
                                   "is there); must be under half the period")
    spin_share: float = param(SPIN_SHARE, ge=0.0, le=0.9,
                              doc="real time: the share of each period the loop spins on the clock before "
                                  "its deadline (the rest it sleeps). Spinning keeps the CPU warm (faster "
                                  "cycles, a punctual start) but burns that share of a CPU; on a machine "
                                  "whose CPU time is capped (a VM with a CPU quota, beside other work) a "
                                  "lower share can cost fewer stalls than it costs compute "
                                  "(docs/machine.md)")

    def validate(self) -> None:
        if self.echo_wait_s > 0.0 and not self.echo_wait_s < 0.5 / self.rate_hz:
            raise ConfigError(f"expected echo_wait_s < half the period ({0.5 / self.rate_hz:g} s at "
                              f"{self.rate_hz:g} Hz), got {self.echo_wait_s:g}", key="echo_wait_s")


@dataclass(frozen=True)
class CompensationSection:
    name: str = param("none", doc="registered compensator: none, osi, polynomial, inverse, "
                                  "adaptive_inverse, ats, model_based")
    params: dict = param(default_factory=dict, doc="the compensator's parameters (see rths compensators)")


@dataclass(frozen=True)
class SafetySection:
    """Detectors and their limits. Graded: warn levels indicate (logged, counted), limits stop."""

    feedback_timeout_cycles: int = param(4, gt=0, doc="this many consecutive cycles without a new valid "
                                                      "feedback -> stop (fewer are ridden through)")
    feedback_timeout_s: float = param(0.1, unit="s", gt=0.0,
                                      doc="newest valid feedback older than this -> stop (backstop, wall time)")
    e2e_window_frames: int = param(200, gt=0, doc="window of feedback frames for the E2E error rate")
    e2e_warn_rate: float = param(0.005, gt=0.0, le=1.0, doc="error rate that is indicated")
    e2e_stop_rate: float = param(0.10, gt=0.0, le=1.0, doc="error rate that stops the test")
    max_disp_m: float = param(0.08, unit="m", gt=0.0, doc="|measured displacement| limit -> stop")
    max_force_n: float = param(30e3, unit="N", gt=0.0, doc="|measured force| limit -> stop")
    tracking_warn_m: float = param(0.002, unit="m", gt=0.0, doc="|target - measured| that is indicated")
    max_tracking_error_m: float = param(0.01, unit="m", gt=0.0, doc="|target - measured| -> stop")
    overrun_streak: int = param(20, gt=0, doc="this many consecutive late cycles -> stop")
    late_fraction: float = param(0.5, gt=0.0, le=10.0,
                                 doc="a cycle is late if it starts this fraction of a period late")
    ramp_in_s: float = param(1.0, unit="s", ge=0.0, doc="ramp from the current position to the start")
    ramp_out_s: float = param(1.0, unit="s", ge=0.0, doc="ramp back to the start position at the end")
    hold_s: float = param(0.2, unit="s", ge=0.0, doc="on abort: hold position this long, then valve null")
    arm_timeout_s: float = param(5.0, unit="s", gt=0.0, doc="wait this long for the rig to arm and run")

    def validate(self) -> None:
        if self.e2e_warn_rate >= self.e2e_stop_rate:
            raise ConfigError(f"expected e2e_warn_rate < e2e_stop_rate ({self.e2e_stop_rate}), got "
                              f"{self.e2e_warn_rate}", key="e2e_warn_rate")
        if self.tracking_warn_m >= self.max_tracking_error_m:
            raise ConfigError(f"expected tracking_warn_m < max_tracking_error_m "
                              f"({self.max_tracking_error_m}), got {self.tracking_warn_m}",
                              key="tracking_warn_m")


@dataclass(frozen=True)
class OutputSection:
    chunk_cycles: int = param(1000, gt=0, le=100000,
                              doc="telemetry is written in chunks of this many cycles (<= 1 s at 1 kHz)")
    can_log: str = param("blf", choices=("blf", "asc", "none"), doc="format of the CAN frame log")
    report: bool = param(True, doc="write plots and report.html at the end")


@dataclass(frozen=True)
class TestConfig:
    test: TestSection = field(default_factory=TestSection)
    target: dict = param(default_factory=dict, doc="tracking target (kind = sine, multisine, chirp, ramp, file)")
    hybrid: dict = param(default_factory=dict, doc="hybrid test: structure, record, integrator")
    control: ControlConfig = field(default_factory=ControlConfig)
    compensation: CompensationSection = field(default_factory=CompensationSection)
    safety: SafetySection = field(default_factory=SafetySection)
    output: OutputSection = field(default_factory=OutputSection)
    faults: tuple[dict, ...] = param(default_factory=tuple,
                                     doc="controller-side faults to inject ([[faults]] kind = stall, "
                                         "late_feedback or jitter; see controller.runtime.faultinject)")

    def validate(self) -> None:
        if self.test.kind == "tracking" and not self.target:
            raise ConfigError("a tracking test needs a [target] table (kind = sine, multisine, chirp, "
                              "ramp or file)", key="target")
        if self.test.kind == "hybrid" and not self.hybrid:
            raise ConfigError("a hybrid test needs a [hybrid] table", key="hybrid")
        load = bus_load(protocol_frames_per_s(self.test.rate_hz), self.test.bitrate_bit_per_s)
        if load > MAX_BUS_LOAD:
            raise ConfigError(
                f"bus load at {self.test.rate_hz:g} Hz and {self.test.bitrate_bit_per_s} bit/s would be "
                f"{load:.0%}, expected <= {MAX_BUS_LOAD:.0%}: lower rate_hz or raise bitrate_bit_per_s",
                key="test.rate_hz")


ENV_OVERRIDES = {"RTHS_RATE_HZ": ("test.rate_hz", float), "RTHS_CLOCK": ("test.clock", str)}


def load_test(path: str | Path, overrides: Mapping[str, Any] | None = None,
              faults: Sequence[str] = (), origins: Mapping[str, str] | None = None) -> TestConfig:
    """Load a test file with environment and command-line overrides (dotted keys).

    ``faults`` (``rths run --fault KIND:k=v,...``) are appended to the file's ``[[faults]]``. An error
    about a key that an override set names where it came from: ``origins[key]`` (e.g. ``"command line
    (--rate)"``), else ``"command line"``, or ``"environment (RTHS_...)"``; not the file."""
    from controller.runtime.faultinject import parse_cycle_fault

    data = load_toml(path)
    if faults:
        extra = [parse_cycle_fault(text).as_table() for text in faults]
        existing = data.get("faults", [])
        data["faults"] = [*existing, *extra] if isinstance(existing, list) else existing  # (not a list: refused below)
    merged: dict[str, Any] = {}
    where: dict[str, str] = {}
    for env, (key, conv) in ENV_OVERRIDES.items():
        if env in os.environ:
            where[key] = f"environment ({env})"
            try:
                merged[key] = conv(os.environ[env])
            except ValueError:
                raise ConfigError(f"expected a {conv.__name__}, got {os.environ[env]!r}",
                                  source="environment", key=env) from None
    merged.update({k: v for k, v in (overrides or {}).items() if v is not None})
    where.update({k: (origins or {}).get(k, "command line") for k, v in (overrides or {}).items() if v is not None})
    for key, value in merged.items():
        set_dotted(data, key, value)
    try:
        cfg = from_mapping(TestConfig, data, source=str(path))
        check_parts(cfg, str(path))
    except ConfigError as err:
        origin = next((o for k, o in where.items() if err.key == k or (err.key or "").startswith(k + ".")), None)
        if origin is None:
            raise
        raise ConfigError(err.message, source=f"{origin}, over {path}", key=err.key) from None
    return cfg


def _check_below_nyquist(target: Any, rate_hz: float, source: str) -> None:
    """Every frequency of a target (fields in Hz) below half the control rate: a sine at 1 MHz sampled
    at 1 kHz is an alias, not the test that was asked for (it ran DONE at J2 26,182,324 %)."""
    import dataclasses

    from rths_common.tomlconfig import _META

    limit = rate_hz / 2.0
    for f in dataclasses.fields(target):
        if (f.metadata.get(_META) or {}).get("unit") != "Hz":
            continue
        value = getattr(target, f.name)
        for v in value if isinstance(value, (tuple, list)) else (value,):
            if v is not None and not v < limit:
                raise ConfigError(f"expected {f.name} < rate_hz / 2 = {limit:g} Hz (the Nyquist frequency of "
                                  f"the control rate {rate_hz:g} Hz), got {v:g}", source=source,
                                  key=f"target.{f.name}")


def check_parts(cfg: TestConfig, source: str) -> None:
    """Build the target, the control law and the compensator once, so that their parameter errors
    name the test file and come before anything is opened or written."""
    from controller.compensation import create
    from controller.config import targets
    from controller.control.law import DisplacementLaw

    dt = 1.0 / cfg.test.rate_hz
    if cfg.test.kind == "tracking":
        target = targets.target_from_mapping(cfg.target, source=source, prefix="target")
        _check_below_nyquist(target, cfg.test.rate_hz, source)
        duration_s = getattr(target, "duration_s", None)
        if duration_s is not None and duration_s > MAX_TARGET_DURATION_S:
            # the target is precomputed at the control rate: 1e12 s asked numpy for 7 PiB
            raise ConfigError(f"expected a target of at most {MAX_TARGET_DURATION_S:g} s, got {duration_s:g} s "
                              f"(it is precomputed at rate_hz: split a longer test)", source=source,
                              key="target.duration_s" if "duration_s" in cfg.target else "target")
    else:
        from controller.config.hybrid_source import hybrid_config_from_mapping

        hybrid_config_from_mapping(cfg.hybrid, source=source)
    from controller.runtime.faultinject import faults_from_tables

    faults_from_tables(cfg.faults, source)
    for prefix, build in (("control", lambda: DisplacementLaw(cfg.control, dt)),
                          ("compensation", lambda: create(cfg.compensation.name, dt, cfg.compensation.params))):
        try:
            build()
        except ConfigError as err:
            raise ConfigError(err.message, source=source,
                              key=f"{prefix}.{err.key}" if err.key else prefix) from None
