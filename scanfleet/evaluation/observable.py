"""Observable ground truth: the faces of a scene's mesh a robot's camera can see from the reachable free space.

A face counts as observable when a test point on it (its centroid; large faces also three points halfway to
their corners) is seen, unoccluded, from a station: a camera position at the robot's camera height above a
floor cell the robot can reach (the largest connected part of the traversable floor for the robot's
footprint), within the sensor's depth range, at an elevation the camera can point at (pitch range widened
by half the vertical field of view; any yaw, the robot turns) and, on a one-sided procedural mesh, from its
front. Stations are one per `station_spacing` square of the reachable floor. The result depends only on the
mesh and these settings, so it is computed once and cached under the user cache dir, keyed on both.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from scanfleet.errors import InputError, ScanfleetError

log = logging.getLogger(__name__)

CACHE_ENV = "SCANFLEET_CACHE_DIR"
"""Environment variable naming the cache folder (default: the user cache dir, e.g. ~/.cache/scanfleet)."""
LARGE_FACE_M2 = 0.01
"""Faces larger than this get three test points besides their centroid (a partly hidden large face still counts)."""
OCCLUSION_TOLERANCE_M = 0.005
"""A ray that stops this close before its test point has hit the point's own surface, not an occluder."""
ALGORITHM_VERSION = 1
"""Part of the cache key: bump it when the rule above changes."""


@dataclass(frozen=True)
class ObservableSettings:
    """What decides observability: the robot's camera height, footprint and pitch range, the sensor's range and
    vertical field of view, and the station spacing (metres, degrees)."""

    camera_height: float = 1.0
    footprint_radius: float = 0.2
    pitch_min_deg: float = -45.0
    pitch_max_deg: float = 30.0
    vfov_deg: float = 60.0
    min_range: float = 0.1
    max_range: float = 5.0
    station_spacing: float = 0.5

    @classmethod
    def from_config(cls, config) -> "ObservableSettings":
        """The settings of a RunConfig (robot, sensor and metrics.observable_station_spacing)."""
        return cls(config.robot.camera_height, config.robot.footprint_radius, config.robot.pitch_min_deg,
                   config.robot.pitch_max_deg, config.sensor.vfov_deg, config.sensor.min_range, config.sensor.max_range,
                   config.metrics.observable_station_spacing)

    @property
    def elevation_range_rad(self) -> tuple[float, float]:
        """Lowest and highest ray elevation the camera reaches, radians."""
        lo = max(-90.0, self.pitch_min_deg - self.vfov_deg / 2)
        hi = min(90.0, self.pitch_max_deg + self.vfov_deg / 2)
        return math.radians(lo), math.radians(hi)

    def validate(self) -> None:
        if not (self.station_spacing > 0 and self.camera_height > 0 and 0 <= self.min_range < self.max_range):
            raise InputError(f"observable ground truth: bad settings {self}")


@dataclass(frozen=True)
class ObservableGroundTruth:
    """face_observable (F,) bool over the scene's triangles; stations (S, 3) camera positions, metres."""

    face_observable: np.ndarray
    stations: np.ndarray
    settings: ObservableSettings
    key: str

    @property
    def observable_fraction(self) -> float:
        """Share of the faces that are observable."""
        return float(self.face_observable.mean()) if len(self.face_observable) else float("nan")

    def triangles(self, scene) -> np.ndarray:
        """(F_obs, 3) the scene's observable triangles (indices into scene.vertices)."""
        return np.asarray(scene.triangles)[self.face_observable]


def mesh_digest(scene) -> str:
    """sha256 of a scene's vertices and triangles (what the cache is keyed on, with the settings)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(scene.vertices, dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(scene.triangles, dtype=np.int64).tobytes())
    return h.hexdigest()


def cache_dir() -> Path:
    """The folder for per-scene evaluation data: $SCANFLEET_CACHE_DIR, else the user cache dir's scanfleet/evaluation."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    import platformdirs

    return Path(platformdirs.user_cache_dir("scanfleet")) / "evaluation"


def _two_sided(scene) -> bool:
    """User meshes are seen from both sides (as the renderer draws them); procedural scenes from the front only."""
    from scanfleet.datasets.scenes import MeshScene

    return isinstance(scene, MeshScene)


def reachable_stations(scene, settings: ObservableSettings, resolution: float = 0.05) -> np.ndarray:
    """(S, 3) camera positions: one per station_spacing square of the reachable floor (the traversable cell nearest
    the square's centre), at the camera height above the floor."""
    from scipy import ndimage

    walk, origin = scene.traversable_map(resolution, settings.footprint_radius)
    labels, n = ndimage.label(walk)
    if n == 0:
        raise ScanfleetError(f"scene '{scene.name}' has no floor a robot of radius {settings.footprint_radius} m can stand on")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    cells = np.argwhere(labels == np.argmax(sizes))
    xy = origin + (cells + 0.5) * resolution
    block = np.floor((xy - origin) / settings.station_spacing).astype(np.int64)
    centre = origin + (block + 0.5) * settings.station_spacing
    off = np.linalg.norm(xy - centre, axis=1)
    order = np.lexsort((off, block[:, 1], block[:, 0]))
    _, first = np.unique(block[order], axis=0, return_index=True)
    chosen = xy[order[first]]
    return np.column_stack([chosen, np.full(len(chosen), scene.floor_z + settings.camera_height)])


def _test_points(scene) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) test points and (P,) their face ids: every centroid, and three more points on each large face."""
    vertices = np.asarray(scene.vertices, dtype=np.float64)
    tris = vertices[np.asarray(scene.triangles)]
    centroids = tris.mean(axis=1)
    large = np.nonzero(scene.face_areas > LARGE_FACE_M2)[0]
    extra = [(centroids[large] + tris[large, k]) / 2 for k in range(3)]
    points = np.concatenate([centroids, *extra]) if len(large) else centroids
    faces = np.concatenate([np.arange(len(tris)), np.tile(large, 3)])
    return points, faces


def compute_observable(scene, settings: ObservableSettings, progress: bool = True) -> ObservableGroundTruth:
    """Ray-cast every not-yet-seen test point from every station (see the module doc); no cache."""
    import open3d as o3d
    from tqdm.auto import tqdm

    settings.validate()
    stations = reachable_stations(scene, settings)
    points, point_face = _test_points(scene)
    normals = np.asarray(scene.face_normals, dtype=np.float64)[point_face]
    two_sided = _two_sided(scene)
    elev_lo, elev_hi = settings.elevation_range_rad
    sin_lo, sin_hi = math.sin(elev_lo), math.sin(elev_hi)
    raycasting = o3d.t.geometry.RaycastingScene()
    raycasting.add_triangles(o3d.core.Tensor(np.ascontiguousarray(scene.vertices, dtype=np.float32)),
                             o3d.core.Tensor(np.ascontiguousarray(scene.triangles, dtype=np.uint32)))
    seen_face = np.zeros(scene.n_faces, bool)
    open_points = np.arange(len(points))
    for station in tqdm(stations, desc=f"observable {scene.name}", unit="station", disable=not progress):
        unseen = open_points[~seen_face[point_face[open_points]]]
        if not len(unseen):
            break
        open_points = unseen
        d = points[unseen] - station
        dist = np.linalg.norm(d, axis=1)
        ok = (dist >= settings.min_range) & (dist <= settings.max_range)
        sin_elev = d[:, 2] / np.maximum(dist, 1e-12)
        ok &= (sin_elev >= sin_lo) & (sin_elev <= sin_hi)
        if not two_sided:
            ok &= np.einsum("ij,ij->i", normals[unseen], d) < 0  # the station is in front of the face
        candidates = unseen[ok]
        if not len(candidates):
            continue
        direction = d[ok] / dist[ok, None]
        rays = np.concatenate([np.broadcast_to(station, direction.shape), direction], axis=1).astype(np.float32)
        t_hit = raycasting.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        visible = t_hit >= dist[ok] - OCCLUSION_TOLERANCE_M
        seen_face[point_face[candidates[visible]]] = True
    log.info("observable ground truth of %s: %d of %d faces (%.1f %% of the area) from %d stations", scene.name,
             int(seen_face.sum()), scene.n_faces, 100 * scene.face_areas[seen_face].sum() / max(scene.face_areas.sum(), 1e-12),
             len(stations))
    return ObservableGroundTruth(seen_face, stations, settings, observable_key(scene, settings))


def observable_key(scene, settings: ObservableSettings) -> str:
    """Cache key: digest of the mesh content, the settings and the algorithm version."""
    text = json.dumps({"mesh": mesh_digest(scene), "settings": asdict(settings), "version": ALGORITHM_VERSION},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _cache_path(scene, key: str, folder: Path | None) -> Path:
    name = "".join(c if c.isalnum() or c in "-_" else "_" for c in str(scene.name))[:40] or "scene"
    return (folder or cache_dir()) / f"observable-{name}-{key}.npz"


def observable_ground_truth(scene, settings: ObservableSettings, folder: Path | None = None,
                            progress: bool = True) -> ObservableGroundTruth:
    """The scene's observable ground truth, from the cache (folder, default `cache_dir()`) or computed and cached there
    with its top-down picture (`<same name>.png`)."""
    key = observable_key(scene, settings)
    return _cached(scene, settings, key, str(folder) if folder else None, progress)


@lru_cache(maxsize=4)
def _cached_file(path: str, mtime: float):
    with np.load(path) as data:
        return data["face_observable"].astype(bool), data["stations"]


def _cached(scene, settings, key, folder, progress) -> ObservableGroundTruth:
    from scanfleet.store import atomic_write_bytes

    path = _cache_path(scene, key, Path(folder) if folder else None)
    if path.is_file():
        try:
            faces, stations = _cached_file(str(path), path.stat().st_mtime)
            if len(faces) == scene.n_faces:
                return ObservableGroundTruth(faces, stations, settings, key)
        except (OSError, ValueError, KeyError) as exc:
            log.warning("unreadable observable ground truth %s (%s); computing it again", path, exc)
    result = compute_observable(scene, settings, progress)
    import io

    buffer = io.BytesIO()
    np.savez_compressed(buffer, face_observable=result.face_observable, stations=result.stations,
                        settings=json.dumps(asdict(settings)), scene=str(scene.name))
    atomic_write_bytes(path, buffer.getvalue())
    try:
        save_observable_topdown(scene, result, path.with_suffix(".png"))
    except Exception as exc:  # noqa: BLE001 - the picture is a by-product; the data is what the metrics need
        log.warning("could not draw %s: %s", path.with_suffix(".png"), exc)
    log.info("cached the observable ground truth of %s in %s", scene.name, path)
    return result


def save_observable_topdown(scene, observable: ObservableGroundTruth, path: Path, cell: float = 0.05) -> Path:
    """PNG from above: per floor cell, the share of the face area above it that is culled (unobservable), and the
    stations; culled area in red, kept in grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = scene.bounds
    shape = np.maximum(np.ceil((hi[:2] - lo[:2]) / cell).astype(int), 1)
    cells = np.clip(np.floor((scene.face_centroids[:, :2] - lo[:2]) / cell).astype(int), 0, shape - 1)
    flat = np.ravel_multi_index(cells.T, shape)
    areas = scene.face_areas
    total = np.bincount(flat, weights=areas, minlength=shape.prod()).reshape(shape)
    culled = np.bincount(flat, weights=areas * ~observable.face_observable, minlength=shape.prod()).reshape(shape)
    share = np.where(total > 0, culled / np.maximum(total, 1e-12), np.nan)
    fig, ax = plt.subplots(figsize=(8, 6), dpi=100)
    image = ax.imshow(share.T, origin="lower", extent=(lo[0], lo[0] + shape[0] * cell, lo[1], lo[1] + shape[1] * cell),
                      cmap="Reds", vmin=0, vmax=1, interpolation="nearest")
    ax.scatter(observable.stations[:, 0], observable.stations[:, 1], s=3, c="tab:blue", label="stations")
    kept = scene.face_areas[observable.face_observable].sum() / max(scene.face_areas.sum(), 1e-12)
    ax.set_title(f"{scene.name}: culled share of the surface above each cell ({100 * (1 - kept):.1f} % of the area culled)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(image, ax=ax, label="culled share")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def export_observable_mesh(scene, observable: ObservableGroundTruth, path) -> Path:
    """Write the observable faces as a PLY (vertex colours as the full mesh's export)."""
    import open3d as o3d

    path = Path(path)
    triangles = observable.triangles(scene)
    used = np.unique(triangles)
    remap = np.zeros(len(scene.vertices), dtype=np.int64)
    remap[used] = np.arange(len(used))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(scene.vertices, np.float64)[used]),
                                     o3d.utility.Vector3iVector(remap[triangles].astype(np.int32)))
    colors = getattr(scene, "vertex_colors", None)
    if colors is not None and len(colors) == len(scene.vertices):
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64)[used] / 255.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False, print_progress=False):
        raise ScanfleetError(f"Open3D could not write {path}")
    return path


def export_observable(scene, folder, settings: ObservableSettings) -> tuple[Path, Path]:
    """Write `<scene>_gt_observable.ply` (the observable faces) and `<scene>_observable_topdown.png` into folder."""
    folder = Path(folder)
    observable = observable_ground_truth(scene, settings)
    mesh_path = export_observable_mesh(scene, observable, folder / f"{scene.name}_gt_observable.ply")
    picture = save_observable_topdown(scene, observable, folder / f"{scene.name}_observable_topdown.png")
    return mesh_path, picture
