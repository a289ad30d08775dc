"""How the rig node runs (:class:`NodeSettings`) and what it did (:class:`NodeReport`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rths_common.errors import ConfigError

__all__ = ["NodeSettings", "NodeReport"]


@dataclass(frozen=True)
class NodeSettings:
    """How the node runs (from the CLI and the rig configuration's [safety] table).

    Validated here (a :class:`ConfigError` naming the setting), so that a bad value stops the program
    before any bus is opened.
    """

    clock: str = "realtime"                 # "realtime" | "lockstep"
    period_s: float = 1e-3                  # controller period: lockstep step, hydraulics cadence
    watchdog_timeout_s: float = 0.005
    lockstep_timeout_s: float = 1.0         # wall-clock watchdog in lockstep mode (inf: off)
    status_period_s: float = 0.1
    hydraulics_every: int = 10
    stroke_limit_m: float = 0.095
    force_limit_n: float = 40e3
    min_supply_pressure_pa: float = 15e6
    wire_bitrate: int | None = None         # emulate CAN wire time at this bitrate (None: off)
    max_catch_up_s: float = 0.2             # realtime: a longer stall is skipped, not integrated
    #                                         (lockstep: the longest tick gap integrated)
    valve_hold_s: float = 0.0               # no valid command this long while RUNNING -> valve null (0: off)
    command_error_budget: float = 10.0      # leaky bucket: +1 per bad command frame, -0.1 per good

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, text: str, got: Any) -> None:
            if not ok:
                raise ConfigError(f"expected {key} {text}, got {got!r}", source="rig node settings", key=key)

        need(self.clock in ("realtime", "lockstep"), "clock", "'realtime' or 'lockstep'", self.clock)
        need(0 < self.period_s <= 1.0, "period_s", "in (0, 1] s (rate >= 1 Hz)", self.period_s)
        need(0 < self.watchdog_timeout_s <= 10.0, "watchdog_timeout_s", "in (0, 10] s", self.watchdog_timeout_s)
        need(self.lockstep_timeout_s > 0, "lockstep_timeout_s", "> 0 s (inf: off)", self.lockstep_timeout_s)
        need(self.status_period_s > 0, "status_period_s", "> 0 s", self.status_period_s)
        need(isinstance(self.hydraulics_every, int) and self.hydraulics_every >= 1, "hydraulics_every",
             "an integer >= 1", self.hydraulics_every)
        need(self.stroke_limit_m > 0, "stroke_limit_m", "> 0 m", self.stroke_limit_m)
        need(self.force_limit_n > 0, "force_limit_n", "> 0 N", self.force_limit_n)
        need(self.min_supply_pressure_pa >= 0, "min_supply_pressure_pa", ">= 0 Pa", self.min_supply_pressure_pa)
        need(self.wire_bitrate is None or 1_000 <= self.wire_bitrate <= 10_000_000, "wire_bitrate",
             "in 1000..10000000 bit/s", self.wire_bitrate)
        need(self.max_catch_up_s > 0, "max_catch_up_s", "> 0 s", self.max_catch_up_s)
        need(self.command_error_budget >= 0, "command_error_budget", ">= 0", self.command_error_budget)
        need(self.valve_hold_s == 0 or self.period_s < self.valve_hold_s <= 10.0, "valve_hold_s",
             f"0 (off) or in ({self.period_s:g}, 10] s (longer than one command period)", self.valve_hold_s)


@dataclass
class NodeReport:
    """What the node did (written by ``rig-sim run --report``, read by tests and benchmarks).

    ``sim_time_s / wall_time_s`` is the real-time factor (1 when the rig keeps up); ``catch_up_clipped``
    counts stalls longer than ``max_catch_up_s`` whose excess time was skipped rather than integrated;
    ``max_lag_s`` is the largest lag of the physics behind the wall clock found at a wake-up (real
    time) and ``max_lag_at_s`` the rig time when it happened, ``cpu_time_s`` the process CPU time
    spent in :meth:`RigNode.run`.
    ``bus_load`` is the emulated wire's load over the whole run, ``bus_load_peak_1s`` the highest over
    a whole one-second window (both ``None`` without ``wire_bitrate``); ``bus_load_1s`` the load of
    each whole window (the last hour at most). ``watchdog_silence_s`` is the
    command silence the watchdog measured when it tripped. ``valve_current_a`` / ``spool_norm`` are the
    valve's state at exit (0 at null). ``valve_holds`` counts the times the valve hold nulled a held
    command, ``valve_holds_waived`` (real time) the silences it let pass because the next command's
    tick showed a late delivery, not a controller stall; ``tick_gaps`` the lockstep commands that
    advanced more than one period, ``max_tick_gap`` the largest such gap in periods.
    """

    state: str = "OFF"
    first_fault: str = "NONE"
    clock: str = "realtime"
    commands_valid: int = 0
    commands_rejected: int = 0
    feedback_sent: int = 0
    hydraulics_sent: int = 0
    status_sent: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    catch_up_clipped: int = 0
    max_lag_s: float = 0.0
    max_lag_at_s: float = 0.0
    cpu_time_s: float | None = None
    bus_load: float | None = None
    bus_load_peak_1s: float | None = None
    bus_load_1s: list[float] = field(default_factory=list)
    watchdog_silence_s: float | None = None
    valve_current_a: float = 0.0
    spool_norm: float = 0.0
    faults_injected: dict[str, int] = field(default_factory=dict)
    valve_holds: int = 0
    valve_holds_waived: int = 0
    tick_gaps: int = 0
    max_tick_gap: int = 0
    link: dict[str, Any] = field(default_factory=dict)
    session_refusals: dict[str, int] = field(default_factory=dict)  # frames refused per reason
    transitions: list[tuple[float, str, str]] = field(default_factory=list)
