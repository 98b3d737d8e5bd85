"""The CLI's operations that run in this process without Prefect: an inline run, a re-run, recording, exports, scenes.

The face (`scanfleet.cli`) talks to these functions, to the Prefect flows beside them and to the reading API
(`scanfleet.inspect`), never to the wiring, the stages or the store directly. Prefect is not imported here.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pyarrow.parquet as pq

from scanfleet.config import RunConfig, SceneImportConfig
from scanfleet.configure import build_config
from scanfleet.datasets.bag_writer import write_bag
from scanfleet.datasets.colmap_io import export_colmap, export_nerfstudio
from scanfleet.datasets.scenes import list_scenes, load_scene
from scanfleet.datasets.scenes.check import check_scene
from scanfleet.errors import ConfigError, InputError, StoreError
from scanfleet.frames import Frame
from scanfleet.inspect import Run
from scanfleet.plots import save_scene_check
from scanfleet.run import dag
from scanfleet.run.captures import scripted_capture
from scanfleet.run.pipeline import default_run_id, resume_config, run_reconstruction
from scanfleet.run.rerun import rerun
from scanfleet.stages.tsdf import tables_to_mesh
from scanfleet.stages.vocabulary import embed_texts
from scanfleet.viewer import make_viewer

__all__ = ["default_run_id", "resume_config", "rerun", "run_inline", "run_frames", "capture_frames", "record_bag",
           "export_run", "scene_summaries", "export_scene", "check_scene_file", "describe_dag"]


def run_inline(config: RunConfig, out_dir: str | Path, run_id: str | None = None, resume: bool = False,
               viewer: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run (or resume) a reconstruction in this process (`viewer`: make_viewer's options); the run summary as a dict."""
    observer = make_viewer(**viewer) if viewer else None
    try:
        summary = run_reconstruction(config, out_dir, run_id, resume=resume, observer=observer)
    finally:
        if observer is not None:
            observer.close()
    return {**summary.__dict__, "run_dir": str(summary.run_dir)}


def run_frames(out_dir: str | Path, run_id: str) -> list[Frame]:
    """Every frame a stored run ingested, in iteration order."""
    run = Run(out_dir, run_id)
    return [f for it in run.iterations() if "ingest" in run.stages(it) for f in run.frames(it, "ingest")]


def capture_frames(config: RunConfig) -> list[Frame]:
    """The frames of the scripted capture (sweep or trajectory) a config describes, rendered by the simulator."""
    capture = scripted_capture(config)
    frames: list[Frame] = []
    for it in range(len(capture.batches)):
        frames += capture.frames(it, capture.views(it), len(frames))
    return frames


def record_bag(frames: list[Frame], dest: str | Path, fmt: str, color_encoding: str, depth_encoding: str) -> Path:
    """Write frames as a ROS bag (ROS1 .bag or a ROS2 folder) with the topics `replay` reads; the path written."""
    if not frames:
        raise InputError("no frames to record")
    return write_bag(frames, dest, fmt, color_encoding=color_encoding, depth_encoding=depth_encoding)


def export_run(out_dir: str | Path, run_id: str, dest: str | Path | None = None, colmap: bool = False,
               nerfstudio: bool = False) -> list[str]:
    """Write a finished run's TSDF mesh as PLY, its 3DGS map and test views, and COLMAP / nerfstudio exports; what was written."""
    run = Run(out_dir, run_id)
    final = run.store.final_dir
    if "mesh_vertices" not in run.final_tables():
        raise StoreError(f"run {run_id} has no final mesh yet; finish it with `scanfleet run --resume {run_id}`")
    mesh = tables_to_mesh(run.final_table("mesh_vertices"), run.final_table("mesh_triangles"))
    dest = Path(dest) if dest else run.run_dir / "export"
    dest.mkdir(parents=True, exist_ok=True)
    o3d.io.write_triangle_mesh(str(dest / "tsdf_mesh.ply"), mesh)
    lines = [f"wrote {dest / 'tsdf_mesh.ply'} ({len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles)"]
    if (final / "gaussians.ply").is_file():
        shutil.copyfile(final / "gaussians.ply", dest / "gaussians.ply")
        lines.append(f"wrote {dest / 'gaussians.ply'} (standard 3DGS layout: SuperSplat and other viewers open it)")
        if (final / "test_views").is_dir():
            shutil.copytree(final / "test_views", dest / "test_views", dirs_exist_ok=True)
            lines.append(f"wrote rendered | ground-truth test views to {dest / 'test_views'}")
    if colmap or nerfstudio:
        frames = run_frames(out_dir, run_id)
        points = np.asarray(mesh.vertices)
        colors = (np.asarray(mesh.vertex_colors) * 255).round().astype(np.uint8) if mesh.has_vertex_colors() else None
        if colmap:
            export_colmap(frames, dest / "colmap", points=points, colors=colors)
            lines.append(f"wrote a COLMAP model of {len(frames)} images to {dest / 'colmap'}")
        if nerfstudio:
            export_nerfstudio(frames, dest / "nerfstudio", points=points, colors=colors)
            lines.append(f"wrote {dest / 'nerfstudio' / 'transforms.json'}")
    return lines


def scene_summaries(seed: int = 0) -> list[str]:
    """One line per built-in scene: name, floor area, rooms, instances."""
    lines = []
    for name in list_scenes():
        scene = load_scene(name, seed=seed)
        lines.append(f"{name:10s} {scene.floor_area:6.1f} m^2  {len(scene.rooms):2d} rooms  "
                     f"{scene.instances_table().num_rows:3d} instances")
    return lines


def export_scene(name: str, out: str | Path, seed: int = 0) -> list[Path]:
    """Write a scene's ground-truth mesh (PLY), instance table (Parquet), observable ground-truth mesh (PLY, the faces
    the default robot and sensor can see) and its top-down picture of what is culled; the four paths."""
    from scanfleet.evaluation.observable import ObservableSettings, export_observable

    scene = load_scene(name, seed=seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mesh_path, table_path = out / f"{scene.name}_gt.ply", out / f"{scene.name}_instances.parquet"
    scene.export_mesh(mesh_path)
    pq.write_table(scene.instances_table(), table_path)
    observable_mesh, picture = export_observable(scene, out, ObservableSettings.from_config(build_config("default")))
    return [mesh_path, table_path, observable_mesh, picture]


def check_scene_file(mesh: str, up_axis: str = "auto", scale: float = 1.0, layout: str = "auto",
                     picture: str | Path | None = None) -> tuple[list[str], Path, bool]:
    """`scanfleet scenes check`: the report's lines, the top-down picture written, and whether a robot can stand anywhere."""
    options = SceneImportConfig(up_axis=up_axis, scale=scale, layout=layout)
    try:
        options.validate()
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("scene_import.", "--").replace("up_axis", "up-axis")) from None
    scene = load_scene(mesh, mesh_options=options, encode=embed_texts)
    report = check_scene(scene)
    path = save_scene_check(scene, report, Path(picture) if picture else Path(f"{scene.name}_check.png"))
    return report.lines(), path, report.usable


def describe_dag(fmt: str = "text", png: str | Path | None = None) -> str:
    """The iteration DAG as text, graphviz DOT or Mermaid (`fmt`); with `png`, also drawn to that file."""
    renderers = {"text": dag.render_text, "dot": dag.render_dot, "mermaid": dag.render_mermaid}
    if fmt not in renderers:
        raise InputError(f"unknown DAG format {fmt!r}; choose one of {', '.join(renderers)}")
    if png is not None:
        dag.save_png(png)
    return renderers[fmt]()
