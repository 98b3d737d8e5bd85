"""COLMAP model export/import (pycolmap) and nerfstudio transforms.json export.

Layout written by `export_colmap` (the one COLMAP, nerfstudio and most 3DGS trainers read):

    out/images/r<robot>_<index>_<time_ns>.png   RGB
    out/depths/r<robot>_<index>_<time_ns>.png   depth, 16-bit millimetres (0 = invalid)
    out/sparse/0/{cameras,images,points3D,rigs,frames}.{bin,txt}

Conventions: COLMAP images hold world-to-camera poses (OpenCV camera axes); nerfstudio's
transforms.json holds OpenGL camera-to-world poses (x right, y up, z backward):
transform_matrix = pose_c2w @ diag(1, -1, -1, 1) (`geometry.opencv_to_opengl_c2w`). The world
frame is scanfleet's (z up), unchanged: no axis permutation is applied (applied_transform is the
identity). Principal points: COLMAP, nerfstudio and scanfleet all put pixel centres at +0.5, so
cx, cy are written as they are.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from scanfleet.datasets.bags import group_frames
from scanfleet.errors import InputError
from scanfleet.frames import DEPTH_SCALE, Frame, encode_depth_png
from scanfleet.geometry import Intrinsics, invert_pose, opencv_to_opengl_c2w

log = logging.getLogger(__name__)

IMAGES_DIR = "images"
DEPTHS_DIR = "depths"
MODEL_DIR = "sparse/0"
_NAME_RE = re.compile(r"^r(?P<robot>\d+)_(?P<index>\d+)_(?P<time>\d+)\.\w+$")


def frame_image_name(frame: Frame, index: int) -> str:
    """File name of a frame's images: r<robot>_<index>_<time_ns>.png (robot and time are read back on import)."""
    idx = frame.frame_index if frame.frame_index >= 0 else index
    return f"r{frame.robot}_{idx:06d}_{int(frame.time_ns)}.png"


def _write_frame_images(frame: Frame, name: str, out: Path) -> None:
    Image.fromarray(np.ascontiguousarray(frame.rgb, dtype=np.uint8)).save(out / IMAGES_DIR / name, compress_level=1)
    (out / DEPTHS_DIR / name).write_bytes(encode_depth_png(frame.depth))


def export_colmap(
    frames: Iterable[Frame],
    out_dir: str | Path,
    *,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    binary: bool = True,
    write_images: bool = True,
    max_points: int = 1_000_000,
) -> Path:
    """Write frames as a COLMAP model (PINHOLE cameras, world-to-camera images, points3D) plus images/ and depths/.

    points (N, 3) metres in the world and colors (N, 3) uint8 (default grey) become points3D
    without tracks (a TSDF's surface points serve 3DGS initialisation). Returns the model folder.
    """
    import pycolmap

    frames = list(frames)
    if not frames:
        raise InputError("export_colmap got no frames; pass at least one Frame")
    out = Path(out_dir)
    model_dir = out / MODEL_DIR
    model_dir.mkdir(parents=True, exist_ok=True)
    if write_images:
        (out / IMAGES_DIR).mkdir(exist_ok=True)
        (out / DEPTHS_DIR).mkdir(exist_ok=True)
    rec = pycolmap.Reconstruction()
    camera_ids: dict[Intrinsics, int] = {}
    for i, frame in enumerate(frames):
        intr = frame.intrinsics
        cam_id = camera_ids.get(intr)
        if cam_id is None:
            cam_id = camera_ids[intr] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                model="PINHOLE", width=int(intr.width), height=int(intr.height),
                params=[intr.fx, intr.fy, intr.cx, intr.cy], camera_id=cam_id))
        name = frame_image_name(frame, i)
        w2c = invert_pose(np.asarray(frame.pose, dtype=np.float64))
        image = pycolmap.Image(name=name, camera_id=cam_id, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(w2c[:3, :]))
        if write_images:
            _write_frame_images(frame, name, out)
    if points is not None:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cols = np.full((len(pts), 3), 128, np.uint8) if colors is None else np.asarray(colors).reshape(-1, 3)
        if cols.dtype != np.uint8 and len(cols):
            cols = np.clip(np.round(cols * 255 if cols.max() <= 1.0 else cols), 0, 255).astype(np.uint8)
        if len(cols) != len(pts):
            raise InputError(f"export_colmap: {len(pts)} points but {len(cols)} colours; pass one colour per point")
        keep = np.all(np.isfinite(pts), axis=1)
        pts, cols = pts[keep], cols[keep]
        if len(pts) > max_points:
            log.warning("export_colmap: %d points subsampled to max_points=%d", len(pts), max_points)
            sel = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
            pts, cols = pts[np.sort(sel)], cols[np.sort(sel)]
        track = pycolmap.Track()
        for p, c in zip(pts, cols):
            rec.add_point3D(p, track, c)
    if binary:
        rec.write_binary(str(model_dir))
    else:
        rec.write_text(str(model_dir))
    log.info("COLMAP model: %d cameras, %d images, %d points -> %s", rec.num_cameras(), rec.num_images(), rec.num_points3D(), model_dir)
    return model_dir


def _find_model_dir(path: Path) -> Path:
    for candidate in (path, path / MODEL_DIR, path / "sparse"):
        if any((candidate / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
            return candidate
    raise InputError(f"no COLMAP model in {path} (looked for cameras.bin/.txt in it, in sparse/0 and in sparse); "
                     "pass the model folder or the folder that holds sparse/0")


class ColmapFrameSource:
    """Frames of a COLMAP model: poses and intrinsics from the model, RGB from images/, depth from depths/ (16-bit mm)."""

    def __init__(self, path: str | Path, *, images_dir: str | Path | None = None, depths_dir: str | Path | None = None) -> None:
        """Open a model (its folder, or the folder holding sparse/0); images and depths default to siblings of sparse/."""
        import pycolmap

        self.model_dir = _find_model_dir(Path(path))
        root = self.model_dir.parent.parent if self.model_dir.parent.name == "sparse" else (
            self.model_dir.parent if self.model_dir.name == "sparse" else self.model_dir)
        self.images_dir = Path(images_dir) if images_dir else root / IMAGES_DIR
        self.depths_dir = Path(depths_dir) if depths_dir else root / DEPTHS_DIR
        try:
            self.reconstruction = pycolmap.Reconstruction(str(self.model_dir))
        except Exception as err:
            raise InputError(f"COLMAP model {self.model_dir} could not be read ({err}); re-export it") from None
        if not self.images_dir.is_dir():
            raise InputError(f"images folder {self.images_dir} does not exist; pass images_dir=")
        self._warned_depth = False

    def _intrinsics(self, camera) -> Intrinsics:
        name = camera.model.name
        p = np.asarray(camera.params, dtype=np.float64)
        if name == "PINHOLE":
            fx, fy, cx, cy = p[:4]
        elif name == "SIMPLE_PINHOLE":
            fx = fy = p[0]
            cx, cy = p[1:3]
        else:
            raise InputError(f"COLMAP camera model {name} has distortion; undistort the model first "
                             "(`colmap image_undistorter`) to get PINHOLE cameras")
        return Intrinsics(int(camera.width), int(camera.height), float(fx), float(fy), float(cx), float(cy))

    def _entries(self) -> list[tuple[int, int, int]]:
        """(time_ns, robot, image_id) sorted by time; names not written by export_colmap get robot 0 and time = image order."""
        entries = []
        for order, (image_id, image) in enumerate(sorted(self.reconstruction.images.items())):
            m = _NAME_RE.match(Path(image.name).name)
            entries.append((int(m["time"]), int(m["robot"]), image_id) if m else (order, 0, image_id))
        return sorted(entries)

    def __len__(self) -> int:
        return self.reconstruction.num_images()

    def __iter__(self) -> Iterator[Frame]:
        """Frames in time order (robot and time parsed from export_colmap's file names)."""
        for index, (time_ns, robot, image_id) in enumerate(self._entries()):
            image = self.reconstruction.images[image_id]
            if not image.has_pose:
                log.warning("COLMAP image %s has no pose; skipped", image.name)
                continue
            intr = self._intrinsics(self.reconstruction.cameras[image.camera_id])
            w2c = np.eye(4)
            w2c[:3, :] = image.cam_from_world().matrix()
            rgb_path = self.images_dir / image.name
            if not rgb_path.exists():
                raise InputError(f"image {rgb_path} of the COLMAP model is missing; pass the right images_dir=")
            rgb = np.asarray(Image.open(rgb_path).convert("RGB"))
            depth_path = self.depths_dir / image.name
            if depth_path.exists():
                depth = np.asarray(Image.open(depth_path)).astype(np.float32) / DEPTH_SCALE
            else:
                if not self._warned_depth:
                    log.warning("no depth image %s; frames of this model get depth 0 (invalid)", depth_path)
                    self._warned_depth = True
                depth = np.zeros(rgb.shape[:2], np.float32)
            if rgb.shape[:2] != (intr.height, intr.width) or depth.shape != rgb.shape[:2]:
                raise InputError(f"image {image.name}: rgb {rgb.shape[:2]} / depth {depth.shape} do not match camera {intr.width}x{intr.height}")
            yield Frame(robot=robot, time_ns=time_ns, pose=invert_pose(w2c), intrinsics=intr, rgb=rgb, depth=depth, frame_index=index)

    def grouped(self, iteration_seconds: float | None = None, frames_per_iteration: int | None = None) -> Iterator[list[Frame]]:
        """Frames grouped into iterations in time order (see bags.group_frames)."""
        return group_frames(self, iteration_seconds=iteration_seconds, frames_per_iteration=frames_per_iteration)


def read_colmap_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """points3D of a COLMAP model: (N, 3) float64 positions and (N, 3) uint8 colours."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(_find_model_dir(Path(path))))
    if rec.num_points3D() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    items = sorted(rec.points3D.items())
    return np.array([p.xyz for _, p in items]), np.array([p.color for _, p in items], dtype=np.uint8)


def write_ply_points(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY of points (N, 3) with uchar colours (nerfstudio's ply_file_path)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    cols = np.full((len(pts), 3), 128, np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    path = Path(path)
    path.write_bytes(header.encode() + rec.tobytes())
    return path


def export_nerfstudio(
    frames: Iterable[Frame],
    out_dir: str | Path,
    *,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    write_images: bool = True,
) -> Path:
    """Write nerfstudio's transforms.json (OpenGL camera-to-world, per-frame fl_x fl_y cx cy w h) plus images/ and depths/.

    file_path and depth_file_path are relative to out_dir (depth: 16-bit millimetres, nerfstudio's
    default depth_unit_scale_factor 1e-3). With points, a sparse_pc.ply is written and referenced
    as ply_file_path. Returns the path of transforms.json.
    """
    frames = list(frames)
    if not frames:
        raise InputError("export_nerfstudio got no frames; pass at least one Frame")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if write_images:
        (out / IMAGES_DIR).mkdir(exist_ok=True)
        (out / DEPTHS_DIR).mkdir(exist_ok=True)
    entries = []
    for i, frame in enumerate(frames):
        name = frame_image_name(frame, i)
        if write_images:
            _write_frame_images(frame, name, out)
        k = frame.intrinsics
        entries.append({
            "file_path": f"{IMAGES_DIR}/{name}",
            "depth_file_path": f"{DEPTHS_DIR}/{name}",
            "transform_matrix": opencv_to_opengl_c2w(np.asarray(frame.pose, dtype=np.float64)).tolist(),
            "fl_x": float(k.fx), "fl_y": float(k.fy), "cx": float(k.cx), "cy": float(k.cy), "w": int(k.width), "h": int(k.height),
            "robot": int(frame.robot), "time_ns": int(frame.time_ns),
        })
    meta: dict = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
                  "applied_transform": np.eye(4)[:3].tolist()}
    first = frames[0].intrinsics
    if all(f.intrinsics == first for f in frames):
        meta.update({"fl_x": first.fx, "fl_y": first.fy, "cx": first.cx, "cy": first.cy, "w": first.width, "h": first.height})
    if points is not None:
        write_ply_points(out / "sparse_pc.ply", points, colors)
        meta["ply_file_path"] = "sparse_pc.ply"
    meta["frames"] = entries
    path = out / "transforms.json"
    path.write_text(json.dumps(meta, indent=2))
    log.info("nerfstudio transforms.json: %d frames -> %s", len(entries), path)
    return path
