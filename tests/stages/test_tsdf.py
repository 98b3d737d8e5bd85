import numpy as np

from scanfleet.config import TsdfConfig
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, viewpoint_to_pose
from scanfleet.stages.tsdf import TsdfMap, mesh_to_tables, tables_to_mesh, update_tsdf


def _frames():
    intr = Intrinsics.from_fov(48, 32, 90, 60)
    frames = []
    for k in range(4):
        depth = np.full((32, 48), 2.0 + 0.2 * k, np.float32)
        rgb = np.full((32, 48, 3), [200, 60, 20], np.uint8)
        frames.append(Frame(0, k, viewpoint_to_pose(0, 0.3 * k, 1, 0.2 * k, 0), intr, rgb, depth, frame_index=k))
    return frames


def test_plane_mesh_lies_at_the_measured_depth():
    m = update_tsdf(TsdfMap(TsdfConfig(voxel_size=0.05, block_count=500)), _frames()[:1])
    v = np.asarray(m.extract_mesh().vertices)
    assert len(v) > 100 and abs(v[:, 0].mean() - 2.0) < 0.03
    assert np.allclose(np.asarray(m.extract_mesh().vertex_colors).mean(axis=0), np.array([200, 60, 20]) / 255, atol=0.02)


def test_a_surface_seen_in_one_frame_is_meshed_and_min_weight_counts_frames():
    """Open3D meshes voxels with weight > threshold: a surface one frame saw (weight 1) must still be meshed."""
    once = update_tsdf(TsdfMap(TsdfConfig(voxel_size=0.05, block_count=500)), _frames()[:1])
    v = np.asarray(once.extract_mesh().vertices)
    assert len(v) > 100 and abs(v[:, 0].mean() - 2.0) < 0.03
    assert len(once.surface_points()) == len(v)
    strict = update_tsdf(TsdfMap(TsdfConfig(voxel_size=0.05, block_count=500, min_weight=2)), _frames()[:1])
    assert len(strict.extract_mesh().vertices) == 0
    twice = update_tsdf(TsdfMap(TsdfConfig(voxel_size=0.05, block_count=500, min_weight=2)), _frames()[:1] * 2)
    assert len(twice.extract_mesh().vertices) == len(v)


def test_a_run_stored_with_weight_threshold_reads_back_with_the_same_voxels():
    from scanfleet.configure import build_config, stored_config

    data = build_config("smoke").to_dict()
    del data["tsdf"]["min_weight"]
    data["tsdf"]["weight_threshold"] = 1.0  # the old default: Open3D's weight > 1, i.e. two frames at least
    assert stored_config(data).tsdf.min_weight == 2
    data["tsdf"]["weight_threshold"] = 0.0
    assert stored_config(data).tsdf.min_weight == 1


def test_deltas_rebuild_the_full_map():
    m = TsdfMap(TsdfConfig(voxel_size=0.05, block_count=500))
    deltas = []
    for frame in _frames():
        update_tsdf(m, [frame])
        deltas.append(m.to_table(only_touched=True))
    rebuilt = TsdfMap.from_tables(deltas, m.cfg)
    assert rebuilt.to_table().equals(m.to_table())
    assert len(rebuilt.extract_mesh().vertices) == len(m.extract_mesh().vertices)


def test_mesh_tables_round_trip():
    m = update_tsdf(TsdfMap(TsdfConfig(voxel_size=0.05, block_count=500)), _frames())
    mesh = m.extract_mesh()
    back = tables_to_mesh(*mesh_to_tables(mesh))
    assert np.allclose(np.asarray(back.vertices), np.asarray(mesh.vertices), atol=1e-6)
    assert np.array_equal(np.asarray(back.triangles), np.asarray(mesh.triangles))


def test_empty_depth_is_skipped(caplog):
    frame = _frames()[0]
    frame.depth[:] = 0
    m = update_tsdf(TsdfMap(TsdfConfig(voxel_size=0.05, block_count=500)), [frame])
    assert m.frames_integrated == 0 and "no valid depth" in caplog.text
    assert m.to_table().num_rows == 0 and len(m.extract_mesh().vertices) == 0
