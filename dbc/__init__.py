"""The protocol definition, installed as the package ``rths_dbc``.

``dbc/rths.dbc`` is the single place where a frame layout lives; both processes load it from here.
"""
from importlib import resources
from pathlib import Path

DBC_NAME = "rths.dbc"


def arxml_path() -> Path:
    """Path of the shipped ``rths.arxml``: the same protocol as AUTOSAR ARXML, with its E2E profile 2
    DataIDLists where third-party tools read them (generated from the DBC by tools/dbc_to_arxml.py)."""
    return Path(str(resources.files(__name__).joinpath("rths.arxml")))


def dbc_path() -> Path:
    """Path of the shipped ``rths.dbc`` (works from a source tree and from an installed wheel)."""
    return Path(str(resources.files(__name__).joinpath(DBC_NAME)))
