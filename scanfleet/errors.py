"""The project's error types: every message says what is wrong and what to do."""


class ScanfleetError(Exception):
    """Base class of every error scanfleet raises on purpose: what is wrong, and optionally a hint saying what to do.

    The command line prints both without a traceback (``-v`` shows it); ``str()`` gives the message and the hint."""

    def __init__(self, message: str = "", hint: str = ""):
        super().__init__(message)
        self.message = str(message)
        self.hint = str(hint)

    def __str__(self) -> str:
        return f"{self.message}\nhint: {self.hint}" if self.hint else self.message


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
