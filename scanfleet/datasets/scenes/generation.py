"""Procedural generation: assembling a floor plan and its furniture into a Scene; the scene loader."""

from __future__ import annotations

import logging
import zlib
from pathlib import Path

import numpy as np

from scanfleet.datasets.scenes.floor_plans import SCENE_SPECS, SceneSpec, _make_plan, list_scenes
from scanfleet.datasets.scenes.furniture import _Ctx, _Item, _furnish, _structure_boxes
from scanfleet.datasets.scenes.labels import class_id_of
from scanfleet.datasets.scenes.mesh_building import _MeshBuilder, _hidden_faces
from scanfleet.datasets.scenes.scene import DEFAULT_TEXEL_SIZE, DOOR_HEIGHT, InstanceInfo, Scene, WALL_HEIGHT, WALL_THICKNESS
from scanfleet.datasets.scenes.textures import Material
from scanfleet.datasets.scenes.user_meshes import MESH_SUFFIXES, MeshScene
from scanfleet.errors import InputError

log = logging.getLogger(__name__)


def generate_scene(spec: SceneSpec, seed: int = 0, texel_size: float = DEFAULT_TEXEL_SIZE) -> Scene:
    """Generate a procedural scene from a SceneSpec; deterministic in (spec, seed, texel_size)."""
    if texel_size <= 0:
        raise InputError(f"texel_size must be positive, got {texel_size}")
    rng = np.random.default_rng([int(seed), zlib.crc32(spec.name.encode())])
    plan = _make_plan(spec, rng)
    ctx = _Ctx(rng)
    placed = _furnish(plan, ctx) if spec.furnished else []

    builder = _MeshBuilder(texel_size)
    instances: list[InstanceInfo] = []

    def new_instance(category: str, room: int) -> int:
        instances.append(InstanceInfo(len(instances) + 1, category, class_id_of(category), room))
        return len(instances)

    t, H = WALL_THICKNESS, WALL_HEIGHT
    W, D = plan.width, plan.depth
    # exterior walls: inward-facing quads on the footprint boundary, solid boxes outside it
    wall_app = ctx.app(Material.PLASTER, "wall")
    for axis, c, sign, (a0, a1) in ((1, 0.0, 1, (0, W)), (1, D, -1, (0, W)), (0, 0.0, 1, (0, D)), (0, W, -1, (0, D))):
        builder.rect(axis, c, sign, a0, a1, 0.0, H, new_instance("wall", -1), wall_app)
    for box in _structure_boxes(plan)[:4]:
        builder.boxes.append(box)
    # interior walls: both sides, door jambs and soffit; tops, bottoms and ends are hidden
    for axis, c, lo, hi, d0, d1 in plan.walls:
        inst = new_instance("wall", -1)
        app = ctx.app(Material.WALLPAPER if ctx.u(0, 1) < 0.3 else Material.PLASTER, "wall")
        other = 1 - axis
        for sign in (-1, 1):
            cc = c + sign * t / 2
            for a0, a1, z0 in ((lo, d0, 0.0), (d1, hi, 0.0), (d0, d1, DOOR_HEIGHT)):
                builder.rect(axis, cc, sign, a0, a1, z0, H, inst, app)
        # jambs: planes across the wall at the opening's ends d0 (facing +) and d1 (facing -)
        for cj, sj in ((d0, 1), (d1, -1)):
            builder.rect(other, cj, sj, c - t / 2, c + t / 2, 0.0, DOOR_HEIGHT, inst, app)
        if axis == 0:
            builder.rect(2, DOOR_HEIGHT, -1, c - t / 2, c + t / 2, d0, d1, inst, app)
        else:
            builder.rect(2, DOOR_HEIGHT, -1, d0, d1, c - t / 2, c + t / 2, inst, app)
    builder.boxes.extend(_structure_boxes(plan)[4:])
    # floors and ceilings per room; doorway thresholds join the first room's floor
    floor_ids = {}
    for room in plan.rooms:
        x0, y0, x1, y1 = room.interior
        wet = room.kind in ("bathroom", "kitchen")
        floor_app = ctx.app(Material.TILE, "tile") if wet else ctx.app(Material.WOOD, "wood_floor")
        floor_ids[room.index] = (new_instance("floor", room.index), floor_app)
        builder.rect(2, 0.0, 1, x0, x1, y0, y1, *floor_ids[room.index])
        builder.rect(2, H, -1, x0, x1, y0, y1, new_instance("ceiling", room.index), ctx.app(Material.CEILING, "ceiling"))
    for door in plan.doorways:
        x0, y0, x1, y1 = door.rect
        builder.rect(2, 0.0, 1, x0, x1, y0, y1, *floor_ids[door.rooms[0]])
    # furniture
    for p in placed:
        _emit_item(builder, p.item, p.room, new_instance)

    vertices, triangles, face_instance, face_appearance = builder.arrays()
    boxes = np.array(builder.boxes, dtype=np.float64).reshape(-1, 6)
    cylinders = np.array(builder.cylinders, dtype=np.float64).reshape(-1, 5)
    footprint = np.array([[0.0, 0.0, 0.0], [W, D, H]])
    # drop faces nobody can see (under beds, behind pictures, between stacked parts): they would count
    # against completion in the metrics and cost ray-casting time
    keep = ~_hidden_faces(vertices, triangles, boxes, cylinders, footprint)
    triangles, face_instance, face_appearance = triangles[keep], face_instance[keep], face_appearance[keep]
    used = np.unique(triangles)
    remap = np.zeros(len(vertices), dtype=np.int32)
    remap[used] = np.arange(len(used), dtype=np.int32)
    vertices, triangles = vertices[used], remap[triangles]
    present = set(np.unique(face_instance).tolist())
    instances = [inst for inst in instances if inst.instance_id in present]
    appearance_material = np.array(ctx.materials, dtype=np.int16)
    scene = Scene(
        name=spec.name, vertices=vertices, triangles=triangles, face_instance=face_instance,
        face_material=appearance_material[face_appearance], instances=instances, rooms=plan.rooms,
        doorways=plan.doorways, seed=int(seed), texel_size=float(texel_size), face_appearance=face_appearance,
        appearance_color=np.array(ctx.colors, dtype=np.float32), appearance_material=appearance_material,
        appearance_seed=np.array(ctx.seeds, dtype=np.uint32), appearance_orient=np.array(ctx.orients, dtype=np.int8),
        solid_boxes=boxes, solid_cylinders=cylinders, footprint=footprint,
    )
    log.info("scene %s (seed %d): %.1f m^2, %d rooms, %d instances, %d faces", spec.name, seed, scene.floor_area,
             len(plan.rooms), len(instances), scene.n_faces)
    return scene


def _emit_item(builder: _MeshBuilder, item: _Item, room: int, new_instance) -> None:
    """Add an item's parts as one instance, then its children as their own instances."""
    if item.parts:
        inst = new_instance(item.category, room)
        for part in item.parts:
            if part[0] == "box":
                builder.box(part[1], part[2], inst, part[3])
            else:
                _, cx, cy, r, z0, z1, app = part
                builder.cylinder(cx, cy, r, z0, z1, inst, app, top=True, bottom=z0 > 1e-6)
    for child in item.children:
        _emit_item(builder, child, room, new_instance)


def box_room(width: float = 4.0, depth: float = 3.0, texel_size: float = DEFAULT_TEXEL_SIZE, seed: int = 0) -> Scene:
    """An empty single room [0, width] x [0, depth] x [0, WALL_HEIGHT] (metres): walls, floor and ceiling only."""
    if min(width, depth) <= 0:
        raise InputError(f"box_room needs a positive size, got {width} x {depth}")
    spec = SceneSpec("box_room", width * depth, ("living",), "an empty room", size=(width, depth), furnished=False)
    return generate_scene(spec, seed=seed, texel_size=texel_size)


def load_scene(name_or_path, seed: int = 0, texel_size: float = DEFAULT_TEXEL_SIZE, mesh_options=None, encode=None) -> Scene:
    """A built-in scene by name (``list_scenes()``) or a user's mesh by path (PLY/OBJ/GLB, see MeshScene).

    mesh_options: a ``SceneImportConfig`` (up axis, scale, layout, class similarity) for a mesh; None: its defaults.
    encode: the sentence encoder that maps class names to ScanNet200 by similarity (``class_map``); None skips it."""
    if isinstance(name_or_path, Scene):
        return name_or_path
    key = str(name_or_path)
    if key in SCENE_SPECS:
        return generate_scene(SCENE_SPECS[key], seed=seed, texel_size=texel_size)
    path = Path(key)
    if path.suffix.lower() in MESH_SUFFIXES or path.exists():
        if mesh_options is None:
            return MeshScene.from_file(path, encode=encode)
        return MeshScene.from_file(path, up_axis=mesh_options.up_axis, scale=mesh_options.scale,
                                   layout=mesh_options.layout, similarity=mesh_options.class_similarity, encode=encode)
    raise InputError(f"unknown scene '{key}': use one of {', '.join(list_scenes())} or a path to a "
                     f"{'/'.join(s.lstrip('.').upper() for s in MESH_SUFFIXES[:3])} mesh")
