"""Fuzz tests of the bag source (hypothesis): damaged ROS bags give frames or InputError, never a crash.

A small valid bag in each of ros1 / ros2-sqlite3 / ros2-mcap, truncated, overwritten, bit-flipped,
metadata.yaml deleted or garbled; either frames come back or InputError is raised. Damage that only removes
data (truncation, appended garbage, lost metadata) must give per robot a prefix of the intact bag's frames,
each identical; damage inside the data may change a frame's contents, but every frame must still be
well-formed (shapes, dtypes, finite pose). A ROS2 sqlite3 bag truncated inside its last page used to read as
complete; bags.py now compares the file with its header's page count and salvages
(test_sqlite_bag_truncated_in_its_last_page_is_noticed). Shared settings: tests/fuzzing.py.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis.control import currently_in_test_context
from hypothesis import strategies as st

from scanfleet.datasets.bag_writer import write_bag
from scanfleet.datasets.bags import BagFrameSource
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, viewpoint_to_pose

from fuzzing import STRICT, expect_only, fuzz_settings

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
@fuzz_settings("bags")
@given(steps=mutations)
def test_damaged_bags_give_a_prefix_or_input_error(intact_bags, fmt, steps):
    check_damaged_bag(intact_bags[fmt], steps)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", BAG_FORMATS)
@fuzz_settings("bags", slow=True)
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
