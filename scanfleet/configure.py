"""The effective config of a run: defaults, then the preset, then the variant's values, then a file, then `--set`.

Presets (`scanfleet.config.PRESETS`) and variants (`scanfleet.variants.VARIANTS`) are both named sets of
config values; this module layers them. A variant's values come before a config file and explicit
overrides, so either can still change any of them.
"""

from __future__ import annotations

import difflib
import math
from typing import Any

from scanfleet.config import DIGEST_NEUTRAL_DEFAULTS, PRESETS, RunConfig, apply_overrides, config_from_dict, load_config_file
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


NEW_VARIANT_FIELDS = ("tasks.source", "modes.enabled", "cluster.method")
"""The config fields that a variant's name alone decided before variants became config values."""


def stored_config(data: dict[str, Any]) -> RunConfig:
    """The RunConfig of a run's stored config dict (its manifest), validated.

    A run stored before the variants became config fields lacks NEW_VARIANT_FIELDS, and its recon_tasks.source was
    read by nothing (the variant's name chose the reconstruction tasks): those are taken from the variant the run
    names, so that resuming or re-running it plans as it did. A run stored with tsdf.weight_threshold t (meshed where
    weight > t) reads back as tsdf.min_weight floor(t) + 1, the same voxels. A field of DIGEST_NEUTRAL_DEFAULTS that
    a stored run lacks reads back as the value listed there, the one runs made before the field existed ran (so a
    run stored before prune.cadence existed prunes once per iteration, though the default is now 'frames').
    """
    data = {section: dict(value) if isinstance(value, dict) else value for section, value in data.items()}
    tsdf = data.get("tsdf")
    if isinstance(tsdf, dict) and "weight_threshold" in tsdf:  # Open3D's strict weight > t, in whole frames
        tsdf["min_weight"] = int(math.floor(float(tsdf.pop("weight_threshold")))) + 1
    for dotted, value in DIGEST_NEUTRAL_DEFAULTS.items():
        section, field = dotted.split(".")
        if isinstance(data.get(section), dict):
            data[section].setdefault(field, value)
    name = str(data.get("variant", "V6"))
    old = any(isinstance(data.get(key.split(".")[0]), dict) and key.split(".")[1] not in data[key.split(".")[0]]
              for key in NEW_VARIANT_FIELDS)
    if old and name.strip().upper() in VARIANTS:
        values = variant_overrides(name)
        for key in (*NEW_VARIANT_FIELDS, "recon_tasks.source"):
            section, field = key.split(".")
            if isinstance(data.get(section), dict):
                data[section][field] = values[key]
    return config_from_dict(data)
