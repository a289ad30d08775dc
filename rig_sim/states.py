"""The rig's states and fault codes (the values of RIG_Status rig_state and first_fault, dbc/rths.dbc)."""

OFF, ARMED, RUNNING, FAULT = 0, 1, 2, 3
F_WATCHDOG, F_STROKE, F_FORCE, F_SUPPLY, F_COMMAND_E2E, F_SENSOR, F_STOP, F_INTERNAL, F_LOCKSTEP = range(1, 10)
