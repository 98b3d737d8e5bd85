"""What every stage wrapper of a run shares: the typed run context, the map state, the timing helper.

`RunContext` carries the config, the store and the capture; `MapState` the in-memory TSDF and
occupancy grid with the cache key of the update that produced them; `run_cached` runs one declared
stage (`scanfleet.run.dag`) through the store and records its wall time; `ensure_maps` rebuilds the
maps from the stored snapshots when a cache hit left the in-memory ones behind.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Protocol

import numpy as np
import pyarrow as pa

from scanfleet.config import RunConfig
from scanfleet.errors import StoreError
from scanfleet.frames import Frame
from scanfleet.limits import memory_guard
from scanfleet.run.dag import stage as stage_spec
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.tsdf import TsdfMap
from scanfleet.store import RunStore, StageOutputs, run_stage, sha256_bytes, table_to_parquet_bytes

log = logging.getLogger(__name__)


class Capture(Protocol):
    """Where a run's frames come from: views per iteration, the frames of those views, the bounds and the scene."""

    bounds: np.ndarray
    scene: Any

    def identity(self) -> str: ...

    def views(self, iteration: int) -> pa.Table | None: ...

    def frames(self, iteration: int, views: pa.Table, first_frame_index: int) -> list[Frame]: ...


@dataclass
class MapState:
    """The maps in memory and the cache key of the update that produced them ('' = empty maps)."""

    tsdf: TsdfMap
    occupancy: OccupancyGrid
    key: str = ""


@dataclass
class RunContext:
    """Everything a run's stages share: config, store, capture (frame source, bounds, ground-truth scene or None)."""

    config: RunConfig
    store: RunStore
    capture: Capture
    timings: list[dict[str, Any]] = field(default_factory=list)
    outputs: dict[str, StageOutputs] = field(default_factory=dict)  # this iteration's stage outputs, for an observer

    @property
    def scene(self):
        return self.capture.scene

    @property
    def floor_z(self) -> float:
        """World z of the floor: the scene's, else the configured one (replays without ground truth)."""
        return float(self.scene.floor_z) if self.scene is not None else float(self.config.esdf.floor_z)


def table_hash(table: pa.Table | None) -> str:
    """Content hash of a table ('' for None)."""
    return "" if table is None else sha256_bytes(table_to_parquet_bytes(table))


def run_cached(ctx: RunContext, iteration: int, name: str, inputs: dict[str, str],
               compute: Callable[[], tuple[dict[str, pa.Table], Any]]) -> StageOutputs:
    """Run the declared stage `name` through the store (cache key: its declared config sections and code, `inputs`), timed."""
    spec = stage_spec(name)
    floor_z = ctx.floor_z if spec.floor_z else None

    def declared() -> tuple[dict[str, pa.Table], Any]:
        tables, value = compute()
        missing, extra = set(spec.outputs) - set(tables), set(tables) - set(spec.all_outputs())
        if missing or extra:  # a wiring bug: the declaration in scanfleet.run.dag is what readers rely on
            raise StoreError(f"stage {name} wrote {sorted(tables)}; scanfleet.run.dag declares {list(spec.outputs)} "
                             f"(optional {list(spec.optional_outputs)}): missing {sorted(missing)}, undeclared {sorted(extra)}")
        return tables, value

    return timed(ctx, iteration, name, lambda: run_stage(ctx.store, iteration, name, spec.config_json(ctx.config, floor_z),
                                                         spec.code_version(), inputs, declared))


def timed(ctx: RunContext, iteration: int, stage: str, fn: Callable[[], StageOutputs]) -> StageOutputs:
    """Run a stage call, record its wall time and cache hit in ctx.timings, check the memory cap."""
    start = time.perf_counter()
    out = fn()
    if ctx.config.limits.max_rss_mb:
        memory_guard(ctx.config.limits.max_rss_mb, what=f"after iteration {iteration} {stage}")
    ctx.timings.append({"iteration": iteration, "stage": stage, "wall_s": time.perf_counter() - start, "cache_hit": out.cache_hit})
    ctx.outputs[stage] = out
    log.info("iter %d %-12s %s %.2fs", iteration, stage, "cached " if out.cache_hit else "computed", time.perf_counter() - start)
    return out


def ensure_maps(ctx: RunContext, maps: MapState, iteration: int, key: str) -> None:
    """Make the in-memory maps those after update_tsdf of `iteration` (cache key `key`), from the store if needed."""
    if maps.key != key:
        restore_maps(ctx, maps, iteration)


def new_maps(ctx: RunContext) -> MapState:
    """Empty maps sized from the capture's bounds (the scene's box, or the recording's extent)."""
    lo, hi = ctx.capture.bounds
    return MapState(TsdfMap(ctx.config.tsdf, max_map_bytes=_map_cap(ctx)), OccupancyGrid.for_bounds(lo, hi, ctx.config.occupancy))


def _map_cap(ctx: RunContext) -> int | None:
    return int(ctx.config.limits.max_map_mb * 2**20) or None


def stored_tsdf_deltas(store: RunStore, iterations: int, purpose: str) -> Iterator[pa.Table]:
    """Each stored iteration's TSDF delta (update_tsdf's tsdf_voxels) for iterations 0..iterations-1, in order;
    StoreError naming `purpose` where one is missing."""
    for it in range(iterations):
        out = store.outputs(it, "update_tsdf")
        if out is None:
            raise StoreError(f"{purpose}: iteration {it} has no completed update_tsdf; resume the run")
        yield out.table("tsdf_voxels")


def restore_maps(ctx: RunContext, maps: MapState, last_iteration: int) -> None:
    """Rebuild the in-memory maps from the stored snapshots of iterations 0..last_iteration."""
    fresh = new_maps(ctx)
    deltas = list(stored_tsdf_deltas(ctx.store, last_iteration + 1, "cannot restore the maps"))
    maps.tsdf = TsdfMap.from_tables(deltas, ctx.config.tsdf, max_map_bytes=_map_cap(ctx)) if deltas else fresh.tsdf
    if last_iteration >= 0:
        last = ctx.store.outputs(last_iteration, "update_tsdf")
        maps.occupancy = OccupancyGrid.from_table(last.table("occupancy_cells"), ctx.config.occupancy)
        maps.key = last.key
    else:
        maps.occupancy, maps.key = fresh.occupancy, ""
    log.info("restored the maps from %d stored iterations", last_iteration + 1)
