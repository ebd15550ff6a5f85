"""JSON text in and out, through orjson (a compiled codec) instead of the ``json`` module.

Measured on the 100 x 100 grid's result (5.8 MB, 30 000 records; CPU time, one process):
``json.loads`` 0.25 s, ``orjson.loads`` 0.11 s; the record-per-line text of
:func:`dumps_records` 0.63 s with ``json.JSONEncoder``, 0.04 s with ``orjson.dumps`` per
record. The parsed values are the same: both codecs write the shortest text that reads
back to the same float (``repr``); orjson spells some of them differently (``0.00001`` for ``1e-05``,
``1e-7`` for ``1e-07``), so the bytes can differ while every number is bit-identical
(``tests/pipeline/test_io_json_codec.py``).

orjson writes NaN and infinity as ``null``; JSON has no such numbers and the ``json``
module refuses them with ``allow_nan=False``. :func:`dumps_records` keeps that refusal:
it raises ``ValueError`` on a non-finite float anywhere in the data, as the ``json``
encoder did.
"""

from __future__ import annotations

import json
import math
from typing import Any

import orjson

from pipeline.errors import SchemaError

__all__ = ["dumps", "dumps_records", "loads"]


def loads(data: bytes | str, source: str) -> Any:
    """Parse JSON text; a syntax error is a one-line :class:`SchemaError` naming ``source``.

    Text orjson refuses is parsed again by the ``json`` module, which also accepts the
    tokens ``NaN`` and ``Infinity`` (not JSON, but written by Python's own encoder): the
    checks after parsing then name the edge with the NaN, as they did before orjson;
    the message of a real syntax error is the ``json`` module's, as before.

    >>> loads(b'{"a": [1, 2.5]}', "x.json")
    {'a': [1, 2.5]}
    >>> loads(b'{"a": }', "x.json")
    Traceback (most recent call last):
    ...
    pipeline.errors.SchemaError: x.json: not valid JSON (line 1, column 7: Expecting value)
    """
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        pass
    try:
        return json.loads(data)
    except RecursionError:  # orjson refused it too (depth > 1024): e.g. nested 100,000 deep
        raise SchemaError(f"{source}: JSON nested too deeply to read") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        if isinstance(exc, UnicodeDecodeError):
            raise SchemaError(f"{source}: not valid JSON (not UTF-8: {exc.reason})") from None
        raise SchemaError(
            f"{source}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None


def _finite_numbers(value: Any) -> bool:
    """No NaN or infinity in ``value`` (nested dicts and lists)."""
    if type(value) is float:
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite_numbers(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_finite_numbers(v) for v in value)
    return True


def _finite_rows(rows: list) -> bool:
    """Flat records: every float finite (a flat pass; nested values are walked)."""
    total = 0.0
    for r in rows:
        for v in r.values():
            tv = type(v)
            if tv is float:
                total += v
            elif tv is dict or tv is list:
                if not _finite_numbers(v):
                    return False
    if math.isfinite(total):
        return True
    # inf/NaN propagate through the sum; a finite overflow (|values| ~ 1e308) does not
    # mean a bad value: look at each one.
    return all(_finite_numbers(r) for r in rows)


def dumps(value: Any) -> bytes:
    """Compact JSON bytes of ``value``; ``ValueError`` on NaN or infinity (as ``json``).

    >>> dumps({"a": 1e-07, "b": [True, None]})
    b'{"a":1e-7,"b":[true,null]}'
    """
    if not _finite_numbers(value):
        raise ValueError("Out of range float values are not JSON compliant")
    return orjson.dumps(value)


def dumps_records(data: dict, check_finite: bool = True) -> bytes:
    """JSON bytes of a mapping, with each record of a top-level list of dicts on one line.

    Readable by people and by ``git diff``, and a tenth of the size of ``indent=2``
    output for 10^6 cameras. Inside a record the text is orjson's compact form (no
    spaces after ``,`` and ``:``).

    ``check_finite=False`` skips the pass over the records for NaN and infinity, for
    records whose columns were checked already (:func:`pipeline.io.results.check_columns`;
    orjson would write a NaN as ``null``).

    Raises
    ------
    ValueError
        A NaN or infinite float anywhere in ``data`` (in the records: when ``check_finite``).

    >>> print(dumps_records({"a": 1, "rows": [{"x": 1}, {"x": 2}], "c": {"d": []}}).decode(), end="")
    {
     "a": 1,
     "rows": [
      {"x":1},
      {"x":2}
     ],
     "c": {"d":[]}
    }
    """
    parts = []
    for k, v in data.items():
        key = orjson.dumps(k)
        if isinstance(v, list) and v and all(type(r) is dict for r in v):
            if check_finite and not _finite_rows(v):
                raise ValueError(f"Out of range float values are not JSON compliant (in {k})")
            rows = b",\n  ".join([orjson.dumps(r) for r in v])
            parts.append(b" " + key + b": [\n  " + rows + b"\n ]")
        else:
            parts.append(b" " + key + b": " + dumps(v))
    return b"{\n" + b",\n".join(parts) + b"\n}\n"
