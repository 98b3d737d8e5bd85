"""Exact surface metrics on analytic cases: a mesh against itself, a shifted plane, half the area gone, a point cloud."""

import numpy as np
import open3d as o3d
import pytest

from scanfleet.errors import InputError
from scanfleet.metrics import Surface, metrics_dict, metrics_table, surface_metrics


def _grid_plane(x0: float, x1: float, y0: float, y1: float, z: float = 0.0, n: int = 8) -> o3d.geometry.TriangleMesh:
    """A flat rectangle at height z split into 2 n^2 triangles (normals up)."""
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    triangles = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))


def _metrics(rec, gt, density=20_000.0):
    return metrics_dict(metrics_table(surface_metrics(rec, gt, density, 0.05, seed=3)))


def test_a_mesh_against_itself_is_exact():
    mesh = _grid_plane(0, 1, 0, 1) + _grid_plane(0, 1, 0, 1, z=1.0)
    m = _metrics(mesh, mesh)
    assert m["accuracy_cm"] < 0.05 and m["completion_cm"] < 0.05
    assert m["accuracy_median_cm"] < 0.05 and m["completion_median_cm"] < 0.05
    assert m["recall"] == 1.0 and m["precision"] == 1.0
    assert m["samples_per_m2"] == 20_000.0 and m["gt_area_m2"] == pytest.approx(2.0)


def test_a_plane_shifted_by_one_cm_is_one_cm_away():
    gt = _grid_plane(0, 2, 0, 1)
    shifted = _grid_plane(0, 2, 0, 1, z=0.01)
    m = _metrics(shifted, gt)
    assert m["accuracy_cm"] == pytest.approx(1.0, abs=0.02)
    assert m["completion_cm"] == pytest.approx(1.0, abs=0.02)
    assert m["accuracy_median_cm"] == pytest.approx(1.0, abs=0.02)
    assert m["recall"] == 1.0


def test_half_the_area_removed_halves_recall():
    far_apart = _grid_plane(0, 1, 0, 1) + _grid_plane(0, 1, 3, 4)  # two squares 2 m apart: no recall across the gap
    half = _grid_plane(0, 1, 0, 1)
    m = _metrics(half, far_apart)
    assert m["recall"] == pytest.approx(0.50, abs=0.01)
    assert m["precision"] == 1.0 and m["accuracy_cm"] < 0.05
    assert m["completion_cm"] == pytest.approx(0.5 * 250, abs=3)  # the far square is 2-3 m (2.5 m on average) away


def test_a_point_cloud_reconstruction_works():
    gt = _grid_plane(0, 1, 0, 1)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(gt.sample_points_uniformly(40_000).points)
                                                               + [0, 0, 0.01]))
    m = _metrics(cloud, gt)
    assert m["accuracy_cm"] == pytest.approx(1.0, abs=0.02)  # exact: to the ground truth's triangles
    assert m["recall"] == 1.0  # nearest points are ~0.5 cm apart, well inside 5 cm
    assert _metrics(np.asarray(cloud.points), gt)["accuracy_cm"] == pytest.approx(m["accuracy_cm"])


def test_an_empty_reconstruction_gives_nan_and_zero_recall():
    m = _metrics(o3d.geometry.TriangleMesh(), _grid_plane(0, 1, 0, 1))
    assert np.isnan(m["accuracy_cm"]) and m["recall"] == 0.0


def test_bad_inputs_say_what_is_wrong():
    with pytest.raises(InputError, match="triangle mesh"):
        surface_metrics(_grid_plane(0, 1, 0, 1), np.zeros((10, 3)), 100.0)
    with pytest.raises(InputError, match="shape"):
        Surface.of(np.zeros((4, 2)))
