#!/usr/bin/env python3
"""Print the protocol table (markdown) generated from dbc/rths.dbc, for README.md and docs/protocol.md.

    python tools/protocol_table.py            # print
    python tools/protocol_table.py --check    # exit 1 if README.md's table is out of date
"""
import sys
from pathlib import Path

from rths_common.link.codec import load_database
from rths_common.link.protocol_doc import protocol_table

table = protocol_table(load_database(Path(__file__).resolve().parents[1] / "dbc" / "rths.dbc"))
if "--check" in sys.argv:
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    sys.exit(0 if table in readme else 1)
print(table, end="")
