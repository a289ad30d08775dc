"""The protocol as an AUTOSAR 4 system description (ARXML), generated from the DBC, E2E included.

A DBC has no standard place for AUTOSAR E2E: our ``E2E_DataIDList`` attribute is read by this project
only, so cantools' own ``compute_profile2_crc(payload, message)`` returns None for a message loaded from
the DBC. ARXML has one (an ``END-TO-END-PROTECTION-SET`` whose ``PROFILE_02`` lists the 16 data IDs
of each I-PDU), and cantools loads it into ``message.autosar.e2e``: then a third-party tool checks our
frames with no code of ours (``cantools.autosar.check_profile2_crc(frame.data, message)``).

:func:`arxml_from_dbc` writes one CAN cluster with a frame, an I-PDU and its I-signals per message
(start bit, length, byte order, signedness, linear scaling with its limits, unit), and one E2E
protection per message. Value tables stay in the DBC (a TEXTTABLE would hide the scaling from the
loader this is tested against). ``dbc/rths.arxml`` is this output for ``dbc/rths.dbc``;
``tools/dbc_to_arxml.py`` regenerates it and ``tests/unit/test_arxml.py`` keeps the two equal.
"""
from __future__ import annotations

from typing import Any
from xml.sax.saxutils import escape

from rths_common.link.codec import _data_ids

__all__ = ["arxml_from_dbc"]

_NS = "http://autosar.org/schema/r4.0"
_CLUSTER = "RTHS_CAN"


def _num(x: float) -> str:
    return repr(float(x)) if not float(x).is_integer() else str(int(x))


def _raw_limits(sig: Any) -> tuple[int, int]:
    """The signal's DBC min/max as raw values (what ARXML's LOWER-/UPPER-LIMIT hold)."""
    lo_raw = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi_raw = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    lo = lo_raw if sig.minimum is None else round((sig.minimum - sig.offset) / sig.scale)
    hi = hi_raw if sig.maximum is None else round((sig.maximum - sig.offset) / sig.scale)
    return max(lo, lo_raw), min(hi, hi_raw)


def _signal_elements(msg: Any) -> tuple[list[str], list[str], list[str], list[str]]:
    mappings: list[str] = []
    isignals: list[str] = []
    syssignals: list[str] = []
    compu: list[str] = []
    for sig in msg.signals:
        key = f"{msg.name}__{sig.name}"
        order = "MOST-SIGNIFICANT-BYTE-LAST" if sig.byte_order == "little_endian" else "MOST-SIGNIFICANT-BYTE-FIRST"
        mappings.append(f"""
            <I-SIGNAL-TO-I-PDU-MAPPING>
              <SHORT-NAME>{key}</SHORT-NAME>
              <I-SIGNAL-REF DEST="I-SIGNAL">/ISignal_{msg.name}/{sig.name}</I-SIGNAL-REF>
              <PACKING-BYTE-ORDER>{order}</PACKING-BYTE-ORDER>
              <START-POSITION>{sig.start}</START-POSITION>
            </I-SIGNAL-TO-I-PDU-MAPPING>""")
        isignals.append(f"""
        <I-SIGNAL>
          <SHORT-NAME>{sig.name}</SHORT-NAME>
          <LENGTH>{sig.length}</LENGTH>
          <NETWORK-REPRESENTATION-PROPS>
            <SW-DATA-DEF-PROPS-VARIANTS>
              <SW-DATA-DEF-PROPS-CONDITIONAL>
                <BASE-TYPE-REF DEST="SW-BASE-TYPE">/BaseType/{"SINT" if sig.is_signed else "UINT"}</BASE-TYPE-REF>
              </SW-DATA-DEF-PROPS-CONDITIONAL>
            </SW-DATA-DEF-PROPS-VARIANTS>
          </NETWORK-REPRESENTATION-PROPS>
          <SYSTEM-SIGNAL-REF DEST="SYSTEM-SIGNAL">/Signal_{msg.name}/{sig.name}</SYSTEM-SIGNAL-REF>
        </I-SIGNAL>""")
        syssignals.append(f"""
        <SYSTEM-SIGNAL>
          <SHORT-NAME>{sig.name}</SHORT-NAME>
          <PHYSICAL-PROPS>
            <SW-DATA-DEF-PROPS-VARIANTS>
              <SW-DATA-DEF-PROPS-CONDITIONAL>
                <COMPU-METHOD-REF DEST="COMPU-METHOD">/Semantics/{key}</COMPU-METHOD-REF>
                <UNIT-REF DEST="UNIT">/Unit/{_unit_name(sig.unit)}</UNIT-REF>
              </SW-DATA-DEF-PROPS-CONDITIONAL>
            </SW-DATA-DEF-PROPS-VARIANTS>
          </PHYSICAL-PROPS>
        </SYSTEM-SIGNAL>""")
        lo, hi = _raw_limits(sig)
        compu.append(f"""
        <COMPU-METHOD>
          <SHORT-NAME>{key}</SHORT-NAME>
          <CATEGORY>LINEAR</CATEGORY>
          <COMPU-INTERNAL-TO-PHYS>
            <COMPU-SCALES>
              <COMPU-SCALE>
                <LOWER-LIMIT INTERVAL-TYPE="CLOSED">{lo}</LOWER-LIMIT>
                <UPPER-LIMIT INTERVAL-TYPE="CLOSED">{hi}</UPPER-LIMIT>
                <COMPU-RATIONAL-COEFFS>
                  <COMPU-NUMERATOR><V>{_num(sig.offset)}</V><V>{_num(sig.scale)}</V></COMPU-NUMERATOR>
                  <COMPU-DENOMINATOR><V>1</V></COMPU-DENOMINATOR>
                </COMPU-RATIONAL-COEFFS>
              </COMPU-SCALE>
            </COMPU-SCALES>
          </COMPU-INTERNAL-TO-PHYS>
        </COMPU-METHOD>""")
    return mappings, isignals, syssignals, compu


def _unit_name(unit: str | None) -> str:
    return {"": "NoUnit", None: "NoUnit"}.get(unit, f"U_{unit}")


def _package(name: str, elements: list[str]) -> str:
    return f"""
    <AR-PACKAGE>
      <SHORT-NAME>{name}</SHORT-NAME>
      <ELEMENTS>{"".join(elements)}
      </ELEMENTS>
    </AR-PACKAGE>"""


def arxml_from_dbc(db: Any) -> str:
    """The ARXML text of ``db`` (a cantools database of this protocol)."""
    msgs = sorted(db.messages, key=lambda m: m.frame_id)
    triggerings, frames, pdus, isignals, syssignals, compu, e2e = [], [], [], [], [], [], []
    for msg in msgs:
        triggerings.append(f"""
                    <CAN-FRAME-TRIGGERING>
                      <SHORT-NAME>FT_{msg.name}</SHORT-NAME>
                      <FRAME-REF DEST="CAN-FRAME">/Frame/{msg.name}</FRAME-REF>
                      <CAN-ADDRESSING-MODE>{"EXTENDED" if msg.is_extended_frame else "STANDARD"}</CAN-ADDRESSING-MODE>
                      <CAN-FRAME-RX-BEHAVIOR>CAN-20</CAN-FRAME-RX-BEHAVIOR>
                      <CAN-FRAME-TX-BEHAVIOR>CAN-20</CAN-FRAME-TX-BEHAVIOR>
                      <IDENTIFIER>{msg.frame_id}</IDENTIFIER>
                    </CAN-FRAME-TRIGGERING>""")
        comment = escape(str(msg.comment)) if msg.comment else ""
        frames.append(f"""
        <CAN-FRAME>
          <SHORT-NAME>{msg.name}</SHORT-NAME>
          <DESC><L-2 L="EN">{comment}</L-2></DESC>
          <FRAME-LENGTH>{msg.length}</FRAME-LENGTH>
          <PDU-TO-FRAME-MAPPINGS>
            <PDU-TO-FRAME-MAPPING>
              <SHORT-NAME>PTF_{msg.name}</SHORT-NAME>
              <PACKING-BYTE-ORDER>MOST-SIGNIFICANT-BYTE-LAST</PACKING-BYTE-ORDER>
              <PDU-REF DEST="I-SIGNAL-I-PDU">/PDU/{msg.name}</PDU-REF>
              <START-POSITION>0</START-POSITION>
            </PDU-TO-FRAME-MAPPING>
          </PDU-TO-FRAME-MAPPINGS>
        </CAN-FRAME>""")
        mappings, isig, ssig, cm = _signal_elements(msg)
        isignals.append(_package(f"ISignal_{msg.name}", isig))
        syssignals.append(_package(f"Signal_{msg.name}", ssig))
        compu += cm
        pdus.append(f"""
        <I-SIGNAL-I-PDU>
          <SHORT-NAME>{msg.name}</SHORT-NAME>
          <LENGTH>{msg.length}</LENGTH>
          <I-SIGNAL-TO-PDU-MAPPINGS>{"".join(mappings)}
          </I-SIGNAL-TO-PDU-MAPPINGS>
          <UNUSED-BIT-PATTERN>0</UNUSED-BIT-PATTERN>
        </I-SIGNAL-I-PDU>""")
        ids = _data_ids(msg)
        if ids is not None:
            e2e.append(f"""
            <END-TO-END-PROTECTION>
              <SHORT-NAME>E2E_{msg.name}</SHORT-NAME>
              <END-TO-END-PROFILE>
                <CATEGORY>PROFILE_02</CATEGORY>
                <DATA-IDS>{"".join(f"<DATA-ID>{i}</DATA-ID>" for i in ids)}</DATA-IDS>
                <DATA-LENGTH>{8 * msg.length}</DATA-LENGTH>
                <MAX-DELTA-COUNTER-INIT>1</MAX-DELTA-COUNTER-INIT>
              </END-TO-END-PROFILE>
              <END-TO-END-PROTECTION-I-SIGNAL-I-PDUS>
                <END-TO-END-PROTECTION-I-SIGNAL-I-PDU>
                  <I-SIGNAL-I-PDU-REF DEST="I-SIGNAL-I-PDU">/PDU/{msg.name}</I-SIGNAL-I-PDU-REF>
                </END-TO-END-PROTECTION-I-SIGNAL-I-PDU>
              </END-TO-END-PROTECTION-I-SIGNAL-I-PDUS>
            </END-TO-END-PROTECTION>""")
    units = sorted({_unit_name(s.unit) for m in msgs for s in m.signals})
    unit_elems = [f"""
        <UNIT>
          <SHORT-NAME>{u}</SHORT-NAME>
          <DISPLAY-NAME>{"" if u == "NoUnit" else u[2:]}</DISPLAY-NAME>
        </UNIT>""" for u in units]
    base = [f"""
        <SW-BASE-TYPE>
          <SHORT-NAME>{n}</SHORT-NAME>
          <CATEGORY>FIXED_LENGTH</CATEGORY>
          <BASE-TYPE-ENCODING>{enc}</BASE-TYPE-ENCODING>
        </SW-BASE-TYPE>""" for n, enc in (("SINT", "2C"), ("UINT", "NONE"))]
    cluster = f"""
        <CAN-CLUSTER>
          <SHORT-NAME>{_CLUSTER}</SHORT-NAME>
          <CAN-CLUSTER-VARIANTS>
            <CAN-CLUSTER-CONDITIONAL>
              <BAUDRATE>1000000</BAUDRATE>
              <PHYSICAL-CHANNELS>
                <CAN-PHYSICAL-CHANNEL>
                  <SHORT-NAME>CHNL</SHORT-NAME>
                  <FRAME-TRIGGERINGS>{"".join(triggerings)}
                  </FRAME-TRIGGERINGS>
                </CAN-PHYSICAL-CHANNEL>
              </PHYSICAL-CHANNELS>
              <PROTOCOL-NAME>CAN</PROTOCOL-NAME>
            </CAN-CLUSTER-CONDITIONAL>
          </CAN-CLUSTER-VARIANTS>
        </CAN-CLUSTER>"""
    e2e_set = f"""
        <END-TO-END-PROTECTION-SET>
          <SHORT-NAME>RTHS_E2E</SHORT-NAME>
          <END-TO-END-PROTECTIONS>{"".join(e2e)}
          </END-TO-END-PROTECTIONS>
        </END-TO-END-PROTECTION-SET>"""
    version = escape(str(db.version or ""))
    return (f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- Generated from dbc/rths.dbc ({version}) by tools/dbc_to_arxml.py: do not edit, regenerate. -->
<AUTOSAR xmlns="{_NS}" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" """
            f"""xsi:schemaLocation="{_NS} AUTOSAR_4-2-2.xsd">
  <AR-PACKAGES>""" + _package("Cluster", [cluster]) + _package("Frame", frames) + _package("PDU", pdus)
            + "".join(isignals) + "".join(syssignals) + _package("Semantics", compu)
            + _package("Unit", unit_elems) + _package("BaseType", base) + _package("E2E", [e2e_set]) + """
  </AR-PACKAGES>
</AUTOSAR>
""")
