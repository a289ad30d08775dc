"""The rig's states and fault codes: the values of RIG_Status ``rig_state`` and ``first_fault``, as
plain ints taken from the DBC's value tables (:mod:`rths_common.link.values`)."""
from rths_common.link.values import Fault, RigState

OFF, ARMED, RUNNING, FAULT = (int(s) for s in (RigState.OFF, RigState.ARMED, RigState.RUNNING, RigState.FAULT))
(F_WATCHDOG, F_STROKE, F_FORCE, F_SUPPLY, F_COMMAND_E2E, F_SENSOR, F_STOP, F_INTERNAL, F_LOCKSTEP) = (
    int(f) for f in (Fault.WATCHDOG, Fault.STROKE_LIMIT, Fault.FORCE_LIMIT, Fault.SUPPLY_LOSS, Fault.COMMAND_E2E,
                     Fault.SENSOR, Fault.STOP_REQUEST, Fault.INTERNAL, Fault.LOCKSTEP_TIMEOUT))
