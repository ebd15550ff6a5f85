"""Strict config loading (pipeline/config.py): unknown keys, types, overrides."""

import os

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


# --- ranges: every number checked once, at the boundary (issue 10, item 3) ----------------

import dataclasses  # noqa: E402
import math  # noqa: E402

from pipeline.config import (  # noqa: E402
    MAX_PLOT_DPI,
    MatchingConfig,
    Range,
    ReportConfig,
    SO2Config,
    TwoViewConfig,
    VerifyConfig,
    config_json_schema,
)

# The QA pass's cases, each with the start of the one-line message it must give.
QA_OVERRIDES = [
    (
        "matching.ratio=2.0",
        r"matching\.ratio = 2\.0 is out of range: expected a number in \(0, 1\]",
    ),
    (
        "features.workers=-1",
        r"features\.workers = -1 is out of range: expected an integer in \[0, 256\]",
    ),
    (
        "two_view.ransac_confidence=1.5",
        r"two_view\.ransac_confidence = 1\.5 is out of range: .* \(0, 1\)",
    ),
    (
        "report.plot_dpi=0",
        r"report\.plot_dpi = 0 is out of range: expected an integer in \[20, 600\]",
    ),
    ("report.plot_dpi=100000", r"report\.plot_dpi = 100000 is out of range"),
    ("verify.cycle_tolerance_deg=.nan", r"verify\.cycle_tolerance_deg = nan is out of range"),
    (
        "two_view.ransac_threshold_px=-1",
        r"two_view\.ransac_threshold_px = -1\.0 is out of range: .* \(0, inf\)",
    ),
    ("features.max_features=-5", r"features\.max_features = -5 is out of range: .* \[0, inf\)"),
    ("so2.fl_tol_rad=.inf", r"so2\.fl_tol_rad = inf is out of range"),
    ("so2.grid_cols=0", r"so2\.grid_cols = 0 is out of range"),
]


@pytest.mark.parametrize("override,message", QA_OVERRIDES, ids=[o for o, _ in QA_OVERRIDES])
def test_out_of_range_override_is_refused_naming_key_value_and_range(override, message):
    with pytest.raises(ConfigError, match=r"^config\." + message):
        load_config(overrides=[override])


def test_out_of_range_in_a_file_names_the_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("verify:\n  cycle_tolerance_deg: .nan\n")
    with pytest.raises(ConfigError, match=r"c\.yaml\.verify\.cycle_tolerance_deg = nan is out"):
        load_config(path)


def test_direct_construction_and_replace_are_checked_too():
    with pytest.raises(ConfigError, match=r"^matching\.ratio = 2\.0 is out of range"):
        MatchingConfig(ratio=2.0)
    with pytest.raises(ConfigError, match=r"^report\.plot_dpi = 100000 is out of range"):
        dataclasses.replace(ReportConfig(), plot_dpi=100000)
    with pytest.raises(ConfigError, match=r"^two_view\.seed = -1 is out of range"):
        TwoViewConfig(seed=-1)


def test_range_ends_are_inclusive_or_exclusive_as_declared():
    assert load_config(overrides=["matching.ratio=1.0"]).matching.ratio == 1.0
    with pytest.raises(ConfigError, match=r"matching\.ratio = 0\.0 is out of range"):
        load_config(overrides=["matching.ratio=0"])
    assert (
        load_config(overrides=[f"report.plot_dpi={MAX_PLOT_DPI}"]).report.plot_dpi == MAX_PLOT_DPI
    )
    assert load_config(overrides=["verify.cycle_tolerance_deg=0"]).verify.cycle_tolerance_deg == 0
    assert load_config(overrides=["so2.grid_cols=null"]).so2.grid_cols is None
    r = Range(lo=0.0, hi=1.0, hi_open=True)
    assert (r.contains(0.0), r.contains(1.0), r.contains(math.inf), r.contains(math.nan)) == (
        True,
        False,
        False,
        False,
    )
    assert Range(finite=False).contains(math.nan) and not Range().contains(-math.inf)


def test_every_float_field_refuses_nan_and_every_default_is_in_range():
    """NaN is refused by every float field of every section (no field opts out)."""
    cfg = load_config()  # the defaults pass their own ranges
    floats = []
    for section in dataclasses.fields(cfg):
        for f in dataclasses.fields(getattr(cfg, section.name)):
            if isinstance(getattr(getattr(cfg, section.name), f.name), float):
                floats.append(f"{section.name}.{f.name}")
    assert len(floats) > 30
    for key in floats:
        with pytest.raises(ConfigError, match=rf"{key} = nan is out of range"):
            load_config(overrides=[f"{key}=.nan"])


def test_the_json_schema_carries_the_ranges():
    schema = config_json_schema()
    ratio = schema["properties"]["matching"]["properties"]["ratio"]
    assert ratio == {"type": "number", "exclusiveMinimum": 0.0, "maximum": 1.0}
    cols = schema["properties"]["so2"]["properties"]["grid_cols"]
    assert {"type": "integer", "minimum": 1} in cols["anyOf"]


def test_qa_overrides_through_the_cli_exit_2_with_one_line(tmp_path, capsys):
    from pipeline.cli.main import main

    for override, message in QA_OVERRIDES[:6]:
        code = main(["calibrate", str(tmp_path), "--out", str(tmp_path / "o"), "--set", override])
        err = capsys.readouterr().err
        assert code == 2, (override, err)
        assert err.count("\n") == 1 and "Traceback" not in err
        import re

        assert re.search(r"camnet calibrate: error: config\." + message, err), err
    assert not (tmp_path / "o").exists()  # refused before any work
    code = main(
        [
            "estimate",
            str(tmp_path / "m.json"),
            "--out",
            str(tmp_path / "r.json"),
            "--set",
            "so2.cg_rtol=-1",
        ]
    )
    assert code == 2 and "so2.cg_rtol = -1.0 is out of range" in capsys.readouterr().err


def test_sections_still_compare_and_hash_as_plain_dataclasses():
    assert SO2Config() == SO2Config() and hash(VerifyConfig()) == hash(VerifyConfig())


def test_related_fields_are_checked_together():
    with pytest.raises(ConfigError, match=r"ransac_min_iterations = 50 is above .*= 10"):
        load_config(
            None, ["two_view.ransac_min_iterations=50", "two_view.ransac_max_iterations=10"]
        )


def test_estimate_and_simulate_refuse_a_non_utf8_path(tmp_path, capsys):
    from pipeline.cli.main import main

    bad = os.fsdecode(bytes(tmp_path) + b"/m\xff.json")
    for extra in (["estimate"], ["simulate", "--algorithm", "tree"]):
        assert main([*extra, bad, "--out", str(tmp_path / "r.json")]) == 4
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "not valid UTF-8" in err[0], err


def test_exponent_without_a_dot_is_a_number_in_set_and_in_files(tmp_path):
    # YAML 1.1 (PyYAML) reads 1e9 as a string; a float setting takes it as the number.
    from pipeline.config import load_config

    cfg = load_config(None, ["two_view.tilt_information_ratio_max=1e9"])
    assert cfg.two_view.tilt_information_ratio_max == 1e9
    f = tmp_path / "c.yaml"
    f.write_text("refine:\n  final_pass_alpha: 5e-3\n")
    assert load_config(f).refine.final_pass_alpha == 0.005
    with pytest.raises(ConfigError, match="expected a number"):
        load_config(None, ["refine.final_pass_alpha=1e9x"])
