"""Validation of data files against the JSON Schemas in ``data_schema/``.

Errors name the file, the key path inside it and, for unknown keys, the allowed ones.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

from pipeline.errors import SchemaError

__all__ = ["SCHEMA_DIR", "format_error", "load_schema", "validate"]

#: ``data_schema/`` at the repository root (the package is installed editable).
SCHEMA_DIR = Path(__file__).resolve().parents[2] / "data_schema"


@cache
def load_schema(name: str) -> dict:
    """The schema ``data_schema/<name>.schema.json``, checked to be a valid schema."""
    path = SCHEMA_DIR / f"{name}.schema.json"
    schema = json.loads(path.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return schema


def format_error(error: jsonschema.ValidationError, source: str) -> str:
    """One line: ``source: at a.b[2].c: message`` (unknown keys list the allowed keys)."""
    where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in error.absolute_path)
    where = where.lstrip(".") or "(top level)"
    message = error.message
    if error.validator == "additionalProperties":
        allowed = sorted(error.schema.get("properties", {}))
        extra = (
            sorted(set(error.instance) - set(allowed)) if isinstance(error.instance, dict) else []
        )
        if extra:
            message = f"unknown key {extra[0]!r}; allowed keys: {', '.join(allowed)}"
    return f"{source}: at {where}: {message}"


def validate(instance: Any, name: str, source: str) -> None:
    """Validate ``instance`` against schema ``name``; raise SchemaError naming ``source``.

    Parameters
    ----------
    instance : object
        Parsed JSON/YAML content.
    name : str
        Schema name, e.g. ``"measurements"`` for ``measurements.schema.json``.
    source : str
        The file the instance came from, used in the message.

    Raises
    ------
    SchemaError
        On the first (most relevant) validation error.
    """
    validator = jsonschema.Draft202012Validator(load_schema(name))
    error = jsonschema.exceptions.best_match(validator.iter_errors(instance))
    if error is not None:
        raise SchemaError(format_error(error, source))
