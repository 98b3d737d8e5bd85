"""Frontier detection, clustering, PCA splitting and the incremental update, on hand-made grids."""

import numpy as np

from scanfleet.config import OccupancyConfig
from scanfleet.stages.frontiers import frontier_band, frontiers_table, update_frontiers
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.config import FrontierConfig


def grid_from_states(states: np.ndarray, resolution: float = 0.1, origin=(0.0, 0.0, 0.0)) -> OccupancyGrid:
    """An OccupancyGrid whose states() equal the given (nx, ny, nz) array of 0 unknown / 1 free / 2 occupied."""
    grid = OccupancyGrid(np.asarray(origin, float), states.shape, OccupancyConfig(resolution=resolution))
    set_states(grid, states)
    return grid


def set_states(grid: OccupancyGrid, states: np.ndarray, box=None) -> None:
    grid.observed[...] = states != UNKNOWN
    grid.log_odds[...] = np.where(states == OCCUPIED, 1.0, np.where(states == FREE, -1.0, 0.0))
    grid.changed_box = box if box is not None else (np.zeros(3, int), np.array(states.shape) - 1)


def brute_force_frontiers(states: np.ndarray, k_lo: int, k_hi: int) -> set:
    out = set()
    nx, ny, nz = states.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(k_lo, k_hi + 1):
                if states[i, j, k] != FREE:
                    continue
                for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
                    a, b, c = i + d[0], j + d[1], k + d[2]
                    if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and states[a, b, c] == UNKNOWN:
                        out.add((i, j, k))
                        break
    return out


def clustered_cells(state) -> set:
    return {tuple(c) for cl in state.clusters.values() for c in cl.cells}


def test_frontier_cells_are_free_cells_next_to_unknown_inside_the_height_band():
    states = np.zeros((30, 20, 25), np.int8)
    states[2:15, 2:18, 1:24] = FREE  # a known free block inside unknown space
    states[2:15, 2:18, 0] = OCCUPIED  # floor layer
    states[8, 10, 5] = UNKNOWN  # an unknown hole inside it
    grid = grid_from_states(states)
    cfg = FrontierConfig(min_cluster_size=1)
    state = update_frontiers(grid, None, cfg)
    k_lo, k_hi = frontier_band(grid, cfg, floor_z=0.0)
    assert (k_lo, k_hi) == (2, 19)  # centres 0.25 .. 1.95 m
    expected = brute_force_frontiers(states, k_lo, k_hi)
    assert {tuple(c) for c in np.argwhere(state.mask)} == expected
    assert (8, 10, 4) in expected and (8, 9, 5) in expected  # the faces of the hole
    assert not any(k < k_lo or k > k_hi for _, _, k in expected)
    assert clustered_cells(state) == expected


def test_grid_border_is_not_unknown_and_occupied_cells_are_never_frontiers():
    states = np.full((10, 10, 10), FREE, np.int8)
    states[4:6, 4:6, :] = OCCUPIED
    grid = grid_from_states(states)
    state = update_frontiers(grid, None, FrontierConfig(min_cluster_size=1))
    assert state.n_cells == 0 and not state.clusters


def test_clusters_are_26_connected_groups_above_the_minimum_size():
    states = np.full((40, 20, 20), FREE, np.int8)
    states[5:8, 5:8, 5:8] = UNKNOWN  # a 3x3x3 unknown blob: 54 face-adjacent free cells around it
    states[30, 10, 10] = UNKNOWN  # one unknown cell: 6 frontier cells, below the minimum
    grid = grid_from_states(states)
    state = update_frontiers(grid, None, FrontierConfig(min_cluster_size=10))
    assert len(state.clusters) == 1
    (cluster,) = state.clusters.values()
    assert cluster.size == 54
    assert state.n_cells == 60  # the small group stays flagged but unclustered
    table = frontiers_table(state)
    assert table.num_rows == 54 and set(table["cluster"].to_pylist()) == {cluster.cluster_id}
    np.testing.assert_allclose(cluster.centre, grid.cell_centers(np.array([[6, 6, 6]]))[0], atol=1e-9)


def test_wide_clusters_are_split_by_pca_until_at_most_the_split_width():
    states = np.full((70, 10, 20), FREE, np.int8)
    states[5:65, 5, 5:15] = UNKNOWN  # a 6 m long, thin unknown wall: one 6 m wide frontier
    grid = grid_from_states(states)
    state = update_frontiers(grid, None, FrontierConfig(min_cluster_size=5, split_width=2.0))
    assert len(state.clusters) >= 3
    for cluster in state.clusters.values():
        xy = grid.cell_centers(cluster.cells)[:, :2]
        assert np.ptp(xy[:, 0]) <= 2.0 + 1e-9
    assert clustered_cells(state) == {tuple(c) for c in np.argwhere(state.mask)}


def test_incremental_update_matches_a_full_recompute_and_keeps_untouched_clusters():
    rng = np.random.default_rng(3)
    states = np.zeros((40, 40, 20), np.int8)
    states[:, :, 1:] = FREE
    for _ in range(12):  # unknown blobs spread over the grid
        x, y, z = rng.integers(2, 36), rng.integers(2, 36), rng.integers(3, 15)
        states[x:x + 3, y:y + 3, z:z + 3] = UNKNOWN
    grid = grid_from_states(states)
    cfg = FrontierConfig(min_cluster_size=5)
    state = update_frontiers(grid, None, cfg)
    before = {cid: frozenset(map(tuple, c.cells)) for cid, c in state.clusters.items()}
    # observe one corner of the grid: blobs there become free, a new blob appears
    new = states.copy()
    box = (np.array([0, 0, 0]), np.array([15, 15, 19]))
    sub = new[:16, :16, 1:]
    sub[sub == UNKNOWN] = FREE
    new[6:9, 6:9, 6:9] = UNKNOWN
    set_states(grid, new, box)
    state = update_frontiers(grid, state, cfg)
    full = update_frontiers(grid, None, cfg)
    np.testing.assert_array_equal(state.mask, full.mask)
    partition = {frozenset(map(tuple, c.cells)) for c in state.clusters.values()}
    assert partition == {frozenset(map(tuple, c.cells)) for c in full.clusters.values()}
    kept = [cid for cid, cells in before.items() if cid in state.clusters]
    assert kept, "clusters away from the changed box keep their ids"
    for cid in kept:
        assert frozenset(map(tuple, state.clusters[cid].cells)) == before[cid]
    assert set(state.new_ids) and set(state.removed_ids)
    # no change: nothing happens
    grid.changed_box = None
    again = update_frontiers(grid, state, cfg)
    assert again.new_ids == [] and again.removed_ids == []


def test_frontiers_that_stay_after_repeated_visits_are_dropped():
    from scanfleet.stages.frontiers import record_visits

    states = np.full((30, 20, 20), FREE, np.int8)
    states[10:13, 8:11, 5:8] = UNKNOWN  # never observed, whatever the robots do
    grid = grid_from_states(states)
    cfg = FrontierConfig(min_cluster_size=5, max_visits=2)
    state = update_frontiers(grid, None, cfg)
    (first,) = state.clusters
    cells = frozenset(map(tuple, state.clusters[first].cells))
    record_visits(state, [first, 999])  # unknown ids are ignored
    grid.changed_box = None  # nothing observed
    state = update_frontiers(grid, state, cfg)
    (second,) = state.clusters  # rebuilt once, same cells, new id
    assert second != first and frozenset(map(tuple, state.clusters[second].cells)) == cells
    record_visits(state, [second])
    state = update_frontiers(grid, state, cfg)
    assert not state.clusters and state.n_cells == len(cells)  # still frontier cells, but no longer clustered
    state = update_frontiers(grid, state, FrontierConfig(min_cluster_size=5, max_visits=0), full=True)
    assert len(state.clusters) == 1  # max_visits=0 keeps them


def test_frontier_state_tables_round_trip_exactly():
    """A resumed run rebuilds the frontier state, cached viewpoints and visits included, from its tables."""
    import numpy as np

    from scanfleet.config import FrontierConfig, OccupancyConfig
    from scanfleet.stages.frontiers import frontier_state_from_tables, frontier_state_tables, record_visits, update_frontiers
    from scanfleet.stages.occupancy import OccupancyGrid

    cfg = OccupancyConfig(resolution=0.1, margin=0.0)
    grid = OccupancyGrid.for_bounds(np.zeros(3), np.array([4.0, 4.0, 2.0]), cfg)
    grid.observed[:20, :25, :] = True
    grid.log_odds[5:7, 5:15, :] = 3.0
    grid.changed_box = (np.zeros(3, int), np.array(grid.shape) - 1)
    state = update_frontiers(grid, None, FrontierConfig(min_cluster_size=3))
    assert state.clusters
    first = sorted(state.clusters)[0]
    state.clusters[first].viewpoint = np.array([1.0, 2.0, 1.0, 0.5, 0.0])
    state.clusters[first].gain = 7.0
    state.clusters[first].candidates_key = b"\x01\x02"
    record_visits(state, [first])
    back = frontier_state_from_tables(*frontier_state_tables(state))
    assert np.array_equal(back.mask, state.mask) and np.array_equal(back.label, state.label)
    assert np.array_equal(back.visits, state.visits) and back.pending == state.pending and back.next_id == state.next_id
    for cid, c in state.clusters.items():
        b = back.clusters[cid]
        assert np.array_equal(b.cells, c.cells) and np.allclose(b.centre, c.centre)
        assert (b.viewpoint is None) == (c.viewpoint is None) and b.gain == c.gain and b.candidates_key == c.candidates_key
