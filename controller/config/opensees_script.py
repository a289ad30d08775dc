"""Load an OpenSees model script (``[hybrid.structure] engine = "opensees"``) into a :class:`ModelScript`.

The script is a plain Python file with ``build(ops)`` and, for the reference solution,
``specimen(ops, node, dof)`` (the contract: docs/opensees.md and
:mod:`controller.substructure.opensees_engine`). It runs in this process with the user's rights, as
any OpenSees script does; loading it is this module's only job (the engine reads no file).
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

from controller.substructure.opensees_engine import ModelScript
from rths_common.errors import ConfigError

__all__ = ["load_model_script"]


def load_model_script(script: str, base_dir: Path | None) -> ModelScript:
    """Import ``script`` (relative to ``base_dir``, the test file's folder) and take its functions."""
    path = Path(script).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        raise ConfigError(f"OpenSees model script not found: {path}", key="hybrid.structure.script")
    spec = importlib.util.spec_from_file_location(f"rths_opensees_model_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"cannot load {path} as a Python module", key="hybrid.structure.script")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as err:  # the user's script: any error it raises is a configuration error here
        raise ConfigError(f"the model script {path} failed to load: {type(err).__name__}: {err}",
                          key="hybrid.structure.script") from err
    build = getattr(module, "build", None)
    if not callable(build):
        raise ConfigError(f"expected the model script {path} to define build(ops)", key="hybrid.structure.script")
    specimen = getattr(module, "specimen", None)
    if specimen is not None and not callable(specimen):
        raise ConfigError(f"expected specimen in {path} to be a function specimen(ops, node, dof)",
                          key="hybrid.structure.script")
    return ModelScript(build=build, specimen=specimen, source=str(path))
