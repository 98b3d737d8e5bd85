"""Fuzz tests of the trajectory loader (hypothesis): random CSV/Parquet contents give InputError, never a crash.

Only InputError may escape, and what loads has finite poses. Shared settings: tests/fuzzing.py.
"""

from __future__ import annotations

import string
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scanfleet.datasets.trajectory import POSE_COLUMNS, VIEWPOINT_COLUMNS, load_trajectory
from scanfleet.errors import InputError

from fuzzing import expect_only, fuzz_settings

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


@fuzz_settings("trajectory")
@given(file=trajectory_files, n_robots=n_robots_arg)
def test_trajectory_loader_random_files(file, n_robots):
    check_trajectory_file(*file, n_robots)


@pytest.mark.slow
@fuzz_settings("trajectory", slow=True)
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
