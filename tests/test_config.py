import json

import pytest

from scanfleet.config import PRESETS, RunConfig, apply_overrides, config_from_dict, parse_seeds, parse_set_options
from scanfleet.configure import build_config
from scanfleet.errors import ConfigError


def test_defaults_validate_and_presets_apply():
    for preset in PRESETS:
        cfg = build_config(preset)
        assert cfg.preset == preset
    assert build_config("smoke").sensor.width == PRESETS["smoke"]["sensor.width"]


def test_override_types_are_coerced():
    cfg = apply_overrides(RunConfig(), {"tsdf.voxel_size": "0.02", "robots": "3", "sensor.depth_noise": "true"})
    assert cfg.tsdf.voxel_size == 0.02 and cfg.robots == 3 and cfg.sensor.depth_noise is True


def test_unknown_key_suggests_nearest():
    with pytest.raises(ConfigError, match="did you mean 'tsdf.voxel_size'"):
        apply_overrides(RunConfig(), {"tsdf.voxel_sise": 0.02})
    with pytest.raises(ConfigError, match="did you mean 'tsdf'"):
        apply_overrides(RunConfig(), {"tsfd.voxel_size": 0.02})


def test_bad_values_are_rejected_with_the_field_named():
    with pytest.raises(ConfigError, match="tsdf.voxel_size"):
        apply_overrides(RunConfig(), {"tsdf.voxel_size": "abc"})
    with pytest.raises(ConfigError, match="tsdf.voxel_size must be"):
        apply_overrides(RunConfig(), {"tsdf.voxel_size": 5.0})
    with pytest.raises(ConfigError, match="robots"):
        apply_overrides(RunConfig(), {"robots": 0})
    with pytest.raises(ConfigError, match="nan"):
        apply_overrides(RunConfig(), {"tsdf.voxel_size": "nan"})


def test_set_option_parsing():
    assert parse_set_options(["a.b=1", "c=x=y"]) == {"a.b": "1", "c": "x=y"}
    with pytest.raises(ConfigError, match="section.key=value"):
        parse_set_options(["novalue"])


def test_seed_parsing_takes_integers_and_inclusive_ranges():
    assert parse_seeds(["0..4"]) == [0, 1, 2, 3, 4]
    assert parse_seeds(["3", "0..1", "1"]) == [0, 1, 3]
    assert parse_seeds([" 7 "]) == [7]
    with pytest.raises(ConfigError, match="integer or an inclusive range"):
        parse_seeds(["0-4"])
    with pytest.raises(ConfigError, match="lower seed first"):
        parse_seeds(["4..0"])


def test_unknown_preset():
    with pytest.raises(ConfigError, match="did you mean 'smoke'"):
        build_config("smok")


def test_round_trip_through_dict_and_file(tmp_path):
    cfg = build_config("smoke", overrides={"tsdf.voxel_size": 0.04})
    assert config_from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    path = tmp_path / "cfg.toml"
    path.write_text('robots = 3\n[tsdf]\nvoxel_size = 0.06\n')
    from_file = build_config("smoke", str(path))
    assert from_file.robots == 3 and from_file.tsdf.voxel_size == 0.06
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="could not be parsed"):
        build_config("default", str(bad))


def test_tuple_fields_accept_comma_lists_with_or_without_brackets():
    from scanfleet.config import RunConfig, apply_overrides

    for text in ("-20,0", "[-20, 0]", "(-20,0)"):
        config = apply_overrides(RunConfig(), {"capture.sweep_pitches_deg": text})
        assert config.capture.sweep_pitches_deg == (-20.0, 0.0)
