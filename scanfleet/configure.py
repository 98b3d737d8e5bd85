"""The effective config of a run: defaults, then the preset, then the variant's values, then a file, then `--set`.

Presets (`scanfleet.config.PRESETS`) and variants (`scanfleet.variants.VARIANTS`) are both named sets of
config values; this module layers them. A variant's values come before a config file and explicit
overrides, so either can still change any of them.
"""

from __future__ import annotations

import difflib
from typing import Any

from scanfleet.config import PRESETS, RunConfig, apply_overrides, load_config_file
from scanfleet.errors import ConfigError
from scanfleet.variants import VARIANTS, variant_overrides


def build_config(preset: str = "default", config_file: str | None = None, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Defaults, then the preset, then the variant (`variant` of the overrides or file, else V6), a config file, overrides; validated."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}" + _suggest(preset, sorted(PRESETS)))
    config = apply_overrides(RunConfig(preset=preset), PRESETS[preset])
    file_overrides = {}
    if config_file:
        file_overrides = load_config_file(config_file)
        file_overrides.pop("preset", None)
    overrides = dict(overrides or {})
    name = str(overrides.get("variant", file_overrides.get("variant", config.variant)))
    if name.strip().upper() not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}" + _suggest(name, list(VARIANTS)))
    config = apply_overrides(config, variant_overrides(name))
    overrides.pop("variant", None)
    file_overrides.pop("variant", None)
    if file_overrides:
        config = apply_overrides(config, file_overrides)
    if overrides:
        config = apply_overrides(config, overrides)
    return config


def _suggest(word: str, options: list[str]) -> str:
    close = difflib.get_close_matches(word, options, n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(sorted(options))}"
