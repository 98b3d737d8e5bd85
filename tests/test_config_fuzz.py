"""Fuzz tests of the config loader (hypothesis): malformed configs give ConfigError, never a crash.

Random dotted keys (valid and misspelt) and values of every type through `apply_overrides`,
`parse_set_options` and `build_config(config_file=...)` with random JSON/TOML files (valid, truncated,
wrong top-level types, binary); only ConfigError may escape, and whatever is accepted is a config whose
`validate()` passes and that round-trips through its dict form. Shared settings: tests/fuzzing.py.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import string
import tempfile
import typing
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scanfleet.config import PRESETS, RunConfig, apply_overrides, config_from_dict, parse_set_options
from scanfleet.configure import build_config
from scanfleet.errors import ConfigError

from fuzzing import expect_only, fuzz_settings

# -------------------------------------------------------------------------------------------------
# (a) the config loader
# -------------------------------------------------------------------------------------------------
def _leaves(obj, prefix: str = ""):
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", hints[f.name], value


DEFAULTS = RunConfig()
LEAVES = {key: (typ, value) for key, typ, value in _leaves(DEFAULTS)}
VALID_KEYS = sorted(LEAVES)
SECTIONS = sorted({k.rsplit(".", 1)[0] for k in VALID_KEYS if "." in k})


def _get(config, key: str):
    for part in key.split("."):
        config = getattr(config, part)
    return config


@st.composite
def misspelt_keys(draw) -> str:
    """A valid key with one typo: a dropped, doubled, swapped or changed character, a case change, or a bad segment."""
    key = draw(st.sampled_from(VALID_KEYS))
    kind = draw(st.sampled_from(["drop", "double", "swap", "change", "upper", "extra_segment", "section_only", "dots", "space"]))
    i = draw(st.integers(0, max(len(key) - 1, 0)))
    if kind == "drop":
        return key[:i] + key[i + 1:]
    if kind == "double":
        return key[:i] + key[i] + key[i:]
    if kind == "swap" and len(key) > 1:
        i = min(i, len(key) - 2)
        return key[:i] + key[i + 1] + key[i] + key[i + 2:]
    if kind == "change":
        return key[:i] + draw(st.sampled_from(string.ascii_lowercase + "._-0")) + key[i + 1:]
    if kind == "upper":
        return key.upper()
    if kind == "extra_segment":
        return key + "." + draw(st.sampled_from(["x", "value", "0", ""]))
    if kind == "section_only":
        return key.rsplit(".", 1)[0]
    if kind == "dots":
        return key.replace(".", draw(st.sampled_from(["..", "_", "/", ""])), 1)
    return " " + key
    # (a swap of a one-letter key falls through to the leading space)


config_keys = st.one_of(
    st.sampled_from(VALID_KEYS),
    misspelt_keys(),
    st.sampled_from(SECTIONS),
    st.text(alphabet=string.ascii_letters + "._- ", max_size=24),
    st.text(max_size=12),
)

NUMBER_STRINGS = ["0", "-0", "1", "-1", "2", "8", "64", "100", "1e400", "-1e400", "nan", "NaN", "inf", "-inf", "Infinity",
                  "0.03", "1_000", "1__0", "0x10", "1e5", "3.0", " 7 ", "", " ", "true", "false", "yes", "off", "none",
                  "null", "1,2,3", "0,0,0,1,0,0,0", "a,b", "9" * 400, "9" * 5000, "١٢", "\x00", "✓"]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.sampled_from([0, 1, -1, 2**31, 2**63, 2**64, 10**30, 10**400, -(10**400)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 0.5, 1e-300, 1e300, 5e-324, math.nan, math.inf, -math.inf]),
    st.sampled_from(NUMBER_STRINGS),
    st.text(max_size=16),
)
config_values = st.one_of(
    scalars,
    st.lists(scalars, max_size=8),
    st.tuples(scalars, scalars),
    st.dictionaries(st.text(max_size=5), scalars, max_size=2),
)


@functools.lru_cache(maxsize=256)
def _round_trip(config: RunConfig) -> RunConfig:
    """config -> to_dict -> JSON -> config_from_dict, as a run's manifest does (50 ms: cached per distinct config)."""
    return config_from_dict(json.loads(json.dumps(config.to_dict())))


def check_accepted_config(config: RunConfig) -> None:
    """An accepted config validates and survives the manifest round trip (to_dict -> JSON -> config_from_dict)."""
    assert isinstance(config, RunConfig)
    assert config.validate() is config
    assert _round_trip(config) == config


def check_overrides(overrides: dict) -> None:
    config = expect_only(ConfigError, apply_overrides, DEFAULTS, overrides)
    if config is not None:
        check_accepted_config(config)


@fuzz_settings("config")
@given(overrides=st.dictionaries(config_keys, config_values, max_size=4))
def test_apply_overrides_random_keys_and_values(overrides):
    check_overrides(overrides)


@pytest.mark.slow
@fuzz_settings("config", slow=True)
@given(overrides=st.dictionaries(config_keys, config_values, max_size=4))
def test_apply_overrides_random_keys_and_values_long(overrides):
    check_overrides(overrides)


@st.composite
def respelt_defaults(draw) -> tuple[str, object]:
    """(key, a valid spelling of that key's default value): the value itself, as a string, 5.0 for 5, 'on' for True, ..."""
    key = draw(st.sampled_from(VALID_KEYS))
    typ, value = LEAVES[key]
    if typ is bool:
        return key, draw(st.sampled_from([value, str(value), str(value).upper(), int(value)] + (["yes", "on", "1"] if value else ["no", "off", "0"])))
    if typ is int:
        return key, draw(st.sampled_from([value, str(value), f" {value} ", float(value)]))
    if typ is float:
        return key, draw(st.sampled_from([value, repr(value), str(value)] + ([int(value)] if float(value).is_integer() else [])))
    if typing.get_origin(typ) is tuple:
        if value and all(isinstance(v, str) and "," not in v for v in value):
            return key, draw(st.sampled_from([value, list(value), ",".join(value)]))
        if value and all(isinstance(v, float) for v in value):
            return key, draw(st.sampled_from([value, list(value), ",".join(repr(v) for v in value), [str(v) for v in value]]))
        return key, value
    return key, value


def check_valid_spellings(items: list[tuple[str, object]]) -> None:
    overrides = dict(items)
    config = apply_overrides(DEFAULTS, overrides)  # valid input: must not raise at all
    check_accepted_config(config)
    for key in overrides:
        assert _get(config, key) == _get(DEFAULTS, key), key


@fuzz_settings("config")
@given(items=st.lists(respelt_defaults(), max_size=6))
def test_valid_spellings_of_valid_values_are_accepted(items):
    check_valid_spellings(items)


@pytest.mark.slow
@fuzz_settings("config", slow=True)
@given(items=st.lists(respelt_defaults(), max_size=6))
def test_valid_spellings_of_valid_values_are_accepted_long(items):
    check_valid_spellings(items)


set_items = st.one_of(
    st.text(max_size=30),
    st.builds(lambda k, v: f"{k}={v}", config_keys, st.one_of(st.sampled_from(NUMBER_STRINGS), st.text(max_size=12))),
    st.builds(lambda k, v: f"{k}={v}", st.sampled_from(VALID_KEYS), st.builds(str, scalars)),
    st.builds(lambda k, v: f" {k} = {v} ", st.sampled_from(VALID_KEYS), st.sampled_from(NUMBER_STRINGS)),
)


def check_set_options(items: list[str]) -> None:
    parsed = expect_only(ConfigError, parse_set_options, items)
    if parsed is None:
        return
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in parsed.items())
    check_overrides(parsed)


@fuzz_settings("config")
@given(items=st.lists(set_items, max_size=4))
def test_set_options_random_items(items):
    check_set_options(items)


@pytest.mark.slow
@fuzz_settings("config", slow=True)
@given(items=st.lists(set_items, max_size=4))
def test_set_options_random_items_long(items):
    check_set_options(items)


# -- config files ---------------------------------------------------------------------------------
def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(value) -> str | None:
    if value is None:
        return None  # TOML has no null
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if value != value else ("inf" if value == math.inf else "-inf" if value == -math.inf else repr(value))
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        items = [_toml_value(v) for v in value]
        return "[" + ", ".join(i for i in items if i is not None) + "]"
    return None


def to_toml(flat: dict[str, object]) -> str:
    """Dotted keys (each part quoted) = values; a TOML document of nested tables."""
    lines = []
    for key, value in flat.items():
        text = _toml_value(value)
        if text is not None:
            lines.append(".".join(_toml_string(p) for p in key.split(".")) + " = " + text)
    return "\n".join(lines) + "\n"


def _nest(flat: dict[str, object]) -> dict:
    """Dotted keys -> nested dicts (a key that is both a value and a section keeps the section)."""
    root: dict = {}
    for key, value in flat.items():
        node = root
        parts = key.split(".")
        for part in parts[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                child = node[part] = {}
            node = child
        if not isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = value
    return root


file_values = st.one_of(scalars, st.lists(scalars, max_size=5))


@st.composite
def config_files(draw) -> tuple[str, bytes]:
    """(suffix, content) of a config file: JSON or TOML of random keys, truncated, of a wrong top-level type, or garbage."""
    flat = draw(st.dictionaries(config_keys, file_values, max_size=5))
    kind = draw(st.sampled_from(["json", "toml", "json_truncated", "toml_truncated", "json_top_level", "text", "binary", "empty"]))
    suffix = draw(st.sampled_from([".json", ".toml", ".JSON", ".cfg", ""])) if kind in ("text", "binary", "empty") else None
    if kind.startswith("json"):
        suffix = suffix or draw(st.sampled_from([".json", ".json", ".conf"]))
        if kind == "json_top_level":
            text = json.dumps(draw(st.one_of(st.lists(scalars, max_size=3), scalars)))
        else:
            text = json.dumps(_nest(flat), allow_nan=True, default=str)
    elif kind.startswith("toml"):
        suffix = ".toml"
        text = to_toml(flat)
    elif kind == "text":
        text = draw(st.text(max_size=80))
    elif kind == "binary":
        return suffix, draw(st.binary(max_size=80))
    else:
        return suffix, b""
    data = text.encode("utf-8")
    if kind.endswith("truncated") and data:
        data = data[: draw(st.integers(0, len(data) - 1))]
    return suffix, data


def check_config_file(preset: str, suffix: str, data: bytes) -> None:
    with tempfile.TemporaryDirectory(prefix="scanfleet-fuzz-") as tmp:
        path = Path(tmp) / f"config{suffix}"
        path.write_bytes(data)
        config = expect_only(ConfigError, build_config, preset, config_file=str(path))
    if config is not None:
        check_accepted_config(config)
        assert config.preset == preset


@fuzz_settings("files")
@given(preset=st.sampled_from(sorted(PRESETS)), file=config_files())
def test_build_config_random_files(preset, file):
    check_config_file(preset, *file)


@pytest.mark.slow
@fuzz_settings("files", slow=True)
@given(preset=st.sampled_from(sorted(PRESETS)), file=config_files())
def test_build_config_random_files_long(preset, file):
    check_config_file(preset, *file)


@st.composite
def valid_config_files(draw) -> tuple[str, dict[str, object]]:
    """(format, overrides): values another preset uses, or the defaults, for random keys."""
    pool = {}
    for preset_values in PRESETS.values():
        for key, value in preset_values.items():
            pool.setdefault(key, []).append(value)
    keys = draw(st.lists(st.sampled_from(sorted(pool) + VALID_KEYS), max_size=6, unique=True))
    overrides = {k: draw(st.sampled_from(pool[k])) if k in pool else LEAVES[k][1] for k in keys if k != "preset"}
    overrides = {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}
    return draw(st.sampled_from(["json", "toml"])), overrides


def check_valid_config_file(preset: str, fmt: str, overrides: dict[str, object]) -> None:
    with tempfile.TemporaryDirectory(prefix="scanfleet-fuzz-") as tmp:
        path = Path(tmp) / f"config.{fmt}"
        path.write_text(json.dumps(_nest(overrides)) if fmt == "json" else to_toml(overrides))
        try:
            config = build_config(preset, config_file=str(path))
        except ConfigError as exc:
            # values of one preset can contradict another's; then the same values as overrides are refused alike
            with pytest.raises(ConfigError) as again:
                build_config(preset, overrides=overrides)
            assert str(again.value) == str(exc)
            return
    check_accepted_config(config)
    assert config == build_config(preset, overrides=overrides)


@fuzz_settings("files")
@given(preset=st.sampled_from(sorted(PRESETS)), file=valid_config_files())
def test_valid_config_files_load_like_overrides(preset, file):
    check_valid_config_file(preset, *file)


@pytest.mark.slow
@fuzz_settings("files", slow=True)
@given(preset=st.sampled_from(sorted(PRESETS)), file=valid_config_files())
def test_valid_config_files_load_like_overrides_long(preset, file):
    check_valid_config_file(preset, *file)


# -- the config crashes found (fixed in config.py), with their minimal inputs --------------------
def test_int_beyond_float_range_for_a_float_field_is_a_config_error():
    with pytest.raises(ConfigError):
        apply_overrides(DEFAULTS, {"tsdf.voxel_size": 10**400})


def test_json_file_with_a_400_digit_number_is_a_config_error(tmp_path):
    (tmp_path / "c.json").write_text('{"tsdf": {"voxel_size": ' + "1" * 400 + "}}")
    with pytest.raises(ConfigError):
        build_config(config_file=str(tmp_path / "c.json"))


@pytest.mark.parametrize("value", [5, None, True, 0.5])
def test_scalar_for_a_tuple_field_is_a_config_error(value):
    with pytest.raises(ConfigError):
        apply_overrides(DEFAULTS, {"replay.t265_to_camera": value})


def test_toml_date_for_a_tuple_field_is_a_config_error(tmp_path):
    (tmp_path / "c.toml").write_text("[replay]\npaths = 1979-05-27\n")
    with pytest.raises(ConfigError):
        build_config(config_file=str(tmp_path / "c.toml"))


def test_config_file_that_is_not_utf8_is_a_config_error(tmp_path):
    (tmp_path / "c.json").write_bytes(b'{"robots": 2, "\xff": 1}')
    with pytest.raises(ConfigError):
        build_config(config_file=str(tmp_path / "c.json"))


def test_deeply_nested_toml_is_a_config_error(tmp_path):
    (tmp_path / "c.toml").write_text("a" + ".a" * 3000 + " = 1\n")
    with pytest.raises(ConfigError):
        build_config(config_file=str(tmp_path / "c.toml"))


def test_deeply_nested_json_is_a_config_error(tmp_path):
    (tmp_path / "c.json").write_text('{"a":' * 100_000 + "1" + "}" * 100_000)
    with pytest.raises(ConfigError):
        build_config(config_file=str(tmp_path / "c.json"))
