"""Fuzz tests (hypothesis): malformed configs, trajectories and ROS bags give scanfleet's own errors, never a crash.

Three targets:
- the config loader: random dotted keys (valid and misspelt) and values of every type through
  `apply_overrides`, `parse_set_options` and `build_config(config_file=...)` with random JSON/TOML
  files (valid, truncated, wrong top-level types, binary); only ConfigError may escape, and whatever
  is accepted is a config whose `validate()` passes and that round-trips through its dict form;
- the trajectory loader: random CSV/Parquet contents; only InputError may escape, and what loads
  has finite poses;
- the bag source: a small valid bag in each of ros1 / ros2-sqlite3 / ros2-mcap, truncated,
  overwritten, bit-flipped, metadata.yaml deleted or garbled; either frames come back or InputError
  is raised. Damage that only removes data (truncation, appended garbage, lost metadata) must give
  per robot a prefix of the intact bag's frames, each identical; damage inside the data may change
  a frame's contents, but every frame must still be well-formed (shapes, dtypes, finite pose).

The CI versions run a modest number of examples (the file runs in well under 60 s); the `slow`
variants run ten times as many: `.venv/bin/python -m pytest -q -m slow tests/test_fuzz.py` (about
3.5 minutes on 2 cores; or `make test-all`). SCANFLEET_FUZZ_SCALE=N multiplies every count;
SCANFLEET_FUZZ_STRICT=1 makes the known, reported crashes below fail the fuzz targets too.

Crashes found: the regression tests below pin each one with its minimal input (those in config.py and
trajectory.py are fixed). One that cannot be fixed at once goes into KNOWN_CRASHES (exception type and
where it escapes scanfleet), so that the fuzz targets skip it and keep looking for new ones, plus a
strict xfail regression test; once fixed, the test XPASSes and fails: drop the marker and the entry.
A ROS2 sqlite3 bag truncated inside its last page used to read as complete; bags.py now compares the file
with its header's page count and salvages (test_sqlite_bag_truncated_in_its_last_page_is_noticed).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import string
import tempfile
import traceback
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis.control import currently_in_test_context
from hypothesis import strategies as st

import scanfleet
from scanfleet.config import PRESETS, RunConfig, apply_overrides, config_from_dict, parse_set_options
from scanfleet.configure import build_config
from scanfleet.datasets.bag_writer import write_bag
from scanfleet.datasets.bags import BagFrameSource
from scanfleet.datasets.trajectory import POSE_COLUMNS, VIEWPOINT_COLUMNS, load_trajectory
from scanfleet.errors import ConfigError, InputError, ScanfleetError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, viewpoint_to_pose

CI_EXAMPLES = {"config": 150, "files": 100, "trajectory": 120, "bags": 25}
"""Examples per fuzz target in CI (bags: per format)."""
SLOW_FACTOR = 10
"""The slow variants run this many times as many examples."""
STRICT = os.environ.get("SCANFLEET_FUZZ_STRICT", "") not in ("", "0")
SCALE = float(os.environ.get("SCANFLEET_FUZZ_SCALE", "1"))
"""Multiplies every example count (SCANFLEET_FUZZ_SCALE=10 with -m slow: a hundred times CI's)."""


def _fuzz_settings(target: str, slow: bool = False):
    return settings(max_examples=max(1, int(CI_EXAMPLES[target] * (SLOW_FACTOR if slow else 1) * SCALE)), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])


# -------------------------------------------------------------------------------------------------
# Known crashes: an exception other than ScanfleetError, escaping at a known place
# -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KnownCrash:
    """A reported crash: exception type, and where it escapes scanfleet (file, function, a piece of the source line)."""

    id: str
    exc_type: type
    file: str
    function: str
    line_contains: str
    what: str


KNOWN_CRASHES: tuple[KnownCrash, ...] = ()
"""None open. The crashes found so far (see the regression tests below) were fixed in config.py and trajectory.py;
a new one that cannot be fixed at once goes here, for example
KnownCrash("config-overflow", OverflowError, "config.py", "_coerce", "float(value)", "an int beyond float range ...")."""

_PACKAGE_DIR = Path(scanfleet.__file__).resolve().parent


def _escape_site(exc: BaseException) -> tuple[str, str, str] | None:
    """(file name, function, source line) of the innermost traceback frame inside the scanfleet package."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if _inside_package(f.filename)]
    if not frames:
        return None
    innermost = frames[-1]
    function = innermost.name
    if function.startswith("<") and len(frames) > 1:  # a comprehension's own frame: name its function
        function = frames[-2].name
    return Path(innermost.filename).name, function, (innermost.line or "").strip()


def _inside_package(filename: str) -> bool:
    try:
        return Path(filename).resolve().is_relative_to(_PACKAGE_DIR)
    except OSError:
        return False


def known_crash(exc: BaseException) -> KnownCrash | None:
    """The KNOWN_CRASHES entry this exception is, or None."""
    site = _escape_site(exc)
    if site is None:
        return None
    for crash in KNOWN_CRASHES:
        if isinstance(exc, crash.exc_type) and site[0] == crash.file and site[1] == crash.function and crash.line_contains in site[2]:
            return crash
    return None


def expect_only(error_type: type, fn, *args, **kwargs):
    """fn(*args) -> its result, or None when it raised error_type; a known crash is allowed (unless strict); anything else fails."""
    try:
        return fn(*args, **kwargs)
    except error_type:
        return None
    except ScanfleetError as exc:
        pytest.fail(f"{fn.__name__} raised {type(exc).__name__} instead of {error_type.__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001 - the point of a fuzz test
        crash = known_crash(exc)
        if crash is not None and not STRICT:
            if currently_in_test_context():
                assume(False)  # a reported crash: do not count this example, keep looking for new ones
            return None
        raise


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


@_fuzz_settings("config")
@given(overrides=st.dictionaries(config_keys, config_values, max_size=4))
def test_apply_overrides_random_keys_and_values(overrides):
    check_overrides(overrides)


@pytest.mark.slow
@_fuzz_settings("config", slow=True)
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


@_fuzz_settings("config")
@given(items=st.lists(respelt_defaults(), max_size=6))
def test_valid_spellings_of_valid_values_are_accepted(items):
    check_valid_spellings(items)


@pytest.mark.slow
@_fuzz_settings("config", slow=True)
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


@_fuzz_settings("config")
@given(items=st.lists(set_items, max_size=4))
def test_set_options_random_items(items):
    check_set_options(items)


@pytest.mark.slow
@_fuzz_settings("config", slow=True)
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


@_fuzz_settings("files")
@given(preset=st.sampled_from(sorted(PRESETS)), file=config_files())
def test_build_config_random_files(preset, file):
    check_config_file(preset, *file)


@pytest.mark.slow
@_fuzz_settings("files", slow=True)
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


@_fuzz_settings("files")
@given(preset=st.sampled_from(sorted(PRESETS)), file=valid_config_files())
def test_valid_config_files_load_like_overrides(preset, file):
    check_valid_config_file(preset, *file)


@pytest.mark.slow
@_fuzz_settings("files", slow=True)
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


# -------------------------------------------------------------------------------------------------
# (b) the trajectory loader
# -------------------------------------------------------------------------------------------------
COLUMN_NAMES = sorted(set(VIEWPOINT_COLUMNS) | set(POSE_COLUMNS)) + ["time_ns"]
column_names = st.one_of(
    st.sampled_from(COLUMN_NAMES),
    st.sampled_from(["Robot", "robot ", "X", "yaw_deg", "q_w", "extra", "", "robot,x", '"x"', "é", "time"]),
    st.text(max_size=6),
)
csv_cells = st.one_of(
    st.integers(-5, 5).map(str),
    st.sampled_from(["0", "1", "-1", "0.5", "1.5", "-0", "", " ", "nan", "NaN", "inf", "-inf", "1e400", "1e300", "3e10",
                     "2147483648", "9223372036854775808", "abc", "true", "0x10", "1,5", '"1"', '"a,b"', "1e", "\"", "\\"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(alphabet=string.printable, max_size=6),
)


@st.composite
def layout_columns(draw) -> list[str]:
    """Column names: a full valid layout with some removed, renamed or added, or random names (duplicates possible)."""
    base = list(draw(st.sampled_from([VIEWPOINT_COLUMNS, POSE_COLUMNS, ()])))
    if base and draw(st.booleans()):
        base.pop(draw(st.integers(0, len(base) - 1)))
    extra = draw(st.lists(column_names, max_size=3)) + (["time_ns"] if draw(st.integers(0, 3)) == 0 else [])
    cols = base + extra
    return list(draw(st.permutations(cols))) if cols else cols


@st.composite
def csv_files(draw) -> tuple[str, bytes]:
    kind = draw(st.sampled_from(["table", "table", "table", "binary", "empty", "header_only", "ragged"]))
    suffix = draw(st.sampled_from([".csv", ".csv", ".txt", ".CSV"]))
    if kind == "binary":
        return suffix, draw(st.binary(max_size=64))
    if kind == "empty":
        return suffix, b""
    cols = draw(layout_columns())
    header = ",".join(cols)
    if kind == "header_only":
        return suffix, (header + "\n").encode()
    n_rows = draw(st.integers(1, 4))
    rows = []
    for _ in range(n_rows):
        n = len(cols) if kind == "table" else draw(st.integers(0, len(cols) + 2))
        # mostly valid numbers, so that a bad cell is usually alone in a row of good ones
        cells = [draw(st.one_of(st.integers(0, 3).map(str), st.floats(-10, 10).map(repr), csv_cells)) for _ in range(n)]
        rows.append(",".join(cells))
    newline = draw(st.sampled_from(["\n", "\r\n"]))
    return suffix, (newline.join([header] + rows) + newline).encode()


_PARQUET_TYPES = ("float", "int", "robot_int", "string", "bool", "null", "list", "struct", "timestamp", "time32", "dict", "binary")


def _parquet_values(draw, kind: str, n: int) -> list:
    floats = st.floats(allow_nan=True, allow_infinity=True)
    value = {
        "float": st.one_of(floats, st.floats(-10, 10), st.none()),
        "int": st.one_of(st.integers(-(2**63), 2**63 - 1), st.none()),
        "robot_int": st.integers(0, 3),
        "string": st.one_of(st.sampled_from(["1", "0.5", "", "nan", "x"]), st.text(max_size=4)),
        "bool": st.booleans(),
        "null": st.none(),
        "list": st.lists(st.floats(-1, 1), max_size=2),
        "struct": st.builds(lambda a: {"a": a}, st.floats(-1, 1)),
        "timestamp": st.integers(0, 10**18),
        "time32": st.integers(0, 86399),
        "dict": st.sampled_from(["0", "1", "a"]),
        "binary": st.binary(max_size=3),
    }[kind]
    return [draw(value) for _ in range(n)]


def _parquet_array(kind: str, values: list) -> pa.Array:
    types = {"float": pa.float64(), "int": pa.int64(), "robot_int": pa.int32(), "null": pa.null(), "list": pa.list_(pa.float64()),
             "timestamp": pa.timestamp("ns"), "time32": pa.time32("s"), "binary": pa.binary()}
    array = pa.array(values, types.get(kind))
    return array.dictionary_encode() if kind == "dict" else array


@dataclass(frozen=True)
class ParquetSpec:
    """A Parquet file to write: (name, kind, values) per column, then cut to truncate_at bytes (None: whole); readable when shrunk."""

    columns: tuple[tuple[str, str, tuple], ...]
    n_rows: int
    truncate_at: float | None = None

    def to_bytes(self) -> bytes:
        arrays = [_parquet_array(kind, list(values)) for _, kind, values in self.columns]
        table = pa.Table.from_arrays(arrays, names=[c[0] for c in self.columns]) if self.columns else pa.table({})
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        data = sink.getvalue().to_pybytes()
        return data if self.truncate_at is None else data[: int(self.truncate_at * (len(data) - 1))]


@st.composite
def parquet_files(draw) -> tuple[str, bytes | ParquetSpec]:
    kind = draw(st.sampled_from(["table", "table", "table", "binary", "truncated"]))
    if kind == "binary":
        return ".parquet", draw(st.binary(max_size=64))
    cols = draw(layout_columns())
    n = draw(st.integers(0, 4))
    kinds = [draw(st.sampled_from(("float",) * 6 + ("robot_int",) * 2 + _PARQUET_TYPES)) for _ in cols]
    columns = tuple((name, k, tuple(_parquet_values(draw, k, n))) for name, k in zip(cols, kinds))
    return ".parquet", ParquetSpec(columns, n, draw(st.floats(0, 1)) if kind == "truncated" else None)


def check_trajectory_file(suffix: str, data: bytes | ParquetSpec, n_robots: int | None) -> None:
    with tempfile.TemporaryDirectory(prefix="scanfleet-fuzz-") as tmp:
        path = Path(tmp) / f"trajectory{suffix}"
        path.write_bytes(data.to_bytes() if isinstance(data, ParquetSpec) else data)
        trajectory = expect_only(InputError, load_trajectory, path, n_robots=n_robots)
    if trajectory is None:
        return
    n = len(trajectory)
    assert n > 0
    assert trajectory.poses.shape == (n, 4, 4) and np.all(np.isfinite(trajectory.poses))
    assert trajectory.robot.shape == (n,) and trajectory.time_ns.shape == (n,)
    if n_robots is not None:
        assert trajectory.robot.max() < n_robots


trajectory_files = st.one_of(csv_files(), parquet_files())
n_robots_arg = st.one_of(st.none(), st.integers(1, 4))


@_fuzz_settings("trajectory")
@given(file=trajectory_files, n_robots=n_robots_arg)
def test_trajectory_loader_random_files(file, n_robots):
    check_trajectory_file(*file, n_robots)


@pytest.mark.slow
@_fuzz_settings("trajectory", slow=True)
@given(file=trajectory_files, n_robots=n_robots_arg)
def test_trajectory_loader_random_files_long(file, n_robots):
    check_trajectory_file(*file, n_robots)


# -- the trajectory crashes found (fixed in trajectory.py), with their minimal inputs -------------
def test_csv_with_a_binary_header_is_an_input_error(tmp_path):
    (tmp_path / "t.csv").write_bytes(b"\xff\n")
    with pytest.raises(InputError):
        load_trajectory(tmp_path / "t.csv")


def test_csv_with_a_duplicate_column_is_an_input_error(tmp_path):
    (tmp_path / "t.csv").write_text("robot,x,y,z,yaw,pitch,x\n0,0,0,0,0,0,0\n")
    with pytest.raises(InputError):
        load_trajectory(tmp_path / "t.csv")


@pytest.mark.parametrize("column", [pa.array([{"a": 1.0}]), pa.array([1], pa.time32("s"))], ids=["struct", "time32"])
def test_parquet_with_a_struct_or_time_column_is_an_input_error(tmp_path, column):
    table = pa.table({c: pa.array([0.0]) for c in VIEWPOINT_COLUMNS}).set_column(1, "x", column)
    pq.write_table(table, tmp_path / "t.parquet")
    with pytest.raises(InputError):
        load_trajectory(tmp_path / "t.parquet")


def test_non_numeric_time_ns_is_an_input_error(tmp_path):
    (tmp_path / "t.csv").write_text("robot,x,y,z,yaw,pitch,time_ns\n0,0,0,0,0,0,abc\n")
    with pytest.raises(InputError):
        load_trajectory(tmp_path / "t.csv")


def test_empty_time_ns_cell_is_an_input_error(tmp_path):
    (tmp_path / "t.csv").write_text("robot,x,y,z,yaw,pitch,time_ns\n0,0,0,0,0,0,\n0,0,0,0,0,0,5\n")
    with pytest.raises(InputError):
        load_trajectory(tmp_path / "t.csv")


def test_robot_id_beyond_int32_is_an_input_error(tmp_path):
    (tmp_path / "t.csv").write_text("robot,x,y,z,yaw,pitch\n30000000000,0,0,0,0,0\n")
    with pytest.raises(InputError):
        load_trajectory(tmp_path / "t.csv")


# -------------------------------------------------------------------------------------------------
# (c) the bag source
# -------------------------------------------------------------------------------------------------
BAG_FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap")
INTR = Intrinsics.from_fov(32, 24, 90, 60)


def synthetic_frames(robots=(0, 1), per_robot: int = 3) -> list[Frame]:
    """A few small frames per robot: random colour, depth 0.5-4 m on the millimetre grid (16UC1 is exact), known poses."""
    rng = np.random.default_rng(7)
    frames = []
    for r in robots:
        for i in range(per_robot):
            pose = viewpoint_to_pose(0.2 * i, 0.5 * r, 1.0, 0.3 * i + r, -0.1 * i)
            rgb = rng.integers(0, 256, (INTR.height, INTR.width, 3), dtype=np.uint8)
            depth = (rng.integers(500, 4000, (INTR.height, INTR.width)) / 1000.0).astype(np.float32)
            depth[rng.random(depth.shape) < 0.05] = 0.0
            frames.append(Frame(r, 1_700_000_000_000_000_000 + i * 100_000_000 + r * 3_000_000, pose, INTR, rgb, depth))
    return frames


@pytest.fixture(scope="module")
def intact_bags(tmp_path_factory) -> dict[str, tuple[Path, dict[int, list[Frame]]]]:
    """Per format: the intact bag and, per robot, the frames it reads back."""
    root = tmp_path_factory.mktemp("fuzz_bags")
    frames = synthetic_frames()
    bags = {}
    for fmt in BAG_FORMATS:
        path = write_bag(frames, root / (f"{fmt}.bag" if fmt == "ros1" else fmt), fmt)
        read = BagFrameSource(path, robots_from_namespaces=True).frames()
        assert len(read) == len(frames)
        per_robot: dict[int, list[Frame]] = {}
        for f in read:
            per_robot.setdefault(f.robot, []).append(f)
        bags[fmt] = (path, per_robot)
    return bags


def _storage_file(path: Path) -> Path:
    if path.is_file():
        return path
    files = sorted(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    return files[0]


CONTENT_CHANGES = ("overwrite", "flip", "zero")
"""Mutations that change bytes inside the data (no checksum catches them in ROS1 / sqlite3 / uncompressed mcap)."""

mutation = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("overwrite"), st.floats(0, 1), st.binary(min_size=1, max_size=48)),
    st.tuples(st.just("flip"), st.floats(0, 1), st.integers(1, 255)),
    st.tuples(st.just("zero"), st.floats(0, 1), st.integers(1, 4096)),
    st.tuples(st.just("append"), st.binary(min_size=1, max_size=48)),
    st.tuples(st.just("delete_metadata")),
    st.tuples(st.just("garble_metadata"), st.floats(0, 1), st.binary(min_size=0, max_size=24)),
)
mutations = st.lists(mutation, min_size=1, max_size=3)


def apply_mutations(path: Path, steps: list[tuple]) -> None:
    storage = _storage_file(path)
    metadata = path / "metadata.yaml" if path.is_dir() else None
    for step in steps:
        kind = step[0]
        if kind in ("delete_metadata", "garble_metadata"):
            if metadata is None or not metadata.exists():
                continue
            if kind == "delete_metadata":
                metadata.unlink()
                continue
            data = bytearray(metadata.read_bytes())
            at = int(step[1] * len(data))
            data[at: at + len(step[2])] = step[2]
            metadata.write_bytes(bytes(data))
            continue
        data = bytearray(storage.read_bytes())
        at = min(int(step[1] * len(data)), max(len(data) - 1, 0)) if kind != "append" else len(data)
        if kind == "truncate":
            del data[at:]
        elif kind == "overwrite":
            data[at: at + len(step[2])] = step[2][: max(len(data) - at, 0)]
        elif kind == "flip" and data:
            data[at] ^= step[2]
        elif kind == "zero":
            data[at: at + step[2]] = bytes(len(data[at: at + step[2]]))
        elif kind == "append":
            data += step[1]
        storage.write_bytes(bytes(data))


def sqlite_truncated_without_fault(path: Path, source: BagFrameSource) -> bool:
    """True for the known issue: an sqlite3 bag shorter than its header's page count, read with no fault reported."""
    storage = _storage_file(path)
    if storage.suffix != ".db3" or source.report.faults:
        return False
    header = storage.read_bytes()[:100]
    if len(header) < 32 or not header.startswith(b"SQLite format 3"):
        return False
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    return storage.stat().st_size < page_size * int.from_bytes(header[28:32], "big")


def _same_frame(a: Frame, b: Frame) -> bool:
    return (a.robot == b.robot and a.time_ns == b.time_ns and a.intrinsics == b.intrinsics and np.array_equal(a.pose, b.pose)
            and np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth))


def check_damaged_bag(intact: tuple[Path, dict[int, list[Frame]]], steps: list[tuple]) -> None:
    original, reference = intact
    with tempfile.TemporaryDirectory(prefix="scanfleet-fuzz-") as tmp:
        path = Path(tmp) / original.name
        (shutil.copytree if original.is_dir() else shutil.copyfile)(original, path)
        apply_mutations(path, steps)
        sources = []

        def read() -> list[Frame]:
            sources.append(BagFrameSource(path, robots_from_namespaces=True))
            return sources[-1].frames()

        frames = expect_only(InputError, read)
        silent_truncation = frames is not None and sqlite_truncated_without_fault(path, sources[-1])
    if frames is None:
        return
    assert frames, "a source that yields nothing must raise InputError"
    assert [f.frame_index for f in frames] == list(range(len(frames)))
    assert all(a.time_ns <= b.time_ns for a, b in zip(frames, frames[1:])), "frames out of time order"
    for f in frames:  # well-formed, whatever the damage
        h, w = f.intrinsics.height, f.intrinsics.width
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (h, w, 3)
        assert f.depth.dtype == np.float32 and f.depth.shape == (h, w)
        assert np.all(np.isfinite(f.depth)) and np.all(f.depth >= 0)
        assert f.pose.shape == (4, 4) and np.all(np.isfinite(f.pose)), "non-finite pose"
        assert f.robot in reference
    if any(step[0] in CONTENT_CHANGES for step in steps):
        return
    by_robot: dict[int, list[Frame]] = {}
    for f in frames:
        by_robot.setdefault(f.robot, []).append(f)
    if silent_truncation and not STRICT:
        if currently_in_test_context():
            assume(False)  # the known issue of test_sqlite_bag_truncated_in_its_last_page_is_noticed
        return
    for robot, got in by_robot.items():
        expected = reference[robot][: len(got)]
        assert len(got) <= len(reference[robot]) and all(_same_frame(a, b) for a, b in zip(got, expected)), \
            f"robot {robot}: the frames read are not a prefix of the intact bag's"


@pytest.mark.parametrize("fmt", BAG_FORMATS)
@_fuzz_settings("bags")
@given(steps=mutations)
def test_damaged_bags_give_a_prefix_or_input_error(intact_bags, fmt, steps):
    check_damaged_bag(intact_bags[fmt], steps)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", BAG_FORMATS)
@_fuzz_settings("bags", slow=True)
@given(steps=mutations)
def test_damaged_bags_give_a_prefix_or_input_error_long(intact_bags, fmt, steps):
    check_damaged_bag(intact_bags[fmt], steps)


@pytest.mark.parametrize("fmt", BAG_FORMATS)
def test_every_truncation_point_gives_a_prefix_or_input_error(intact_bags, fmt):
    """Truncation at 24 evenly spaced offsets of the storage file (a recorder killed at any moment)."""
    for fraction in np.linspace(0.0, 0.999, 24):
        check_damaged_bag(intact_bags[fmt], [("truncate", float(fraction))])


def test_sqlite_bag_truncated_in_its_last_page_is_noticed(intact_bags):
    original, reference = intact_bags["ros2-sqlite3"]
    with tempfile.TemporaryDirectory(prefix="scanfleet-fuzz-") as tmp:
        path = Path(tmp) / original.name
        shutil.copytree(original, path)
        storage = _storage_file(path)
        storage.write_bytes(storage.read_bytes()[:-256])  # the last 256 bytes of the last depth image are lost
        source = BagFrameSource(path, robots_from_namespaces=True)
        frames = source.frames()
    last = [f for f in frames if f.robot == 1][-1]
    assert source.report.faults and _same_frame(last, [f for f in reference[1] if f.time_ns == last.time_ns][0])
