"""Reading a user's YAML file with one-line errors that name the file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from pipeline.errors import CamnetError, InputError, SchemaError

__all__ = ["load_yaml_file"]

# The C loader when PyYAML has it: the pure-Python one needs ~1 ms per camera entry.
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_yaml_file(
    path: str | Path,
    what: str,
    *,
    unreadable: type[CamnetError] = InputError,
    invalid: type[CamnetError] = SchemaError,
) -> Any:
    """The parsed content of the YAML file ``path`` (safe loader).

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for the message ("cameras file", "layout", ...).
    unreadable, invalid : CamnetError subclasses
        Raised when the file cannot be read / is not valid YAML.

    Examples
    --------
    >>> load_yaml_file("/nonexistent/cameras.yaml", "cameras file")
    Traceback (most recent call last):
    ...
    pipeline.errors.InputError: /nonexistent/cameras.yaml: cannot read cameras file (No such file or directory)
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise unreadable(f"{path}: cannot read {what} ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise invalid(f"{path}: {what} is not UTF-8 text") from None
    try:
        return yaml.load(text, Loader=_LOADER)
    except yaml.YAMLError as exc:
        raise invalid(f"{path}: not valid YAML ({exc})") from None
