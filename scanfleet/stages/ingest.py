"""The ingest stage: frames from a source into the frames table."""

from __future__ import annotations

import logging

import pyarrow as pa

from scanfleet.config import IngestConfig
from scanfleet.frames import Frame, frames_to_table

log = logging.getLogger(__name__)


def ingest(frames: list[Frame], cfg: IngestConfig) -> pa.Table:
    """Validate frames (NaN depth -> invalid, with a warning) and encode them as the frames table (PNG images)."""
    if not frames:
        log.warning("ingest: the source gave no frames for this iteration")
    return frames_to_table([f.validate() for f in frames], cfg.png_compression)
