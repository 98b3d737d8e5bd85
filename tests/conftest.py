"""Shared test settings: quiet, offline Prefect with its temporary local server."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# per-scene evaluation data (observable ground truth, held-out views) in a fresh folder, not the user's cache
if "SCANFLEET_CACHE_DIR" not in os.environ:
    os.environ["SCANFLEET_CACHE_DIR"] = tempfile.mkdtemp(prefix="scanfleet-test-cache-")
    atexit.register(shutil.rmtree, os.environ["SCANFLEET_CACHE_DIR"], ignore_errors=True)
import scanfleet.flows  # noqa: E402,F401  (Prefect defaults before prefect is imported)
