"""Held-out views of a scene, sampled once per scene and cached with it, and the image quality of a 3DGS map on them.

The views are seeded random poses on the scene's free floor (at least footprint + 0.2 m from obstacles), at the
camera height, random yaw, pitch in -20..+10 degrees. Their random generator is seeded from the mesh content, not
from the run, so every run and method on a scene is scored on the same views; robots never ingest them (the
planner and the sweeps choose their own poses; `nearest_training_distance` reports how far the closest one came).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
from pathlib import Path

import numpy as np

from scanfleet.evaluation.observable import cache_dir, mesh_digest

log = logging.getLogger(__name__)

PITCH_RANGE_DEG = (-20.0, 10.0)
"""Pitch of the held-out views: about the robots' usual range, with the floor in view."""
CLEARANCE_M = 0.2
"""Extra distance from obstacles beyond the robot's footprint."""


def _views_key(scene, n_views: int, camera_height: float, footprint: float) -> str:
    text = json.dumps({"mesh": mesh_digest(scene), "n": int(n_views), "camera_height": float(camera_height),
                       "footprint": float(footprint), "pitch": PITCH_RANGE_DEG, "clearance": CLEARANCE_M, "version": 1},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def sample_held_out_views(scene, n_views: int, camera_height: float, footprint: float) -> np.ndarray:
    """(n, 5) x, y, z, yaw, pitch (metres, radians) held-out views from a generator seeded by the mesh content."""
    walk, origin = scene.traversable_map(0.05, footprint + CLEARANCE_M)
    cells = np.argwhere(walk)
    if n_views <= 0 or not len(cells):
        return np.zeros((0, 5))
    rng = np.random.default_rng(int(mesh_digest(scene)[:15], 16))
    pick = cells[rng.choice(len(cells), size=min(n_views, len(cells)), replace=False)]
    xy = origin + (pick + rng.random(pick.shape)) * 0.05
    yaw = rng.uniform(-np.pi, np.pi, len(xy))
    pitch = np.radians(rng.uniform(*PITCH_RANGE_DEG, len(xy)))
    return np.column_stack([xy, np.full(len(xy), scene.floor_z + camera_height), yaw, pitch])


def held_out_views(scene, n_views: int, camera_height: float, footprint: float, folder: Path | None = None) -> np.ndarray:
    """The scene's held-out views (see sample_held_out_views), from the cache or sampled and stored there
    (`held_out-<scene>-<key>.npy` under `cache_dir()`)."""
    from scanfleet.store import atomic_write_bytes

    key = _views_key(scene, n_views, camera_height, footprint)
    name = "".join(c if c.isalnum() or c in "-_" else "_" for c in str(scene.name))[:40] or "scene"
    path = (folder or cache_dir()) / f"held_out-{name}-{key}.npy"
    if path.is_file():
        try:
            views = np.load(path)
            if views.ndim == 2 and views.shape[1] == 5:
                return views
        except (OSError, ValueError) as exc:
            log.warning("unreadable held-out views %s (%s); sampling them again", path, exc)
    views = sample_held_out_views(scene, n_views, camera_height, footprint)
    buffer = io.BytesIO()
    np.save(buffer, views)
    atomic_write_bytes(path, buffer.getvalue())
    return views


def config_held_out_views(scene, config) -> np.ndarray:
    """The held-out views of a run's scene at its settings (metrics.n_test_views, the robot's camera height and footprint)."""
    return held_out_views(scene, config.metrics.n_test_views, config.robot.camera_height, config.robot.footprint_radius)


def nearest_training_distance(views: np.ndarray, training: np.ndarray) -> np.ndarray:
    """(n,) metres from each held-out view's camera position to the nearest training view's ((m, 5) or (m, 3))."""
    from scipy.spatial import cKDTree

    if not len(training):
        return np.full(len(views), np.inf)
    return cKDTree(np.asarray(training)[:, :3]).query(np.asarray(views)[:, :3])[0]


def render_truth(scene, views: np.ndarray, config, renderer=None, face_observable: np.ndarray | None = None):
    """Simulator images of the views ((H, W, 3) float [0, 1]) and, per view, the (H, W) bool mask of pixels whose
    surface is in the observable ground truth (all hits when face_observable is None)."""
    import open3d as o3d

    from scanfleet.datasets.renderer import Renderer
    from scanfleet.geometry import viewpoint_to_pose

    renderer = renderer or Renderer(scene)
    intr = config.sensor.intrinsics()
    truths, masks = [], []
    for vp in views:
        pose = viewpoint_to_pose(*vp)
        view = renderer.render(pose, intr, max_range=config.sensor.max_range, min_range=config.sensor.min_range)
        truths.append(view.rgb.astype(np.float32) / 255)
        faces = renderer.raycasting.cast_rays(o3d.core.Tensor(renderer.rays(pose[None], intr)[0]))["primitive_ids"].numpy()
        hit = view.depth > 0
        if face_observable is not None:
            inside = faces < len(face_observable)
            observable = np.zeros(faces.shape, bool)
            observable[inside] = face_observable[faces[inside].astype(np.int64)]
            hit &= observable
        masks.append(hit)
    return truths, masks


def render_map(gmap, vp: np.ndarray, config) -> np.ndarray:
    """(H, W, 3) float [0, 1] image of a 3DGS map at a viewpoint (x, y, z, yaw, pitch)."""
    import torch

    from scanfleet.geometry import viewpoint_to_pose, world_to_camera

    intr = config.sensor.intrinsics()
    with torch.no_grad():
        rgb, _, _, _ = gmap.render(torch.as_tensor(world_to_camera(viewpoint_to_pose(*vp)), dtype=torch.float32),
                                   torch.as_tensor(intr.matrix, dtype=torch.float32), intr.width, intr.height,
                                   backend=config.gaussians.backend, near=config.gaussians.near, far=config.gaussians.far)
    return rgb.clamp(0, 1).cpu().numpy()


def image_quality(gmap, views: np.ndarray, truths: list, masks: list, config) -> tuple[dict[str, list[float]], list]:
    """Per view: PSNR and SSIM on the whole image and masked to the observable surface; and the (rendered, truth) pairs."""
    import torch

    from scanfleet.stages.gaussians.quality import psnr, ssim

    torch.set_num_threads(config.gaussians.threads)
    scores: dict[str, list[float]] = {"psnr": [], "ssim": [], "psnr_observable": [], "ssim_observable": []}
    pairs = []
    for vp, truth, mask in zip(views, truths, masks):
        image = render_map(gmap, vp, config)
        scores["psnr"].append(psnr(image, truth))
        scores["ssim"].append(ssim(image, truth))
        if mask.any():
            scores["psnr_observable"].append(psnr(image, truth, mask=mask))
            scores["ssim_observable"].append(ssim(image, truth, mask=mask))
        pairs.append((image, truth))
    return scores, pairs


def _finite_mean(values: list[float]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def novel_view_metrics(gmap, scene, config, renderer=None, online=None) -> tuple[list, list]:
    """PSNR and SSIM of a 3DGS map on the scene's held-out views, whole images and masked to the observable ground
    truth; (metrics, [(rendered, truth) images]). `online`: the map before the final refinement, whose PSNR joins
    the metrics as psnr_online_db and psnr_observable_online_db (the same views and truths)."""
    from scanfleet.evaluation.observable import ObservableSettings, observable_ground_truth
    from scanfleet.metrics import Metric

    views = config_held_out_views(scene, config)
    observable = observable_ground_truth(scene, ObservableSettings.from_config(config), progress=False)
    truths, masks = render_truth(scene, views, config, renderer, observable.face_observable)
    scores, pairs = image_quality(gmap, views, truths, masks, config)
    n = len(scores["psnr"])
    masked_share = float(np.mean([m.mean() for m in masks])) if masks else float("nan")
    metrics = [
        Metric("psnr_db", _finite_mean(scores["psnr"]), "dB", f"mean PSNR of the 3DGS map on {n} held-out views "
               "(seeded random free-space poses, the same for every run on the scene)"),
        Metric("ssim", _finite_mean(scores["ssim"]), "ratio", "mean SSIM on the same views"),
        Metric("psnr_observable_db", _finite_mean(scores["psnr_observable"]), "dB",
               "mean PSNR over the pixels whose surface is in the observable ground truth"),
        Metric("ssim_observable", _finite_mean(scores["ssim_observable"]), "ratio", "mean SSIM over the same pixels"),
        Metric("held_out_observable_pixel_share", masked_share, "ratio",
               "share of the held-out pixels whose surface is in the observable ground truth"),
        Metric("gaussians", len(gmap), "count", "Gaussians in the final map"),
    ]
    if online is not None:
        online_scores, _ = image_quality(online, views, truths, masks, config)
        metrics += [
            Metric("psnr_online_db", _finite_mean(online_scores["psnr"]), "dB",
                   "mean PSNR on the same views of the online map (the last iteration's, before the final refinement)"),
            Metric("psnr_observable_online_db", _finite_mean(online_scores["psnr_observable"]), "dB",
                   "the online map's PSNR over the observable pixels"),
        ]
    return metrics, pairs
