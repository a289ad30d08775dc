"""The one text form of a value and the one percentile summary (controller/reports/numbers.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.reports.numbers import MISSING, fmt_number, fmt_value, percentiles


@pytest.mark.parametrize("value", [None, math.nan, math.inf, -math.inf, np.float64("nan")])
def test_missing_and_non_finite_values_read_as_a_dash(value):
    assert fmt_number(value) == MISSING


@pytest.mark.parametrize("value, spec, text", [(1.2345, ".2f", "1.23"), (3, ".1f", "3.0"),
                                               (np.float32(0.5), ".3f", "0.500"), (np.int64(7), "d", "7"),
                                               (True, ".2f", "yes"), ("DONE", ".2f", "DONE")])
def test_numbers_take_the_spec_and_other_values_their_name(value, spec, text):
    assert fmt_number(value, spec) == text


def test_percentiles_of_0_to_100_are_the_values_themselves():
    # numpy's linear interpolation on 0..100: the q-th percentile is q
    p = percentiles(np.arange(101.0), ("p50", "p90", "p99", "p999", "max", "mean"))
    assert p == {"p50": 50.0, "p90": 90.0, "p99": 99.0, "p999": pytest.approx(99.9), "max": 100.0, "mean": 50.0}


def test_an_empty_sample_has_nan_percentiles():
    p = percentiles(np.array([]), ("p50", "p99", "max", "mean"))
    assert list(p) == ["p50", "p99", "max", "mean"] and all(math.isnan(v) for v in p.values())


@pytest.mark.parametrize("key", ["median", "p", "px9", "min"])
def test_an_unknown_key_is_an_error_that_names_it(key):
    with pytest.raises(ValueError, match=repr(key)):
        percentiles([1.0, 2.0], ("p50", key))


def test_a_report_cell_keeps_integers_exact_and_formats_lists_and_tables_item_by_item():
    assert fmt_value(123456789) == "123456789" and fmt_value(np.int64(-4)) == "-4"
    assert fmt_value(2.0 / 3.0) == "0.6667" and fmt_value(True) == "yes"
    assert fmt_value([1.5, None, math.nan]) == f"1.5, {MISSING}, {MISSING}"
    assert fmt_value({"state": "ABORT", "cycle": 12, "t_s": 0.0125}) == "state=ABORT; cycle=12; t_s=0.0125"
