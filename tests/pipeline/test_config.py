"""Strict config loading (pipeline/config.py): unknown keys, types, overrides."""

import pytest

from pipeline.config import CamnetConfig, apply_overrides, load_config, to_mapping
from pipeline.errors import ConfigError


def test_defaults_round_trip():
    cfg = load_config()
    assert isinstance(cfg, CamnetConfig)
    assert load_config(overrides=[]) == cfg
    from pipeline.config import from_mapping

    assert from_mapping(CamnetConfig, to_mapping(cfg)) == cfg


def test_yaml_file_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("so2:\n  method: tree\n")
    assert load_config(path).so2.method == "tree"
    assert load_config(path, ["so2.method=spectral"]).so2.method == "spectral"


def test_unknown_key_names_file_path_and_allowed(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("so2:\n  mehtod: tree\n")
    with pytest.raises(ConfigError, match=r"c\.yaml\.so2: unknown key 'mehtod'; allowed keys: "):
        load_config(path)
    with pytest.raises(ConfigError, match=r"config: unknown key 'nope'"):
        load_config(overrides=["nope.x=1"])


def test_bad_value_names_choices():
    with pytest.raises(ConfigError, match=r"so2\.method: 'magic' is not one of 'robust', 'minimal-cycles'"):
        load_config(overrides=["so2.method=magic"])


def test_override_syntax_errors(tmp_path):
    with pytest.raises(ConfigError, match="expected section.key=value"):
        apply_overrides({}, ["so2.method"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("so2: [unclosed\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.yaml")
