"""Procedural furniture: ScanNet200 categories from boxes and cylinders, room programs, placement that keeps
doorways clear and every room reachable."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from scanfleet.datasets.scenes.floor_plans import _Plan
from scanfleet.datasets.scenes.mesh_building import _free_from_solids
from scanfleet.datasets.scenes.scene import DOOR_HEIGHT, ROBOT_HEIGHT, ROBOT_RADIUS, Room, WALL_HEIGHT, WALL_THICKNESS, _erode
from scanfleet.datasets.scenes.textures import Material
from scanfleet.errors import ScanfleetError

log = logging.getLogger(__name__)


_PALETTE = {
    "wall": [(0.92, 0.9, 0.84), (0.85, 0.88, 0.9), (0.88, 0.84, 0.78), (0.8, 0.86, 0.8), (0.93, 0.93, 0.93),
             (0.9, 0.8, 0.75), (0.78, 0.82, 0.88)],
    "wood_floor": [(0.62, 0.44, 0.27), (0.5, 0.34, 0.2), (0.72, 0.58, 0.4), (0.42, 0.3, 0.22)],
    "tile": [(0.86, 0.86, 0.84), (0.8, 0.76, 0.68), (0.75, 0.8, 0.84), (0.6, 0.62, 0.64)],
    "ceiling": [(0.95, 0.95, 0.93)],
    "fabric": [(0.32, 0.36, 0.52), (0.55, 0.22, 0.2), (0.45, 0.45, 0.44), (0.62, 0.56, 0.45), (0.25, 0.42, 0.36),
               (0.7, 0.6, 0.3)],
    "linen": [(0.92, 0.92, 0.9), (0.85, 0.88, 0.95), (0.95, 0.9, 0.82)],
    "wood": [(0.6, 0.44, 0.3), (0.4, 0.27, 0.17), (0.76, 0.62, 0.45), (0.55, 0.38, 0.26)],
    "paint": [(0.9, 0.9, 0.88), (0.6, 0.63, 0.66), (0.2, 0.25, 0.36), (0.36, 0.46, 0.36), (0.7, 0.5, 0.35),
              (0.85, 0.82, 0.7)],
    "metal": [(0.72, 0.74, 0.77), (0.55, 0.56, 0.58)],
    "dark_metal": [(0.22, 0.22, 0.24), (0.3, 0.3, 0.32)],
    "ceramic": [(0.95, 0.95, 0.94)],
    "foliage": [(0.22, 0.48, 0.16), (0.3, 0.52, 0.2), (0.18, 0.4, 0.22)],
    "screen": [(0.07, 0.08, 0.1)],
    "art": [(1.0, 1.0, 1.0)],
    "rug": [(0.6, 0.2, 0.18), (0.2, 0.3, 0.55), (0.65, 0.55, 0.3), (0.3, 0.45, 0.35)],
    "pot": [(0.7, 0.38, 0.25), (0.85, 0.85, 0.82), (0.3, 0.3, 0.32)],
    "glass": [(0.55, 0.7, 0.8)],
}


class _Ctx:
    """Random source and appearance registry shared by the furniture builders."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.colors: list[tuple] = []
        self.materials: list[int] = []
        self.seeds: list[int] = []
        self.orients: list[int] = []

    def app(self, material: Material, palette: str, orient: int | None = None) -> int:
        """Register an appearance: a material and a jittered base colour from a palette."""
        options = _PALETTE[palette]
        base = np.array(options[self.rng.integers(len(options))]) * self.rng.uniform(0.92, 1.08, 3)
        self.colors.append(tuple(np.clip(base, 0, 1)))
        self.materials.append(int(material))
        self.seeds.append(int(self.rng.integers(1, 2**31)))
        self.orients.append(int(self.rng.integers(2)) if orient is None else orient)
        return len(self.colors) - 1

    def u(self, lo: float, hi: float) -> float:
        """A uniform draw."""
        return float(self.rng.uniform(lo, hi))


@dataclass
class _Item:
    """A furniture instance in local coordinates: x along the wall, y away from it (y = 0 at the wall), z up."""

    category: str
    parts: list[tuple]  # ("box", lo, hi, app) | ("cyl", cx, cy, r, z0, z1, app)
    children: list["_Item"] = field(default_factory=list)
    flat: bool = False  # lies on the floor (rugs): robots drive over it, other items may stand on it

    def bbox(self) -> np.ndarray:
        """(2, 3) bounds of the parts of this item and its children."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for part in self.parts:
            if part[0] == "box":
                lo, hi = np.minimum(lo, part[1]), np.maximum(hi, part[2])
            else:
                _, cx, cy, r, z0, z1, _ = part
                lo, hi = np.minimum(lo, (cx - r, cy - r, z0)), np.maximum(hi, (cx + r, cy + r, z1))
        for child in self.children:
            b = child.bbox()
            lo, hi = np.minimum(lo, b[0]), np.maximum(hi, b[1])
        return np.stack([lo, hi])

    def transformed(self, quarter_turns: int, offset) -> "_Item":
        """The item rotated by quarter_turns * 90 degrees about z, then moved by offset (x, y)."""
        c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
        R = np.array([[c, -s], [s, c]], dtype=float)
        off = np.asarray(offset, dtype=float)
        parts = []
        for part in self.parts:
            if part[0] == "box":
                _, lo, hi, app = part
                corners = np.array([[lo[0], lo[1]], [hi[0], hi[1]]]) @ R.T + off
                nlo = np.array([*corners.min(0), lo[2]])
                nhi = np.array([*corners.max(0), hi[2]])
                parts.append(("box", nlo, nhi, app))
            else:
                _, cx, cy, r, z0, z1, app = part
                p = R @ np.array([cx, cy]) + off
                parts.append(("cyl", float(p[0]), float(p[1]), r, z0, z1, app))
        return _Item(self.category, parts, [ch.transformed(quarter_turns, offset) for ch in self.children], self.flat)

    def lifted(self, dz: float) -> "_Item":
        """The item moved up by dz metres."""
        parts = []
        for part in self.parts:
            if part[0] == "box":
                parts.append(("box", part[1] + (0, 0, dz), part[2] + (0, 0, dz), part[3]))
            else:
                parts.append((*part[:4], part[4] + dz, part[5] + dz, part[6]))
        return _Item(self.category, parts, [ch.lifted(dz) for ch in self.children], self.flat)


def _B(x0, x1, y0, y1, z0, z1, app) -> tuple:
    return ("box", np.array([x0, y0, z0], float), np.array([x1, y1, z1], float), app)


def _C(cx, cy, r, z0, z1, app) -> tuple:
    return ("cyl", float(cx), float(cy), float(r), float(z0), float(z1), app)


def _legs(w, y0, y1, z1, leg, app) -> list[tuple]:
    """Four square legs under a top spanning x in [-w/2, w/2], y in [y0, y1]."""
    h = w / 2
    return [_B(x, x + leg, y, y + leg, 0.0, z1, app) for x in (-h, h - leg) for y in (y0, y1 - leg)]


def _table_lamp(ctx: _Ctx, x: float, y: float, z: float) -> _Item:
    shade = ctx.app(Material.FABRIC, "linen")
    metal = ctx.app(Material.METAL, "metal")
    return _Item("lamp", [_C(x, y, 0.08, z, z + 0.02, metal), _C(x, y, 0.012, z + 0.02, z + 0.3, metal),
                          _C(x, y, 0.12, z + 0.28, z + 0.48, shade)])


def _couch(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.8, 2.3), ctx.u(0.85, 0.95)
    cloth = ctx.app(Material.FABRIC, "fabric")
    arm = 0.18
    parts = [_B(-w / 2, w / 2, 0.0, 0.2, 0.0, 0.85, cloth),
             _B(-w / 2 + arm, w / 2 - arm, 0.2, d, 0.0, 0.4, cloth),
             _B(-w / 2, -w / 2 + arm, 0.2, d, 0.0, 0.62, cloth),
             _B(w / 2 - arm, w / 2, 0.2, d, 0.0, 0.62, cloth)]
    n = 3 if w > 2.0 else 2
    cw = (w - 2 * arm) / n
    cushion_app = ctx.app(Material.FABRIC, "fabric")
    cushions = [_Item("cushion", [_B(-w / 2 + arm + k * cw + 0.01, -w / 2 + arm + (k + 1) * cw - 0.01, 0.22, d - 0.02,
                                     0.4, 0.52, cushion_app)]) for k in range(n)]
    pillow = ctx.app(Material.FABRIC, "fabric")
    cushions.append(_Item("pillow", [_B(-w / 2 + arm + 0.05, -w / 2 + arm + 0.45, 0.2, 0.32, 0.52, 0.85, pillow)]))
    return _Item("couch", parts, cushions)


def _coffee_table(ctx: _Ctx, y0: float) -> _Item:
    w, d = ctx.u(0.9, 1.2), ctx.u(0.5, 0.6)
    wood = ctx.app(Material.WOOD, "wood")
    return _Item("coffee table", [_B(-w / 2, w / 2, y0, y0 + d, 0.38, 0.42, wood), *_legs(w, y0, y0 + d, 0.38, 0.05, wood)])


def _armchair(ctx: _Ctx) -> _Item:
    w = d = ctx.u(0.8, 0.9)
    cloth = ctx.app(Material.FABRIC, "fabric")
    return _Item("armchair", [_B(-w / 2, w / 2, 0.0, 0.18, 0.0, 0.9, cloth), _B(-w / 2 + 0.15, w / 2 - 0.15, 0.18, d, 0.0, 0.45, cloth),
                              _B(-w / 2, -w / 2 + 0.15, 0.18, d, 0.0, 0.62, cloth), _B(w / 2 - 0.15, w / 2, 0.18, d, 0.0, 0.62, cloth)])


def _tv_stand(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.2, 1.6), 0.4
    body = ctx.app(Material.PAINTED, "paint")
    screen = ctx.app(Material.SCREEN, "screen")
    frame = ctx.app(Material.METAL, "dark_metal")
    tw = min(w - 0.1, ctx.u(0.95, 1.25))
    tv = _Item("tv", [_B(-0.15, 0.15, 0.1, 0.3, 0.5, 0.52, frame), _B(-0.03, 0.03, 0.15, 0.19, 0.52, 0.6, frame),
                      _B(-tw / 2, tw / 2, 0.14, 0.2, 0.6, 0.6 + tw * 0.57, screen)])
    return _Item("tv stand", [_B(-w / 2, w / 2, 0.0, d, 0.0, 0.5, body)], [tv])


def _bookshelf(ctx: _Ctx) -> _Item:
    w, d, h = ctx.u(0.8, 1.0), 0.32, ctx.u(1.7, 2.0)
    wood = ctx.app(Material.WOOD, "wood")
    b = 0.025
    parts = [_B(-w / 2, -w / 2 + b, 0, d, 0, h, wood), _B(w / 2 - b, w / 2, 0, d, 0, h, wood),
             _B(-w / 2 + b, w / 2 - b, 0, 0.015, 0, h, wood)]
    n_shelves = 5
    levels = np.linspace(0.0, h - b, n_shelves)
    for z in levels:
        parts.append(_B(-w / 2 + b, w / 2 - b, 0.015, d, z, z + b, wood))
    books = []
    for lo, hi in zip(levels[:-1], levels[1:]):
        x = -w / 2 + b + 0.01
        while True:
            bw, bh = ctx.u(0.025, 0.06), ctx.u(0.6, 0.9) * (hi - lo - b)
            if x + bw > w / 2 - b - 0.02 or ctx.u(0, 1) < 0.06:
                break
            books.append(_Item("book", [_B(x, x + bw, 0.03, ctx.u(0.2, 0.28), lo + b, lo + b + bh, ctx.app(Material.PAINTED, "paint"))]))
            x += bw + (0.004 if ctx.u(0, 1) < 0.85 else ctx.u(0.05, 0.15))
    return _Item("bookshelf", parts, books)


def _plant(ctx: _Ctx) -> _Item:
    r = ctx.u(0.13, 0.2)
    pot = ctx.app(Material.CERAMIC, "pot")
    leaf = ctx.app(Material.FOLIAGE, "foliage")
    ph = ctx.u(0.3, 0.4)
    parts = [_C(0.0, r + 0.02, r, 0.0, ph, pot), _C(0.0, r + 0.02, 0.015, ph, ph + 0.4, leaf)]
    for k in range(int(ctx.rng.integers(3, 6))):
        dx, dy = ctx.u(-0.6, 0.6) * r, ctx.u(-0.6, 0.6) * r
        z = ph + 0.15 + k * ctx.u(0.1, 0.2)
        s = ctx.u(0.6, 1.1) * r
        parts.append(_B(dx - s, dx + s, r + 0.02 + dy - s, r + 0.02 + dy + s, z, z + ctx.u(0.12, 0.25), leaf))
    return _Item("potted plant", parts)


def _floor_lamp(ctx: _Ctx) -> _Item:
    metal = ctx.app(Material.METAL, "metal")
    shade = ctx.app(Material.FABRIC, "linen")
    return _Item("lamp", [_C(0, 0.22, 0.15, 0.0, 0.03, metal), _C(0, 0.22, 0.015, 0.03, 1.45, metal),
                          _C(0, 0.22, 0.2, 1.3, 1.62, shade)])


def _picture(ctx: _Ctx) -> _Item:
    w, h = ctx.u(0.5, 1.1), ctx.u(0.4, 0.75)
    zc = ctx.u(1.45, 1.65)
    frame = ctx.app(Material.WOOD, "wood")
    art = ctx.app(Material.ART, "art")
    return _Item("picture", [_B(-w / 2, w / 2, 0.0, 0.02, zc - h / 2, zc + h / 2, frame),
                             _B(-w / 2 + 0.03, w / 2 - 0.03, 0.02, 0.03, zc - h / 2 + 0.03, zc + h / 2 - 0.03, art)])


def _window(ctx: _Ctx) -> _Item:
    w = ctx.u(1.0, 1.6)
    frame = ctx.app(Material.PAINTED, "paint")
    glass = ctx.app(Material.METAL, "glass")
    z0, z1, b = 0.9, 2.15, 0.05
    return _Item("window", [_B(-w / 2, w / 2, 0.0, 0.01, z0, z1, glass),
                            _B(-w / 2, -w / 2 + b, 0.0, 0.04, z0, z1, frame), _B(w / 2 - b, w / 2, 0.0, 0.04, z0, z1, frame),
                            _B(-w / 2 + b, w / 2 - b, 0.0, 0.04, z0, z0 + b, frame), _B(-w / 2 + b, w / 2 - b, 0.0, 0.04, z1 - b, z1, frame),
                            _B(-0.02, 0.02, 0.01, 0.04, z0 + b, z1 - b, frame)])


def _rug(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.4, 2.2), ctx.u(1.0, 1.6)
    return _Item("mat", [_B(-w / 2, w / 2, -d / 2, d / 2, 0.0, 0.01, ctx.app(Material.RUG, "rug"))], flat=True)


def _bed(ctx: _Ctx) -> _Item:
    w = ctx.u(1.4, 1.7) if ctx.u(0, 1) < 0.7 else ctx.u(0.9, 1.05)
    length = 2.05
    wood = ctx.app(Material.WOOD, "wood")
    linen = ctx.app(Material.FABRIC, "linen")
    parts = [_B(-w / 2, w / 2, 0.0, 0.07, 0.0, 1.0, wood), _B(-w / 2, w / 2, 0.07, length, 0.0, 0.3, wood),
             _B(-w / 2 + 0.02, w / 2 - 0.02, 0.08, length - 0.02, 0.3, 0.52, linen)]
    blanket = _Item("blanket", [_B(-w / 2 + 0.01, w / 2 - 0.01, 0.75, length - 0.01, 0.52, 0.56, ctx.app(Material.FABRIC, "fabric"))])
    pw = 0.5 if w > 1.2 else w - 0.2
    xs = (-w / 4, w / 4) if w > 1.2 else (0.0,)
    pillows = [_Item("pillow", [_B(x - pw / 2, x + pw / 2, 0.12, 0.45, 0.52, 0.64, ctx.app(Material.FABRIC, "linen"))]) for x in xs]
    return _Item("bed", parts, [blanket, *pillows])


def _nightstand(ctx: _Ctx) -> _Item:
    body = ctx.app(Material.PAINTED, "paint")
    w = ctx.u(0.4, 0.5)
    lamp = _table_lamp(ctx, 0.0, 0.2, 0.55) if ctx.u(0, 1) < 0.8 else None
    return _Item("nightstand", [_B(-w / 2, w / 2, 0.0, 0.4, 0.0, 0.55, body)], [lamp] if lamp else [])


def _wardrobe(ctx: _Ctx) -> _Item:
    w, d, h = ctx.u(1.0, 1.5), 0.6, ctx.u(1.9, 2.2)
    body = ctx.app(Material.PAINTED, "paint")
    metal = ctx.app(Material.METAL, "metal")
    return _Item("wardrobe", [_B(-w / 2, w / 2, 0.0, d, 0.0, h, body), _B(-0.06, -0.03, d, d + 0.02, 0.9, 1.2, metal),
                              _B(0.03, 0.06, d, d + 0.02, 0.9, 1.2, metal)])


def _dresser(ctx: _Ctx) -> _Item:
    w, d = ctx.u(0.9, 1.3), 0.5
    body = ctx.app(Material.WOOD, "wood")
    parts = [_B(-w / 2, w / 2, 0.0, d, 0.0, 0.8, body)]
    for z in (0.2, 0.45, 0.68):
        parts.append(_B(-0.1, 0.1, d, d + 0.02, z, z + 0.03, body))
    return _Item("dresser", parts)


def _desk(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.1, 1.5), ctx.u(0.6, 0.75)
    wood = ctx.app(Material.WOOD, "wood")
    panel = ctx.app(Material.PAINTED, "paint")
    screen = ctx.app(Material.SCREEN, "screen")
    dark = ctx.app(Material.METAL, "dark_metal")
    top = 0.75
    parts = [_B(-w / 2, w / 2, 0.0, d, top - 0.03, top, wood), _B(-w / 2, -w / 2 + 0.03, 0.0, d, 0.0, top - 0.03, panel),
             _B(w / 2 - 0.03, w / 2, 0.0, d, 0.0, top - 0.03, panel), _B(-w / 2 + 0.03, w / 2 - 0.03, 0.02, 0.05, 0.3, top - 0.03, panel)]
    sw = ctx.u(0.5, 0.65)
    monitor = _Item("monitor", [_B(-0.12, 0.12, 0.08, 0.24, top, top + 0.02, dark), _B(-0.02, 0.02, 0.1, 0.14, top + 0.02, top + 0.15, dark),
                                _B(-sw / 2, sw / 2, 0.14, 0.17, top + 0.12, top + 0.12 + sw * 0.58, screen)])
    keyboard = _Item("keyboard", [_B(-0.22, 0.22, d - 0.3, d - 0.15, top, top + 0.025, dark)])
    children = [monitor, keyboard]
    if ctx.u(0, 1) < 0.7:
        children.append(_table_lamp(ctx, w / 2 - 0.15, 0.15, top))
    chair = _office_chair(ctx).transformed(2, (0.0, 2 * d + 0.05))  # faces the desk
    children.append(chair)
    return _Item("desk", parts, children)


def _office_chair(ctx: _Ctx) -> _Item:
    fabric = ctx.app(Material.FABRIC, "fabric")
    dark = ctx.app(Material.METAL, "dark_metal")
    y = 0.3
    return _Item("office chair", [_C(0.0, y, 0.28, 0.0, 0.06, dark), _C(0.0, y, 0.03, 0.06, 0.44, dark),
                                  _B(-0.24, 0.24, y - 0.24, y + 0.24, 0.44, 0.52, fabric),
                                  _B(-0.22, 0.22, y - 0.3, y - 0.25, 0.58, 1.05, fabric),
                                  _B(-0.03, 0.03, y - 0.28, y - 0.22, 0.44, 0.58, dark)])


def _chair(ctx: _Ctx, app: int | None = None) -> _Item:
    app = ctx.app(Material.WOOD, "wood") if app is None else app
    s = 0.44
    return _Item("chair", [_B(-s / 2, s / 2, 0.0, s, 0.43, 0.47, app), *_legs(s, 0.0, s, 0.43, 0.04, app),
                           _B(-s / 2, s / 2, 0.0, 0.04, 0.47, 0.92, app)])


def _dining_table(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.3, 1.7), ctx.u(0.8, 0.9)
    wood = ctx.app(Material.WOOD, "wood")
    chair_app = ctx.app(Material.WOOD, "wood")
    table = _Item("dining table", [_B(-w / 2, w / 2, -d / 2, d / 2, 0.72, 0.76, wood), *[
        _B(x, x + 0.06, y, y + 0.06, 0.0, 0.72, wood) for x in (-w / 2 + 0.04, w / 2 - 0.1) for y in (-d / 2 + 0.04, d / 2 - 0.1)]])
    xs = (-w / 4, w / 4) if w > 1.1 else (0.0,)
    for x in xs:
        table.children.append(_chair(ctx, chair_app).transformed(0, (x, d / 2 - 0.1)))  # back away from the table, +y side
        table.children.append(_chair(ctx, chair_app).transformed(2, (x, -d / 2 + 0.1)))
    return table


def _kitchen_run(ctx: _Ctx, length: float) -> _Item:
    """Base cabinets (one instance per unit) with a counter, a sink, a stove, a microwave and upper cabinets."""
    unit = 0.6
    n = max(2, int(length // unit))
    w = n * unit
    body = ctx.app(Material.PAINTED, "paint")
    counter_app = ctx.app(Material.TILE if ctx.u(0, 1) < 0.3 else Material.WOOD, "wood")
    metal = ctx.app(Material.METAL, "metal")
    dark = ctx.app(Material.METAL, "dark_metal")
    children = []
    stove_k = int(ctx.rng.integers(n))
    sink_k = (stove_k + max(1, n // 2)) % n
    for k in range(n):
        x0 = -w / 2 + k * unit
        if k == stove_k:
            stove = [_B(x0, x0 + unit, 0.0, 0.6, 0.0, 0.9, dark)]
            stove += [_C(x0 + unit / 2 + dx, 0.3 + dy, 0.08, 0.9, 0.915, metal) for dx in (-0.14, 0.14) for dy in (-0.12, 0.12)]
            children.append(_Item("stove", stove))
        else:
            children.append(_Item("kitchen cabinet", [_B(x0, x0 + unit, 0.0, 0.58, 0.0, 0.86, body),
                                                      _B(x0 + unit / 2 - 0.1, x0 + unit / 2 + 0.1, 0.58, 0.6, 0.75, 0.78, metal)]))
    counter_parts = []
    for k in range(n):  # the counter runs over every unit but the stove
        if k != stove_k:
            x0 = -w / 2 + k * unit
            counter_parts.append(_B(x0, x0 + unit, 0.0, 0.62, 0.86, 0.9, counter_app))
    children.append(_Item("kitchen counter", counter_parts))
    sx = -w / 2 + sink_k * unit + unit / 2
    children.append(_Item("sink", [_B(sx - 0.24, sx + 0.24, 0.12, 0.5, 0.9, 0.93, metal), _C(sx, 0.07, 0.015, 0.9, 1.15, metal),
                                   _B(sx - 0.015, sx + 0.015, 0.07, 0.22, 1.12, 1.15, metal)]))
    free = [k for k in range(n) if k not in (stove_k, sink_k)]
    if free:
        mx = -w / 2 + free[0] * unit + unit / 2
        children.append(_Item("microwave", [_B(mx - 0.25, mx + 0.25, 0.05, 0.4, 0.9, 1.18, dark)]))
    upper = ctx.app(Material.PAINTED, "paint")
    for k in range(n):
        x0 = -w / 2 + k * unit
        children.append(_Item("cabinet", [_B(x0 + 0.005, x0 + unit - 0.005, 0.0, 0.35, 1.5, 2.2, upper)]))
    return _Item("kitchen cabinet", [], children)


def _refrigerator(ctx: _Ctx) -> _Item:
    body = ctx.app(Material.METAL if ctx.u(0, 1) < 0.5 else Material.PAINTED, "metal")
    handle = ctx.app(Material.METAL, "dark_metal")
    return _Item("refrigerator", [_B(-0.35, 0.35, 0.0, 0.7, 0.0, 1.85, body), _B(0.25, 0.28, 0.7, 0.73, 0.9, 1.6, handle)])


def _trash_can(ctx: _Ctx) -> _Item:
    return _Item("trash can", [_C(0.0, 0.16, 0.14, 0.0, ctx.u(0.3, 0.45), ctx.app(Material.METAL, "metal"))])


def _toilet(ctx: _Ctx) -> _Item:
    c = ctx.app(Material.CERAMIC, "ceramic")
    return _Item("toilet", [_B(-0.2, 0.2, 0.0, 0.18, 0.38, 0.8, c), _B(-0.12, 0.12, 0.05, 0.45, 0.0, 0.36, c),
                            _C(0.0, 0.45, 0.2, 0.0, 0.38, c), _B(-0.18, 0.18, 0.18, 0.3, 0.36, 0.4, c)])


def _vanity(ctx: _Ctx) -> _Item:
    w = ctx.u(0.6, 0.9)
    body = ctx.app(Material.PAINTED, "paint")
    c = ctx.app(Material.CERAMIC, "ceramic")
    metal = ctx.app(Material.METAL, "metal")
    sink = _Item("sink", [_B(-0.25, 0.25, 0.05, 0.45, 0.82, 0.88, c), _C(0.0, 0.05, 0.015, 0.88, 1.05, metal)])
    mirror = _Item("mirror", [_B(-min(w, 0.7) / 2, min(w, 0.7) / 2, 0.0, 0.02, 1.15, 1.95, ctx.app(Material.METAL, "glass"))])
    return _Item("bathroom vanity", [_B(-w / 2, w / 2, 0.0, 0.46, 0.0, 0.82, body)], [sink, mirror])


def _bathtub(ctx: _Ctx) -> _Item:
    length, d, h, t = 1.7, 0.75, 0.55, 0.07
    c = ctx.app(Material.CERAMIC, "ceramic")
    L = length / 2
    return _Item("bathtub", [_B(-L, L, 0.0, d, 0.0, 0.12, c), _B(-L, L, 0.0, t, 0.12, h, c), _B(-L, L, d - t, d, 0.12, h, c),
                             _B(-L, -L + t, t, d - t, 0.12, h, c), _B(L - t, L, t, d - t, 0.12, h, c)])


def _towel(ctx: _Ctx) -> _Item:
    w = ctx.u(0.3, 0.5)
    return _Item("towel", [_B(-w / 2, w / 2, 0.0, 0.04, 0.9, 1.5, ctx.app(Material.FABRIC, "fabric"))])


def _file_cabinet(ctx: _Ctx) -> _Item:
    return _Item("file cabinet", [_B(-0.22, 0.22, 0.0, 0.6, 0.0, 0.72, ctx.app(Material.METAL, "metal"))])


def _cabinet(ctx: _Ctx) -> _Item:
    w = ctx.u(0.8, 1.2)
    return _Item("cabinet", [_B(-w / 2, w / 2, 0.0, 0.45, 0.0, ctx.u(0.8, 1.0), ctx.app(Material.WOOD, "wood"))])


def _ceiling_light(ctx: _Ctx) -> _Item:
    return _Item("ceiling light", [_C(0.0, 0.0, 0.22, WALL_HEIGHT - 0.07, WALL_HEIGHT, ctx.app(Material.CERAMIC, "ceramic"))])


# Room programs: (builder, placement, required). Placement: "wall", "centre", "window" (exterior wall), "corner".
_PROGRAMS: dict[str, list[tuple[str, str]]] = {
    "living": [("couch", "wall"), ("tv_stand", "wall"), ("rug", "centre"), ("armchair", "wall"), ("bookshelf", "wall"),
               ("plant", "corner"), ("floor_lamp", "corner"), ("window", "window"), ("picture", "wall"),
               ("picture", "wall"), ("plant", "corner")],
    "kitchen": [("kitchen_run", "wall"), ("refrigerator", "wall"), ("dining_table", "centre"), ("trash_can", "wall"),
                ("window", "window"), ("picture", "wall"), ("plant", "corner")],
    "dining": [("dining_table", "centre"), ("cabinet", "wall"), ("plant", "corner"), ("window", "window"),
               ("picture", "wall"), ("picture", "wall"), ("floor_lamp", "corner")],
    "bedroom": [("bed", "wall"), ("wardrobe", "wall"), ("dresser", "wall"), ("plant", "corner"), ("window", "window"),
                ("picture", "wall"), ("trash_can", "corner")],
    "office": [("desk", "wall"), ("bookshelf", "wall"), ("file_cabinet", "wall"), ("bookshelf", "wall"),
               ("plant", "corner"), ("window", "window"), ("picture", "wall"), ("trash_can", "corner")],
    "bathroom": [("vanity", "wall"), ("toilet", "wall"), ("bathtub", "wall"), ("towel", "wall"), ("trash_can", "corner")],
    "studio": [("bed", "wall"), ("couch", "wall"), ("desk", "wall"), ("wardrobe", "wall"), ("tv_stand", "wall"),
               ("rug", "centre"), ("plant", "corner"), ("bookshelf", "wall"), ("window", "window"), ("picture", "wall"),
               ("picture", "wall"), ("floor_lamp", "corner")],
}

# Extra items for larger rooms: one per FILLER_AREA m^2 beyond the first 10 m^2, drawn in turn.
FILLER_AREA = 4.0
_FILLERS: dict[str, list[tuple[str, str]]] = {
    "living": [("armchair", "wall"), ("cabinet", "wall"), ("plant", "corner"), ("bookshelf", "wall"), ("chair", "wall")],
    "kitchen": [("cabinet", "wall"), ("chair", "wall"), ("plant", "corner"), ("trash_can", "corner")],
    "dining": [("cabinet", "wall"), ("chair", "wall"), ("bookshelf", "wall"), ("plant", "corner"), ("armchair", "wall")],
    "bedroom": [("rug", "centre"), ("chair", "wall"), ("bookshelf", "wall"), ("plant", "corner"), ("cabinet", "wall")],
    "office": [("cabinet", "wall"), ("chair", "wall"), ("file_cabinet", "wall"), ("plant", "corner")],
    "bathroom": [("cabinet", "wall"), ("towel", "wall"), ("plant", "corner")],
    "studio": [("armchair", "wall"), ("chair", "wall"), ("plant", "corner"), ("cabinet", "wall")],
}

_BUILDERS = {
    "couch": lambda ctx: _with_front(_couch(ctx), _coffee_table(ctx, 1.35) if ctx.u(0, 1) < 0.85 else None),
    "tv_stand": _tv_stand, "armchair": _armchair, "bookshelf": _bookshelf, "plant": _plant, "floor_lamp": _floor_lamp,
    "picture": _picture, "window": _window, "rug": _rug, "wardrobe": _wardrobe, "dresser": _dresser, "desk": _desk,
    "dining_table": _dining_table, "refrigerator": _refrigerator, "trash_can": _trash_can, "toilet": _toilet,
    "vanity": _vanity, "bathtub": _bathtub, "towel": _towel, "file_cabinet": _file_cabinet, "cabinet": _cabinet,
    "chair": _chair,
}


def _with_front(item: _Item, front: _Item | None) -> _Item:
    if front is not None:
        item.children.append(front)
    return item


def _bed_with_nightstands(ctx: _Ctx) -> _Item:
    bed = _bed(ctx)
    half = bed.bbox()[1][0]
    for side in (-1, 1):
        if ctx.u(0, 1) < 0.75:
            bed.children.append(_nightstand(ctx).transformed(0, (side * (half + 0.3), 0.0)))
    return bed


_BUILDERS["bed"] = _bed_with_nightstands


@dataclass
class _Placed:
    item: _Item  # world coordinates
    room: int
    box: np.ndarray  # (2, 3)
    flat: bool


class _RoomLayout:
    """Places items in one room without overlaps, keeping doorways clear."""

    def __init__(self, room: Room, plan: _Plan, ctx: _Ctx, placed: list[_Placed]):
        self.room, self.plan, self.ctx, self.placed = room, plan, ctx, placed
        x0, y0, x1, y1 = room.interior
        self.keepouts = []
        for door in plan.doorways:
            if room.index in door.rooms:
                dx0, dy0, dx1, dy1 = door.rect
                if dx1 - dx0 < dy1 - dy0:  # wall along y: the door opens in x
                    self.keepouts.append(np.array([[dx0 - 1.0, dy0 - 0.25, 0.0], [dx1 + 1.0, dy1 + 0.25, DOOR_HEIGHT + 0.05]]))
                else:
                    self.keepouts.append(np.array([[dx0 - 0.25, dy0 - 1.0, 0.0], [dx1 + 0.25, dy1 + 1.0, DOOR_HEIGHT + 0.05]]))
        W, D = plan.width, plan.depth
        # (quarter turns, wall point function, along-wall range, exterior?) for the four sides
        self.sides = [
            (0, lambda s: (s, y0), (x0, x1), y0 <= 1e-9),  # south wall, items face +y
            (1, lambda s: (x1, s), (y0, y1), x1 >= W - 1e-9),  # east wall, face -x
            (2, lambda s: (s, y1), (x0, x1), y1 >= D - 1e-9),  # north wall, face -y
            (3, lambda s: (x0, s), (y0, y1), x0 <= 1e-9),  # west wall, face +x
        ]

    def _fits(self, box: np.ndarray, flat: bool, clearance: float = 0.0) -> bool:
        x0, y0, x1, y1 = self.room.interior
        eps = 1e-6
        if box[0, 0] < x0 + clearance - eps or box[0, 1] < y0 + clearance - eps or box[1, 0] > x1 - clearance + eps or box[1, 1] > y1 - clearance + eps:
            return False
        if box[1, 2] > WALL_HEIGHT + eps:
            return False
        grown = box + np.array([[-clearance, -clearance, 0.0], [clearance, clearance, 0.0]])
        for k in self.keepouts:
            if not flat and _overlap(grown, k):
                return False
        for other in self.placed:
            if other.flat != flat and (flat or other.flat):
                continue  # rugs and furniture may overlap
            if _overlap(grown, other.box, margin=0.02):
                return False
        return True

    def place(self, name: str, mode: str) -> _Placed | None:
        """Try to place one item of the program; None when nothing fits."""
        ctx = self.ctx
        if name == "kitchen_run":
            return self._place_kitchen_run()
        for _attempt in range(25):
            item = _BUILDERS[name](ctx)
            local = item.bbox()
            if mode == "centre":
                q = int(ctx.rng.integers(4))
                c = self.room.center + ctx.rng.uniform(-0.15, 0.15, 2) * (np.array(self.room.interior[2:]) - self.room.interior[:2])
                wb = item.transformed(q, (0, 0)).bbox()
                world = item.transformed(q, c - (wb[0, :2] + wb[1, :2]) / 2)
                clearance = 0.0 if item.flat else 0.6
                if self._fits(world.bbox(), item.flat, clearance):
                    return self._commit(world, item.flat)
                continue
            sides = [s for s in self.sides if s[3]] if mode == "window" else self.sides
            if not sides:
                return None
            q, point, (lo, hi), _ = sides[int(ctx.rng.integers(len(sides)))]
            half = (local[1, 0] - local[0, 0]) / 2
            xc = (local[1, 0] + local[0, 0]) / 2
            if hi - lo < 2 * half + 0.04:
                continue
            if mode == "corner":
                s = lo + half + 0.02 if ctx.u(0, 1) < 0.5 else hi - half - 0.02
            else:
                s = ctx.u(lo + half + 0.02, hi - half - 0.02)
            direction = [1, 1, -1, -1][q]  # local +x along the wall maps to +x, +y, -x, -y
            wx, wy = point(s - direction * xc)
            world = item.transformed(q, (wx, wy))
            if self._fits(world.bbox(), item.flat):
                return self._commit(world, item.flat)
        return None

    def _place_kitchen_run(self) -> _Placed | None:
        ctx = self.ctx
        for _attempt in range(25):
            q, point, (lo, hi), _ = self.sides[int(ctx.rng.integers(4))]
            length = min(hi - lo - 0.1, ctx.u(1.8, 3.6))
            if length < 1.2:
                continue
            item = _kitchen_run(ctx, length)
            half = (item.bbox()[1, 0] - item.bbox()[0, 0]) / 2
            s = ctx.u(lo + half + 0.02, max(lo + half + 0.02, hi - half - 0.02))
            world = item.transformed(q, point(s))
            if self._fits(world.bbox(), False):
                return self._commit(world, False)
        return None

    def _commit(self, world: _Item, flat: bool) -> _Placed:
        placed = _Placed(world, self.room.index, world.bbox(), flat)
        self.placed.append(placed)
        return placed


def _overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two (2, 3) boxes overlap by more than margin on every axis."""
    return bool(np.all(a[0] < b[1] - margin) and np.all(b[0] < a[1] - margin))


def _item_solids(item: _Item) -> tuple[list, list]:
    """Boxes (x0 y0 z0 x1 y1 z1) and cylinders (cx cy r z0 z1) of an item and its children."""
    boxes, cyls = [], []
    for part in item.parts:
        if part[0] == "box":
            boxes.append((*part[1], *part[2]))
        else:
            cyls.append(part[1:6])
    for child in item.children:
        b, c = _item_solids(child)
        boxes += b
        cyls += c
    return boxes, cyls


def _structure_boxes(plan: _Plan) -> list[tuple]:
    """Solid boxes of exterior and interior walls (interior walls split around their doorways)."""
    t, H = WALL_THICKNESS, WALL_HEIGHT
    W, D = plan.width, plan.depth
    boxes = [(-t, -t, 0, W + t, 0, H), (-t, D, 0, W + t, D + t, H), (-t, 0, 0, 0, D, H), (W, 0, 0, W + t, D, H)]
    for axis, c, lo, hi, d0, d1 in plan.walls:
        for a0, a1, z0 in ((lo, d0, 0.0), (d1, hi, 0.0), (d0, d1, DOOR_HEIGHT)):
            if axis == 0:
                boxes.append((c - t / 2, a0, z0, c + t / 2, a1, H))
            else:
                boxes.append((a0, c - t / 2, z0, a1, c + t / 2, H))
    return boxes


def _unreachable_rooms(plan: _Plan, boxes: list, cyls: list, res: float = 0.05) -> list[int]:
    """Rooms a robot of ROBOT_RADIUS cannot reach from the largest free region (or with little free floor)."""
    from scipy.ndimage import label

    nx, ny = int(math.ceil(plan.width / res)), int(math.ceil(plan.depth / res))
    nz = int(math.ceil((ROBOT_HEIGHT - 0.05) / res))
    interior = np.array([[0, 0, 0], [plan.width, plan.depth, WALL_HEIGHT]], dtype=float)
    origin = np.array([0.0, 0.0, 0.05])
    free = _free_from_solids(np.array(boxes).reshape(-1, 6), np.array(cyls).reshape(-1, 5), interior, origin, res,
                             (nx, ny, nz)).all(axis=2)
    walk = _erode(free, ROBOT_RADIUS / res)
    lab, n = label(walk)
    if n == 0:
        return [r.index for r in plan.rooms]
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    main = lab == np.argmax(sizes)
    bad = []
    for room in plan.rooms:
        x0, y0, x1, y1 = room.interior
        sl = (slice(int(x0 / res), int(math.ceil(x1 / res))), slice(int(y0 / res), int(math.ceil(y1 / res))))
        reach = main[sl].sum() * res * res
        if reach < max(0.25 * room.area, 1.0):
            bad.append(room.index)
    for door in plan.doorways:
        cx, cy = door.center
        if not main[min(nx - 1, int(cx / res)), min(ny - 1, int(cy / res))]:
            bad.extend(door.rooms)
    return sorted(set(bad))


def _furnish(plan: _Plan, ctx: _Ctx) -> list[_Placed]:
    """Place every room's program, then drop items until every room is reachable."""
    placed: list[_Placed] = []
    for room in plan.rooms:
        layout = _RoomLayout(room, plan, ctx, placed)
        for name, mode in _PROGRAMS[room.kind]:
            layout.place(name, mode)
        fillers = _FILLERS[room.kind]
        for k in range(max(0, int((room.area - 10.0) / FILLER_AREA))):
            layout.place(*fillers[k % len(fillers)])
    structure = _structure_boxes(plan)
    for _round in range(200):
        boxes, cyls = list(structure), []
        for p in placed:
            b, c = _item_solids(p.item)
            boxes += b
            cyls += c
        bad = _unreachable_rooms(plan, boxes, cyls)
        if not bad:
            break
        # drop the last placed floor-standing item of an unreachable room (or beside its doors)
        victims = [k for k, p in enumerate(placed) if p.room in bad and not p.flat and p.box[0, 2] < ROBOT_HEIGHT]
        if not victims:
            raise ScanfleetError(f"scene layout leaves rooms {bad} unreachable even when empty; try another seed")
        log.debug("dropping %s from room %d to keep it reachable", placed[victims[-1]].item.category, placed[victims[-1]].room)
        placed.pop(victims[-1])
    for room in plan.rooms:  # ceiling lights never block the floor
        light = _ceiling_light(ctx).transformed(0, tuple(room.center))
        placed.append(_Placed(light, room.index, light.bbox(), False))
    return placed
