"""Malformed test definitions, rig configurations, DBC files and records, fuzzed with hypothesis.

Every loader either accepts its input or raises one of the project's errors (:class:`RthsError`
subclasses: ConfigError, RecordError, DbcError) — never a bare ValueError/KeyError/TypeError/
MemoryError from deep inside. The command-line programs map those to ``error: ...`` and exit 2
(a handful of subprocess checks at the end). In-process for speed; the CI form runs ~60-150
examples per loader, the long form (``--long``) 10x more.
"""
from __future__ import annotations

import copy
import math
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rths_common.errors import RthsError
from tests.conftest import REPO, program
from tests.reliability.conftest import HYBRID, TRACKING

pytestmark = pytest.mark.reliability

RIG_TOML = REPO / "rig_sim" / "data" / "default_rig.toml"


def _examples(request, n: int) -> int:
    return n * 10 if request.config.getoption("--long") else n


# ------------------------------------------------------------------------------------------- strategies
_odd_floats = st.sampled_from([0.0, -0.0, -1.0, 1e-300, 1e-9, 0.5, 1.0, 2.0, 7.0, 1e3, 1e6, 1e12, 1e300,
                               math.inf, -math.inf, math.nan, -1e6])
_scalars = st.one_of(
    st.integers(min_value=-(2 ** 63), max_value=2 ** 63 - 1), st.sampled_from([0, -1, 1, 2, 10 ** 9]),
    st.floats(allow_nan=True, allow_infinity=True), _odd_floats,
    st.text(max_size=12), st.sampled_from(["", "osi", "none", "pid", "lockstep", "elcentro", "sine", "g"]),
    st.booleans())
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(min_size=1, max_size=8),
                                                                         inner, max_size=3)), max_leaves=6)
_ops = st.lists(st.tuples(st.sampled_from(["set", "scale", "delete", "add", "retype"]),
                          st.lists(st.integers(min_value=0, max_value=50), min_size=1, max_size=4),
                          _values, st.text(min_size=1, max_size=10), _odd_floats), min_size=1, max_size=4)


def _mutate(doc: dict, ops) -> dict:
    """Apply mutations at pseudo-random places of a nested TOML mapping."""
    doc = copy.deepcopy(doc)
    for kind, picks, value, new_key, factor in ops:
        node = doc
        for p in picks[:-1]:
            tables = [k for k, v in node.items() if isinstance(v, dict)]
            if not tables or p % 4 == 0:
                break
            node = node[tables[p % len(tables)]]
        keys = list(node)
        key = keys[picks[-1] % len(keys)] if keys else None
        if kind == "add" or key is None:
            node[new_key] = value
        elif kind == "delete":
            del node[key]
        elif kind == "set":
            node[key] = value
        elif kind == "scale":  # a near-valid variation of a number (0, negative, huge, NaN ...)
            v = node[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                node[key] = value
            elif isinstance(v, int):
                node[key] = int(v * factor) if math.isfinite(v * factor) and abs(v * factor) < 2 ** 63 else -v
            else:
                node[key] = v * factor if not math.isnan(factor) else factor
        else:  # retype: a table becomes a value and a value a table
            node[key] = value if isinstance(node[key], dict) else {"x": node[key]}
    return doc


def _write(path: Path, doc: dict) -> bool:
    try:
        path.write_text(tomli_w.dumps(doc))
        return True
    except (TypeError, ValueError):  # tomli_w refuses some shapes (e.g. mixed key types): not our input
        return False


def _text_mutations(text: str, data) -> str:
    """Random byte-level damage: cut, duplicate, replace and insert characters."""
    chars = list(text)
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["cut", "dup", "replace", "insert", "truncate"]))
        i = data.draw(st.integers(0, max(0, len(chars) - 1)))
        if op == "cut":
            del chars[i:i + data.draw(st.integers(1, 20))]
        elif op == "dup":
            chars[i:i] = chars[i:i + data.draw(st.integers(1, 40))]
        elif op == "replace" and chars:
            chars[i] = data.draw(st.sampled_from(list("=[]\"'.,#\n 0123456789-eE+abcx\x00\t{}")))
        elif op == "insert":
            chars[i:i] = list(data.draw(st.text(max_size=8)))
        else:
            del chars[i:]
    return "".join(chars)


def _only_project_errors(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except RthsError:
        return None


# --------------------------------------------------------------------------------------- test definitions
def _load_and_build(path: Path, base_dir: Path):
    from controller.commands.runner import build_source
    from controller.config.testdef import load_test

    cfg = load_test(path)
    # what `rths run` does next, before opening the bus: build the target / the hybrid substructure
    if cfg.test.kind == "tracking" or cfg.hybrid.get("duration_s", 1.0) * cfg.test.rate_hz < 2e5:
        build_source(cfg, base_dir)
    return cfg


@pytest.mark.parametrize("base", [TRACKING, HYBRID], ids=["tracking", "hybrid"])
def test_mutated_test_definitions_give_project_errors(base, tmp_path_factory, request):
    doc0 = tomllib.loads(base.read_text())
    folder = tmp_path_factory.mktemp("testdefs")

    @settings(max_examples=_examples(request, 60), deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(ops=_ops)
    def check(ops):
        path = folder / "test.toml"
        if _write(path, _mutate(doc0, ops)):
            _only_project_errors(_load_and_build, path, base.parent)

    check()


def test_damaged_test_definition_text_gives_project_errors(tmp_path_factory, request):
    text0 = HYBRID.read_text()
    folder = tmp_path_factory.mktemp("testtext")

    @settings(max_examples=_examples(request, 80), deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(data=st.data())
    def check(data):
        path = folder / "test.toml"
        path.write_text(_text_mutations(text0, data), errors="surrogatepass")
        _only_project_errors(_load_and_build, path, HYBRID.parent)

    check()


# ---------------------------------------------------------------------------------------- rig configuration
def _load_rig(path: Path):
    from rig_sim.config import load_rig_config
    from rig_sim.plant import build_plant

    cfg = load_rig_config(path)
    plant = build_plant(cfg, seed=1)  # what `rig-sim run` does next
    plant.advance(1.0, 0.002)
    return cfg


def test_mutated_rig_configs_give_project_errors(tmp_path_factory, request):
    doc0 = tomllib.loads(RIG_TOML.read_text())
    folder = tmp_path_factory.mktemp("rigcfg")

    @settings(max_examples=_examples(request, 80), deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(ops=_ops)
    def check(ops):
        path = folder / "rig.toml"
        if _write(path, _mutate(doc0, ops)):
            _only_project_errors(_load_rig, path)

    check()


# ------------------------------------------------------------------------------------------------- DBC
def _load_dbc(path: Path):
    import can

    from rths_common.link.codec import Link, load_database

    db = load_database(path)
    # a database that loads must give working links that never raise on receipt
    for node in ("RTHS", "RIG"):
        link = Link(node, db)
        for fid in (0x100, 0x110, 0x120, 0x130, 0x140, 0x7FF):
            link.classify(can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False), 0)
    return db


def test_damaged_dbc_files_give_project_errors(tmp_path_factory, request):
    from rths_common.link.codec import default_dbc_path

    text0 = Path(default_dbc_path()).read_text()
    folder = tmp_path_factory.mktemp("dbc")

    @settings(max_examples=_examples(request, 60), deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(data=st.data())
    def check(data):
        path = folder / "rths.dbc"
        lines = text0.splitlines()
        if data.draw(st.booleans()):  # line-level damage: drop / duplicate / swap lines
            for _ in range(data.draw(st.integers(1, 4))):
                i = data.draw(st.integers(0, len(lines) - 1))
                op = data.draw(st.sampled_from(["drop", "dup", "swap"]))
                if op == "drop":
                    del lines[i]
                elif op == "dup":
                    lines.insert(i, lines[i])
                else:
                    j = data.draw(st.integers(0, len(lines) - 1))
                    lines[i], lines[j] = lines[j], lines[i]
            text = "\n".join(lines)
        else:
            text = _text_mutations(text0, data)
        path.write_bytes(text.encode("utf-8", "surrogatepass"))
        _only_project_errors(_load_dbc, path)

    check()


# ------------------------------------------------------------------------------------------------ records
_record_lines = st.lists(st.one_of(
    st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True))
    .map(lambda p: f"{p[0]!r} {p[1]!r}"),
    st.tuples(st.integers(-5, 50), st.integers(-3, 3)).map(lambda p: f"{p[0] * 0.02:.4f}, {p[1] * 0.1}"),
    st.text(max_size=20), st.sampled_from(["", "# c", "time acc", "NPTS= 3, DT= 0.01 SEC", "UNITS OF G",
                                           "1 2 3", "0.0;0.1", "nan nan", "1e400 0"])), max_size=12)


@given(lines=_record_lines, units=st.sampled_from(["g", "m/s2", "cm/s2", "furlong"]))
@settings(max_examples=300, deadline=None, database=None)
def test_record_parsers_give_record_errors(lines, units):
    from controller.config.targets import parse_displacement_text
    from controller.substructure.ground_motions import parse_at2, parse_two_column

    _only_project_errors(parse_two_column, lines, units=units, source="fuzz")
    _only_project_errors(parse_at2, ["PEER", "title", "UNITS OF G", "NPTS= 4, DT= 0.01 SEC"] + lines,
                         source="fuzz")
    _only_project_errors(parse_at2, lines, source="fuzz")
    result = _only_project_errors(parse_displacement_text, "\n".join(lines), source="fuzz")
    if result is not None:  # what it accepts is what it promises: finite, strictly increasing times
        t, d = result
        assert len(t) >= 2 and np.all(np.isfinite(t)) and np.all(np.diff(t) > 0) and np.all(np.isfinite(d))


@given(raw=st.binary(max_size=200))
@settings(max_examples=100, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_record_files_of_random_bytes_give_record_errors(raw, tmp_path):
    from controller.config.targets import read_displacement_file
    from controller.substructure.ground_motions import read_at2, read_two_column

    path = tmp_path / "record.txt"
    path.write_bytes(raw)
    for reader in (read_at2, read_two_column, read_displacement_file):
        _only_project_errors(reader, path)


# ------------------------------------------------------------------------------------ the programs (CLI)
def _cli(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(program(name) + list(args), capture_output=True, text=True, timeout=120, cwd=cwd)


def _assert_clear_error(out: subprocess.CompletedProcess) -> None:
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert "error:" in out.stderr and "Traceback" not in out.stderr, out.stderr[-2000:]


@pytest.mark.parametrize("case", ["unknown_key", "malformed_toml", "huge_duration", "bad_record", "not_utf8",
                                  "nan_amplitude"])
def test_rths_run_bad_test_files_exit_2(case, tmp_path, hub_port):
    path = tmp_path / "t.toml"
    text = TRACKING.read_text()
    if case == "unknown_key":
        text = text.replace("amplitude_m", "amplitude_mm")
    elif case == "malformed_toml":
        text = text.replace("[target]", "[target")
    elif case == "huge_duration":
        text = text.replace("duration_s = 8.0", "duration_s = 1e12")
    elif case == "nan_amplitude":
        text = text.replace("amplitude_m = 0.010", "amplitude_m = nan")
    elif case == "bad_record":
        (tmp_path / "rec.csv").write_text("time acc\n0 0\n0.02 x\n")
        text = HYBRID.read_text().replace('record = "elcentro"', 'record = "rec.csv"\nunits = "g"')
    if case == "not_utf8":
        path.write_bytes(text.encode() + b"\xff\xfe")
    else:
        path.write_text(text)
    # -i rigsim: nothing must be opened anyway, and no hub is started
    _assert_clear_error(_cli("rths", "run", str(path), "-i", "rigsim", "-c", "default", "--bus-option",
                             "rate_hz=1000", "--clock", "lockstep", "--no-report", "--out", str(tmp_path / "runs"),
                             cwd=tmp_path))
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_rig_sim_check_config_bad_file_exits_2(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML.read_text().replace("[cylinder]", "[cylinder]\nmass_kgg = 3", 1))
    _assert_clear_error(_cli("rig-sim", "check-config", str(path), cwd=tmp_path))
    path.write_text("[cylinder\n")
    _assert_clear_error(_cli("rig-sim", "check-config", str(path), cwd=tmp_path))


def test_rths_ping_broken_dbc_exits_2(tmp_path, hub_port):
    from rths_common.link.codec import default_dbc_path

    path = tmp_path / "broken.dbc"
    path.write_text(Path(default_dbc_path()).read_text().replace("BO_ 288 RIG_Feedback", "BO_ 288 RIG_Feedbak"))
    _assert_clear_error(_cli("rths", "ping", "--dbc", str(path), "-i", "hub", "--count", "5", "--wait", "1",
                             cwd=tmp_path))


# ------------------------------------------------------------------ what the fuzzing found (regressions)
@pytest.mark.parametrize("base,edit", [
    (TRACKING, {"target": 1}),                       # a value for a table: was TypeError deep in targets
    (HYBRID, {"hybrid": 1}),                         # ... and in hybrid_source
    (TRACKING, {"target.kind": {"x": 1}}),           # a table for the kind: was "unhashable type: 'dict'"
    (TRACKING, {"target.duration_s": 1e12}),         # was numpy's ArrayMemoryError (7 PiB) from rths run
    (TRACKING, {"compensation.params": [1, 2]}),     # a list for a table
])
def test_found_by_fuzzing(base, edit, tmp_path):
    from controller.config.testdef import load_test
    from rths_common.errors import ConfigError
    from rths_common.tomlconfig import set_dotted

    doc = tomllib.loads(base.read_text())
    for key, value in edit.items():
        set_dotted(doc, key, value)
    path = tmp_path / "t.toml"
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(ConfigError) as err:
        load_test(path)
    assert str(path) in str(err.value)
