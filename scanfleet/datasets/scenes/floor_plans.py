"""Procedural floor plans: scene specs, a weighted binary treemap of rooms, interior walls with one doorway each."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scanfleet.datasets.scenes.scene import DOOR_WIDTH, Doorway, MIN_ROOM_SIDE, Room, WALL_THICKNESS
from scanfleet.errors import ScanfleetError


@dataclass(frozen=True)
class SceneSpec:
    """A named procedural scene: target floor area (m^2) and its rooms, largest first by weight."""

    name: str
    area: float
    rooms: tuple[str, ...]
    description: str
    size: tuple[float, float] | None = None  # exact footprint (x, y) in metres; None: drawn from the seed
    furnished: bool = True


_ROOM_WEIGHT = {"studio": 3.0, "living": 1.6, "kitchen": 1.0, "dining": 0.9, "bedroom": 1.05, "office": 0.8,
                "bathroom": 0.5}

SCENE_SPECS: dict[str, SceneSpec] = {
    "tiny": SceneSpec("tiny", 16.0, ("bedroom", "office"), "two small rooms, ~16 m^2, for smoke tests"),
    "studio": SceneSpec("studio", 40.0, ("studio", "kitchen", "bathroom"), "studio flat, ~40 m^2, 3 rooms"),
    "apartment": SceneSpec("apartment", 100.0, ("living", "kitchen", "bedroom", "bedroom", "office", "bathroom"),
                           "apartment, ~100 m^2, 6 rooms"),
    "house": SceneSpec("house", 180.0, ("living", "kitchen", "dining", "bedroom", "bedroom", "bedroom", "office",
                                        "bathroom", "bathroom"), "house, ~180 m^2, 9 rooms"),
}


def list_scenes() -> list[str]:
    """Names of the built-in procedural scenes."""
    return list(SCENE_SPECS)


@dataclass
class _Plan:
    width: float
    depth: float
    rooms: list[Room]
    walls: list[tuple]  # (axis, c, lo, hi, door_lo, door_hi): wall along the other axis at axis-coordinate c
    doorways: list[Doorway]


def _partition(rect, kinds, weights, rng, splits) -> list[tuple[str, tuple]]:
    """Binary treemap: split rect along its longer side between two weight-balanced groups of rooms."""
    if len(kinds) == 1:
        return [(kinds[0], rect)]
    x0, y0, x1, y1 = rect
    cum = np.cumsum(weights)
    total = cum[-1]
    gaps = np.abs(cum[:-1] - total / 2)
    best = np.argsort(gaps)[: 2 if len(kinds) > 3 else 1]
    k = int(best[rng.integers(len(best))]) + 1
    frac = cum[k - 1] / total
    if (x1 - x0) >= (y1 - y0):
        c = x0 + frac * (x1 - x0)
        first, second, split = (x0, y0, c, y1), (c, y0, x1, y1), (0, c, y0, y1)
    else:
        c = y0 + frac * (y1 - y0)
        first, second, split = (x0, y0, x1, c), (x0, c, x1, y1), (1, c, x0, x1)
    left = _partition(first, kinds[:k], weights[:k], rng, splits)
    right = _partition(second, kinds[k:], weights[k:], rng, splits)
    splits.append((split, len(left), len(right)))
    return left + right


def _make_plan(spec: SceneSpec, rng: np.random.Generator) -> _Plan:
    """Footprint, rooms, interior walls and one doorway per wall; the footprint grows so the floor inside the walls
    has the spec's area; retries until rooms are usable."""
    for _attempt in range(500):
        attempt_seed = int(rng.integers(2**62))
        plan = _plan_attempt(spec, spec.area, np.random.default_rng(attempt_seed))
        if plan is None:
            continue
        if spec.size is None:  # the same draws on a footprint scaled to make up for the walls
            floor = sum(room.area for room in plan.rooms)
            plan = _plan_attempt(spec, spec.area * spec.area / floor, np.random.default_rng(attempt_seed)) or plan
        return plan
    raise ScanfleetError(f"could not lay out scene '{spec.name}' (area {spec.area} m^2, {len(spec.rooms)} rooms); "
                         "give it more area or fewer rooms")


def _plan_attempt(spec: SceneSpec, footprint_area: float, rng: np.random.Generator) -> _Plan | None:
    """One try at a floor plan of a footprint of that area; None when a room or a doorway does not fit."""
    t = WALL_THICKNESS
    margin = t / 2 + 0.2
    if spec.size is not None:
        width, depth = (float(v) for v in spec.size)
    else:
        aspect = rng.uniform(1.15, 1.6)
        width = math.sqrt(footprint_area * aspect)
        depth = footprint_area / width
    order = rng.permutation(len(spec.rooms))
    kinds = [spec.rooms[i] for i in order]
    weights = np.array([_ROOM_WEIGHT[k] * rng.uniform(0.85, 1.15) for k in kinds])
    splits: list = []
    leaves = _partition((0.0, 0.0, width, depth), kinds, weights, rng, splits)
    rects = [r for _, r in leaves]
    ok = len(rects) == 1 or all(min(r[2] - r[0], r[3] - r[1]) >= MIN_ROOM_SIDE and
             max(r[2] - r[0], r[3] - r[1]) / min(r[2] - r[0], r[3] - r[1]) <= 3.0 for r in rects)
    if not ok:
        return None
    walls, doorways = [], []
    for (axis, c, lo, hi), _nl, _nr in splits:
        other = 1 - axis
        side_a = [i for i, r in enumerate(rects) if abs(r[2 + axis] - c) < 1e-9 and r[other] < hi - 1e-9 and r[2 + other] > lo + 1e-9]
        side_b = [i for i, r in enumerate(rects) if abs(r[axis] - c) < 1e-9 and r[other] < hi - 1e-9 and r[2 + other] > lo + 1e-9]
        options = []
        for i in side_a:
            for j in side_b:
                o0 = max(rects[i][other], rects[j][other], lo) + margin
                o1 = min(rects[i][2 + other], rects[j][2 + other], hi) - margin
                if o1 - o0 >= DOOR_WIDTH:
                    options.append((i, j, o0, o1))
        if not options:
            return None
        i, j, o0, o1 = options[rng.integers(len(options))]
        centre = rng.uniform(o0 + DOOR_WIDTH / 2, o1 - DOOR_WIDTH / 2)
        d0, d1 = centre - DOOR_WIDTH / 2, centre + DOOR_WIDTH / 2
        wall_lo = lo + (t / 2 if lo > 1e-9 else 0.0)
        wall_hi = hi - (t / 2 if hi < (width, depth)[other] - 1e-9 else 0.0)
        walls.append((axis, c, wall_lo, wall_hi, d0, d1))
        door = [0.0] * 4
        door[axis], door[2 + axis] = c - t / 2, c + t / 2
        door[other], door[2 + other] = d0, d1
        doorways.append(Doorway(tuple(door), (i, j)))
    rooms = []
    for idx, (kind, r) in enumerate(leaves):
        full = (width, depth)
        interior = (r[0] + (t / 2 if r[0] > 1e-9 else 0.0), r[1] + (t / 2 if r[1] > 1e-9 else 0.0),
                    r[2] - (t / 2 if r[2] < full[0] - 1e-9 else 0.0), r[3] - (t / 2 if r[3] < full[1] - 1e-9 else 0.0))
        rooms.append(Room(idx, kind, tuple(float(v) for v in r), tuple(float(v) for v in interior)))
    return _Plan(width, depth, rooms, walls, doorways)
