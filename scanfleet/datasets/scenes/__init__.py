"""Scenes: seedable procedural multi-room interiors and user meshes, with instances and textures.

A scene is a triangle mesh in the world frame (right-handed, z up, metres; see
``scanfleet.geometry``) with, per face, an instance id (int32, >= 1; 0 means "no
instance") and a material id, a table of instances with ScanNet200 categories,
a deterministic albedo ``color_at(points, face_ids)`` and geometric helpers for
free space, start poses and surface sampling.

Procedural scenes (``load_scene("studio" | "apartment" | "house" | "tiny")``):

- Floor plan: a rectangular footprint split recursively (a binary treemap
  weighted by room kind) into axis-aligned rooms. Every split is an interior wall
  of ``WALL_THICKNESS`` centred on the split line with one doorway
  (``DOOR_WIDTH`` x ``DOOR_HEIGHT``), so the doors form a spanning tree and every
  room is reachable. Exterior walls are inward-facing quads on the footprint
  boundary. Floor and ceiling are one instance each per room.
- Furniture: ScanNet200 categories built from boxes and vertical cylinders,
  placed against walls or in room centres, never in front of a doorway; after
  placement a robot of radius ``ROBOT_RADIUS`` must reach every room (items are
  dropped until it can).
- Texture: a procedural albedo per material (plaster, wallpaper, wood planks,
  tiles, fabric, paint, brushed metal, ceramic, foliage, screen, art, rug)
  sampled on a world-aligned grid of ``texel_size`` metres. Faces are tessellated
  on that grid, so each triangle covers one texel and carries one albedo
  (``face_albedo``): the renderer looks colours up per triangle, and the
  exported PLY carries them as vertex colours.
- Hidden faces are left out: wall tops and ends are never built, and every
  triangle lying wholly inside one solid part or outside the building (floor under
  a wardrobe, wall behind a picture, a mattress's underside) is dropped. That cut
  the apartment's surface by a quarter, to about 2.5 % hidden area left (mostly
  where two parts together cover a face), so ``sample_surface_points`` samples
  what a camera can see and completion metrics are not biased by hidden surface.

User meshes: ``MeshScene.from_file(path, labels=None)`` (PLY/OBJ/GLB via Open3D),
see its docstring for the label side file.

Modules: ``scene`` (Scene, rooms, instances), ``labels`` (ScanNet200), ``textures`` (materials and the
procedural albedo), ``mesh_building`` (tessellated boxes and cylinders, hidden faces, free cells),
``floor_plans``, ``furniture``, ``generation`` (assembling a procedural scene, ``load_scene``) and
``user_meshes`` (MeshScene). Everything public is re-exported here.
"""

from scanfleet.datasets.scenes.floor_plans import SCENE_SPECS, SceneSpec, list_scenes
from scanfleet.datasets.scenes.furniture import FILLER_AREA
from scanfleet.datasets.scenes.generation import box_room, generate_scene, load_scene
from scanfleet.datasets.scenes.labels import LABELS_FILE, class_id_of, labels_path, scannet200_labels
from scanfleet.datasets.scenes.scene import (
    DEFAULT_TEXEL_SIZE,
    DOOR_HEIGHT,
    DOOR_WIDTH,
    MIN_ROOM_SIDE,
    ROBOT_HEIGHT,
    ROBOT_RADIUS,
    WALL_HEIGHT,
    WALL_THICKNESS,
    Doorway,
    InstanceInfo,
    Room,
    Scene,
    label_sidecar,
)
from scanfleet.datasets.scenes.textures import Material
from scanfleet.datasets.scenes.user_meshes import MESH_SUFFIXES, MeshScene

__all__ = [
    "DEFAULT_TEXEL_SIZE", "DOOR_HEIGHT", "DOOR_WIDTH", "FILLER_AREA", "LABELS_FILE", "MESH_SUFFIXES", "MIN_ROOM_SIDE",
    "ROBOT_HEIGHT", "ROBOT_RADIUS", "SCENE_SPECS", "WALL_HEIGHT", "WALL_THICKNESS", "Doorway", "InstanceInfo",
    "Material", "MeshScene", "Room", "Scene", "SceneSpec", "box_room", "class_id_of", "generate_scene",
    "label_sidecar", "labels_path", "list_scenes", "load_scene", "scannet200_labels",
]
