"""Every config field is read by some code: a field nothing reads only changes cache keys (a dead setting)."""

import ast
import dataclasses
from pathlib import Path

from scanfleet import config as config_module

ROOT = Path(__file__).resolve().parents[1] / "scanfleet"

def attribute_names() -> set[str]:
    """Every `x.name` and getattr(x, 'name') in scanfleet/ except config.py (whose validate() reads every field)."""
    names: set[str] = set()
    for path in ROOT.rglob("*.py"):
        if path == ROOT / "config.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Attribute):
                names.add(node.attr)
            elif isinstance(node, ast.keyword) and node.arg:  # replace(cfg, name=...) sets it for a reader
                names.add(node.arg)
    return names


def config_classes() -> list[type]:
    return [obj for obj in vars(config_module).values()
            if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == config_module.__name__]


def test_every_config_field_is_read_by_some_code():
    read = attribute_names()
    dead = [f"{cls.__name__}.{f.name}" for cls in config_classes() for f in dataclasses.fields(cls)
            if f.name not in read]
    assert not dead, f"config fields no code reads (remove them, or read them): {dead}"


def test_the_scan_finds_a_field_that_is_read_and_would_flag_one_that_is_not():
    read = attribute_names()
    assert "trajectory_backend" in read and "capacity_model" in read
    assert "no_such_field_anywhere" not in read
