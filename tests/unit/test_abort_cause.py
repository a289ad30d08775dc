"""Which aborts the machine caused (a stall) and which the test did (controller.runtime.safety)."""
from __future__ import annotations

import pytest

from controller.runtime.safety import machine_caused_abort


@pytest.mark.parametrize("run", [
    {"abort_reason": "feedback_timeout"},
    {"abort_reason": "overrun_streak"},
    {"abort_reason": "rig_not_ready"},
    {"abort_reason": "rig_fault", "rig_first_fault": "WATCHDOG"},          # the rig saw the commands stop
    {"abort_reason": "rig_fault", "rig_first_fault": "LOCKSTEP_TIMEOUT"},
])
def test_stalls_and_the_rig_watchdog_are_the_machine(run):
    assert machine_caused_abort(run)


@pytest.mark.parametrize("run", [
    {"abort_reason": None, "final_state": "DONE"},
    {"abort_reason": "tracking_error"},                                     # instability
    {"abort_reason": "non_finite"},
    {"abort_reason": "displacement_limit"},
    {"abort_reason": "interrupted"},                                        # the operator
    {"abort_reason": "rig_fault", "rig_first_fault": "STROKE_LIMIT"},       # the rig's limits: the test
    {"abort_reason": "rig_fault", "rig_first_fault": "SUPPLY_LOSS"},
    {"abort_reason": "rig_fault"},                                          # no fault named: not a stall
])
def test_the_test_own_aborts_are_not(run):
    assert not machine_caused_abort(run)
