"""Resource limits: stop with a clear ResourceLimitError before the OS kills the run for memory.

Two guards:

- the TSDF map cap (`tsdf_block_bytes`, `check_tsdf_capacity`, used by `TsdfMap(max_map_bytes=...)`):
  checked before a frame is fused, so a frame that would take the map past the cap leaves the map
  (and everything already written to the run store) exactly as it was;
- the process guard (`memory_guard`): the resident set size of this process against a cap, for
  stage boundaries and long loops.

Memory of the TSDF map, measured (Open3D 0.20 CPU build, x86-64, Python 3.11; `measure_tsdf_block_bytes`
in a fresh process: RSS before and after creating a VoxelBlockGrid of N blocks and activating them all,
N = 20,000, 50,000 and 100,000):

- Open3D allocates *and zeroes* the attribute buffers of the whole hash capacity when the grid is
  made: `tsdf.block_count` blocks of 12 bytes per voxel (tsdf float32 4 + weight uint16 2 + colour
  3 x uint16 6) x block_resolution^3, i.e. 6,144 B per block at resolution 8, 768 B at 4, 49,152 B
  at 16. The default `tsdf.block_count` of 40,000 is thus about 240 MB before the first frame.
- The hash map adds 134 B per block at N = 100,000 (151 B at 20,000, fixed costs amortised): about
  8-20 B per capacity slot plus 124-130 B per active block (keys, buffer indices, TBB hash nodes).
  Measured totals at full occupancy: 6,278 / 6,279 / 6,295 B per block at resolution 8 for
  N = 100k / 50k / 20k, 902 / 903 / 919 B at 4, 49,303 B at 16 (N = 20k). The model uses 136 B.
- When size + the blocks a frame touches (new or not: Open3D counts every key passed) exceed the
  capacity, Open3D rehashes to max(2 x capacity, size + touched) blocks. The new buffers are
  allocated (and zeroed) while the old ones are still held, so for a moment the map takes old + new
  capacity (measured, resolution 8, 40,000 -> 80,000 blocks: process RSS 387 MB before, a 751 MB
  peak, 623 MB after). A frame that adds no new block can thus still double the map.

So the map's memory is capacity x `tsdf_block_bytes(cfg)` (a slight overestimate: the ~125 B
node overhead only exists for active blocks), and the check counts the peak of a growth step
(old + new capacity) against the cap. MB here and in the messages is 2^20 bytes.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from scanfleet.errors import ResourceLimitError

if TYPE_CHECKING:  # pragma: no cover
    from scanfleet.config import TsdfConfig
    from scanfleet.stages.tsdf import TsdfMap

MB = 1 << 20
"""Bytes in the megabyte (MiB) the `*_mb` limits are given in."""

TSDF_VOXEL_BYTES = 4 + 2 + 3 * 2
"""Bytes per voxel of the TSDF attributes: tsdf float32, weight uint16, colour 3 x uint16."""

TSDF_HASH_OVERHEAD_BYTES = 136
"""Measured hash-map bytes per block on top of the voxels (key, buffer index, hash node); see the module doc."""


def tsdf_block_bytes(cfg: "TsdfConfig") -> int:
    """Bytes one TSDF block takes: 12 B per voxel x block_resolution^3 + the measured hash overhead (136 B).

    6,280 B at the default resolution 8 (6,278 B measured at 100,000 blocks), 904 B at 4 (902 B measured).
    """
    return TSDF_VOXEL_BYTES * int(cfg.block_resolution) ** 3 + TSDF_HASH_OVERHEAD_BYTES


def tsdf_max_blocks(cfg: "TsdfConfig", max_bytes: int | None) -> int | None:
    """The most blocks (hash capacity) that fit in max_bytes, or None for no cap."""
    if max_bytes is None:
        return None
    return int(max_bytes) // tsdf_block_bytes(cfg)


def grown_capacity(capacity: int, size: int, incoming: int) -> int:
    """Open3D's hash capacity after activating `incoming` keys in a map of `size` blocks.

    Open3D (HashMap::Insert) rehashes when size + the number of keys passed exceeds the capacity,
    counting keys that are already in the map, to max(2 x capacity, size + keys); so a frame that
    adds no new block can still double the map.
    """
    needed = size + incoming
    return capacity if needed <= capacity else max(2 * capacity, needed)


def _mb(nbytes: float) -> str:
    return f"{nbytes / MB:,.1f} MB"


def _fix(cfg: "TsdfConfig", max_bytes: int) -> str:
    return (f"Use a coarser tsdf.voxel_size (now {cfg.voxel_size:g} m; doubling it needs about a quarter of the blocks), "
            f"or raise the cap (limits.max_map_mb, now {max_bytes / MB:,.4g}) if the machine has the memory")


def check_tsdf_preallocation(cfg: "TsdfConfig", max_bytes: int | None) -> None:
    """Raise ResourceLimitError if the preallocated tsdf.block_count alone is over max_bytes (call before making the grid)."""
    if max_bytes is None:
        return
    per_block = tsdf_block_bytes(cfg)
    prealloc = int(cfg.block_count) * per_block
    if prealloc > max_bytes:
        raise ResourceLimitError(
            f"TSDF map memory cap reached: tsdf.block_count = {cfg.block_count:,} preallocated blocks of {per_block:,} B = "
            f"{_mb(prealloc)}, above the cap of {_mb(max_bytes)} (limits.max_map_mb). Lower tsdf.block_count to at most "
            f"{max_bytes // per_block:,} (the map grows past it as needed), or raise limits.max_map_mb")


def check_tsdf_capacity(tsdf_map: "TsdfMap", max_bytes: int | None, incoming=None) -> None:
    """Raise ResourceLimitError if the TSDF map is, or would become, larger than max_bytes.

    `incoming` are the block keys ((K, 3) int32, an Open3D tensor or numpy array) a frame is about
    to activate: the check then predicts the hash map's growth (and its peak: old and new buffers
    at once) before anything is changed. Without `incoming`, the map's current capacity is checked.
    max_bytes None: no cap (and no cost).
    """
    if max_bytes is None:
        return
    cfg = tsdf_map.cfg
    per_block = tsdf_block_bytes(cfg)
    hashmap = tsdf_map.grid.hashmap()
    size, capacity = int(hashmap.size()), int(hashmap.capacity())
    current = capacity * per_block
    if current > max_bytes:
        raise ResourceLimitError(
            f"TSDF map memory cap reached: the map holds {capacity:,} blocks ({size:,} in use) of {per_block:,} B = {_mb(current)}, "
            f"above the cap of {_mb(max_bytes)} (limits.max_map_mb). " + _fix(cfg, max_bytes))
    if incoming is None:
        return
    import numpy as np
    import open3d.core as o3c

    keys = incoming if isinstance(incoming, o3c.Tensor) else o3c.Tensor(np.ascontiguousarray(incoming, dtype=np.int32).reshape(-1, 3))
    if keys.shape[0] == 0:
        return
    _, found = hashmap.find(keys)
    new_blocks = int(keys.shape[0]) - int(found.to(o3c.int64).sum().item())
    grown = grown_capacity(capacity, size, int(keys.shape[0]))
    if grown == capacity:
        return
    peak = (capacity + grown) * per_block
    if peak > max_bytes:
        raise ResourceLimitError(
            f"TSDF map memory cap reached: the map uses {_mb(current)} ({size:,} of {capacity:,} blocks of {per_block:,} B in use) "
            f"and the next frame touches {int(keys.shape[0]):,} blocks ({new_blocks:,} new), which grows the hash map to {grown:,} blocks = "
            f"{_mb(grown * per_block)} ({_mb(peak)} while it grows), above the cap of {_mb(max_bytes)} (limits.max_map_mb). "
            "The map was not changed. " + _fix(cfg, max_bytes))


def measure_tsdf_block_bytes(block_resolution: int = 8, n_blocks: int = 20_000) -> dict[str, float]:
    """Measure the map's memory per block: RSS before/after making a grid of n_blocks capacity and activating them.

    Returns bytes per block for 'preallocate' (grid made), 'activate' (all blocks inserted) and
    'total'. Run it in a fresh process for the cleanest figures (freed heap is reused otherwise).
    """
    import numpy as np
    import open3d as o3d
    import open3d.core as o3c

    before = current_rss_bytes()
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
        attr_channels=((1), (1), (3)), voxel_size=0.05, block_resolution=block_resolution, block_count=n_blocks,
        device=o3c.Device("CPU:0"))
    made = current_rss_bytes()
    side = int(np.ceil(n_blocks ** (1 / 3)))
    keys = np.stack(np.unravel_index(np.arange(n_blocks), (side, side, side)), axis=1).astype(np.int32)
    grid.hashmap().activate(o3c.Tensor(keys))
    done = current_rss_bytes()
    del grid
    return {"preallocate": (made - before) / n_blocks, "activate": (done - made) / n_blocks, "total": (done - before) / n_blocks}


# -- the whole process ---------------------------------------------------------------------------


def current_rss_bytes() -> int:
    """Resident set size of this process in bytes (psutil if installed, else /proc/self/statm)."""
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        return int(psutil.Process().memory_info().rss)
    try:
        with open("/proc/self/statm") as f:
            resident_pages = int(f.read().split()[1])
    except (OSError, IndexError, ValueError) as err:
        raise ResourceLimitError(f"cannot measure this process's memory ({err}); install psutil, or turn the memory guard off "
                                 "(limits.max_rss_mb=0)") from None
    return resident_pages * os.sysconf("SC_PAGE_SIZE")


def memory_guard(max_rss_mb: float | None, what: str = "") -> float:
    """Raise ResourceLimitError when this process's RSS is above max_rss_mb; returns the RSS in MB.

    Call it at stage boundaries or inside long loops; `what` names the step for the message.
    max_rss_mb None or 0: no cap (the RSS is still returned).
    """
    rss = current_rss_bytes()
    if max_rss_mb and rss > float(max_rss_mb) * MB:
        where = f" {what}" if what else ""
        raise ResourceLimitError(
            f"process memory cap reached{where}: this process uses {_mb(rss)}, above the cap of {float(max_rss_mb):,.0f} MB "
            f"(limits.max_rss_mb). Use a smaller map or images (a coarser tsdf.voxel_size, a lower tsdf.block_count, a smaller "
            f"sensor.width/height or the smoke preset), fewer views per iteration, or raise limits.max_rss_mb if the machine "
            f"has the memory; a completed stage is kept, resume with `scanfleet run --resume RUN`.")
    return rss / MB
