"""The rig node across a controller stall: lockstep tick gaps, the valve hold, the watchdog in rig time."""
from __future__ import annotations

import pytest

from rig_sim import node as rn
from rig_sim.config import DEFAULT_VALVE_HOLD_S, RigConfig, benchmark_rig_config, default_rig_config, valve_hold_s
from rig_sim.node import NodeSettings
from rig_sim.plant import PlantSample
from rths_common.errors import ConfigError
from rths_common.tomlconfig import from_mapping, to_mapping
from tests.unit.test_rig_node import FakePlant, Harness

MS = 1_000_000


class TimedPlant(FakePlant):
    """Records (valve, duration) of every advance."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[tuple[float, float]] = []

    def advance(self, valve_v: float, duration_s: float) -> None:
        super().advance(valve_v, duration_s)
        self.steps.append((valve_v, duration_s))

    def sample(self) -> PlantSample:
        return super().sample()


def _lockstep(**settings):
    plant = TimedPlant()
    h = Harness(plant=plant, clock="lockstep", **settings)
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)
    return h, plant


def _send(h, tick: int, volts: float = 2.0, session: int | None = None) -> None:
    h.bus.inbox.append(h.ctrl.encode("RTHS_Command", {
        "command_mode": 1, "valve_cmd_v": volts, "cycle_count": tick % 65536,
        "session_id": h.session.tag if session is None else session}))
    h.node.poll(0.0)


def test_lockstep_advances_by_the_tick_difference_and_stale_ticks_are_refused():
    h, plant = _lockstep()
    for tick in (65534, 65535, 0, 1):   # one period per command, across the 16-bit wrap
        _send(h, tick)
    assert h.node._rig_ns == 4 * MS
    _send(h, 21)                        # the controller missed 19 deadlines: 20 periods
    assert h.node._rig_ns == 24 * MS
    assert h.node.report.tick_gaps == 1 and h.node.report.max_tick_gap == 20
    for tick in (21, 20, 65535):        # a repeat, one behind, far behind: replays, refused
        _send(h, tick)
    assert h.node._rig_ns == 24 * MS and h.node.report.commands_valid == 5
    assert h.node.session.refusals["stale_tick"] == 3
    _send(h, 22)                        # the session's own next tick is taken
    assert h.node._rig_ns == 25 * MS and h.node.state == rn.RUNNING


def test_lockstep_jump_beyond_the_stall_bound_is_refused_within_a_session():
    h, _ = _lockstep()
    _send(h, 0)
    _send(h, 202)                       # 202 periods: beyond max_catch_up_s (0.2 s = 200 periods)
    assert h.node._rig_ns == 1 * MS and h.node.session.refusals["tick_jump"] == 1
    _send(h, 200)                       # 200: a stall the rig rides through
    assert h.node._rig_ns == 201 * MS and h.node.report.catch_up_clipped == 0


def test_lockstep_gap_is_clipped_at_max_catch_up_outside_a_session():
    h = Harness(plant=TimedPlant(), clock="lockstep")  # OFF: null heartbeats of session 0
    _send(h, 0, 0.0, session=0)
    _send(h, 10_000, 0.0, session=0)    # 10 s at 1 kHz: clipped at max_catch_up_s (0.2 s)
    assert h.node._rig_ns == (1 + 200) * MS
    assert h.node.report.catch_up_clipped == 1


def test_valve_hold_nulls_the_held_command_inside_a_gap_and_the_rig_stays_running():
    h, plant = _lockstep(valve_hold_s=0.003)
    _send(h, 0, 2.0)
    _send(h, 1, 2.0)
    plant.steps.clear()
    _send(h, 11, 5.0)                    # 10 periods since the last command
    # 3 ms with the last command held, the other 7 at null; then the new command is taken
    assert [(v, round(d * 1e3, 9)) for v, d in plant.steps] == [(pytest.approx(2.0, abs=1e-3), 3.0),
                                                                (0.0, 7.0)]
    assert h.node.state == rn.RUNNING and h.node.report.valve_holds == 1
    assert h.node.valve_v == pytest.approx(5.0, abs=1e-3)
    plant.steps.clear()
    _send(h, 12, 5.0)                    # back to one period per command, valve driven
    assert [(round(v, 3), round(d * 1e3, 9)) for v, d in plant.steps] == [(5.0, 1.0)]


def test_without_valve_hold_a_gap_runs_on_with_the_held_command():
    h, plant = _lockstep(valve_hold_s=0.0)
    _send(h, 0, 2.0)
    plant.steps.clear()
    _send(h, 11, 2.0)
    assert [round(v, 3) for v, _ in plant.steps] == [2.0]
    assert sum(d for _, d in plant.steps) == pytest.approx(0.011)
    assert h.node.report.valve_holds == 0


def test_watchdog_trips_in_rig_time_inside_a_lockstep_gap():
    h, plant = _lockstep(valve_hold_s=0.003, watchdog_timeout_s=0.02)
    _send(h, 0, 2.0)
    _send(h, 20, 2.0)                    # a 20-period gap: silence == timeout, not more
    assert h.node.state == rn.RUNNING
    plant.steps.clear()
    _send(h, 41, 2.0)                    # 21 periods: FAULT at 20 ms, the rest at null
    assert h.node.state == rn.FAULT and h.node.first_fault == rn.F_WATCHDOG
    assert h.node.report.watchdog_silence_s == pytest.approx(0.02)
    assert [round(d * 1e3, 9) for _, d in plant.steps] == [3.0, 17.0, 1.0]
    assert [round(v, 3) for v, _ in plant.steps[1:]] == [0.0, 0.0]
    assert h.node.valve_v == 0.0         # the command that arrives after the trip is not obeyed


def test_realtime_valve_hold_nulls_the_valve_after_the_hold_time_and_stays_running():
    plant = TimedPlant()
    h = Harness(plant=plant, valve_hold_s=0.003, watchdog_timeout_s=0.02)
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)
    h.stream(0.01, volts=2.0)            # one command per ms
    plant.steps.clear()
    h.idle(0.01)                         # silent for 10 ms (the last command came 1 ms ago)
    held = sum(d for v, d in plant.steps if v != 0.0)
    assert held == pytest.approx(0.002, abs=1.01e-4)  # 3 ms after the last command, at the 0.1 ms step
    assert plant.steps[-1][0] == 0.0 and h.node.state == rn.RUNNING
    assert h.node.report.valve_holds == 1
    h.stream(0.002, volts=2.0)           # the next command drives the valve again
    assert plant.steps[-1][0] == pytest.approx(2.0, abs=1e-3)
    h.idle(0.03)                          # the watchdog still trips later
    assert h.node.state == rn.FAULT and h.node.first_fault == rn.F_WATCHDOG


@pytest.mark.parametrize("hold", [0.0005, 0.001, -0.001, 11.0])
def test_valve_hold_must_exceed_one_period(hold):
    with pytest.raises(ConfigError) as err:
        NodeSettings(valve_hold_s=hold)
    assert "valve_hold_s" in str(err.value)


def test_rig_file_valve_hold_defaults_by_profile_and_is_refused_for_the_benchmark_plant():
    assert valve_hold_s(default_rig_config()) == 0.003
    assert valve_hold_s(benchmark_rig_config()) == 0.0
    data = to_mapping(default_rig_config())
    data["safety"].pop("valve_hold_s", None)
    assert valve_hold_s(from_mapping(RigConfig, data)) == DEFAULT_VALVE_HOLD_S
    bench = to_mapping(benchmark_rig_config())
    bench["safety"]["valve_hold_s"] = 0.003
    with pytest.raises(ConfigError) as err:
        from_mapping(RigConfig, bench, source="bench.toml")
    assert err.value.key == "safety.valve_hold_s" and "position set-point" in str(err.value)


def _realtime_running(**settings):
    plant = TimedPlant()
    h = Harness(plant=plant, valve_hold_s=0.003, watchdog_timeout_s=0.02, **settings)
    h.control(rn.REQ_ARM)
    h.control(rn.REQ_RUN)
    h.stream(0.01, volts=2.0)            # one command per ms; the last one 1 ms ago
    plant.steps.clear()
    return h, plant


@pytest.mark.parametrize("jump, nulled", [(5, True), (0, False)])
def test_realtime_valve_hold_waits_for_the_tick_to_tell_a_stall_from_a_late_delivery(jump, nulled):
    """Silent 6 ms, then a command: if its tick jumped, the controller stalled (valve null from 3 ms
    after the last command); if not, the commands were only delivered late (bus, hub, or this
    process descheduled) and the valve stayed on the last command, as on a real bus."""
    h, plant = _realtime_running()
    h.idle(0.005)
    assert h.node._hold_waiting       # integrated up to the hold instant, no further
    assert sum(d for _, d in plant.steps) == pytest.approx(0.002, abs=1.01e-4)
    h.k += jump
    h.command(2.0)
    held = sum(d for v, d in plant.steps if v != 0.0)
    assert held == pytest.approx(0.002 if nulled else 0.005, abs=1.01e-4)  # (1 ms before the clear)
    assert (h.node.report.valve_holds, h.node.report.valve_holds_waived) == ((1, 0) if nulled else (0, 1))
    assert h.node.state == rn.RUNNING and h.node.valve_v == pytest.approx(2.0, abs=1e-3)
    assert h.node.report.max_lag_s < 0.0012  # the wait is not the rig falling behind
