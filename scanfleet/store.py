"""Run store: `runs/<run_id>/manifest.json` and `runs/<run_id>/iter_NNNN/<stage>/*.parquet`.

Writes are atomic (a temporary file, fsync, then rename). A stage counts as done only when its
marker `_done.json` exists, and the marker is written after every output; it records the stage's
cache key and the SHA-256 of each output, so a corrupt or half-written artifact is detected.

Stage outputs are also published into a content-addressed cache shared by all runs under the same
output folder (`<out>/.cache/<key>/`, hard links, so no data is copied): a new run whose stage has
the same key (same stage name, config, code version and input hashes) reuses the outputs instead of
recomputing them. We use this store rather than Prefect's result cache because the Parquet
artifacts *are* the results; Prefect's cache would keep a second, pickled copy of each.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import inspect
import io
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from scanfleet.errors import StoreError
from scanfleet.hashing import sha256_file

log = logging.getLogger(__name__)

DONE_MARKER = "_done.json"
MANIFEST = "manifest.json"
CACHE_DIR = ".cache"


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of bytes."""
    return hashlib.sha256(data).hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write bytes to path atomically: temporary file in the same folder, fsync, rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def table_to_parquet_bytes(table: pa.Table) -> bytes:
    """Serialise a table as Parquet (zstd) bytes."""
    sink = io.BytesIO()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue()


def atomic_write_json(path: Path, data: Any) -> None:
    """Write JSON atomically."""
    atomic_write_bytes(path, json.dumps(data, indent=2, sort_keys=True, default=str).encode())


def code_version(*modules: ModuleType | Callable) -> str:
    """Hash of the source of the given modules (or the modules of the given functions)."""
    from scanfleet import __version__

    h = hashlib.sha256(__version__.encode())
    for item in modules:
        module = item if isinstance(item, ModuleType) else inspect.getmodule(item)
        try:
            h.update(inspect.getsource(module).encode())
        except (OSError, TypeError):
            h.update(getattr(module, "__name__", repr(module)).encode())
    return h.hexdigest()[:16]


def cache_key(stage: str, config_json: str, code: str, inputs: dict[str, str]) -> str:
    """Cache key of a stage run: its name, config, code version and input content hashes."""
    payload = json.dumps({"stage": stage, "config": config_json, "code": code, "inputs": inputs}, sort_keys=True)
    return sha256_bytes(payload.encode())[:32]


@dataclass
class StageOutputs:
    """What a stage wrote: artifact name -> content hash, where the files are, and in-memory values."""

    stage: str
    iteration: int
    key: str
    hashes: dict[str, str]
    directory: Path
    cache_hit: bool
    wall_s: float
    value: Any = None
    _tables: dict[str, pa.Table] = field(default_factory=dict)

    def table(self, artifact: str) -> pa.Table:
        """The artifact as a table (read from disk, verified, when not already in memory)."""
        if artifact not in self._tables:
            self._tables[artifact] = read_verified(self.directory / f"{artifact}.parquet", self.hashes.get(artifact))
        return self._tables[artifact]


def read_verified(path: Path, expected_hash: str | None) -> pa.Table:
    """Read a Parquet artifact, checking its content hash against the stage marker."""
    if not path.is_file():
        raise StoreError(f"artifact {path} is missing; delete its stage folder and resume the run to recompute it")
    data = path.read_bytes()
    if expected_hash is not None and sha256_bytes(data) != expected_hash:
        raise StoreError(
            f"artifact {path} does not match the hash recorded when it was written (corrupt or edited); "
            f"run `scanfleet run --resume {path.parents[2].name}` to recompute it"
        )
    try:
        return pq.read_table(io.BytesIO(data))
    except Exception as exc:  # noqa: BLE001
        raise StoreError(f"artifact {path} is not readable Parquet ({exc}); resume the run to recompute it") from None


class RunStore:
    """One run's folder: manifest, per-iteration stage outputs, timings, final products."""

    def __init__(self, out_dir: str | Path, run_id: str):
        self.out_dir = Path(out_dir)
        self.run_id = run_id
        self.run_dir = self.out_dir / run_id
        self.cache_dir = self.out_dir / CACHE_DIR

    # -- manifest -------------------------------------------------------------------------------

    @property
    def manifest_path(self) -> Path:
        return self.run_dir / MANIFEST

    def exists(self) -> bool:
        """Whether this run has a manifest."""
        return self.manifest_path.is_file()

    def write_manifest(self, manifest: dict[str, Any]) -> None:
        """Write the manifest atomically."""
        atomic_write_json(self.manifest_path, manifest)

    def read_manifest(self) -> dict[str, Any]:
        """Read the manifest; a clear error when the run does not exist or the file is damaged."""
        if not self.exists():
            raise StoreError(f"no run at {self.run_dir} (no {MANIFEST}); list runs with `ls {self.out_dir}`")
        try:
            return json.loads(self.manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise StoreError(f"{self.manifest_path} is not valid JSON ({exc})") from None

    def update_manifest(self, **changes: Any) -> dict[str, Any]:
        """Merge keys into the manifest and write it back."""
        manifest = self.read_manifest()
        manifest.update(changes)
        self.write_manifest(manifest)
        return manifest

    # -- stage outputs --------------------------------------------------------------------------

    def iteration_dir(self, iteration: int) -> Path:
        return self.run_dir / f"iter_{iteration:04d}"

    def stage_dir(self, iteration: int, stage: str) -> Path:
        return self.iteration_dir(iteration) / stage

    def iterations(self) -> list[int]:
        """Iterations that have a folder, in order."""
        if not self.run_dir.is_dir():
            return []
        return sorted(int(p.name[5:]) for p in self.run_dir.glob("iter_[0-9][0-9][0-9][0-9]"))

    def marker(self, iteration: int, stage: str) -> dict[str, Any] | None:
        """The done marker of a stage, or None when the stage is not complete."""
        path = self.stage_dir(iteration, stage) / DONE_MARKER
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            return None

    def outputs(self, iteration: int, stage: str) -> StageOutputs | None:
        """The completed outputs of a stage, or None."""
        marker = self.marker(iteration, stage)
        if marker is None:
            return None
        return StageOutputs(stage, iteration, marker["key"], marker["outputs"], self.stage_dir(iteration, stage), True, 0.0)

    def write_stage(self, iteration: int, stage: str, key: str, tables: dict[str, pa.Table], wall_s: float) -> StageOutputs:
        """Write every output atomically, then the done marker; publish them to the shared cache."""
        directory = self.stage_dir(iteration, stage)
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        hashes = {}
        for name, table in tables.items():
            data = table_to_parquet_bytes(table)
            atomic_write_bytes(directory / f"{name}.parquet", data)
            hashes[name] = sha256_bytes(data)
        marker = {"key": key, "stage": stage, "iteration": iteration, "outputs": hashes, "wall_s": wall_s,
                  "finished_at": _dt.datetime.now(_dt.timezone.utc).isoformat()}
        atomic_write_json(directory / DONE_MARKER, marker)
        self._publish(directory, key, marker)
        return StageOutputs(stage, iteration, key, hashes, directory, False, wall_s, _tables=dict(tables))

    def _publish(self, directory: Path, key: str, marker: dict[str, Any]) -> None:
        target = self.cache_dir / key
        if (target / DONE_MARKER).is_file():
            return
        tmp = self.cache_dir / f".{key}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        try:
            for name in marker["outputs"]:
                _link_or_copy(directory / f"{name}.parquet", tmp / f"{name}.parquet")
            atomic_write_json(tmp / DONE_MARKER, marker)
            os.replace(tmp, target)
        except OSError as exc:
            log.debug("could not publish %s to the cache: %s", directory, exc)
            shutil.rmtree(tmp, ignore_errors=True)

    def adopt_from_cache(self, iteration: int, stage: str, key: str) -> StageOutputs | None:
        """Reuse another run's outputs with the same cache key, linking them into this run."""
        source = self.cache_dir / key
        marker_path = source / DONE_MARKER
        if not marker_path.is_file():
            return None
        marker = json.loads(marker_path.read_text())
        for name, digest in marker["outputs"].items():
            path = source / f"{name}.parquet"
            if not path.is_file() or sha256_file(path) != digest:
                log.warning("cache entry %s is damaged; recomputing %s", source, stage)
                shutil.rmtree(source, ignore_errors=True)
                return None
        directory = self.stage_dir(iteration, stage)
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        for name in marker["outputs"]:
            _link_or_copy(source / f"{name}.parquet", directory / f"{name}.parquet")
        marker = dict(marker, iteration=iteration, adopted_from_cache=True)
        atomic_write_json(directory / DONE_MARKER, marker)
        return StageOutputs(stage, iteration, key, marker["outputs"], directory, True, 0.0)

    def discard_incomplete(self) -> list[Path]:
        """Remove stage folders without a done marker and stray temporary files; return what was removed."""
        removed = []
        for iteration in self.iterations():
            for stage_dir in self.iteration_dir(iteration).iterdir():
                if stage_dir.is_dir() and not (stage_dir / DONE_MARKER).is_file():
                    shutil.rmtree(stage_dir)
                    removed.append(stage_dir)
            for tmp in self.iteration_dir(iteration).glob(".*.tmp-*"):
                tmp.unlink(missing_ok=True)
                removed.append(tmp)
        return removed

    def verify(self) -> list[str]:
        """Check every completed stage's outputs against their recorded hashes; return the problems."""
        problems = []
        for iteration in self.iterations():
            for stage_dir in sorted(self.iteration_dir(iteration).iterdir()):
                marker = self.marker(iteration, stage_dir.name) if stage_dir.is_dir() else None
                if marker is None:
                    continue
                for name, digest in marker["outputs"].items():
                    path = stage_dir / f"{name}.parquet"
                    if not path.is_file():
                        problems.append(f"{path} is missing")
                    elif sha256_file(path) != digest:
                        problems.append(f"{path} does not match its recorded hash")
        return problems

    def drop_iterations_from(self, first: int) -> None:
        """Remove iteration folders from `first` on (left by an earlier, longer capture of the same run id)."""
        for iteration in self.iterations():
            if iteration >= first:
                shutil.rmtree(self.iteration_dir(iteration), ignore_errors=True)

    def invalidate(self, iteration: int, stage: str) -> None:
        """Forget a stage's outputs so that it is recomputed."""
        shutil.rmtree(self.stage_dir(iteration, stage), ignore_errors=True)

    # -- timings and final products -------------------------------------------------------------

    def write_timings(self, iteration: int, rows: Iterable[dict[str, Any]]) -> None:
        """Write the iteration's timings.parquet (stage, wall seconds, cache hit)."""
        from scanfleet.schema import make_table

        rows = list(rows)
        table = make_table("timings", {
            "iteration": [r["iteration"] for r in rows],
            "stage": [r["stage"] for r in rows],
            "wall_s": [float(r["wall_s"]) for r in rows],
            "cache_hit": [bool(r["cache_hit"]) for r in rows],
        })
        atomic_write_bytes(self.iteration_dir(iteration) / "timings.parquet", table_to_parquet_bytes(table))

    @property
    def final_dir(self) -> Path:
        return self.run_dir / "final"

    def write_final_table(self, name: str, table: pa.Table) -> Path:
        """Write a run-level table (metrics, mesh) into final/ atomically."""
        path = self.final_dir / f"{name}.parquet"
        atomic_write_bytes(path, table_to_parquet_bytes(table))
        return path


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def run_stage(
    store: RunStore,
    iteration: int,
    stage: str,
    config_json: str,
    code: str,
    inputs: dict[str, str],
    compute: Callable[[], tuple[dict[str, pa.Table], Any]],
) -> StageOutputs:
    """Run a stage unless its outputs for the same cache key exist (in this run or the shared cache)."""
    key = cache_key(stage, config_json, code, inputs)
    marker = store.marker(iteration, stage)
    if marker is not None and marker.get("key") == key:
        log.debug("iter %d %s: cache hit", iteration, stage)
        return StageOutputs(stage, iteration, key, marker["outputs"], store.stage_dir(iteration, stage), True, 0.0)
    adopted = store.adopt_from_cache(iteration, stage, key)
    if adopted is not None:
        log.debug("iter %d %s: reused from the shared cache", iteration, stage)
        return adopted
    start = time.perf_counter()
    tables, value = compute()
    wall_s = time.perf_counter() - start
    outputs = store.write_stage(iteration, stage, key, tables, wall_s)
    outputs.value = value
    return outputs
