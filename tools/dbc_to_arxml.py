#!/usr/bin/env python3
"""Write dbc/rths.arxml from dbc/rths.dbc: the protocol with its AUTOSAR E2E profile 2 DataIDLists in
a form third-party tools read (cantools loads it into ``message.autosar.e2e``).

    python tools/dbc_to_arxml.py            # rewrite dbc/rths.arxml
    python tools/dbc_to_arxml.py --check    # exit 1 if it is out of date
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from rths_common.link.arxml import arxml_from_dbc  # noqa: E402
from rths_common.link.codec import default_dbc_path, load_database  # noqa: E402

target = default_dbc_path().with_suffix(".arxml")
text = arxml_from_dbc(load_database())
if "--check" in sys.argv:
    sys.exit(0 if target.exists() and target.read_text() == text else 1)
target.write_text(text)
print(f"wrote {target}")
