"""`scanfleet scenes check MESH`: what a scene offers a robot fleet, so a user sees at once whether a mesh will work."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from scanfleet.datasets.scenes.free_space import rooms_from_free_space
from scanfleet.datasets.scenes.scene import ROBOT_RADIUS, Scene

CHECK_RESOLUTION = 0.05  # m
MIN_ROOM_FLOOR = 0.5  # m^2: a region above door height with less free floor under it is not a room


@dataclass
class SceneCheck:
    """Floor height, free and reachable floor areas (m^2), rooms, instances per category and the class mapping."""

    name: str
    faces: int
    bounds: np.ndarray  # (2, 3)
    floor_z: float
    floor_source: str
    free_floor_area: float
    reachable_floor_area: float
    rooms: list[float]  # area of each room found on the free floor, m^2
    instances_per_category: dict[str, int]
    unmapped: list[str] = field(default_factory=list)
    mapped_by: dict[str, int] = field(default_factory=dict)  # exact / synonym / similar / unmapped -> names
    layout: str = ""
    up_axis: str = "z"
    free_floor: np.ndarray | None = None  # (nx, ny) bool
    reachable: np.ndarray | None = None  # (nx, ny) bool
    room_map: np.ndarray | None = None  # (nx, ny) int, -1 none
    origin: np.ndarray | None = None  # (2,) x, y of the maps

    @property
    def usable(self) -> bool:
        """Whether a ground robot of the default radius has somewhere to stand."""
        return self.reachable_floor_area > 0

    def lines(self) -> list[str]:
        """The report as text lines."""
        lo, hi = self.bounds
        out = [f"scene {self.name}: {self.faces} faces" + (f", {self.layout} layout, {self.up_axis} up" if self.layout else ""),
               f"bounds       x {lo[0]:.2f}..{hi[0]:.2f}  y {lo[1]:.2f}..{hi[1]:.2f}  z {lo[2]:.2f}..{hi[2]:.2f} m",
               f"floor        z = {self.floor_z:.3f} m (from {self.floor_source})",
               f"free floor   {self.free_floor_area:.1f} m^2 (free from the floor to robot height)",
               f"reachable    {self.reachable_floor_area:.1f} m^2 (a robot of radius {ROBOT_RADIUS} m, largest connected region)",
               f"rooms        {len(self.rooms)}" + (": " + ", ".join(f"{a:.1f}" for a in self.rooms) + " m^2" if self.rooms else "")]
        total = sum(self.instances_per_category.values())
        out.append(f"instances    {total} in {len(self.instances_per_category)} categories")
        for cat, n in sorted(self.instances_per_category.items(), key=lambda kv: (-kv[1], kv[0])):
            out.append(f"  {n:4d}  {cat}")
        if self.mapped_by:
            out.append("class names  " + ", ".join(f"{how}: {n}" for how, n in sorted(self.mapped_by.items())))
        if self.unmapped:
            out.append("open-vocabulary (no ScanNet200 label, kept as text): " + ", ".join(self.unmapped))
        if not self.usable:
            out.append("NOT USABLE: no floor a robot can stand on; check --up-axis and --scale")
        return out


def check_scene(scene: Scene, robot_radius: float = ROBOT_RADIUS) -> SceneCheck:
    """Measure a scene: its floor, free and reachable floor, rooms and instances per category."""
    res = CHECK_RESOLUTION
    free, origin = scene.traversable_map(res, robot_radius=0.0)
    walk, _ = scene.traversable_map(res, robot_radius=robot_radius)
    labels, n = ndimage.label(walk)
    reachable = np.zeros_like(walk)
    if n:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        reachable = labels == int(np.argmax(sizes))
    if hasattr(scene, "free_space"):  # a mesh: rooms from the free space above door height
        room_map = rooms_from_free_space(scene.free_space(res), free, origin, res)
    else:  # a procedural scene knows its rooms
        room_map = np.full(free.shape, -1, np.int64)
        cells = np.argwhere(free)
        xy = origin + (cells + 0.5) * res
        for room in scene.rooms:
            x0, y0, x1, y1 = room.interior
            inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
            room_map[cells[inside, 0], cells[inside, 1]] = room.index
    rooms = [float((room_map == k).sum() * res * res) for k in range(int(room_map.max()) + 1)] if room_map.size else []
    rooms = [a for a in rooms if a >= MIN_ROOM_FLOOR]
    counts = Counter(inst.category for inst in scene.instances)
    matches = getattr(scene, "class_matches", {}) or {}
    floor = getattr(scene, "floor", None)
    return SceneCheck(
        name=scene.name, faces=scene.n_faces, bounds=scene.bounds, floor_z=float(scene.floor_z),
        floor_source=(f"{floor.source}, {floor.area:.1f} m^2 horizontal there" if floor is not None else "the floor plan"),
        free_floor_area=float(free.sum() * res * res), reachable_floor_area=float(reachable.sum() * res * res),
        rooms=sorted(rooms, reverse=True), instances_per_category=dict(counts),
        unmapped=sorted(m.name for m in matches.values() if m.how == "unmapped"),
        mapped_by=dict(Counter(m.how for m in matches.values())), layout=getattr(scene, "layout", ""),
        up_axis=getattr(scene, "up_axis", "z"), free_floor=free, reachable=reachable, room_map=room_map, origin=origin)
