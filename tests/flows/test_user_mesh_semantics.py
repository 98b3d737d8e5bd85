"""The semantic half of the method (V6) on a user's labelled mesh: reconstruction instances and tasks appear.

The mesh is built here: an office room (inward-facing walls, floor, ceiling) with a desk, a monitor on it, a
chair and a cabinet, written as PLY with the `<stem>.labels.parquet` side file (face_index, instance_id,
category), the way a user brings a Replica-style labelled mesh. Issue 15 reported zero reconstruction
instances on such a mesh; the cause measured there: the simulated detector's objectness of an unoccluded,
fully seen object saturates above C_max (0.70-0.86 for the furniture of a bare box room after one
iteration), so by the paper's rule O_rec is empty; what is seen only partly (the monitor, seen edge-on
or against the desk) stays in [C_min, C_max] and gets reconstruction tasks.
"""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

ROOM = (5.0, 4.0, 2.6)
OBJECTS = [((1.0, 1.0, 0.0), (2.2, 1.8, 0.75), "desk"), ((3.5, 0.3, 0.0), (4.5, 0.8, 1.8), "cabinet"),
           ((1.4, 2.2, 0.0), (1.9, 2.7, 0.9), "chair"), ((1.3, 1.1, 0.75), (1.8, 1.16, 1.1), "monitor")]


def _box(lo, hi, inward=False):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_box(*np.subtract(hi, lo))
    mesh.translate(lo)
    triangles = np.asarray(mesh.triangles)
    return np.asarray(mesh.vertices), triangles[:, ::-1] if inward else triangles


def write_office(path):
    """A labelled office mesh at path (PLY) and its side file; returns the side file's path."""
    import open3d as o3d

    vertices, triangles, labels = [], [], []
    v, t = _box((0.0, 0.0, 0.0), ROOM, inward=True)
    normals = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    for n in normals:  # floor 1, ceiling 2, one wall instance per side (3..6)
        side = int(np.argmax(np.abs(n[:2])))
        labels.append((1, "floor") if n[2] > 0.5 else (2, "ceiling") if n[2] < -0.5 else (3 + 2 * side + int(n[side] > 0), "wall"))
    vertices.append(v)
    triangles.append(t)
    offset = len(v)
    for k, (lo, hi, category) in enumerate(OBJECTS):
        v, t = _box(lo, hi)
        vertices.append(v)
        triangles.append(t + offset)
        labels += [(10 + k, category)] * len(t)
        offset += len(v)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.concatenate(vertices)),
                                     o3d.utility.Vector3iVector(np.concatenate(triangles).astype(np.int32)))
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    side = path.with_name(path.stem + ".labels.parquet")
    pq.write_table(pa.table({"face_index": np.arange(len(labels), dtype=np.int64),
                             "instance_id": np.array([i for i, _ in labels], np.int32),
                             "category": [c for _, c in labels]}), side)
    return side


def test_v6_on_a_labelled_user_mesh_makes_reconstruction_instances_and_tasks(tmp_path):
    from scanfleet.configure import build_config
    from scanfleet.inspect import load_run, robot_activity
    from scanfleet.run.pipeline import run_reconstruction

    mesh = tmp_path / "office.ply"
    write_office(mesh)
    cfg = build_config("smoke", overrides={"variant": "V6", "scene": str(mesh)})
    summary = run_reconstruction(cfg, tmp_path / "runs", progress=False)
    assert summary.metrics["instances"] >= len(OBJECTS) and summary.metrics["label_accuracy"] > 0.8
    run = load_run(out_dir=tmp_path / "runs")
    rec_instances = sum(run.frame("segment_rec_instances", it).shape[0] for it in run.iterations())
    rec_tasks = sum(int((run.frame("tasks", it)["kind"] == "reconstruction").sum()) for it in run.iterations())
    assert rec_instances >= 1 and rec_tasks >= 1
    activity = robot_activity(run)
    assert activity.groupby("iteration")["rec_tasks_generated"].first().sum() == rec_tasks  # a fleet column
    assert (run.run_dir / "final" / "robot_activity.png").is_file()
    # the robots moved under the limits of the one motion model
    assert 0 < summary.metrics["mean_speed"] <= cfg.robot.v_max
    assert summary.metrics["max_acceleration"] <= cfg.robot.a_max * 1.05
