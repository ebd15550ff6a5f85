"""Validation of data files against the JSON Schemas in ``data_schema/``.

Errors name the file, the key path inside it and, for unknown keys, the allowed ones.

Two libraries, one schema source. ``jsonschema`` checks the schemas themselves and
words the messages (:func:`format_error`). Files with long record lists (measurements,
results: 10^6 records) are checked first by ``fastjsonschema``, which compiles the
same schema file into Python code (:func:`fast_validator`); it needs about 5 us per
record where ``jsonschema`` needs about 0.5 ms (100 x 100 grid result, 30 000 records:
0.30 s against about 15 s). Only when it finds an error is the failing record (or the
top level, the record lists emptied) validated again with ``jsonschema``, for the
message.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import fastjsonschema
import jsonschema

from pipeline.errors import SchemaError

__all__ = ["SCHEMA_DIR", "fast_validator", "format_error", "load_schema", "validate"]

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


@cache
def fast_validator(name: str):
    """The schema ``name`` compiled by ``fastjsonschema``: a function that returns the
    instance or raises ``fastjsonschema.JsonSchemaValueException``."""
    return fastjsonschema.compile(load_schema(name))


def _slow_error(instance: Any, name: str, path: list[str]):
    """The ``jsonschema`` error for what the fast validator refused at ``path``.

    ``path`` is fastjsonschema's (``["data", "edges", "3", "k"]``). When it points into
    an item of a top-level list, only that item is validated (against the list's
    ``items`` schema) and the error path gets its position; otherwise the top level
    with its lists emptied, then (if that passes) the whole instance.
    """
    schema = load_schema(name)
    if (
        isinstance(instance, dict)
        and len(path) >= 3
        and isinstance(instance.get(path[1]), list)
        and path[2].isdigit()
        and isinstance(schema.get("properties", {}).get(path[1], {}).get("items"), dict)
    ):
        key, i = path[1], int(path[2])
        rows = instance[key]
        if i < len(rows):
            validator = jsonschema.Draft202012Validator(schema["properties"][key]["items"])
            error = jsonschema.exceptions.best_match(validator.iter_errors(rows[i]))
            if error is not None:
                error.path.appendleft(i)
                error.path.appendleft(key)
                return error
    validator = jsonschema.Draft202012Validator(schema)
    if isinstance(instance, dict):
        light = {k: ([] if isinstance(v, list) else v) for k, v in instance.items()}
        error = jsonschema.exceptions.best_match(validator.iter_errors(light))
        if error is not None:
            return error
    return jsonschema.exceptions.best_match(validator.iter_errors(instance))


def validate(instance: Any, name: str, source: str, *, fast: bool = False) -> None:
    """Validate ``instance`` against schema ``name``; raise SchemaError naming ``source``.

    Parameters
    ----------
    instance : object
        Parsed JSON/YAML content.
    name : str
        Schema name, e.g. ``"measurements"`` for ``measurements.schema.json``.
    source : str
        The file the instance came from, used in the message.
    fast : bool
        Check with :func:`fast_validator` first (for long record lists; its compilation
        costs ~0.05 s once per process), ``jsonschema`` only for the message.

    Raises
    ------
    SchemaError
        On the first (most relevant) validation error.
    """
    if fast:
        try:
            fast_validator(name)(instance)
            return
        except fastjsonschema.JsonSchemaValueException as exc:
            error = _slow_error(instance, name, list(exc.path))
        if error is not None:
            raise SchemaError(format_error(error, source))
        return  # pragma: no cover - fastjsonschema stricter: jsonschema decides
    validator = jsonschema.Draft202012Validator(load_schema(name))
    error = jsonschema.exceptions.best_match(validator.iter_errors(instance))
    if error is not None:
        raise SchemaError(format_error(error, source))
