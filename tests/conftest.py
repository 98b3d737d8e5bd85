"""Shared test settings: quiet, offline Prefect with its temporary local server."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
import scanfleet.flows  # noqa: E402,F401  (Prefect defaults before prefect is imported)
