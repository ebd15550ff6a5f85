"""Every schema in data_schema/ is a valid 2020-12 schema; every example validates.

Examples are named ``data_schema/examples/<schema>.example.json|yaml`` and validated
against ``data_schema/<schema>.schema.json``. ``config.schema.json`` is generated from
``pipeline.config.config_json_schema()``; when a config field changes, regenerate it::

    .venv/bin/python tests/test_schemas.py --write-config-schema
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jsonschema
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
SCHEMA_DIR = ROOT / "data_schema"
EXAMPLE_DIR = SCHEMA_DIR / "examples"
CONFIG_SCHEMA = SCHEMA_DIR / "config.schema.json"
#: Hand-written schemas whose every property must carry a description (frame, unit).
DESCRIBED = ("measurements", "result", "truth_yaws")

SCHEMAS = sorted(p.name.removesuffix(".schema.json") for p in SCHEMA_DIR.glob("*.schema.json"))
EXAMPLES = sorted(p for p in EXAMPLE_DIR.iterdir() if not p.name.startswith("."))


def _load(path: Path):
    text = path.read_text()
    return json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)


def _config_schema_text() -> str:
    from pipeline.config import config_json_schema

    return json.dumps(config_json_schema(), indent=2) + "\n"


def test_the_schemas_are_found():
    assert {"measurements", "result", "config", "truth_yaws"} <= set(SCHEMAS)


@pytest.mark.parametrize("name", SCHEMAS)
def test_schema_is_valid_2020_12(name):
    schema = json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())
    assert schema.get("$schema") == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("name", SCHEMAS)
def test_every_schema_has_an_example(name):
    assert [p for p in EXAMPLES if p.name.split(".example.")[0] == name], (
        f"no data_schema/examples/{name}.example.json|yaml"
    )


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_validates(path):
    name, sep, suffix = path.name.partition(".example.")
    assert sep and suffix in ("json", "yaml"), f"{path.name}: name it <schema>.example.json|yaml"
    schema = json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())
    errors = list(jsonschema.Draft202012Validator(schema).iter_errors(_load(path)))
    assert not errors, f"{path.name}: {jsonschema.exceptions.best_match(errors).message}"


def test_invalid_instances_are_refused():
    """The validation above can fail: a wrong example does not pass."""
    schema = json.loads((SCHEMA_DIR / "measurements.schema.json").read_text())
    v = jsonschema.Draft202012Validator(schema)
    assert not v.is_valid({"edges": [{"source": "a", "target": "b"}]})
    assert not v.is_valid({"edges": [], "extra": 1})
    schema = json.loads((SCHEMA_DIR / "result.schema.json").read_text())
    example = _load(EXAMPLE_DIR / "result.example.json")
    example["cameras"][0]["status"] = "lost"
    assert not jsonschema.Draft202012Validator(schema).is_valid(example)


def test_config_schema_is_up_to_date():
    assert CONFIG_SCHEMA.read_text() == _config_schema_text(), (
        "data_schema/config.schema.json is stale; regenerate it with "
        "`.venv/bin/python tests/test_schemas.py --write-config-schema`"
    )


def test_config_example_loads_as_a_config():
    from pipeline.config import load_config

    cfg = load_config(EXAMPLE_DIR / "config.example.yaml")
    assert cfg.so2.method == "tree" and cfg.measurements.duplicate_edges == "error"


def _walk(node, where):
    """Yield (path, property schema) of every property, and object schemas."""
    if isinstance(node, dict):
        if node.get("type") == "object" and "properties" in node:
            yield where, node
        for key, sub in node.get("properties", {}).items():
            yield f"{where}.{key}", sub
            yield from _walk(sub, f"{where}.{key}")
        for key in ("items", "additionalProperties"):
            if isinstance(node.get(key), dict):
                yield from _walk(node[key], f"{where}[]")


@pytest.mark.parametrize("name", DESCRIBED)
def test_every_property_is_described_and_objects_are_closed(name):
    schema = json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())
    assert schema.get("description")
    for where, sub in _walk(schema, name):
        if sub.get("type") == "object" and "properties" in sub:
            assert sub.get("additionalProperties") is False, f"{where}: not closed"
        else:
            assert len(sub.get("description", "")) >= 10, f"{where}: no description"


if __name__ == "__main__":
    if sys.argv[1:] == ["--write-config-schema"]:
        CONFIG_SCHEMA.write_text(_config_schema_text())
        print(f"wrote {CONFIG_SCHEMA}")
    else:
        sys.exit("usage: python tests/test_schemas.py --write-config-schema")
