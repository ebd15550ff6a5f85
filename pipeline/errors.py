"""Exception hierarchy of camnet; the CLI maps each class to an exit code."""

from __future__ import annotations

__all__ = [
    "EXIT_CODES",
    "CamnetError",
    "ConfigError",
    "DegenerateInputError",
    "InputError",
    "NotConvergedError",
    "SchemaError",
]


class CamnetError(Exception):
    """Base class of every error camnet raises on purpose."""


class ConfigError(CamnetError):
    """A config file, a ``--set`` override or an option value is invalid."""


class SchemaError(CamnetError):
    """A data file does not validate against its schema in ``data_schema/``."""


class InputError(CamnetError):
    """Input data is unusable (missing file, bad value); the message names it."""


class DegenerateInputError(CamnetError):
    """The input is valid but the problem it poses has no defined answer."""


class NotConvergedError(CamnetError):
    """An iterative method stopped before reaching its tolerance."""


EXIT_CODES = {
    ConfigError: 2,
    SchemaError: 3,
    InputError: 4,
    DegenerateInputError: 5,
    NotConvergedError: 6,
}
