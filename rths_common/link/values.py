"""The protocol's enumerations, built from the DBC's value tables (``VAL_`` lines of dbc/rths.dbc).

The DBC is the only definition of the protocol, its value tables included: the rig's states and
fault codes, the control requests and the command modes are read from it here, once, and both
programs take their names and numbers from these enums (``tests/unit/test_dbc.py`` checks that they
equal the DBC's tables). The members are ``IntEnum``: ``RigState.FAULT == 3`` and they go into a
frame as the integer they are; hot paths bind plain ``int(...)`` constants from them.
"""
from __future__ import annotations

from enum import IntEnum
from typing import Any

from rths_common.link.codec import load_database

__all__ = ["VALUE_TABLES", "RigState", "Fault", "ControlRequest", "CommandMode"]

# enum name -> (message, signal) whose value table defines it
VALUE_TABLES = {
    "RigState": ("RIG_Status", "rig_state"),
    "Fault": ("RIG_Status", "first_fault"),
    "ControlRequest": ("RTHS_Control", "control_request"),
    "CommandMode": ("RTHS_Command", "command_mode"),
}


def _from_value_tables() -> dict[str, Any]:
    db = load_database()  # the shipped DBC: the protocol both programs speak
    out: dict[str, Any] = {}
    for name, (message, signal) in VALUE_TABLES.items():
        choices: dict[Any, Any] = db.get_message_by_name(message).get_signal_by_name(signal).choices or {}
        members = [(str(label), int(value)) for value, label in choices.items()]
        out[name] = IntEnum(name, members, module=__name__)  # type: ignore[misc]
    return out


_ENUMS = _from_value_tables()
# Any to a type checker: the members come from the DBC at import, so no checker can list them
RigState: Any = _ENUMS["RigState"]
Fault: Any = _ENUMS["Fault"]
ControlRequest: Any = _ENUMS["ControlRequest"]
CommandMode: Any = _ENUMS["CommandMode"]
