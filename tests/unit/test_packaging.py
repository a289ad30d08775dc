"""The architecture as the layout promises it: installable packages, pure numerical cores, one-way
imports, and a README whose commands are the ones CI runs."""
from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

import pytest

from tests.conftest import REPO

# The one purity check (STYLE: pure numerical cores, thin I/O shells): every file of these folders and
# these files imports no CAN, clock, logging, file, process or plotting module and calls no print,
# open or exit.
PURE_CORES = [
    "controller/control", "controller/compensation", "controller/substructure", "rig_sim/components",
    "controller/reports/metrics.py", "controller/reports/numbers.py", "controller/runtime/safety.py",
    "rig_sim/plant.py", "rig_sim/benchmark_plant.py", "rig_sim/plant_sample.py", "rths_common/delay.py",
]
# modules inside core folders that are allowed I/O (file readers, plots)
IO_ALLOWED = {"controller/substructure/ground_motions.py", "controller/substructure/plots.py"}
FORBIDDEN = {"can", "cantools", "time", "logging", "os", "sys", "io", "pathlib", "socket", "threading",
             "subprocess", "builtins", "matplotlib", "tqdm"}
FORBIDDEN_CALLS = {"print", "open", "exit", "input"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _calls(path: Path) -> set[str]:
    """Names called as plain functions or as attributes (``print(…)``, ``sys.exit(…)``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call):
            f = node.func
            out.add(f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else "")
    return out


def _files(entry: str) -> list[Path]:
    p = REPO / entry
    return [p] if p.is_file() else sorted(p.rglob("*.py"))


@pytest.mark.parametrize("entry", PURE_CORES)
def test_numerical_cores_do_no_io(entry):
    for f in _files(entry):
        rel = f.relative_to(REPO).as_posix()
        if rel in IO_ALLOWED:
            continue
        bad = _imports(f) & FORBIDDEN
        assert not bad, f"{rel} imports {sorted(bad)}: numerical cores do arithmetic only"
        called = _calls(f) & FORBIDDEN_CALLS
        assert not called, f"{rel} calls {sorted(called)}: numerical cores do arithmetic only"


# Imports point one way (STYLE: a bench device's simulator must not need the controller, and the
# controller must run against real rigs): both programs stand on rths_common, which stands on neither.
FORBIDDEN_IMPORTS = {
    "controller": {"rig_sim"},
    "rig_sim": {"controller"},
    "rths_common": {"controller", "rig_sim"},
}


@pytest.mark.parametrize("package", sorted(FORBIDDEN_IMPORTS))
def test_imports_point_one_way(package):
    files = sorted((REPO / package).rglob("*.py"))
    assert len(files) > 3, f"no package at {package}/"
    for f in files:
        bad = _imports(f) & FORBIDDEN_IMPORTS[package]
        assert not bad, f"{f.relative_to(REPO)} imports {sorted(bad)}"


def test_controller_keeps_its_modules_in_rooms():
    # the folder tree shows the architecture: runtime/, config/, commands/, reports/ and the cores
    top = sorted(p.name for p in (REPO / "controller").glob("*.py"))
    assert len(top) <= 6, f"{len(top)} modules directly in controller/: {top}"


def test_every_package_is_installed():
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())
    listed = set(cfg["tool"]["setuptools"]["packages"])
    for top in ("rths_common", "controller", "rig_sim"):
        for init in (REPO / top).rglob("__init__.py"):
            pkg = ".".join(init.parent.relative_to(REPO).parts)
            assert pkg in listed, f"package {pkg} is not listed in pyproject.toml [tool.setuptools] packages"


def test_readme_opens_with_the_two_commands_and_ci_runs_the_second():
    readme = (REPO / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", readme, re.S)
    main_job, tests = blocks[0].strip(), blocks[1].strip()
    assert readme.index(main_job) < readme.index("## "), "the two commands come before the first section"
    assert "python3 -m venv" in main_job and "pip install" in main_job
    assert "rths" in main_job
    assert "pip install" in tests and "'.[test]'" in tests and tests.endswith("-m pytest")
    ci = (REPO / ".ci" / "run").read_text()
    assert re.search(r"^python -m pytest$", ci, re.M), ".ci/run must run the README's test command as is"
    assert "-eq 5" in ci, ".ci/run must handle pytest's exit code 5 (no tests collected)"


_NOT_IN_THE_DATA_LAYER = ("can", "cantools", "rths_common.cliutil")


def _modules_loaded(code: str) -> list[str]:
    import subprocess
    import sys

    probe = f"import sys\n{code}\nprint(','.join(m for m in {_NOT_IN_THE_DATA_LAYER!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=REPO)
    return [m for m in out.stdout.strip().split(",") if m]


@pytest.mark.parametrize("module", ["controller.reports.metrics", "controller.reports.numbers",
                                    "rths_common.jsonsafe", "rths_common.delay"])
def test_the_data_layer_does_not_pull_in_the_cli_or_the_bus(module):
    # the metrics and the run folder are read by tools and notebooks without python-can or a CLI
    assert _modules_loaded(f"import {module}") == []


def test_a_run_folder_is_written_without_the_cli_or_the_bus(tmp_path):
    code = ("from controller.runtime.telemetry import RunFolder\n"
            f"rf = RunFolder({str(tmp_path)!r}, (), 16)\n"
            "rf.write_json('m.json', {'x': float('nan')}); rf.event('state', state='DONE')")
    assert _modules_loaded(code) == []
    assert (tmp_path / "m.json").read_text().replace(" ", "").replace("\n", "") == '{"x":null}'


def test_ci_checks_before_the_tests_with_pinned_versions():
    """.ci/run installs from constraints.txt and runs ruff and mypy before pytest; constraints.txt pins
    every dependency and every extra's package to one version inside its range (the [opensees] extra too)."""
    ci = (REPO / ".ci" / "run").read_text()
    assert "-c constraints.txt" in ci and "'.[test,dev,opensees]'" in ci
    pytest_at = ci.index("\npython -m pytest")
    assert -1 < ci.find("\nruff check .") < pytest_at and -1 < ci.find("\nmypy") < pytest_at
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            pins[re.sub(r"[-_.]+", "-", name.strip().lower())] = version.strip()
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = list(cfg["dependencies"]) + [r for extra in cfg["optional-dependencies"].values() for r in extra]
    from packaging.requirements import Requirement  # pytest's own dependency

    for text in wanted:
        req = Requirement(text)
        name = re.sub(r"[-_.]+", "-", req.name.lower())
        assert pins.get(name), f"{name} ({text}) is not pinned in constraints.txt"
        assert req.specifier.contains(pins[name]), f"constraints.txt pins {name} {pins[name]}, outside {text}"
