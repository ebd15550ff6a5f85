"""True yaws for ``camnet estimate --ground-truth``: a minimal file, or ``ground_truth.yaml``.

Two forms are accepted (JSON or YAML, by content; YAML is a superset of JSON):

- ``camnet render``'s ``ground_truth.yaml`` (``data_schema/ground_truth.schema.json``:
  full poses and overlapping pairs), read and checked by
  :func:`pipeline.io.ground_truth.load_ground_truth`;
- the minimal form ``data_schema/truth_yaws.schema.json``, for measurements that come
  from elsewhere: ``cameras: [{id, yaw_rad | yaw_deg}]``.

A file is read as the full form when it has ``pairs`` or a camera with more keys than
``id`` and a yaw; otherwise as the minimal form. Only yaw differences matter: errors
are computed with each component's anchor at 0 (CONVENTIONS.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from pipeline.errors import InputError, SchemaError
from pipeline.geometry.angles import wrap
from pipeline.io.schema import validate

__all__ = [
    "TruthYaws",
    "load_truth",
    "load_truth_yaws",
    "truth_yaws_from_mapping",
    "write_truth_yaws",
]

_MINIMAL_KEYS = frozenset(("id", "yaw_rad", "yaw_deg"))


@dataclass(frozen=True)
class TruthYaws:
    """Ground truth for ``camnet estimate``.

    Attributes
    ----------
    yaw_rad_by_id : dict of str to float
        True yaw in ``[-pi, pi)`` (radians), by camera id, in file order.
    noise_sigma_rad : float or None
        Standard deviation of the measurement noise (minimal form's ``noise_sigma_rad``),
        for the theory value E[W]; None when not given.
    source : str
    position_m_by_id : dict of str to tuple, or None
        True camera centres (metres, world frame) by id: the full form's ``position_m``;
        None for the minimal form.
    """

    yaw_rad_by_id: dict
    noise_sigma_rad: float | None = None
    source: str = "truth"
    position_m_by_id: dict | None = None


def _is_full_form(data) -> bool:
    if not isinstance(data, dict):
        return False
    if "pairs" in data or "anchor" in data:
        return True
    cams = data.get("cameras")
    return isinstance(cams, list) and any(
        isinstance(c, dict) and not c.keys() <= _MINIMAL_KEYS for c in cams
    )


def _camera_ok(c) -> bool:
    """Fast structural check of one minimal-form camera, equivalent to the schema."""
    if type(c) is not dict or not c.keys() <= _MINIMAL_KEYS:
        return False
    if not (isinstance(c.get("id"), str) and c["id"]):
        return False
    if ("yaw_rad" in c) == ("yaw_deg" in c):
        return False
    v = c["yaw_rad"] if "yaw_rad" in c else c["yaw_deg"]
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def truth_yaws_from_mapping(data, source: str = "truth") -> dict[str, float]:
    """True yaw in radians, ``[-pi, pi)``, by camera id, from the minimal form.

    Raises
    ------
    SchemaError
        Not valid against ``truth_yaws.schema.json`` (names file and key path).
    InputError
        A camera id given twice.

    Examples
    --------
    >>> truth_yaws_from_mapping({"cameras": [{"id": "a", "yaw_deg": 90}, {"id": "b",
    ...     "yaw_rad": 4.0}]})
    {'a': 1.5707963267948966, 'b': -2.2831853071795862}
    """
    cams = data.get("cameras") if isinstance(data, dict) else None
    if isinstance(cams, list) and cams and all(_camera_ok(c) for c in cams):
        # Each camera passed a check equivalent to the schema's (fast for 10^6 cameras).
        validate({**data, "cameras": cams[:1]}, "truth_yaws", source)
    else:
        validate(data, "truth_yaws", source)
    out: dict[str, float] = {}
    for i, c in enumerate(data["cameras"]):
        if c["id"] in out:
            raise InputError(f"{source}: cameras[{i}]: camera id {c['id']!r} is given twice")
        yaw = c["yaw_rad"] if "yaw_rad" in c else math.radians(c["yaw_deg"])
        out[c["id"]] = wrap(float(yaw))
    return out


def load_truth(path: str | Path) -> TruthYaws:
    """Read ground truth (either form) from ``path``.

    Raises
    ------
    InputError
        Missing or unreadable file, duplicate ids, inconsistent full ground truth.
    SchemaError
        Not JSON/YAML, or valid against neither form.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: ground-truth file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise InputError(f"{path}: cannot read ground-truth file ({reason})") from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SchemaError(
                f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
            ) from None
        except RecursionError:
            raise SchemaError(f"{path}: JSON nested too deeply to read") from None
    else:
        try:
            # The C loader when PyYAML has it: the pure-Python one needs ~1 ms per camera.
            data = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        except yaml.YAMLError as exc:
            raise SchemaError(f"{path}: not valid YAML ({exc})") from None
    if _is_full_form(data):
        from pipeline.io.ground_truth import ground_truth_from_mapping

        gt = ground_truth_from_mapping(data, source=path)
        where = {c.id: tuple(c.position_m) for c in gt.cameras}
        return TruthYaws(dict(gt.yaw_rad_by_id), None, str(path), where)
    yaws = truth_yaws_from_mapping(data, str(path))
    sigma = data.get("noise_sigma_rad")
    return TruthYaws(yaws, None if sigma is None else float(sigma), str(path))


def load_truth_yaws(path: str | Path) -> dict[str, float]:
    """True yaws (radians, ``[-pi, pi)``) by camera id: ``load_truth(path).yaw_rad_by_id``."""
    return load_truth(path).yaw_rad_by_id


def write_truth_yaws(
    path: str | Path,
    yaw_rad_by_id: dict[str, float],
    *,
    comment: str | None = None,
    noise_sigma_rad: float | None = None,
) -> Path:
    """Write the minimal form (``yaw_rad``, YAML or JSON by suffix); returns the path."""
    from pipeline.io.results import atomic_write_text

    path = Path(path)
    data: dict = {}
    if comment is not None:
        data["comment"] = comment
    if noise_sigma_rad is not None:
        data["noise_sigma_rad"] = float(noise_sigma_rad)
    data["cameras"] = [{"id": k, "yaw_rad": float(wrap(v))} for k, v in yaw_rad_by_id.items()]
    validate(data, "truth_yaws", str(path))
    if path.suffix.lower() == ".json":
        text = json.dumps(data, indent=1) + "\n"
    else:
        text = yaml.safe_dump(data, sort_keys=False)
    return atomic_write_text(path, text)
