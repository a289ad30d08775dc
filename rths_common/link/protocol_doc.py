"""The protocol table of the README and docs/protocol.md, generated from the DBC so it cannot drift."""
from __future__ import annotations

import cantools

from rths_common.link.codec import SENDER, _data_ids

_SEND_TYPE = {"Cyclic": "cyclic", "Event": "event", "CyclicAndEvent": "cyclic + on change"}


def _cycle(msg) -> str:
    send = _SEND_TYPE.get(msg.send_type or "", msg.send_type or "")
    if msg.cycle_time:
        if msg.name in ("RTHS_Command", "RIG_Feedback"):
            return f"every cycle ({msg.cycle_time} ms at 1 kHz), {send}"
        if msg.name == "RIG_Hydraulics":
            return f"every 10 cycles ({msg.cycle_time} ms at 1 kHz), {send}"
        return f"{msg.cycle_time} ms, {send}"
    return send


def _signal(sig) -> str:
    unit = f" {sig.unit}" if sig.unit else ""
    rng = f"[{sig.minimum:.10g}, {sig.maximum:.10g}]{unit}" if sig.minimum is not None else ""
    res = f", {sig.scale:g}{unit}/LSB" if sig.unit and sig.scale != 1 else ""
    return f"`{sig.name}` {rng}{res}"


def _id_list(ids) -> str:
    """A DataIDList as a range where it is one (0x20..0x2F), else the 16 values."""
    if ids is None:
        return "?"
    if all(b - a == 1 for a, b in zip(ids, ids[1:])):
        return f"0x{ids[0]:02X}..0x{ids[-1]:02X}"
    return ", ".join(f"0x{i:02X}" for i in ids)


def protocol_table(db: cantools.database.can.Database) -> str:
    """Markdown table: one row per message (ID, name, direction, rate, E2E data ID, signals)."""
    rows = ["| ID | frame | from → to | rate | E2E DataIDList | signals (besides `e2e_crc`, `e2e_counter`) |",
            "|---|---|---|---|---|---|"]
    for msg in sorted(db.messages, key=lambda m: m.frame_id):
        sender = SENDER.get(msg.name, "?")
        receiver = "RIG" if sender == "RTHS" else "RTHS"
        sigs = "; ".join(_signal(s) for s in msg.signals if s.name not in ("e2e_crc", "e2e_counter"))
        rows.append(f"| 0x{msg.frame_id:03X} | `{msg.name}` | {sender} → {receiver} | {_cycle(msg)} | "
                    f"{_id_list(_data_ids(msg))} | {sigs} |")
    return "\n".join(rows) + "\n"
