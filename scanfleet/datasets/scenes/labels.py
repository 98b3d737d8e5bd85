"""The ScanNet200 label table: where it is, label -> class id."""

from __future__ import annotations

import csv
from importlib import resources
from pathlib import Path

from scanfleet.errors import InputError

LABELS_FILE = "scannet200_labels.tsv"


def labels_path() -> Path:
    """Path of the ScanNet200 label table: ``shared/data`` beside or inside the repo, else the packaged copy."""
    repo_root = Path(__file__).resolve().parents[3]
    for candidate in (repo_root.parent / "shared" / "data" / LABELS_FILE, repo_root / "shared" / "data" / LABELS_FILE):
        if candidate.is_file():
            return candidate
    return Path(str(resources.files("scanfleet") / "data" / LABELS_FILE))


_LABELS: dict[str, int] | None = None


def scannet200_labels() -> dict[str, int]:
    """ScanNet200 label -> class_id, read once from ``labels_path()``."""
    global _LABELS
    if _LABELS is None:
        path = labels_path()
        if not path.is_file():
            raise InputError(f"ScanNet200 label table not found at {path}; reinstall scanfleet or restore shared/data/{LABELS_FILE}")
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
        _LABELS = {row["label"].strip(): int(row["class_id"]) for row in rows}
    return _LABELS


def class_id_of(category: str) -> int:
    """ScanNet200 class_id of a label; raises InputError for a label outside ScanNet200."""
    labels = scannet200_labels()
    if category not in labels:
        raise InputError(f"'{category}' is not a ScanNet200 label (see {labels_path()})")
    return labels[category]
