"""Ground-motion records: the vendored El Centro record, readers, transforms, bad input."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from controller.substructure import ground_motions as gm
from rths_common.errors import RecordError

FILES = Path(__file__).resolve().parents[1] / "files"
DATA = Path(gm.__file__).resolve().parent / "data"
G = gm.G_M_PER_S2


# ----------------------------------------------------------------------------- El Centro

def test_elcentro_is_the_1559_point_record():
    m = gm.load_motion("elcentro")
    s = gm.summary(m)
    assert s["n_points"] == 1559
    assert s["dt_s"] == pytest.approx(0.02, abs=1e-12)
    assert m.start_s == pytest.approx(0.02)          # first sample at 0.02 s, at rest at t = 0
    assert s["duration_s"] == pytest.approx(31.18)
    assert s["pga_g"] == pytest.approx(0.319, rel=0.01)  # acceptance: within 1 % of 0.319 g
    assert s["pga_m_per_s2"] == pytest.approx(s["pga_g"] * G)
    assert s["time_of_pga_s"] == pytest.approx(2.04)


def test_elcentro_provenance_hash_matches_the_file():
    text = (DATA / "PROVENANCE.md").read_text()
    digest = hashlib.sha256((DATA / "elcentro_ns_1940.csv").read_bytes()).hexdigest()
    assert digest in text


def test_elcentro_resampled_starts_at_rest_and_keeps_the_samples():
    raw = gm.load_motion("elcentro")
    m = gm.load_motion("elcentro", dt_s=0.001)
    assert m.start_s == 0.0 and m.acc_m_per_s2[0] == 0.0
    assert m.n_points == 31181                       # 0 .. 31.18 s at 1 ms
    # every original sample is reproduced exactly at its time (linear interpolation)
    idx = np.round(raw.time_s / 0.001).astype(int)
    np.testing.assert_allclose(m.acc_m_per_s2[idx], raw.acc_m_per_s2, rtol=0, atol=1e-12)
    # between 0 and the first sample: the ramp from rest
    assert m.acc_m_per_s2[10] == pytest.approx(0.5 * raw.acc_m_per_s2[0])


# ----------------------------------------------------------------------------- readers

def test_at2_reader_values_dt_and_units():
    m = gm.read_at2(FILES / "sample_peer.AT2")
    assert m.n_points == 12 and m.dt_s == pytest.approx(0.01)
    assert m.acc_m_per_s2[3] == pytest.approx(0.1 * G)
    assert m.acc_m_per_s2[4] == pytest.approx(-0.25 * G)
    assert m.pga_m_per_s2 == pytest.approx(0.25 * G)
    assert m.source.endswith("sample_peer.AT2")


def test_at2_reader_old_header():
    m = gm.load_motion(FILES / "sample_peer_oldformat.AT2")
    assert m.n_points == 6 and m.dt_s == pytest.approx(0.005)
    assert m.acc_m_per_s2[-1] == pytest.approx(0.06 * G)


def test_two_column_reader_units_comments_header():
    m = gm.read_two_column(FILES / "sample_two_column.txt", units="m/s2")
    assert m.n_points == 7 and m.dt_s == pytest.approx(0.005) and m.start_s == 0.0
    np.testing.assert_allclose(m.acc_m_per_s2, [0, 0.1, -0.2, 0.4, -0.3, 0.05, 0])
    g = gm.load_motion(FILES / "sample_two_column_g.csv", units="g")
    assert g.start_s == pytest.approx(0.01)
    assert g.acc_m_per_s2[2] == pytest.approx(0.04 * G)


def test_transform_scale_time_scale_pad():
    m = gm.read_two_column(FILES / "sample_two_column.txt", units="m/s2")
    t = gm.transform(m, scale=0.4, time_scale=0.5, pad_s=0.01)
    assert t.dt_s == pytest.approx(0.0025)
    assert t.n_points == 7 + 4                       # 0.01 s of zeros at 2.5 ms
    np.testing.assert_allclose(t.acc_m_per_s2[:7], 0.4 * m.acc_m_per_s2)
    assert np.all(t.acc_m_per_s2[7:] == 0)
    assert t.duration_s == pytest.approx(0.015 + 0.01)


def test_resample_linear():
    m = gm.GroundMotion(np.array([0.0, 1.0, -1.0]), 0.1)
    r = gm.resample(m, 0.025)
    np.testing.assert_allclose(r.acc_m_per_s2, [0, .25, .5, .75, 1, .5, 0, -.5, -1], atol=1e-12)


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("body, line, words", [
    ("0 0\n0.01 0.1\n0.02 abc\n", 3, "expected a number"),
    ("0 0\n0.01 nan\n", 2, "finite"),
    ("0 0\n0.01 0.1\n0.01 0.2\n", 3, "time must increase"),
    ("0 0\n0.02 0.1\n0.01 0.2\n", 3, "time must increase"),
    ("0 0\n0.01 0.1\n0.02 0.1\n0.05 0.3\n0.06 0\n", 4, "non-uniform"),
    ("0 0\n0.01 0.1 7\n", 2, "expected 2 columns"),
])
def test_bad_two_column_names_file_and_line(tmp_path, body, line, words):
    path = tmp_path / "bad.txt"
    path.write_text(body)
    with pytest.raises(RecordError) as info:
        gm.read_two_column(path, units="m/s2")
    msg = str(info.value)
    assert str(path) in msg and f"line {line}" in msg and words in msg


@pytest.mark.parametrize("header4, values, line, words", [
    ("NPTS=      4, DT=   .0100 SEC", "0.1 0.2\n0.3 0.4 0.5\n", 6, "more values than NPTS"),
    ("NPTS=      4, DT=   .0100 SEC", "0.1 0.2\n0.3\n", 6, "expected NPTS = 4 values, got 3"),
    ("NPTS=      4, DT=   .0100 SEC", "0.1 0.2\n0.3 x\n", 6, "expected a number"),
    ("NPTS=      4, DT=   .0100 SEC", "0.1 NaN\n0.3 0.4\n", 5, "finite"),
    ("NPTS=4 DX=.01", "0.1\n", 4, "NPTS="),
])
def test_bad_at2_names_file_and_line(tmp_path, header4, values, line, words):
    path = tmp_path / "bad.AT2"
    path.write_text(f"PEER NGA STRONG MOTION DATABASE RECORD\nev\nACCELERATION TIME SERIES IN UNITS OF G\n"
                    f"{header4}\n{values}")
    with pytest.raises(RecordError) as info:
        gm.load_motion(path)
    msg = str(info.value)
    assert str(path) in msg and f"line {line}" in msg and words in msg


def test_at2_other_units_refused():
    lines = ["t", "ev", "VELOCITY TIME SERIES IN UNITS OF CM/S", "NPTS= 1, DT= .01 SEC", "1.0"]
    with pytest.raises(RecordError, match="line 3.*UNITS OF G"):
        gm.parse_at2(lines, source="x.AT2")


def test_missing_file_and_bad_units(tmp_path):
    with pytest.raises(RecordError, match="not found"):
        gm.load_motion(tmp_path / "nope.txt")
    with pytest.raises(RecordError, match="units"):
        gm.parse_two_column(["0 0", "1 1"], units="furlongs")


def test_plot_motion_writes_a_figure(tmp_path):
    from controller.substructure.plots import plot_motion

    out = plot_motion(gm.load_motion("elcentro"), tmp_path / "elcentro.png")
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(dt=st.sampled_from([0.001, 0.005, 0.01, 0.02, 0.0025]),
       values=st.lists(st.floats(-5, 5, allow_nan=False, allow_infinity=False), min_size=2,
                       max_size=60),
       sep=st.sampled_from([" ", ",", "\t", ";"]))
def test_two_column_round_trip(dt, values, sep):
    """Whatever a lab writes with %.6f times and repr values reads back exactly."""
    lines = [f"{k * dt:.6f}{sep}{v!r}" for k, v in enumerate(values)]
    m = gm.parse_two_column(lines, units="m/s2", source="prop")
    assert m.n_points == len(values) and m.dt_s == pytest.approx(dt, rel=1e-9)
    np.testing.assert_array_equal(m.acc_m_per_s2, values)
