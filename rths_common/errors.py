"""One exception tree for the whole project (controller and rig simulator).

Every error a user can cause derives from :class:`RthsError` and mixes in the builtin that fits, so
callers may catch either. Messages say what was expected, what was got, and where.
"""
from __future__ import annotations


class RthsError(Exception):
    """Base of every error raised on purpose by this project."""


class ConfigError(RthsError, ValueError):
    """A configuration file, option or value is wrong.

    Parameters
    ----------
    message:
        What is wrong, with the allowed values (``expected mass_kg > 0, got -3``).
    source:
        The file (or ``"command line"``, ``"environment"``) the value came from.
    key:
        The dotted key (``cylinder.mass_kg``).
    """

    def __init__(self, message: str, *, source: str | None = None, key: str | None = None):
        self.message = message
        self.source = source
        self.key = key
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.key:
            where.append(f"key '{self.key}'")
        if self.source:
            where.append(f"in {self.source}")
        prefix = " ".join(where)
        return f"{prefix}: {self.message}" if prefix else self.message

    def located(self, *, source: str | None = None, key_prefix: str | None = None) -> "ConfigError":
        """A copy with the file and/or an outer key prefix filled in (used while unwinding)."""
        key = self.key
        if key_prefix:
            key = f"{key_prefix}.{key}" if key else key_prefix
        return ConfigError(self.message, source=self.source or source, key=key)


class DbcError(RthsError, ValueError):
    """The DBC file is missing, unreadable or does not define the protocol this program speaks."""


class BusError(RthsError, OSError):
    """A CAN bus could not be opened or used (unknown interface, busy port, missing device)."""


class OutputError(RthsError, OSError):
    """The output (run) folder cannot be created or written (names the folder and the system's reason)."""


class LinkTimeoutError(RthsError, TimeoutError):
    """No valid frame arrived within the allowed time."""


class RecordError(RthsError, ValueError):
    """A ground-motion or displacement record file cannot be read (names file and line)."""


class SafetyAbort(RthsError, RuntimeError):
    """A safety detector stopped the test; ``reason`` is the detector's name."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)
