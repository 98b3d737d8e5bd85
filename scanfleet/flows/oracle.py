"""Oracle ceiling per scene: the metrics an exhaustive capture reaches with the same sensor and map settings.

The exhaustive capture stands at stations on the reachable floor (as the observable ground truth's, one per
`metrics.oracle_station_spacing` square, 1 m by default) and looks around with `ORACLE_YAWS` yaws, noise as configured.
It runs through the ordinary pipeline as a scripted trajectory of one robot (`capture.source='trajectory'`, the budget
lifted to every pose), so its maps and metrics are made exactly as a method's are, in updates of
`ORACLE_VIEWS_PER_ITERATION` views (or the runs' cadence, where larger). A ceiling is two such captures:

- the **geometry capture** (recall, accuracy, completion) at three pitches, the robot's lowest, middle and highest,
  so that the floor beside the robot and the tops of furniture are seen; its 3DGS map is not trained, since the
  TSDF and the metrics on its mesh do not depend on it;
- the **image capture** (held-out PSNR) at one pitch, the middle of the held-out views' range (`image_pitch_deg`),
  whose final 3DGS refinement trains as many steps per frame as a run's, and at least as many in all
  (`image_refine_steps`). The three-pitch capture is no PSNR ceiling: on apartment seed 1 it scored 25.91 dB,
  below most methods' 600 views (up to 27.51), while the middle pitch alone (a third of the views) scored 27.85
  (bench/RESULTS.md).

Each capture's metrics are stored beside the observable ground truth (`oracle-<scene>-<key>.json` and
`oracle-image-<scene>-<key>.json`, keyed on the mesh and `ceiling_settings`); the bench tables divide each method's
recall and PSNR by them. A bench with a results folder also keeps each there (`<results>/<scene>/ORACLE/`, committed
like the cells), so a ceiling computed on a larger machine reaches the tables made on any other.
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
GEOMETRY_METRICS = ("recall_observable", "accuracy_observable_cm", "completion_observable_cm", "views")
IMAGE_METRICS = ("psnr_db", "psnr_observable_db")
CEILING_METRICS = GEOMETRY_METRICS + IMAGE_METRICS
"""The metrics a capture's record keeps (a geometry capture has no PSNR; those stored before the image capture have
their three-pitch PSNR, kept in the merged ceiling as `psnr_three_pitches_db`)."""
CAPTURES = ("geometry", "image")
ORACLE_VIEWS_PER_ITERATION = 50
"""Views per update of the exhaustive capture. Larger updates than a run's make fewer iterations (cheaper) and, measured
on studio seed 0 (864 views), a higher held-out PSNR: 28.98 dB with 50 views per update against 28.29 with the
default run's 10, though the smaller updates train more Adam steps per view (6.0 against 2.8); recall 0.986 with both."""
SECTIONS = ("sensor", "robot", "tsdf", "occupancy", "gaussians", "refine", "prune", "metrics", "ingest")
"""The config sections a ceiling depends on; of the capture section, the update size (`oracle_cadence`), the runs'
view budget (`oracle_refine_steps`) and, for the image capture, the runs' update size (`run_training_steps`)."""


ORACLE_PRUNE_CADENCE = "iteration"
"""The ceilings' pruning cadence, whatever the runs': one pass per 50-view update. The fifteen layouts' ceilings were
captured with it before the runs' default became the paper's every 30 frames, and the cadence was level on the final
metrics of studio and house (bench/RESULTS.md, "Departures measured on apartment"), so they are not captured again."""


def oracle_cadence(views_per_iteration: int) -> int:
    """Views per update of the exhaustive capture for runs of this `capture.views_per_iteration`."""
    return max(int(views_per_iteration), ORACLE_VIEWS_PER_ITERATION)


def oracle_refine_steps(refine_steps: int, views: int, view_budget: int) -> int:
    """Final refinement steps of an exhaustive capture of `views` frames: as many per frame as a run of `view_budget`
    frames gets from `refine_steps`, never fewer. With the runs' 1000 steps over apartment's 2304 frames (0.43
    visits per frame against a run's 1.7), seed 1's capture scored 25.04 dB, below every method's 600 views."""
    return int(round(refine_steps * max(1.0, views / max(int(view_budget), 1))))


def _online_steps(gaussians, views: int, views_per_update: int) -> int:
    """Adam steps of the online 3DGS updates of `views` frames taken `views_per_update` at a time."""
    from scanfleet.stages.gaussians.update import update_steps

    full, rest = divmod(int(views), max(int(views_per_update), 1))
    return full * update_steps(gaussians, views_per_update) + (update_steps(gaussians, rest) if rest else 0)


def run_training_steps(config) -> int:
    """An upper bound on the 3DGS Adam steps of a run of these settings: its final refinement and one online update
    per `capture.views_per_iteration` views of the budget (4600 at the defaults). Runs update less often than that
    (planned ones 4-12 times for 600 views on the default sweep, 2400-2700 steps)."""
    return int(config.refine.steps) + _online_steps(config.gaussians, config.capture.view_budget,
                                                    config.capture.views_per_iteration)


def image_refine_steps(config, views: int) -> int:
    """Final refinement steps of an image capture of `views` frames: as many per frame as a run's
    (`oracle_refine_steps`), and enough that its training in all is no less than any run's (`run_training_steps`).
    With 1000 steps, studio seed 0's 288 views trained 1816 steps in all and scored 28.99 dB, below the best method's
    29.25; with 3760 (4600 in all), 29.71."""
    online = _online_steps(config.gaussians, views, oracle_cadence(config.capture.views_per_iteration))
    return max(oracle_refine_steps(config.refine.steps, views, config.capture.view_budget),
               run_training_steps(config) - online)


def ceiling_settings(config) -> dict:
    """The settings a layout's ceiling depends on: the SECTIONS, the capture's update size and the runs' view budget."""
    settings = {name: json.loads(config.section_json(name)) for name in SECTIONS if hasattr(config, name)}
    settings["prune"]["cadence"] = ORACLE_PRUNE_CADENCE
    return {"settings": settings,
            "views_per_iteration": oracle_cadence(config.capture.views_per_iteration),
            "view_budget": int(config.capture.view_budget)}


def image_pitch_deg(config) -> float:
    """Pitch of the image capture (degrees): the middle of the held-out views' range, within the robot's limits."""
    from scanfleet.evaluation.views import PITCH_RANGE_DEG

    return float(np.clip(np.mean(PITCH_RANGE_DEG), config.robot.pitch_min_deg, config.robot.pitch_max_deg))


def oracle_viewpoints(scene, config, capture: str = "geometry") -> np.ndarray:
    """(N, 5) x, y, z, yaw, pitch of an exhaustive capture (stations x yaws x pitches): the geometry capture's three
    pitches or the image capture's one (`image_pitch_deg`)."""
    from dataclasses import replace

    _check_capture(capture)
    stations = reachable_stations(scene, replace(ObservableSettings.from_config(config),
                                                 station_spacing=config.metrics.oracle_station_spacing))
    if capture == "image":
        pitches = np.radians([image_pitch_deg(config)])
    else:
        pitches = np.radians(np.unique([config.robot.pitch_min_deg,
                                        (config.robot.pitch_min_deg + config.robot.pitch_max_deg) / 2,
                                        config.robot.pitch_max_deg]))
    yaws = np.arange(ORACLE_YAWS) * 2 * np.pi / ORACLE_YAWS
    rows = [(x, y, z, yaw, pitch) for x, y, z in stations for pitch in pitches for yaw in yaws]
    return np.asarray(rows, dtype=float).reshape(-1, 5)


def _check_capture(capture: str) -> None:
    if capture not in CAPTURES:
        raise ValueError(f"an exhaustive capture is one of {', '.join(CAPTURES)}, not {capture!r}")


def oracle_key(scene, config, capture: str = "geometry") -> str:
    """Cache key of a scene's capture: the mesh and the settings that make the capture and its maps (the geometry
    capture's is the version-4 key of the single capture before it, whose geometry it reproduces)."""
    _check_capture(capture)
    fields = {"mesh": mesh_digest(scene), "yaws": ORACLE_YAWS, "version": 4, **ceiling_settings(config)}
    if capture == "image":
        fields.update(version=2, capture="image", pitch_deg=image_pitch_deg(config),
                      run_views_per_iteration=int(config.capture.views_per_iteration))  # in run_training_steps
    text = json.dumps(fields, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


ORACLE_FOLDER = "ORACLE"
"""The method-folder name under <results>/<scene>/ where a bench keeps the scene's ceilings."""


def _file_name(scene_name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(scene_name))[:40] or "scene"


def results_ceiling_folder(results_dir: str | Path, scene_name: str) -> Path:
    """Where a results folder keeps a scene's ceilings: <results>/<scene>/ORACLE, beside its methods' cells."""
    from scanfleet.run.pipeline import scene_label

    return Path(results_dir) / scene_label(scene_name) / ORACLE_FOLDER


def captures_needed(config) -> tuple[str, ...]:
    """The captures a ceiling of these settings is made of: the geometry capture, and the image capture where runs
    train a 3DGS map (`gaussians.enabled`)."""
    return CAPTURES if config.gaussians.enabled else ("geometry",)


def _capture_id(scene, config, capture: str) -> str:
    prefix = "oracle" if capture == "geometry" else "oracle-image"
    return f"{prefix}-{_file_name(scene.name)}-{oracle_key(scene, config, capture)}"  # the key hashes the mesh


def _capture_paths(scene, config, capture: str, folder: Path | None, results_dir: str | Path | None) -> list[Path]:
    """The files a layout's capture is kept in: the cache folder's, then (with results_dir) the results folder's."""
    name = f"{_capture_id(scene, config, capture)}.json"
    return [target / name for target in _ceiling_folders(scene.name, folder, results_dir)]


def _ceiling_folders(scene_name: str, folder: Path | None, results_dir: str | Path | None) -> list[Path]:
    return [folder or cache_dir()] + ([results_ceiling_folder(results_dir, scene_name)] if results_dir else [])


def stored_capture(scene, config, capture: str, folder: Path | None = None, results_dir: str | Path | None = None
                   ) -> dict[str, float] | None:
    """One capture's stored metrics for these settings (the cache folder first, then the results folder), or None."""
    path = next((p for p in _capture_paths(scene, config, capture, folder, results_dir) if p.is_file()), None)
    return json.loads(path.read_text())["metrics"] if path is not None else None


def merge_ceiling(geometry: dict[str, float] | None, image: dict[str, float] | None) -> dict[str, float]:
    """A layout's ceiling: the geometry capture's recall, accuracy, completion and views, the image capture's PSNRs
    and views (`image_views`), and a geometry capture's own three-pitch PSNR where it has one."""
    ceiling: dict[str, float] = {}
    if geometry:
        ceiling.update({k: geometry[k] for k in GEOMETRY_METRICS if k in geometry})
        if "psnr_db" in geometry:
            ceiling["psnr_three_pitches_db"] = geometry["psnr_db"]
    if image:
        ceiling.update({k: image[k] for k in IMAGE_METRICS if k in image})
        ceiling["image_views"] = image.get("views", 0.0)
    return ceiling


def stored_ceiling(scene, config, folder: Path | None = None, results_dir: str | Path | None = None,
                   partial: bool = False) -> dict[str, float] | None:
    """The layout's stored ceiling for these settings (merge_ceiling of its captures), or None until every capture of
    captures_needed is stored; with partial, whatever captures are stored (None when none is)."""
    parts = {capture: stored_capture(scene, config, capture, folder, results_dir) for capture in captures_needed(config)}
    stored = [p for p in parts.values() if p is not None]
    if not stored or (not partial and len(stored) < len(parts)):
        return None
    return merge_ceiling(parts.get("geometry"), parts.get("image"))


def oracle_ceiling(scene_name: str, config, out_dir: str | Path, folder: Path | None = None, progress: bool = True,
                   results_dir: str | Path | None = None) -> dict[str, float]:
    """Run the exhaustive captures of a layout that are not stored yet and return its ceiling (merge_ceiling); with
    results_dir, each capture is also kept there (one stored only there is copied to the cache)."""
    from scanfleet.datasets.scenes import load_scene

    scene = load_scene(scene_name, seed=config.seed)
    parts = {}
    for capture in captures_needed(config):
        metrics = stored_capture(scene, config, capture, folder, results_dir)
        if metrics is None:
            metrics = _run_capture(scene_name, scene, config, capture, Path(out_dir), progress)
        keep_capture(scene, config, capture, folder, results_dir, metrics)
        parts[capture] = metrics
    return merge_ceiling(parts.get("geometry"), parts.get("image"))


def _run_capture(scene_name: str, scene, config, capture: str, out_dir: Path, progress: bool) -> dict[str, float]:
    """One exhaustive capture through the ordinary pipeline; its metrics (CEILING_METRICS it has)."""
    from scanfleet.config import apply_overrides
    from scanfleet.datasets.trajectory import Trajectory, write_trajectory
    from scanfleet.geometry import viewpoint_to_pose
    from scanfleet.run.pipeline import run_reconstruction

    views = oracle_viewpoints(scene, config, capture)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_id = _capture_id(scene, config, capture)
    path = out_dir / f"{run_id}.parquet"
    poses = np.stack([viewpoint_to_pose(*vp) for vp in views])
    write_trajectory(path, Trajectory(np.zeros(len(views), int), poses, np.arange(len(views), dtype=np.int64) * 10**8))
    overrides = {"scene": scene_name, "robots": 1, "capture.source": "trajectory",
                 "capture.trajectory": str(path.resolve()), "capture.view_budget": len(views),
                 "capture.views_per_iteration": oracle_cadence(config.capture.views_per_iteration),
                 "prune.cadence": ORACLE_PRUNE_CADENCE}
    if capture == "geometry":
        overrides["gaussians.enabled"] = False  # the TSDF and its mesh's metrics do not depend on the 3DGS map
    else:
        overrides["refine.steps"] = image_refine_steps(config, len(views))
    pitches = len(np.unique(views[:, 4]))
    log.info("oracle %s capture of %s: %d views from %d stations at %d pitch(es)", capture, scene.name, len(views),
             len(views) // (pitches * ORACLE_YAWS), pitches)
    summary = run_reconstruction(apply_overrides(config, overrides), out_dir, run_id=run_id, progress=progress)
    return {k: float(summary.metrics[k]) for k in CEILING_METRICS if k in summary.metrics}


def keep_capture(scene, config, capture: str, folder: Path | None, results_dir: str | Path | None,
                 metrics: dict[str, float]) -> None:
    """Write a capture's metrics to the cache folder and, with results_dir, to the results folder, where missing."""
    from scanfleet.store import atomic_write_json

    record = {"scene": scene.name, "seed": int(config.seed), "capture": capture, "metrics": metrics,
              "run_id": _capture_id(scene, config, capture), "views": int(metrics.get("views", 0))}
    for path in _capture_paths(scene, config, capture, folder, results_dir):
        if not path.is_file():
            atomic_write_json(path, record)


def has_stored_ceilings(scene_name: str, folder: Path | None = None, results_dir: str | Path | None = None) -> bool:
    """Whether any capture of a scene of that name is stored (a cheap check before loading the scene)."""
    patterns = [f"oracle-{_file_name(scene_name)}-*.json", f"oracle-image-{_file_name(scene_name)}-*.json"]
    return any(any(Path(f).glob(p)) for f in _ceiling_folders(scene_name, folder, results_dir) for p in patterns)
