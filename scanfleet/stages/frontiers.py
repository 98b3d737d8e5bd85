"""Frontiers after FUEL (Zhou et al. 2021), updated incrementally inside the grid's changed box.

A frontier cell is a known-free cell of the occupancy grid with an unknown cell among its 6 (or 26)
neighbours, restricted to the height band [floor + z_min, floor + z_max] the camera usefully sees
(cells outside the grid are not unknown). Frontier cells are grouped by 26-connectivity; groups
smaller than `min_cluster_size` are ignored, and a group is split in two along its first principal
axis (in xy) while its extent along that axis exceeds `split_width`.

Cells whose cluster's viewpoint was reached `max_visits` times without them being cleared are
dropped from the clusters (`record_visits`), so that exploration ends instead of revisiting
frontiers no view can clear.

Incremental update (the FUEL scheme): frontier flags are recomputed only inside `grid.changed_box`
grown by `update_margin_cells`; a cluster is rebuilt only when one of its cells stopped being a
frontier or a new frontier cell touches it, so every other cluster keeps its id (and the viewpoint
cached for it by `generate_tasks`). Call `update_frontiers` after every `update_occupancy` (the
grid's changed box covers only its last update).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
from scipy import ndimage

from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.config import FrontierConfig
from scanfleet.schema import empty_table, make_table

log = logging.getLogger(__name__)

_STRUCT26 = np.ones((3, 3, 3), bool)
_OFFSETS26 = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)])


@dataclass
class FrontierCluster:
    """One cluster: cells (N, 3) grid indices, centre (3,) metres, inclusive cell box, cached viewpoint."""

    cluster_id: int
    cells: np.ndarray
    centre: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    viewpoint: np.ndarray | None = None  # (5,) best viewpoint, filled by generate_tasks
    gain: float = 0.0
    candidates_key: bytes | None = None  # which candidate viewpoints were valid when the viewpoint was chosen

    @property
    def size(self) -> int:
        """Number of cells."""
        return len(self.cells)


@dataclass
class FrontierState:
    """Frontier flags and cluster labels over the whole grid (nx, ny, nz), and the clusters by id."""

    shape: tuple[int, int, int]
    origin: np.ndarray
    resolution: float
    k_range: tuple[int, int]  # inclusive z-layer band of frontier cells
    mask: np.ndarray
    label: np.ndarray  # int32 cluster id per cell, -1 for none
    visits: np.ndarray | None = None  # uint8 per cell: times a viewpoint of its cluster was reached (record_visits)
    clusters: dict[int, FrontierCluster] = field(default_factory=dict)
    next_id: int = 0
    new_ids: list[int] = field(default_factory=list)  # clusters made by the last update
    removed_ids: list[int] = field(default_factory=list)  # clusters removed by the last update
    update_s: float = 0.0  # wall time of the last update
    pending: set[int] = field(default_factory=set)  # clusters to rebuild at the next update (visited)

    def matches(self, grid: OccupancyGrid) -> bool:
        """Whether this state was built for a grid of the same geometry."""
        return (self.shape == grid.shape and abs(self.resolution - grid.resolution) < 1e-12
                and np.allclose(self.origin, grid.origin))

    @property
    def n_cells(self) -> int:
        """Number of frontier cells (clustered or not)."""
        return int(self.mask.sum())


def frontier_band(grid: OccupancyGrid, cfg: FrontierConfig, floor_z: float) -> tuple[int, int]:
    """Inclusive z-layer range of the cells whose centres lie in [floor + z_min, floor + z_max]."""
    z_centres = grid.origin[2] + (np.arange(grid.shape[2]) + 0.5) * grid.resolution - floor_z
    layers = np.flatnonzero((z_centres >= cfg.z_min) & (z_centres <= cfg.z_max))
    if not len(layers):
        return 0, -1
    return int(layers[0]), int(layers[-1])


def _padded_block(array: np.ndarray, lo: np.ndarray, hi: np.ndarray, fill) -> np.ndarray:
    """array[lo:hi+1] per axis, with cells outside the array filled with `fill`."""
    shape = np.array(array.shape)
    clo = np.maximum(lo, 0)
    chi = np.minimum(hi, shape - 1)
    block = array[clo[0]:chi[0] + 1, clo[1]:chi[1] + 1, clo[2]:chi[2] + 1]
    pad = [(int(a), int(b)) for a, b in zip(clo - lo, hi - chi)]
    if any(a or b for a, b in pad):
        block = np.pad(block, pad, constant_values=fill)
    return block


def frontier_flags(grid: OccupancyGrid, lo: np.ndarray, hi: np.ndarray, connectivity: int = 6) -> np.ndarray:
    """Bool block (hi - lo + 1): known-free cells of the inclusive cell box [lo, hi] with an unknown neighbour."""
    plo, phi = lo - 1, hi + 1
    observed = _padded_block(grid.observed, plo, phi, True)  # outside the grid: not unknown
    occupied = _padded_block(grid.log_odds, plo, phi, 0.0) > grid.cfg.occupied_threshold
    unknown = ~observed
    free = (observed & ~occupied)[1:-1, 1:-1, 1:-1]
    if connectivity == 6:
        u = unknown
        near = (u[:-2, 1:-1, 1:-1] | u[2:, 1:-1, 1:-1] | u[1:-1, :-2, 1:-1] | u[1:-1, 2:, 1:-1]
                | u[1:-1, 1:-1, :-2] | u[1:-1, 1:-1, 2:])
    else:
        near = ndimage.binary_dilation(unknown, structure=_STRUCT26)[1:-1, 1:-1, 1:-1]
    return free & near


def _make_clusters(cells: np.ndarray, grid: OccupancyGrid, cfg: FrontierConfig) -> list[np.ndarray]:
    """Split one connected group of cells (N, 3) by PCA while wider than split_width; returns the parts."""
    points = grid.cell_centers(cells)[:, :2]
    if len(cells) < 2:
        return [cells]
    centred = points - points.mean(axis=0)
    sxx, syy, sxy = (centred[:, 0] ** 2).mean(), (centred[:, 1] ** 2).mean(), (centred[:, 0] * centred[:, 1]).mean()
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # direction of the first principal axis of the 2x2 covariance
    proj = centred @ np.array([np.cos(angle), np.sin(angle)])
    if proj.max() - proj.min() <= cfg.split_width:
        return [cells]
    left = proj < 0.0
    if left.all() or not left.any():
        return [cells]
    return _make_clusters(cells[left], grid, cfg) + _make_clusters(cells[~left], grid, cfg)


def _group_labels(labels: np.ndarray, offset: np.ndarray) -> list[np.ndarray]:
    """Cells (N, 3) of each positive label of a labelled block, offset to grid indices."""
    flat = np.flatnonzero(labels)
    if not len(flat):
        return []
    ids = labels.reshape(-1)[flat]
    order = np.argsort(ids, kind="stable")
    flat, ids = flat[order], ids[order]
    cells = np.stack(np.unravel_index(flat, labels.shape), axis=1) + offset
    splits = np.flatnonzero(np.diff(ids)) + 1
    return np.split(cells, splits)


def update_frontiers(grid: OccupancyGrid, state: FrontierState | None, cfg: FrontierConfig,
                     floor_z: float = 0.0, full: bool = False) -> FrontierState:
    """Update (in place) or build the frontier state from the grid; `full` recomputes everything."""
    t0 = time.perf_counter()
    k_lo, k_hi = frontier_band(grid, cfg, floor_z)
    rebuild = full or state is None or not state.matches(grid) or state.k_range != (k_lo, k_hi)
    if rebuild:
        old_visits = state.visits if state is not None and state.matches(grid) else None
        state = FrontierState(shape=grid.shape, origin=grid.origin.copy(), resolution=grid.resolution,
                              k_range=(k_lo, k_hi), mask=np.zeros(grid.shape, bool),
                              label=np.full(grid.shape, -1, np.int32),
                              visits=old_visits if old_visits is not None else np.zeros(grid.shape, np.uint8),
                              next_id=0 if state is None else state.next_id)
        lo = np.array([0, 0, k_lo])
        hi = np.array([grid.shape[0] - 1, grid.shape[1] - 1, k_hi])
    else:
        assert state is not None
        if state.visits is None:
            state.visits = np.zeros(grid.shape, np.uint8)
        pending = [state.clusters[c] for c in state.pending if c in state.clusters]
        m = cfg.update_margin_cells
        if grid.changed_box is not None:
            lo = np.maximum(np.asarray(grid.changed_box[0]) - m, [0, 0, k_lo])
            hi = np.minimum(np.asarray(grid.changed_box[1]) + m, [grid.shape[0] - 1, grid.shape[1] - 1, k_hi])
        elif pending:
            lo = np.min([c.box_min for c in pending], axis=0)
            hi = np.max([c.box_max for c in pending], axis=0)
        else:
            state.new_ids, state.removed_ids = [], []
            state.update_s = time.perf_counter() - t0
            return state
    sl = tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi))
    new_flags = frontier_flags(grid, lo, hi, cfg.unknown_connectivity)
    old_flags = state.mask[sl]
    off = old_flags & ~new_flags
    on = new_flags & ~old_flags
    state.mask[sl] = new_flags

    # clusters that lost a cell, or that a new frontier cell touches (26-neighbours), are rebuilt
    affected = set(np.unique(state.label[sl][off]).tolist())
    if on.any():
        on_cells = np.argwhere(on) + lo
        near = (on_cells[:, None, :] + _OFFSETS26[None, :, :]).reshape(-1, 3)
        near = np.clip(near, 0, np.array(grid.shape) - 1)
        affected |= set(np.unique(state.label[near[:, 0], near[:, 1], near[:, 2]]).tolist())
    affected |= {c for c in state.pending if c in state.clusters}
    state.pending = set()
    affected.discard(-1)

    region_lo, region_hi = lo.copy(), hi.copy()
    for cid in sorted(affected):
        cluster = state.clusters.pop(cid)
        state.label[tuple(cluster.cells.T)] = -1
        region_lo = np.minimum(region_lo, cluster.box_min)
        region_hi = np.maximum(region_hi, cluster.box_max)
        state.removed_ids.append(cid)

    rsl = tuple(slice(int(a), int(b) + 1) for a, b in zip(region_lo, region_hi))
    domain = state.mask[rsl] & (state.label[rsl] < 0)
    if cfg.max_visits:
        domain &= state.visits[rsl] < cfg.max_visits
    labels, n = ndimage.label(domain, structure=_STRUCT26)
    if n:
        for group in _group_labels(labels, region_lo):
            if len(group) < cfg.min_cluster_size:
                continue
            for cells in _make_clusters(group, grid, cfg):
                cid = state.next_id
                state.next_id += 1
                state.clusters[cid] = FrontierCluster(
                    cluster_id=cid, cells=cells, centre=grid.cell_centers(cells).mean(axis=0),
                    box_min=cells.min(axis=0), box_max=cells.max(axis=0))
                state.label[tuple(cells.T)] = cid
                state.new_ids.append(cid)
    state.update_s = time.perf_counter() - t0
    log.debug("frontiers: %d cells, %d clusters (%d new, %d removed) in %.1f ms", state.n_cells,
              len(state.clusters), len(state.new_ids), len(state.removed_ids), 1e3 * state.update_s)
    return state


def record_visits(state: FrontierState, cluster_ids) -> None:
    """Count one visit on every cell of each cluster whose viewpoint a robot reached; rebuilt at the next update.

    Cells that stay frontiers through `FrontierConfig.max_visits` visits leave the clusters (their
    unknown neighbours are out of every view's reach, for example inside furniture).
    """
    if state.visits is None:
        state.visits = np.zeros(state.shape, np.uint8)
    for cid in cluster_ids:
        cluster = state.clusters.get(int(cid))
        if cluster is None:
            continue
        idx = tuple(cluster.cells.T)
        state.visits[idx] = np.minimum(state.visits[idx].astype(np.int32) + 1, 255).astype(np.uint8)
        state.pending.add(int(cid))


def frontiers_table(state: FrontierState) -> pa.Table:
    """The clustered frontier cells (schema `frontiers`); unclustered (too small) groups are left out."""
    if not state.clusters:
        return empty_table("frontiers")
    ids = sorted(state.clusters)
    cells = np.concatenate([state.clusters[c].cells for c in ids])
    cluster = np.concatenate([np.full(state.clusters[c].size, c, np.int64) for c in ids])
    centres = state.origin + (cells + 0.5) * state.resolution
    return make_table("frontiers", {
        "cluster": cluster, "i": cells[:, 0], "j": cells[:, 1], "k": cells[:, 2],
        "x": centres[:, 0], "y": centres[:, 1], "z": centres[:, 2]})


def frontier_state_tables(state: FrontierState) -> tuple[pa.Table, pa.Table]:
    """The whole frontier state as (`frontier_cells`, `frontier_clusters`) tables, so a run can resume exactly."""
    visits = state.visits if state.visits is not None else np.zeros(state.shape, np.uint8)
    keep = state.mask | (state.label >= 0) | (visits > 0)
    idx = np.argwhere(keep)
    order = np.lexsort((idx[:, 2], idx[:, 1], idx[:, 0]))
    idx = idx[order]
    t = tuple(idx.T)
    member = np.full(state.shape, -1, np.int32)
    for c in state.clusters.values():
        member[tuple(c.cells.T)] = np.arange(len(c.cells), dtype=np.int32)
    meta = {"shape": ",".join(map(str, state.shape)), "origin": ",".join(repr(float(v)) for v in state.origin),
            "resolution": repr(float(state.resolution)), "k_range": ",".join(map(str, state.k_range)),
            "next_id": str(state.next_id), "has_visits": str(state.visits is not None).lower()}
    cells = make_table("frontier_cells", {"i": idx[:, 0].astype(np.int32), "j": idx[:, 1].astype(np.int32),
                                          "k": idx[:, 2].astype(np.int32), "frontier": state.mask[t], "label": state.label[t].astype(np.int64),
                                          "member_index": member[t], "visits": visits[t]}, meta)
    ids = sorted(state.clusters)
    rows: dict[str, list] = {k: [] for k in ("cluster_id", "cx", "cy", "cz", "has_viewpoint", "x", "y", "z", "yaw", "pitch",
                                             "gain", "candidates_key", "pending")}
    for cid in ids:
        c = state.clusters[cid]
        vp = c.viewpoint if c.viewpoint is not None else np.full(5, np.nan)
        for k, v in zip(("cluster_id", "cx", "cy", "cz", "has_viewpoint", "x", "y", "z", "yaw", "pitch", "gain", "candidates_key", "pending"),
                        (cid, *c.centre, c.viewpoint is not None, *vp, c.gain, c.candidates_key, cid in state.pending)):
            rows[k].append(v)
    clusters = make_table("frontier_clusters", rows) if ids else empty_table("frontier_clusters")
    return cells, clusters


def frontier_state_from_tables(cells: pa.Table, clusters: pa.Table) -> FrontierState:
    """Rebuild the exact frontier state from `frontier_state_tables` output."""
    from scanfleet.schema import table_metadata

    meta = table_metadata(cells)
    shape = tuple(int(v) for v in meta["shape"].split(","))
    state = FrontierState(shape=shape, origin=np.array([float(v) for v in meta["origin"].split(",")]),
                          resolution=float(meta["resolution"]), k_range=tuple(int(v) for v in meta["k_range"].split(",")),
                          mask=np.zeros(shape, bool), label=np.full(shape, -1, np.int32),
                          visits=np.zeros(shape, np.uint8) if meta.get("has_visits") == "true" else None,
                          next_id=int(meta["next_id"]))
    if cells.num_rows:
        t = (cells["i"].to_numpy(), cells["j"].to_numpy(), cells["k"].to_numpy())
        state.mask[t] = cells["frontier"].to_numpy(zero_copy_only=False)
        state.label[t] = cells["label"].to_numpy()
        if state.visits is not None:
            state.visits[t] = cells["visits"].to_numpy()
    ijk = np.stack([cells["i"].to_numpy(), cells["j"].to_numpy(), cells["k"].to_numpy()], axis=1) if cells.num_rows else np.zeros((0, 3), int)
    labels = cells["label"].to_numpy() if cells.num_rows else np.zeros(0, np.int64)
    member_index = cells["member_index"].to_numpy() if cells.num_rows else np.zeros(0, np.int32)
    d = clusters.to_pydict()
    for row in range(clusters.num_rows):
        cid = int(d["cluster_id"][row])
        sel = np.flatnonzero(labels == cid)
        members = ijk[sel[np.argsort(member_index[sel])]].astype(np.int64)
        vp = np.array([d[k][row] for k in ("x", "y", "z", "yaw", "pitch")]) if d["has_viewpoint"][row] else None
        state.clusters[cid] = FrontierCluster(
            cluster_id=cid, cells=members, centre=np.array([d["cx"][row], d["cy"][row], d["cz"][row]]),
            box_min=members.min(axis=0), box_max=members.max(axis=0), viewpoint=vp, gain=float(d["gain"][row]),
            candidates_key=d["candidates_key"][row])
        if d["pending"][row]:
            state.pending.add(cid)
    return state
