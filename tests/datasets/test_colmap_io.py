"""COLMAP model export/import with pycolmap and nerfstudio transforms.json export."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from scanfleet.datasets.colmap_io import ColmapFrameSource, export_colmap, export_nerfstudio, read_colmap_points
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, c2w_from_colmap, opengl_to_opencv_c2w, viewpoint_to_pose


def make_frames() -> list[Frame]:
    """Two robots with their own cameras, textured images and known depth and poses."""
    rng = np.random.default_rng(3)
    cams = {0: Intrinsics.from_fov(40, 30, 90.0, 70.0), 1: Intrinsics(48, 32, 30.0, 31.0, 24.2, 15.9)}
    frames = []
    for r, intr in cams.items():
        for i in range(3):
            pose = viewpoint_to_pose(0.5 * i, 1.0 * r - 0.3, 1.0 + 0.1 * r, 0.7 * i - r, 0.2 - 0.1 * i)
            rgb = rng.integers(0, 255, (intr.height, intr.width, 3), dtype=np.uint8)
            depth = np.round(rng.uniform(0.3, 5.0, (intr.height, intr.width)), 3).astype(np.float32)
            depth[0, :3] = 0.0
            frames.append(Frame(r, 2_000_000_000 + i * 50_000_000 + r * 1_000_000, pose, intr, rgb, depth, frame_index=2 * i + r))
    return sorted(frames, key=lambda f: (f.time_ns, f.robot))


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_export_reads_back_with_pycolmap(tmp_path, binary):
    frames = make_frames()
    points = np.random.default_rng(0).uniform(-2, 2, (50, 3))
    colors = np.random.default_rng(1).integers(0, 255, (50, 3), dtype=np.uint8)
    model_dir = export_colmap(frames, tmp_path / "out", points=points, colors=colors, binary=binary)
    assert (model_dir / ("cameras.bin" if binary else "cameras.txt")).exists()
    rec = pycolmap.Reconstruction(str(model_dir))
    assert rec.num_images() == len(frames) and rec.num_cameras() == 2 and rec.num_points3D() == 50
    by_name = {im.name: im for im in rec.images.values()}
    for i, f in enumerate(frames):
        image = next(im for name, im in by_name.items() if f"_{f.time_ns}." in name)
        cam = rec.cameras[image.camera_id]
        assert cam.model.name == "PINHOLE"
        assert np.allclose(cam.params, [f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy])
        w2c = np.eye(4)
        w2c[:3, :] = image.cam_from_world().matrix()
        assert np.allclose(w2c @ f.pose, np.eye(4), atol=1e-9)  # world-to-camera
        # same pose through geometry's COLMAP converter (qvec in wxyz; pycolmap stores xyzw)
        x, y, z, w = image.cam_from_world().rotation.quat
        assert np.allclose(c2w_from_colmap(np.array([w, x, y, z]), image.cam_from_world().translation), f.pose, atol=1e-9)
        # the camera centre projects the way OpenCV does: a point 2 m ahead lands on the principal point
        ahead = f.pose[:3, :3] @ np.array([0, 0, 2.0]) + f.pose[:3, 3]
        assert np.allclose(image.project_point(ahead), [f.intrinsics.cx, f.intrinsics.cy], atol=1e-6)
    pts, cols = read_colmap_points(tmp_path / "out")
    assert np.allclose(np.sort(pts, axis=0), np.sort(points, axis=0)) and set(map(tuple, cols)) == set(map(tuple, colors))


def test_colmap_import_gives_the_frames_back(tmp_path):
    frames = make_frames()
    export_colmap(frames, tmp_path / "out")
    source = ColmapFrameSource(tmp_path / "out")
    read = list(source)
    assert len(source) == len(frames)
    assert [(f.robot, f.time_ns) for f in read] == [(f.robot, f.time_ns) for f in frames]
    for a, b in zip(read, frames):
        assert np.allclose(a.pose, b.pose, atol=1e-9) and a.intrinsics == b.intrinsics
        assert np.array_equal(a.rgb, b.rgb) and np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6
    assert [len(g) for g in source.grouped(frames_per_iteration=4)] == [4, 2]
    # the model folder itself works too
    assert len(list(ColmapFrameSource(tmp_path / "out" / "sparse" / "0"))) == len(frames)


def test_colmap_import_errors(tmp_path):
    with pytest.raises(InputError, match="no COLMAP model"):
        ColmapFrameSource(tmp_path)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="OPENCV", width=8, height=6, params=[5, 5, 4, 3, 0.1, 0, 0, 0], camera_id=1))
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1), pycolmap.Rigid3d())
    (tmp_path / "m").mkdir()
    (tmp_path / "images").mkdir()
    from PIL import Image

    Image.fromarray(np.zeros((6, 8, 3), np.uint8)).save(tmp_path / "images" / "a.png")
    rec.write_binary(str(tmp_path / "m"))
    with pytest.raises(InputError, match="undistort"):
        list(ColmapFrameSource(tmp_path / "m", images_dir=tmp_path / "images"))


def test_transforms_json_poses_match_after_the_opengl_convention_change(tmp_path):
    frames = make_frames()
    path = export_nerfstudio(frames, tmp_path / "ns", points=np.zeros((4, 3)))
    meta = json.loads(path.read_text())
    assert len(meta["frames"]) == len(frames) and meta["ply_file_path"] == "sparse_pc.ply"
    assert "fl_x" not in meta  # two different cameras: intrinsics per frame only
    for entry, f in zip(meta["frames"], frames):
        gl = np.array(entry["transform_matrix"])
        # OpenGL camera-to-world: same camera centre, y and z camera axes flipped
        assert np.allclose(gl[:3, 3], f.pose[:3, 3])
        assert np.allclose(gl[:3, 0], f.pose[:3, 0]) and np.allclose(gl[:3, 1], -f.pose[:3, 1]) and np.allclose(gl[:3, 2], -f.pose[:3, 2])
        assert np.allclose(opengl_to_opencv_c2w(gl), f.pose)
        k = f.intrinsics
        assert (entry["fl_x"], entry["fl_y"], entry["cx"], entry["cy"], entry["w"], entry["h"]) == (k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        assert (tmp_path / "ns" / entry["file_path"]).exists() and (tmp_path / "ns" / entry["depth_file_path"]).exists()
    one_camera = [f for f in frames if f.robot == 0]
    meta = json.loads(export_nerfstudio(one_camera, tmp_path / "ns1").read_text())
    assert meta["fl_x"] == one_camera[0].intrinsics.fx and meta["w"] == one_camera[0].intrinsics.width
