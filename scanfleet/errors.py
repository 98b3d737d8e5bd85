"""The project's error types: every message says what is wrong and what to do."""


class ScanfleetError(Exception):
    """Base class of every error scanfleet raises on purpose."""


class ConfigError(ScanfleetError):
    """A configuration value, key or preset is invalid."""


class InputError(ScanfleetError):
    """An input file, scene, trajectory or frame is missing or malformed."""


class StoreError(ScanfleetError):
    """The run store is inconsistent: a corrupt, missing or half-written artifact."""


class ResourceLimitError(ScanfleetError):
    """A configured cap (Gaussians, map memory, views) was reached."""


class NativeBuildError(ScanfleetError):
    """The compiled CPU rasterizer could not be built (no C++ compiler, or the compiler failed)."""
