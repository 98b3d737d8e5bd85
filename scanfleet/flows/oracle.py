"""Oracle ceiling per scene: the metrics an exhaustive capture reaches with the same sensor and map settings.

The exhaustive capture stands at stations on the reachable floor (as the observable ground truth's, one per
`metrics.oracle_station_spacing` square, 1 m by default) and looks around: `ORACLE_YAWS` yaws x three pitches (the robot's lowest,
middle and highest), noise as configured. It runs through the ordinary pipeline as a scripted trajectory of one
robot (`capture.source='trajectory'`, the budget lifted to every pose), so its TSDF, 3DGS and metrics are made
exactly as a method's are, in updates of `ORACLE_VIEWS_PER_ITERATION` views (or the runs' cadence, where larger), and
its final 3DGS refinement trains as many steps per frame as a run's (`oracle_refine_steps`).
Its metrics are stored beside the observable ground truth (`oracle-<scene>-<key>.json`, keyed on the mesh and
`ceiling_settings`); the bench tables divide each method's
recall and PSNR by them. A bench with a results folder also keeps each ceiling there
(`<results>/<scene>/ORACLE/oracle-<scene>-<key>.json`, committed like the cells), so a ceiling computed on a larger
machine reaches the tables made on any other.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from scanfleet.evaluation.observable import ObservableSettings, cache_dir, mesh_digest, reachable_stations

log = logging.getLogger(__name__)

ORACLE_YAWS = 8
"""Yaws per station: 45 degrees apart, each seen twice by a 90 degree camera."""
CEILING_METRICS = ("recall_observable", "accuracy_observable_cm", "completion_observable_cm", "psnr_db",
                   "psnr_observable_db", "views")
ORACLE_VIEWS_PER_ITERATION = 50
"""Views per update of the exhaustive capture. Larger updates than a run's make fewer iterations (cheaper) and, measured
on studio seed 0 (864 views), a higher held-out PSNR: 28.98 dB with 50 views per update against 28.29 with the
default run's 10, though the smaller updates train more Adam steps per view (6.0 against 2.8); recall 0.986 with both."""
SECTIONS = ("sensor", "robot", "tsdf", "occupancy", "gaussians", "refine", "prune", "metrics", "ingest")
"""The config sections a ceiling depends on; of the capture section, the update size (`oracle_cadence`) and the
runs' view budget (`oracle_refine_steps`)."""


def oracle_cadence(views_per_iteration: int) -> int:
    """Views per update of the exhaustive capture for runs of this `capture.views_per_iteration`."""
    return max(int(views_per_iteration), ORACLE_VIEWS_PER_ITERATION)


def oracle_refine_steps(refine_steps: int, views: int, view_budget: int) -> int:
    """Final refinement steps of an exhaustive capture of `views` frames: as many per frame as a run of `view_budget`
    frames gets from `refine_steps`, never fewer. With the runs' 1000 steps over apartment's 2304 frames (0.43
    visits per frame against a run's 1.7), seed 1's capture scored 25.04 dB, below every method's 600 views."""
    return int(round(refine_steps * max(1.0, views / max(int(view_budget), 1))))


def ceiling_settings(config) -> dict:
    """The settings a layout's ceiling depends on: the SECTIONS, the capture's update size and the runs' view budget."""
    return {"settings": {name: json.loads(config.section_json(name)) for name in SECTIONS if hasattr(config, name)},
            "views_per_iteration": oracle_cadence(config.capture.views_per_iteration),
            "view_budget": int(config.capture.view_budget)}


def oracle_viewpoints(scene, config) -> np.ndarray:
    """(N, 5) x, y, z, yaw, pitch of the exhaustive capture (stations x yaws x pitches)."""
    from dataclasses import replace

    stations = reachable_stations(scene, replace(ObservableSettings.from_config(config),
                                                 station_spacing=config.metrics.oracle_station_spacing))
    pitches = np.radians(np.unique([config.robot.pitch_min_deg, (config.robot.pitch_min_deg + config.robot.pitch_max_deg) / 2,
                                    config.robot.pitch_max_deg]))
    yaws = np.arange(ORACLE_YAWS) * 2 * np.pi / ORACLE_YAWS
    rows = [(x, y, z, yaw, pitch) for x, y, z in stations for pitch in pitches for yaw in yaws]
    return np.asarray(rows, dtype=float).reshape(-1, 5)


def oracle_key(scene, config) -> str:
    """Cache key of a scene's ceiling: the mesh and the settings that make the capture and its maps."""
    text = json.dumps({"mesh": mesh_digest(scene), "yaws": ORACLE_YAWS, "version": 4, **ceiling_settings(config)},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


ORACLE_FOLDER = "ORACLE"
"""The method-folder name under <results>/<scene>/ where a bench keeps the scene's ceilings."""


def _file_name(scene_name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(scene_name))[:40] or "scene"


def results_ceiling_folder(results_dir: str | Path, scene_name: str) -> Path:
    """Where a results folder keeps a scene's ceilings: <results>/<scene>/ORACLE, beside its methods' cells."""
    from scanfleet.run.pipeline import scene_label

    return Path(results_dir) / scene_label(scene_name) / ORACLE_FOLDER


def _ceiling_paths(scene, config, folder: Path | None, results_dir: str | Path | None) -> list[Path]:
    """The files a layout's ceiling is kept in: the cache folder's, then (with results_dir) the results folder's."""
    name = f"oracle-{_file_name(scene.name)}-{oracle_key(scene, config)}.json"  # the key hashes the mesh: once
    return [target / name for target in _ceiling_folders(scene.name, folder, results_dir)]


def _ceiling_folders(scene_name: str, folder: Path | None, results_dir: str | Path | None) -> list[Path]:
    return [folder or cache_dir()] + ([results_ceiling_folder(results_dir, scene_name)] if results_dir else [])


def stored_ceiling(scene, config, folder: Path | None = None, results_dir: str | Path | None = None
                   ) -> dict[str, float] | None:
    """The scene's stored ceiling for these settings (the cache folder first, then the results folder), or None
    when it was never computed."""
    path = next((p for p in _ceiling_paths(scene, config, folder, results_dir) if p.is_file()), None)
    return json.loads(path.read_text())["metrics"] if path is not None else None


def oracle_ceiling(scene_name: str, config, out_dir: str | Path, folder: Path | None = None, progress: bool = True,
                   results_dir: str | Path | None = None) -> dict[str, float]:
    """Run the exhaustive capture of a scene (or read its stored result) and return the ceiling metrics; with
    results_dir, the ceiling is also kept there (a stored one found only there is copied to the cache)."""
    from scanfleet.config import apply_overrides
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.datasets.trajectory import Trajectory, write_trajectory
    from scanfleet.geometry import viewpoint_to_pose
    from scanfleet.run.pipeline import run_reconstruction

    scene = load_scene(scene_name, seed=config.seed)
    stored = stored_ceiling(scene, config, folder, results_dir)
    if stored is not None:
        keep_ceiling(scene, config, folder, results_dir, stored)
        return stored
    views = oracle_viewpoints(scene, config)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_id = f"oracle-{scene.name}-{oracle_key(scene, config)}"
    path = out_dir / f"{run_id}.parquet"
    poses = np.stack([viewpoint_to_pose(*vp) for vp in views])
    write_trajectory(path, Trajectory(np.zeros(len(views), int), poses, np.arange(len(views), dtype=np.int64) * 10**8))
    run_config = apply_overrides(config, {"scene": scene_name, "robots": 1, "capture.source": "trajectory",
                                          "capture.trajectory": str(path.resolve()), "capture.view_budget": len(views),
                                          "capture.views_per_iteration": oracle_cadence(config.capture.views_per_iteration),
                                          "refine.steps": oracle_refine_steps(config.refine.steps, len(views),
                                                                              config.capture.view_budget)})
    log.info("oracle ceiling of %s: %d views from %d stations", scene.name, len(views), len(views) // (3 * ORACLE_YAWS))
    summary = run_reconstruction(run_config, out_dir, run_id=run_id, progress=progress)
    metrics = {k: float(summary.metrics[k]) for k in CEILING_METRICS if k in summary.metrics}
    keep_ceiling(scene, config, folder, results_dir, metrics, summary.run_id)
    return metrics


def keep_ceiling(scene, config, folder: Path | None, results_dir: str | Path | None, metrics: dict[str, float],
                 run_id: str | None = None) -> None:
    """Write the ceiling to the cache folder and, with results_dir, to the results folder, where it is missing."""
    from scanfleet.store import atomic_write_json

    run_id = run_id or f"oracle-{scene.name}-{oracle_key(scene, config)}"
    record = {"scene": scene.name, "seed": int(config.seed), "metrics": metrics, "run_id": run_id,
              "views": int(metrics.get("views", 0))}
    for path in _ceiling_paths(scene, config, folder, results_dir):
        if not path.is_file():
            atomic_write_json(path, record)


def has_stored_ceilings(scene_name: str, folder: Path | None = None, results_dir: str | Path | None = None) -> bool:
    """Whether any ceiling of a scene of that name is stored (a cheap check before loading the scene)."""
    pattern = f"oracle-{_file_name(scene_name)}-*.json"
    return any(any(Path(f).glob(pattern)) for f in _ceiling_folders(scene_name, folder, results_dir))
