"""The rig's side of the protocol as the controller compares it: states, requests and fault names as
plain ints and strings, from the DBC's value tables (:mod:`rths_common.link.values`)."""
from __future__ import annotations

from rths_common.link.values import ControlRequest, Fault, RigState

# The protocol's values as plain ints (the cycle compares them), from the DBC's value tables.
RIG_OFF, RIG_ARMED, RIG_RUNNING, RIG_FAULT = (
    int(s) for s in (RigState.OFF, RigState.ARMED, RigState.RUNNING, RigState.FAULT))
RIG_STATE_NAMES = {**{int(s): s.name for s in RigState}, -1: "UNKNOWN"}
REQ_ARM, REQ_RUN, REQ_HOLD, REQ_STOP, REQ_RESET = (
    int(r) for r in (ControlRequest.ARM, ControlRequest.RUN, ControlRequest.HOLD, ControlRequest.STOP,
                     ControlRequest.RESET_FAULTS))
FAULT_NAMES = {int(f): f.name for f in Fault if f != Fault.NONE}  # no fault: None in the results
