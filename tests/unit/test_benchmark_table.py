"""The J1..J9 table of ``rths benchmark`` (controller.commands.benchmark.benchmark_markdown)."""
from __future__ import annotations

import math

from controller.commands.benchmark import J_KEYS, benchmark_markdown


def _row(plant, comp, state, j2, **extra):
    row = {"plant": plant, "compensator": comp, "final_state": state, "J2_noise_floor_pct": 2.55,
           **{k: 1.0 for k in J_KEYS}, "J2_pct": j2}
    row.update(extra)
    return row


def test_the_table_has_a_row_per_run_with_missing_values_as_dashes():
    result = {"record": "elcentro", "scale": 0.4, "rate_hz": 1000.0, "params": {}, "plants": ["nominal"],
              "compensators": ["none", "osi"],
              "rows": [_row("nominal", "none", "DONE", 32.1234),
                       _row("nominal", "osi", "ABORT", math.nan, abort_reason="tracking_error",
                            completed_fraction=0.25, J1_ms=None)]}
    lines = benchmark_markdown(result).splitlines()
    rows = [line for line in lines if line.startswith("| nominal")]
    assert rows[0].split(" | ")[:6] == ["| nominal", "none", "DONE", "1.00", "32.12", "2.55"]
    assert rows[1].split(" | ")[:5] == ["| nominal", "osi", "ABORT (tracking_error, 25 %)", "–", "–"]
