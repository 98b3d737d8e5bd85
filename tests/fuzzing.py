"""What the fuzz tests (hypothesis) share: example counts, the known-crash list and `expect_only`.

The fuzz tests sit beside the tests of what they fuzz: tests/test_config_fuzz.py (the config loader),
tests/datasets/test_trajectory_fuzz.py (the trajectory loader), tests/datasets/test_bags_fuzz.py (the bag
source). Each asks that malformed input gives scanfleet's own error, never a crash. The CI versions run a
modest number of examples; the `slow` variants run ten times as many
(`.venv/bin/python -m pytest -q -m slow -k fuzz`, about 3.5 minutes on 2 cores; or `make test-all`).
SCANFLEET_FUZZ_SCALE=N multiplies every count; SCANFLEET_FUZZ_STRICT=1 makes the known, reported crashes
below fail the fuzz targets too.

Crashes found: the regression tests pin each one with its minimal input (those in config.py and
trajectory.py are fixed). One that cannot be fixed at once goes into KNOWN_CRASHES (exception type and
where it escapes scanfleet), so that the fuzz targets skip it and keep looking for new ones, plus a
strict xfail regression test; once fixed, the test XPASSes and fails: drop the marker and the entry.
"""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, settings
from hypothesis.control import currently_in_test_context

import scanfleet
from scanfleet.errors import ScanfleetError


CI_EXAMPLES = {"config": 150, "files": 100, "trajectory": 120, "bags": 25}
"""Examples per fuzz target in CI (bags: per format)."""
SLOW_FACTOR = 10
"""The slow variants run this many times as many examples."""
STRICT = os.environ.get("SCANFLEET_FUZZ_STRICT", "") not in ("", "0")
SCALE = float(os.environ.get("SCANFLEET_FUZZ_SCALE", "1"))
"""Multiplies every example count (SCANFLEET_FUZZ_SCALE=10 with -m slow: a hundred times CI's)."""


def fuzz_settings(target: str, slow: bool = False):
    """Hypothesis settings of a fuzz target: its CI example count (ten times that for the slow variant), no deadline."""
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
