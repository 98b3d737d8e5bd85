"""Configuration: one frozen dataclass per stage, the run config that holds them, and presets.

Every field is documented where it is declared. A config is built from the defaults, then a
preset (smoke, default, paper), then a config file, then `--set section.key=value` overrides;
each step is validated (types, ranges, unknown keys with the nearest valid key suggested).
The effective config is saved in every run's manifest.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from scanfleet.errors import ConfigError
from scanfleet.geometry import Intrinsics


@dataclass(frozen=True)
class SensorConfig:
    """The simulated RGB-D camera."""

    width: int = 160
    """Image width in pixels."""
    height: int = 96
    """Image height in pixels."""
    hfov_deg: float = 90.0
    """Horizontal field of view in degrees."""
    vfov_deg: float = 60.0
    """Vertical field of view in degrees."""
    min_range: float = 0.1
    """Nearest valid depth in metres; closer returns read as 0 (invalid)."""
    max_range: float = 5.0
    """Farthest valid depth in metres; farther returns read as 0 (invalid)."""
    depth_noise: bool = False
    """Apply the Kinect-like depth noise model of the renderer."""

    def intrinsics(self) -> Intrinsics:
        """Pinhole intrinsics of this sensor."""
        return Intrinsics.from_fov(self.width, self.height, self.hfov_deg, self.vfov_deg)

    def validate(self) -> None:
        _require(self.width >= 8 and self.height >= 8, "sensor.width and sensor.height must be at least 8 pixels")
        _require(0 < self.hfov_deg < 170 and 0 < self.vfov_deg < 170, "sensor fields of view must be in (0, 170) degrees")
        _require(0 < self.min_range < self.max_range, "sensor.min_range must be positive and below sensor.max_range")


@dataclass(frozen=True)
class RobotConfig:
    """The ground robot: holonomic in the plane, yaw free, camera at a fixed height."""

    camera_height: float = 1.0
    """Camera height above the floor in metres."""
    footprint_radius: float = 0.2
    """Radius of the robot's footprint in metres, for collision checks."""
    v_max: float = 0.5
    """Maximum speed in m/s."""
    a_max: float = 0.5
    """Maximum acceleration in m/s^2 (tangential and centripetal together), for every trajectory backend."""
    yaw_rate_deg: float = 60.0
    """Maximum yaw rate in degrees per second."""
    pitch_rate_deg: float = 30.0
    """Maximum camera pitch rate in degrees per second."""
    pitch_min_deg: float = -45.0
    """Lowest camera pitch in degrees (negative looks down)."""
    pitch_max_deg: float = 30.0
    """Highest camera pitch in degrees."""

    def validate(self) -> None:
        _require(self.camera_height > 0, "robot.camera_height must be positive")
        _require(self.footprint_radius > 0, "robot.footprint_radius must be positive")
        _require(self.v_max > 0 and self.a_max > 0 and self.yaw_rate_deg > 0 and self.pitch_rate_deg > 0,
                 "robot rate limits (v_max, a_max, yaw_rate_deg, pitch_rate_deg) must be positive")
        _require(-90 <= self.pitch_min_deg <= self.pitch_max_deg <= 90, "robot pitch limits must satisfy -90 <= pitch_min_deg <= pitch_max_deg <= 90")


START_LAYOUTS = ("spread", "together")
"""capture.start_layout values (scanfleet.datasets.scenes.scene.Scene.start_poses)."""


@dataclass(frozen=True)
class CaptureConfig:
    """Where frames come from and how they are grouped into iterations."""

    source: str = "planner"
    """'planner' (autonomous: the planner's next views, rendered by the simulator), 'sweep' (a scripted
    sweep the simulator makes from the scene's floor plan), 'trajectory' (a pose file) or 'replay'
    (recorded frames, see the replay section)."""
    start_layout: str = "spread"
    """Where the robots of an autonomous capture start: 'spread' over the reachable floor (farthest-point sampling,
    each robot in its own part of the scene) or 'together' (side by side around the widest open spot, as a fleet
    leaving one base). With 'spread' on a large scene the robots' known free space can stay disconnected for the
    whole budget, and the clustering then never has a choice (bench/bench_shared_parts.py)."""
    initial_spin_views: int = 4
    """Views each robot takes at its start pose, turning in place, before the planner takes over; 4 views of the
    90 degree camera make a full turn, so a robot knows the space around itself (one view left robots in a
    corner boxed in by unknown cells until another robot came by)."""
    trajectory: str = ""
    """Path of a Parquet or CSV trajectory (robot, x, y, z, yaw, pitch or a pose per row); used when source='trajectory'."""
    views_per_iteration: int = 10
    """Views per robot grouped into one iteration of a scripted capture."""
    view_budget: int = 600
    """Maximum number of views over all robots in a run."""
    stall_iterations: int = 3
    """Stop an autonomous run ("no progress") once this many iterations in a row plan only views the fleet has taken
    already (`scanfleet.run.planning.repeats_taken_views`); 0 never stops. A reconstruction task whose uncertainty does
    not fall would otherwise keep one robot retaking one image until the budget is spent: studio seed 4 with the
    packaged models spent 100 iterations so, one view each, and its 3DGS map, overfit to that view, lost 8 dB."""
    sweep_spacing: float = 1.0
    """Distance in metres between sweep stations along a room's waypoints."""
    sweep_yaw_steps: int = 4
    """Views per sweep station, spread evenly in yaw."""
    sweep_pitches_deg: tuple[float, ...] = (-20.0, 0.0)
    """Camera pitches (degrees, positive up) taken at each yaw of a sweep station. A level camera at 1 m with a 60 degree
    vertical field of view never sees the floor within 1.7 m; -20 does (the studio sweep: 20.1 dB held-out PSNR level
    only, 22.7 dB with both)."""

    def validate(self) -> None:
        _require(self.source in ("planner", "sweep", "trajectory", "replay"),
                 f"capture.source must be 'planner', 'sweep', 'trajectory' or 'replay', not {self.source!r}")
        _require(self.start_layout in START_LAYOUTS,
                 f"capture.start_layout must be one of {', '.join(START_LAYOUTS)}, not {self.start_layout!r}")
        _require(self.initial_spin_views >= 1, "capture.initial_spin_views must be at least 1")
        _require(self.source != "trajectory" or bool(self.trajectory), "capture.source='trajectory' needs capture.trajectory=FILE (or --trajectory FILE)")
        _require(self.views_per_iteration >= 1, "capture.views_per_iteration must be at least 1")
        _require(self.view_budget >= 1, "capture.view_budget must be at least 1")
        _require(self.stall_iterations >= 0, "capture.stall_iterations must be 0 (never stop) or a number of iterations")
        _require(self.sweep_spacing > 0.05, "capture.sweep_spacing must be above 0.05 m")
        _require(self.sweep_yaw_steps >= 1, "capture.sweep_yaw_steps must be at least 1")
        _require(len(self.sweep_pitches_deg) >= 1 and all(-80 <= p <= 80 for p in self.sweep_pitches_deg),
                 "capture.sweep_pitches_deg needs at least one pitch, each within -80..80 degrees")


@dataclass(frozen=True)
class SceneImportConfig:
    """Reading a mesh file as the scene (Replica, HM3D / Habitat, ScanNet layouts or a side file; `scanfleet scenes check MESH`)."""

    up_axis: str = "auto"
    """The file's up axis: 'z', 'y' (Habitat, HM3D) or 'auto' (y for .glb/.gltf, whose standard is y up; z otherwise)."""
    scale: float = 1.0
    """Metres per file unit (0.001 for a mesh in millimetres)."""
    layout: str = "auto"
    """Where the labels are: 'auto' (found from the files beside the mesh), 'replica', 'habitat', 'scannet' or 'sidefile'."""
    class_similarity: float = 0.75
    """Cosine similarity (sentence encoder) at which a class name with no exact or synonym match takes its nearest
    ScanNet200 label; below it the name is kept as open-vocabulary text."""

    def validate(self) -> None:
        _require(self.up_axis in ("auto", "z", "y"), f"scene_import.up_axis must be auto, z or y, not {self.up_axis!r}")
        _require(self.scale > 0, "scene_import.scale must be a positive number of metres per file unit")
        _require(self.layout in ("auto", "replica", "habitat", "scannet", "sidefile"),
                 f"scene_import.layout must be auto, replica, habitat, scannet or sidefile, not {self.layout!r}")
        _require(0.0 < self.class_similarity <= 1.0, "scene_import.class_similarity must be in (0, 1]")


@dataclass(frozen=True)
class ReplayRobotConfig:
    """One recorded robot (a `[[replay.robots]]` table): its namespace, where its odometry frame sits in the world,
    and its T265 -> camera extrinsic."""

    namespace: str = ""
    """Topic namespace of the robot (`/tb0`); empty for topics at the root (one robot per bag)."""
    robot: int = -1
    """Robot id; -1: the namespace's trailing number (robots_from_namespaces) or the entry's position."""
    start: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    """Start transform world <- odom (where the T265 was at power-on): tx, ty, tz, qw, qx, qy, qz (metres), or
    x, y, z, yaw_deg for a ground robot."""
    t265_to_camera: tuple[float, ...] = ()
    """Extrinsic T265 pose frame <- colour camera, tx, ty, tz, qw, qx, qy, qz; empty: replay.t265_to_camera."""

    def start_matrix(self):
        """The 4x4 start transform."""
        import numpy as np

        from scanfleet.geometry import pose_from_translation_quat

        s = [float(v) for v in self.start]
        if len(s) == 4:
            yaw = np.radians(s[3])
            return pose_from_translation_quat(np.array(s[:3]), np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
        return pose_from_translation_quat(np.array(s[:3]), np.array(s[3:]))

    def validate(self) -> None:
        _require(len(self.start) in (4, 7), f"replay.robots[{self.namespace or self.robot}].start needs 7 numbers "
                 "(tx, ty, tz, qw, qx, qy, qz) or 4 (x, y, z, yaw_deg)")
        _require(len(self.t265_to_camera) in (0, 7), f"replay.robots[{self.namespace or self.robot}].t265_to_camera needs "
                 "7 numbers: tx, ty, tz, qw, qx, qy, qz")
        for name, q in (("start", self.start[3:] if len(self.start) == 7 else ()), ("t265_to_camera", self.t265_to_camera[3:])):
            norm = sum(float(x) ** 2 for x in q) ** 0.5
            _require(not q or abs(norm - 1.0) < 1e-3, f"replay.robots[{self.namespace or self.robot}].{name}: the quaternion "
                     f"{tuple(q)} is not unit length (norm {norm:.4f}); normalise it")


@dataclass(frozen=True)
class ReplayConfig:
    """Replaying recorded robots (ROS1 .bag, ROS2 sqlite3/mcap folders) through the same iteration DAG."""

    paths: tuple[str, ...] = ()
    """Bag files or ROS2 bag folders; several paths are one robot each (robot id = position)."""
    robots_from_namespaces: bool = False
    """Find robots from topic namespaces (/tb0/..., /tb1/...) instead of one robot per path."""
    frames_per_iteration: int = 60
    """Frames over all robots grouped into one iteration, in time order (0: group by iteration_seconds). Each iteration
    trains 3DGS for gaussians.steps steps and runs the planner stages, so fewer, larger iterations replay faster
    (bench/bench_replay.py)."""
    iteration_seconds: float = 0.0
    """Group frames into iterations of this many seconds of recording (used when frames_per_iteration is 0)."""
    estimate_start_transforms: bool = False
    """Place each robot in the common world frame by ICP of its first depth frames against the first robot's."""
    color_depth_tolerance_s: float = 0.010
    """Colour and depth stamps closer than this (s) form one frame."""
    pose_tolerance_s: float = 0.050
    """A frame needs odometry within this many seconds (poses are slerped between samples)."""
    t265_to_camera: tuple[float, ...] = (0.0, 0.0, 0.0, 0.5, -0.5, 0.5, -0.5)
    """Extrinsic T265 pose frame <- colour camera as tx, ty, tz, qw, qx, qy, qz; the default is the
    ROS-body-to-optical axis change with zero offset: measure your mount."""
    undistort: bool = True
    """Undistort colour and depth on ingest when camera_info carries distortion."""
    robots: tuple[ReplayRobotConfig, ...] = ()
    """Per-robot start transforms and extrinsics: `[[replay.robots]]` tables in a TOML/JSON config (namespace, start,
    t265_to_camera) or `--robot-start NS=...` on the command line. With estimate_start_transforms they are ICP's initial
    guesses."""
    icp_min_fitness: float = 0.6
    """ICP start estimation: least share of a robot's points with a match within 0.25 m, else the run stops."""
    icp_max_rmse_m: float = 0.03
    """ICP start estimation: largest point-to-plane RMSE (metres) of those matches, else the run stops."""
    icp_min_overlap: float = 0.4
    """ICP start estimation: least share of a robot's points within 0.1 m of the reference after alignment."""
    image_width_limit: int = 160
    """Frames wider than this are downscaled by an integer factor on reading (640 x 480 -> 160 x 120; block-mean colour,
    block-median depth), the resolution the maps' defaults are tuned for; 0 keeps the recorded resolution."""
    keyframe_translation_m: float = 0.15
    """A robot's frame is replayed when its camera moved at least this far since its last replayed frame (or turned
    keyframe_rotation_deg); both 0 replay every frame."""
    keyframe_rotation_deg: float = 15.0
    """See keyframe_translation_m: the turn, degrees, that makes a frame a keyframe."""
    background_read: bool = True
    """Read and decode the recording in a background thread while the first iterations run."""

    def validate(self) -> None:
        for r in self.robots:
            r.validate()
        ids = [r.robot for r in self.robots if r.robot >= 0]
        _require(len(set(ids)) == len(ids), f"replay.robots has duplicate robot ids {ids}")
        names = [r.namespace for r in self.robots if r.namespace]
        _require(len(set(names)) == len(names), f"replay.robots has duplicate namespaces {names}")
        _require(self.image_width_limit >= 0, "replay.image_width_limit must be >= 0 pixels (0: no downscaling)")
        _require(self.keyframe_translation_m >= 0 and self.keyframe_rotation_deg >= 0,
                 "replay.keyframe_translation_m and keyframe_rotation_deg must be >= 0 (0 and 0 replay every frame)")
        _require(0 <= self.icp_min_fitness <= 1 and 0 <= self.icp_min_overlap <= 1 and self.icp_max_rmse_m > 0,
                 "replay.icp_min_fitness and icp_min_overlap must be in [0, 1], icp_max_rmse_m positive")
        _require(self.frames_per_iteration >= 0, "replay.frames_per_iteration must be >= 0")
        _require(self.frames_per_iteration > 0 or self.iteration_seconds > 0,
                 "replay needs frames_per_iteration > 0 or iteration_seconds > 0")
        _require(self.color_depth_tolerance_s > 0 and self.pose_tolerance_s > 0, "replay tolerances must be positive")
        _require(len(self.t265_to_camera) == 7, "replay.t265_to_camera needs 7 numbers: tx,ty,tz,qw,qx,qy,qz")


@dataclass(frozen=True)
class IngestConfig:
    """The ingest stage: frames from a source into the frames table."""

    png_compression: int = 1
    """zlib level of the PNG images stored in the frames table (0-9; 1 is fast and still compact)."""

    def validate(self) -> None:
        _require(0 <= self.png_compression <= 9, "ingest.png_compression must be in 0..9")


@dataclass(frozen=True)
class TsdfConfig:
    """The TSDF map (ASH: Open3D's VoxelBlockGrid)."""

    voxel_size: float = 0.03
    """TSDF voxel edge in metres."""
    trunc_voxels: float = 4.0
    """Truncation distance in voxels."""
    block_resolution: int = 8
    """Voxels per block edge."""
    block_count: int = 40000
    """Preallocated hash capacity in blocks; the map grows past it, at a cost."""
    depth_max: float = 5.0
    """Depth beyond this (metres) is not integrated."""
    min_weight: int = 1
    """A voxel is meshed (and gives surface points) when at least this many frames were integrated into it. It
    replaces `weight_threshold`, which was passed to Open3D's extract_triangle_mesh as is: that test is strict
    (weight > threshold), so the old default 1.0 dropped every surface seen in one frame only: the spin's whole
    first map on house (MS3DSR then found no surface and stopped), and on finished runs 2-3 % of the observable
    recall (bench/RESULTS.md). Runs stored with weight_threshold t read back as min_weight floor(t) + 1."""

    def validate(self) -> None:
        _require(0.005 <= self.voxel_size <= 0.5, "tsdf.voxel_size must be in [0.005, 0.5] m")
        _require(1.0 <= self.trunc_voxels <= 20.0, "tsdf.trunc_voxels must be in [1, 20]")
        _require(self.block_resolution in (4, 8, 16), "tsdf.block_resolution must be 4, 8 or 16")
        _require(self.block_count >= 100, "tsdf.block_count must be at least 100")
        _require(self.depth_max > 0, "tsdf.depth_max must be positive")
        _require(self.min_weight >= 1, "tsdf.min_weight must be at least 1 (a voxel no frame reached has no surface)")


@dataclass(frozen=True)
class OccupancyConfig:
    """The 3D occupancy grid: unknown / free / occupied, with free space carved along each ray."""

    resolution: float = 0.1
    """Cell edge in metres."""
    ray_stride: int = 0
    """Use every ray_stride-th pixel in each direction for the ray updates; 0 = automatic (rays about a cell apart at 3 m)."""
    log_odds_hit: float = 0.85
    """Log-odds added to the cell of a depth return."""
    log_odds_miss: float = -0.4
    """Log-odds added to each cell a ray passes through before its return."""
    log_odds_min: float = -2.0
    """Lower clamp of the log-odds."""
    log_odds_max: float = 3.5
    """Upper clamp of the log-odds."""
    occupied_threshold: float = 0.0
    """Observed cells with log-odds above this are occupied, the rest free."""
    margin: float = 0.5
    """Margin in metres added around the scene bounds to size the grid."""

    def validate(self) -> None:
        _require(0.02 <= self.resolution <= 1.0, "occupancy.resolution must be in [0.02, 1.0] m")
        _require(self.ray_stride >= 0, "occupancy.ray_stride must be 0 (automatic) or a positive stride")
        _require(self.log_odds_hit > 0 > self.log_odds_miss, "occupancy.log_odds_hit must be positive and log_odds_miss negative")
        _require(self.log_odds_min < self.occupied_threshold < self.log_odds_max, "occupancy.occupied_threshold must lie between log_odds_min and log_odds_max")
        _require(self.margin >= 0, "occupancy.margin must be non-negative")


@dataclass(frozen=True)
class FrontierConfig:
    """Frontier cells (known-free cells next to unknown ones) and their clusters, after FUEL."""

    z_min: float = 0.2
    """Lowest frontier cell centre, metres above the floor (below, the camera sees too little to matter)."""
    z_max: float = 2.0
    """Highest frontier cell centre, metres above the floor."""
    unknown_connectivity: int = 6
    """Neighbourhood that makes a free cell a frontier when one neighbour is unknown: 6 (faces) or 26."""
    min_cluster_size: int = 15
    """Smallest 26-connected group of frontier cells kept as a cluster (smaller groups are ignored)."""
    split_width: float = 2.0
    """A cluster is split in two along its first principal axis (xy) while its extent along it is larger (m)."""
    update_margin_cells: int = 2
    """Cells added around the grid's changed box before frontiers are recomputed inside it."""
    max_visits: int = 2
    """Frontier cells stop counting once robots reached a viewpoint of their cluster this many times and they stayed frontiers (cells next to unknown space no view reaches); 0 keeps them forever."""

    def validate(self) -> None:
        _require(self.z_max > self.z_min, "frontiers.z_max must be above frontiers.z_min")
        _require(self.unknown_connectivity in (6, 26), "frontiers.unknown_connectivity must be 6 or 26")
        _require(self.min_cluster_size >= 1, "frontiers.min_cluster_size must be at least 1")
        _require(self.split_width > 0.1, "frontiers.split_width must be above 0.1 m")
        _require(self.update_margin_cells >= 1, "frontiers.update_margin_cells must be at least 1")
        _require(0 <= self.max_visits <= 255, "frontiers.max_visits must be in [0, 255]")


@dataclass(frozen=True)
class EsdfConfig:
    """The 2D clearance map of a ground robot, from the occupancy grid."""

    floor_z: float = 0.0
    """World z of the floor in metres."""
    obstacle_z_min: float = 0.1
    """Occupied cells from this height above the floor (m) block the robot ..."""
    robot_top: float = 1.2
    """... up to this height above the floor (m): the robot's body and camera mast."""
    unknown_as_obstacle: bool = True
    """Treat columns whose camera-height cell is unknown as obstacles for planning (safe: paths stay in known space)."""
    safety_margin: float = 0.05
    """Clearance kept on top of the footprint radius (m): traversable cells have ESDF >= footprint + margin."""
    robots_clear_unknown: bool = True
    """Unknown columns within footprint + margin + one cell of a robot count as free: a robot stands in free space."""
    low_check_height: float = 0.6
    """A column also counts as unknown until one of its cells from obstacle_z_min up to this height (m above the floor) was observed, so that low furniture the camera has not seen yet is not driven into; 0 turns the check off."""
    low_check_free_radius: float = 0.8
    """... except within this distance (m) of a robot: a camera at 1 m with a 30 degree half field of view cannot see that low close to itself."""

    def validate(self) -> None:
        _require(self.robot_top > self.obstacle_z_min >= 0, "esdf.robot_top must be above esdf.obstacle_z_min >= 0")
        _require(self.safety_margin >= 0, "esdf.safety_margin must be non-negative")
        _require(self.low_check_height >= 0 and self.low_check_free_radius >= 0, "esdf.low_check_height and esdf.low_check_free_radius must be non-negative")


@dataclass(frozen=True)
class ExplorationTaskConfig:
    """Exploration tasks: one viewpoint per frontier cluster, the candidate that sees most of it."""

    source: str = "frontiers"
    """The exploration task generator: 'frontiers' (one viewpoint per frontier cluster, FUEL) or 'surface_elements'
    (MS3DSR's viewpoints along the normals of surface-frontier elements, `scanfleet.stages.ms3dsr`)."""
    radii: tuple[float, ...] = (1.5, 2.0, 2.5)
    """Radii (m) of the circles of candidate viewpoints around a cluster's centre."""
    angle_step_deg: float = 15.0
    """Angular step (degrees) between candidates on a circle."""
    use_pitch: bool = False
    """Choose the camera pitch per viewpoint within the robot's limits (variant V2); False keeps pitch 0 (V1)."""
    pitch_step_deg: float = 15.0
    """Step (degrees) of the pitch values tried when use_pitch is set."""
    max_gain_cells: int = 64
    """At most this many of a cluster's cells (evenly subsampled) are tested for visibility; the gain is rescaled."""
    gain_range: float = 4.5
    """Frontier cells farther than this from a viewpoint (m) do not count (kept below the sensor's max range)."""
    min_gain: float = 5.0
    """A cluster whose best viewpoint sees fewer frontier cells than this gets no task."""
    ray_step_cells: float = 1.0
    """Step of the occlusion ray cast, in cells."""

    def validate(self) -> None:
        _require(self.source in ("frontiers", "surface_elements"),
                 f"tasks.source must be 'frontiers' or 'surface_elements', not {self.source!r}")
        _require(len(self.radii) >= 1 and all(r > 0 for r in self.radii), "tasks.radii must be positive")
        _require(0 < self.angle_step_deg <= 180, "tasks.angle_step_deg must be in (0, 180]")
        _require(0 < self.pitch_step_deg <= 90, "tasks.pitch_step_deg must be in (0, 90]")
        _require(self.max_gain_cells >= 1, "tasks.max_gain_cells must be at least 1")
        _require(self.gain_range > 0, "tasks.gain_range must be positive")
        _require(self.min_gain >= 0, "tasks.min_gain must be non-negative")
        _require(0.2 <= self.ray_step_cells <= 2.0, "tasks.ray_step_cells must be in [0.2, 2]")


CLUSTER_METHODS = ("plain", "improved_kmeans", "acams", "ms3dsr")
RECON_SOURCES = ("none", "surface", "semantic", "incompleteness")


@dataclass(frozen=True)
class ClusterConfig:
    """Multi-robot assignment: the method, and the baseline's K-means on task positions with Hungarian matching to robots."""

    method: str = "improved_kmeans"
    """'plain' (K-means + Hungarian, below), 'improved_kmeans' (the paper's, per mode; see the improved_kmeans section,
    whose capacity_model 'dong' is Dong et al. 2019's), or a baseline's own assignment: 'acams' (modified MDMTSP by
    iterative insertion) or 'ms3dsr' (TSP-greedy allocation)."""
    n_init: int = 4
    """K-means restarts (k-means++ seeding); the lowest inertia wins."""
    max_iter: int = 50
    """Lloyd iterations per restart."""
    seed: int = 0
    """Seed of the k-means++ seeding (the result is deterministic for a seed)."""

    def validate(self) -> None:
        _require(self.method in CLUSTER_METHODS, f"cluster.method must be one of {CLUSTER_METHODS}, not {self.method!r}")
        _require(self.n_init >= 1 and self.max_iter >= 1, "cluster.n_init and cluster.max_iter must be at least 1")


@dataclass(frozen=True)
class PathConfig:
    """Single-robot planning: open ATSP tour over the robot's tasks, then the executed path."""

    solver: str = "auto"
    """ATSP solver: 'auto' (exact Held-Karp up to held_karp_max_tasks, OR-tools above), 'held_karp', 'ortools', 'greedy', 'elkai' (optional, non-commercial)."""
    held_karp_max_tasks: int = 12
    """Largest tour solved exactly by dynamic programming under solver='auto'."""
    ortools_time_limit_s: float = 0.0
    """Guided local search time of the OR-tools solver per tour (s); 0 (default): first solution plus plain local search to a local optimum, which is deterministic (a time limit makes tours depend on the machine's speed)."""
    l_exec: float = 6.0
    """Executed path length per robot and iteration (m), the paper's L_exec."""
    sample_dt: float = 0.4
    """A view is taken every sample_dt seconds of travel."""
    trajectory_dt: float = 0.1
    """Time step of the trajectories table (s)."""
    max_views_per_robot: int = 40
    """Cap on the views a robot takes in one iteration (turning in place also takes views)."""
    view_at_tasks: bool = True
    """Also take a view exactly at each task reached (the step is cut short there)."""
    trajectory_backend: str = "bspline"
    """How the executed path is timed and sampled, for every method: 'bspline' (an optimised B-spline through the legs,
    see the bspline section, timed per segment under robot.v_max / robot.a_max) or 'polyline' (for debugging: the grid
    path's straight segments with a trapezoidal speed profile, at rest at each vertex, under the same limits)."""
    snap_radius: float = 1.0
    """A robot or task off the traversable map is moved to the nearest traversable cell within this distance (m)."""

    def validate(self) -> None:
        _require(self.solver in ("auto", "held_karp", "ortools", "greedy", "elkai"),
                 f"paths.solver must be auto, held_karp, ortools, greedy or elkai, not {self.solver!r}")
        _require(1 <= self.held_karp_max_tasks <= 16, "paths.held_karp_max_tasks must be in [1, 16]")
        _require(self.ortools_time_limit_s >= 0, "paths.ortools_time_limit_s must be non-negative")
        _require(self.l_exec > 0, "paths.l_exec must be positive")
        _require(self.sample_dt > 0 and self.trajectory_dt > 0, "paths.sample_dt and paths.trajectory_dt must be positive")
        _require(self.max_views_per_robot >= 1, "paths.max_views_per_robot must be at least 1")
        _require(self.snap_radius >= 0, "paths.snap_radius must be non-negative")
        _require(self.trajectory_backend in ("polyline", "bspline"),
                 f"paths.trajectory_backend must be 'polyline' or 'bspline', not {self.trajectory_backend!r}")


@dataclass(frozen=True)
class PlanningConfig:
    """All planner sections together."""

    frontiers: FrontierConfig = field(default_factory=FrontierConfig)
    esdf: EsdfConfig = field(default_factory=EsdfConfig)
    tasks: ExplorationTaskConfig = field(default_factory=ExplorationTaskConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    paths: PathConfig = field(default_factory=PathConfig)

    def validate(self) -> "PlanningConfig":
        """Check every section; raise ConfigError naming the problem. Returns self."""
        for section in (self.frontiers, self.esdf, self.tasks, self.cluster, self.paths):
            section.validate()
        return self


@dataclass(frozen=True)
class SimDetectorConfig:
    """The simulated open-vocabulary 2D detector (`sim` proposer); its model is in `scanfleet.stages.proposals`."""

    seed: int = 0
    """Seed of the detector's randomness; with the frame's robot, time and instance id it fixes every draw."""
    min_pixels: int = 8
    """An instance with fewer visible pixels than this is missed ..."""
    min_pixel_fraction: float = 0.002
    """... or with fewer than this share of the image's pixels (the larger of the two applies)."""
    max_hidden_boundary: float = 0.6
    """An instance is missed when more than this share of its silhouette lies on the image border or against a nearer
    surface (in the apartment sweep, 11 % of the objects' views; the median view has 0.35)."""
    occlusion_depth_margin: float = 0.05
    """A neighbouring pixel occludes when it is nearer by more than this (metres)."""
    random_miss_rate: float = 0.03
    """Chance that a detectable instance is missed anyway."""
    reference_pixel_fraction: float = 0.06
    """Visible pixels (as a share of the image) at which the size term of the visibility saturates at 1."""
    true_probability_min: float = 0.3
    """At visibility 0 a mask's feature gives its true label this probability under the objectness softmax ...
    (the weight a of the true category's embedding is solved per object for it)"""
    true_probability_max: float = 0.97
    """... and this one at visibility 1 (linear in between)."""
    calibration_scale: float = 50.0
    """Softmax scale the detector calibrates against: keep it equal to segment.softmax_scale."""
    clean_weight_min: float = 0.0
    """Lower clamp of the weight a."""
    clean_weight_max: float = 1.0
    """Upper clamp of the weight a."""
    object_confusion: float = 0.95
    """Share of the (1 - a) part that goes to the object's own ambiguity (fixed per object, like a detector that
    keeps hesitating between cabinet and kitchen cabinet for this one); the rest goes to confusers drawn in every view."""
    object_confusers: int = 3
    """Confusers fixed per object ..."""
    confusers: int = 2
    """... and confusers drawn per view; all come from the most similar labels ..."""
    confuser_pool: int = 8
    """... among this many nearest labels of the true one in the vocabulary."""
    confusion_concentration: float = 5.0
    """Dirichlet concentration of the confusers' weights: large spreads the confusion evenly (an unsure detector,
    low objectness), small lets one confuser dominate (a confidently wrong detector, high objectness)."""
    feature_noise: float = 0.1
    """Expected L2 norm of the isotropic Gaussian noise added to the feature before normalising."""
    boundary_jitter: float = 0.5
    """Chance that a mask is eroded or dilated by one pixel (half each)."""
    band_drop: float = 0.3
    """Chance that a boundary band on one random side of the mask is dropped."""
    band_width_px: int = 2
    """Width in pixels of the dropped boundary band."""
    detect_structure: bool = True
    """Detect walls, floor and ceiling too (as OVIR-3D does with a generic vocabulary); False skips them."""
    structure_labels: tuple[str, ...] = ("wall", "floor", "ceiling")
    """Categories treated as structure (skipped when detect_structure is False, left out of object recall)."""

    def validate(self) -> None:
        _require(self.min_pixels >= 1, "segment.sim.min_pixels must be at least 1")
        _require(0 <= self.min_pixel_fraction < 1, "segment.sim.min_pixel_fraction must be in [0, 1)")
        _require(0 < self.max_hidden_boundary <= 1, "segment.sim.max_hidden_boundary must be in (0, 1]")
        _require(self.occlusion_depth_margin >= 0, "segment.sim.occlusion_depth_margin must be non-negative")
        _require(0 <= self.random_miss_rate < 1, "segment.sim.random_miss_rate must be in [0, 1)")
        _require(0 < self.reference_pixel_fraction <= 1, "segment.sim.reference_pixel_fraction must be in (0, 1]")
        _require(0 <= self.clean_weight_min <= self.clean_weight_max <= 1,
                 "segment.sim needs 0 <= clean_weight_min <= clean_weight_max <= 1")
        _require(0 < self.true_probability_min <= self.true_probability_max < 1,
                 "segment.sim needs 0 < true_probability_min <= true_probability_max < 1")
        _require(self.calibration_scale > 0, "segment.sim.calibration_scale must be positive")
        _require(0 <= self.confusers <= self.confuser_pool and 0 <= self.object_confusers <= self.confuser_pool,
                 "segment.sim.confusers and object_confusers must be in [0, confuser_pool]")
        _require(0 <= self.object_confusion <= 1, "segment.sim.object_confusion must be in [0, 1]")
        _require(self.confusion_concentration > 0, "segment.sim.confusion_concentration must be positive")
        _require(self.feature_noise >= 0, "segment.sim.feature_noise must be non-negative")
        _require(0 <= self.boundary_jitter <= 1 and 0 <= self.band_drop <= 1, "segment.sim mask chances must be in [0, 1]")
        _require(self.band_width_px >= 1, "segment.sim.band_width_px must be at least 1")


@dataclass(frozen=True)
class ClipProposerConfig:
    """The `clip` proposer for real images: depth-discontinuity masks, features from an open_clip image tower."""

    model_name: str = "ViT-B-32"
    """open_clip architecture name of the weights (e.g. ViT-B-32, ViT-B-16)."""
    weights: str = ""
    """Path of a local open_clip checkpoint (.pt/.bin/.safetensors); nothing is downloaded."""
    device: str = "cpu"
    """torch device of the encoder."""
    prompt: str = "a photo of a {}"
    """Text prompt of each vocabulary label for the CLIP text tower."""
    depth_edge_relative: float = 0.04
    """Neighbouring pixels whose depths differ by more than this share of the nearer depth are split ..."""
    depth_edge_absolute: float = 0.03
    """... plus this many metres."""
    color_edge: float = 90.0
    """Neighbouring pixels whose RGB values differ by more than this (sum of absolute differences, 0-765) are split; 0 disables."""
    min_mask_fraction: float = 0.004
    """Connected regions smaller than this share of the image are not proposed."""
    max_masks: int = 24
    """At most this many masks per frame (the largest)."""
    crop_padding: float = 0.1
    """Context added around a mask's bounding box, as a share of its size, before the crop is encoded."""
    batch_size: int = 16
    """Crops encoded per forward pass."""

    def validate(self) -> None:
        _require(self.depth_edge_relative >= 0 and self.depth_edge_absolute >= 0, "segment.clip depth edge thresholds must be non-negative")
        _require(self.color_edge >= 0, "segment.clip.color_edge must be non-negative")
        _require(0 <= self.min_mask_fraction < 1, "segment.clip.min_mask_fraction must be in [0, 1)")
        _require(self.max_masks >= 1 and self.batch_size >= 1, "segment.clip.max_masks and batch_size must be at least 1")
        _require(self.crop_padding >= 0, "segment.clip.crop_padding must be non-negative")
        _require("{}" in self.prompt, "segment.clip.prompt must contain {} where the label goes")


@dataclass(frozen=True)
class PackagedProposerConfig:
    """The `packaged` proposer: MobileSAM masks, SSD-MobileNetV2 COCO and EfficientNet-lite3 labels (weights from PyPI packages)."""

    encoder_size: int = 512
    """MobileSAM's input side (px, multiple of 64, <= 1024 as trained): the frame is resized so its long side is this.
    512 costs about a third of 1024's 4 s per frame here and keeps box-prompted IoU above 0.99 on simple shapes."""
    detector_min_score: float = 0.3
    """SSD detections below this score are not used as box prompts."""
    grid_points: int = 4
    """Point prompts on a grid_points x grid_points grid (0: boxes only) find what the detector does not; a point
    inside an already accepted mask is skipped. Each costs a mask decoding (about 0.1 s at encoder_size 512)."""
    min_predicted_iou: float = 0.8
    """A point-prompted mask is kept when MobileSAM's own IoU estimate reaches this ..."""
    min_stability: float = 0.85
    """... and its stability (area at logit > +1 over area at logit > -1) reaches this."""
    min_mask_fraction: float = 0.01
    """Masks smaller than this share of the image are dropped."""
    max_mask_fraction: float = 0.9
    """Masks larger than this share of the image are dropped (a whole-view mask says nothing)."""
    duplicate_iou: float = 0.7
    """A mask overlapping an already kept (higher-scored) one by this IoU is a duplicate."""
    max_masks: int = 12
    """At most this many masks per frame (by score)."""
    detector_weight: float = 0.5
    """Share of a box-prompted mask's label distribution that comes from its detection (the rest from the classifier)."""
    structure_from_geometry: bool = True
    """Label a mask 'wall', 'floor' or 'ceiling' when its depth is one large plane that is vertical / horizontal
    below / above the camera (depth and pose only): neither packaged model knows these classes."""
    structure_min_extent: float = 0.5
    """m: the plane must span this much (5-95 % range of its points) in both in-plane directions."""
    structure_confidence: float = 0.9
    """The probability the geometric rule puts on its structure label."""
    min_label_mass: float = 0.05
    """A mask whose distribution puts less than this on matched ScanNet200 labels is not proposed (nothing known)."""
    crop_padding: float = 0.1
    """Context around a mask's box, as a share of its size, in the classifier's crop (outside the mask: the crop's mean colour)."""
    match_similarity: float = 0.75
    """Replaces segment.match_similarity with this proposer: its mask features are label mixtures, so two views of
    one object agree less than the sim detector's (whose 0.9 was tuned on it)."""
    merge_similarity: float = 0.75
    """Replaces segment.merge_similarity with this proposer."""
    threads: int = 0
    """torch and OpenCV threads of the packaged models while they run (0: one, so their masks do not depend on the
    machine's cores; more is faster, and the masks then depend on the count in their last bits)."""

    def validate(self) -> None:
        _require(self.encoder_size % 64 == 0 and 256 <= self.encoder_size <= 1024,
                 "segment.packaged.encoder_size must be a multiple of 64 in [256, 1024]")
        _require(0 <= self.detector_min_score <= 1, "segment.packaged.detector_min_score must be in [0, 1]")
        _require(0 <= self.grid_points <= 32, "segment.packaged.grid_points must be in [0, 32]")
        for name in ("min_predicted_iou", "min_stability", "duplicate_iou", "detector_weight", "min_label_mass"):
            _require(0 <= getattr(self, name) <= 1, f"segment.packaged.{name} must be in [0, 1]")
        _require(0 <= self.min_mask_fraction < self.max_mask_fraction <= 1,
                 "segment.packaged needs 0 <= min_mask_fraction < max_mask_fraction <= 1")
        _require(self.max_masks >= 1, "segment.packaged.max_masks must be at least 1")
        _require(self.crop_padding >= 0, "segment.packaged.crop_padding must be non-negative")
        for name in ("match_similarity", "merge_similarity"):
            _require(-1 <= getattr(self, name) <= 1, f"segment.packaged.{name} must be in [-1, 1]")
        _require(self.threads >= 0, "segment.packaged.threads must be non-negative")
        _require(self.structure_min_extent > 0 and 0 < self.structure_confidence <= 1,
                 "segment.packaged needs structure_min_extent > 0 and structure_confidence in (0, 1]")


PROPOSERS = ("auto", "sim", "packaged", "clip")
KEYFRAME_POLICIES = ("auto", "all", "motion")
OBJECTNESS_CONTROLS = ("observed", "shuffled", "uniform")


@dataclass(frozen=True)
class SegmentConfig:
    """Online 3D instance segmentation: 2D proposals fused onto the surface points S (OVIR-3D style)."""

    proposer: str = "auto"
    """'sim' (simulated detector from the renderer's instance ids and categories: fast, but it is given the ground
    truth), 'packaged' (MobileSAM + COCO detector + ImageNet classifier on the RGB image, weights from PyPI packages),
    'clip' (image backend with local open_clip weights), or 'auto': 'sim' on built-in scenes and on meshes with
    instance labels, 'packaged' on replayed recordings and on meshes without labels."""
    keyframes: str = "auto"
    """Which frames are segmented: 'all', 'motion' (a frame whose camera is within keyframe_translation and
    keyframe_rotation_deg of an earlier keyframe adds no view and is skipped), 'auto' ('all' for the sim detector,
    'motion' for the image proposers, whose cost is seconds per frame)."""
    keyframe_translation: float = 0.5
    """m: a keyframe's camera is at least this far from every earlier keyframe's ..."""
    keyframe_rotation_deg: float = 30.0
    """... or looks at least this many degrees away from it (the viewing directions' angle)."""
    max_keyframes: int = 4
    """'motion': at most this many keyframes per iteration (0: no cap), spread evenly over the frames that add view,
    so the segment stage's cost per iteration is bounded whatever the robots' speed (the others stay unsegmented
    and a later iteration's frames may cover them)."""
    objectness_control: str = "observed"
    """'observed' (the paper's C^1 from what was seen); controls that cut C^1 from the observations while keeping
    the labels: 'shuffled' permutes the iteration's C^1 values among the instances (same distribution, so O_rec keeps
    its size), 'uniform' draws each C^1 from U(0, 1); both seeded by (control_seed, iteration)."""
    control_seed: int = 0
    """Seed of the objectness control's draws."""
    voxel_size: float = 0.05
    """Edge (m) of the grid that keys instance points: instances own voxels, so S may change between iterations."""
    projection: str = "surface"
    """How masks land on S: 'surface' projects every surface point into the view and keeps those on a mask pixel
    whose depth shows them (all of S under the mask, however dense S is); 'nearest' back-projects each mask pixel
    and snaps it to the nearest surface point within projection_radius (one point per pixel)."""
    projection_radius: float = 0.05
    """Distance (m): 'nearest' snaps a back-projected pixel to a surface point this close; 'surface' accepts a point
    whose depth is this close to the pixel's (plus the slack below)."""
    projection_slack_pixels: float = 1.0
    """'surface' also accepts this many pixel footprints (depth / focal length) of depth difference, for slanted surfaces."""
    depth_max: float = 5.0
    """Mask pixels deeper than this (m) are not projected."""
    min_region_voxels: int = 3
    """A projected region on fewer voxels than this is dropped (a mask with no usable depth)."""
    match_overlap: float = 0.4
    """A region joins the instances whose contact with it reaches this: the share of the smaller of the two voxel
    sets that lies in, or next to (26-neighbourhood), the other (a view that sees another side of an object touches
    what earlier views saw of it). When a region joins several instances they are merged into the oldest ..."""
    match_similarity: float = 0.9
    """... provided the cosine between the mask feature and the instance feature reaches this. Tuned on the sim
    detector: views of one object have cosine above 0.98 in 95 % of pairs, objects of other categories below 0.76 and
    other objects of the same category below 0.87 in half of the pairs. Re-tune for the clip backend."""
    merge_overlap: float = 0.5
    """Two instances merge when their contact (as for match_overlap) reaches this ..."""
    merge_similarity: float = 0.9
    """... and their features' cosine reaches this."""
    min_instance_points: int = 10
    """Instances owning fewer surface points than this are left out of the artifacts (they stay in the state)."""
    min_detections: int = 1
    """Instances fused from fewer detections than this are left out of the artifacts."""
    softmax_scale: float = 50.0
    """lambda_e: cosine similarities to the vocabulary are scaled by this before the softmax."""
    c_min: float = 0.2
    """C_min: instances with objectness below this are taken as noise and are not reconstruction instances."""
    c_max: float = 0.6
    """C_max: instances with objectness above this count as well reconstructed and are not reconstruction instances."""
    top_k: int = 3
    """Labels with scores kept per instance in the instances table."""
    plot_z_max: float = 1.9
    """The top-down instance map leaves out surface points above this height (m), so the ceiling does not hide the room."""
    sim: SimDetectorConfig = field(default_factory=SimDetectorConfig)
    """The simulated detector."""
    clip: ClipProposerConfig = field(default_factory=ClipProposerConfig)
    """The image backend."""
    packaged: PackagedProposerConfig = field(default_factory=PackagedProposerConfig)
    """The packaged-model proposer."""

    def validate(self) -> None:
        _require(self.proposer in PROPOSERS, f"segment.proposer must be one of {', '.join(PROPOSERS)}, not {self.proposer!r}")
        _require(self.keyframes in KEYFRAME_POLICIES, f"segment.keyframes must be one of {', '.join(KEYFRAME_POLICIES)}, not {self.keyframes!r}")
        _require(self.max_keyframes >= 0, "segment.max_keyframes must be non-negative (0: no cap)")
        _require(self.keyframe_translation >= 0 and 0 <= self.keyframe_rotation_deg <= 180,
                 "segment.keyframe_translation must be >= 0 and keyframe_rotation_deg in [0, 180]")
        _require(self.objectness_control in OBJECTNESS_CONTROLS,
                 f"segment.objectness_control must be one of {', '.join(OBJECTNESS_CONTROLS)}, not {self.objectness_control!r}")
        _require(0.005 <= self.voxel_size <= 0.5, "segment.voxel_size must be in [0.005, 0.5] m")
        _require(self.projection in ("surface", "nearest"), f"segment.projection must be 'surface' or 'nearest', not {self.projection!r}")
        _require(self.projection_radius > 0, "segment.projection_radius must be positive")
        _require(self.projection_slack_pixels >= 0, "segment.projection_slack_pixels must be non-negative")
        _require(self.depth_max > 0, "segment.depth_max must be positive")
        _require(self.min_region_voxels >= 1, "segment.min_region_voxels must be at least 1")
        for name in ("match_overlap", "merge_overlap"):
            _require(0 < getattr(self, name) <= 1, f"segment.{name} must be in (0, 1]")
        for name in ("match_similarity", "merge_similarity"):
            _require(-1 <= getattr(self, name) <= 1, f"segment.{name} must be in [-1, 1]")
        _require(self.min_instance_points >= 1 and self.min_detections >= 1, "segment.min_instance_points and min_detections must be at least 1")
        _require(self.softmax_scale > 0, "segment.softmax_scale must be positive")
        _require(0 <= self.c_min <= self.c_max <= 1, "segment needs 0 <= c_min <= c_max <= 1")
        _require(self.top_k >= 1, "segment.top_k must be at least 1")
        self.sim.validate()
        self.clip.validate()
        self.packaged.validate()


@dataclass(frozen=True)
class GaussianUpdateConfig:
    """Seeding, optimisation and pruning of the global Gaussian map in update_gaussians."""

    sh_degree: int = 0
    """SH degree of the colours: 0 (view-independent, default on the CPU) up to 3 (the paper's value)."""
    max_gaussians: int = 300_000
    """Cap on the map size; seeding beyond it keeps a random subset of the new seeds and warns."""
    steps: int = 40
    """Adam steps of every update_gaussians call, whatever its number of new frames (plus steps_per_new_frame per new
    frame); each step renders frames_per_step frames. A fixed 200 made the studio sweep's online curve unstable (a dip
    of 8 dB in an iteration that trained 200 steps on a few new frames): the steps grow with the new frames instead."""
    steps_per_new_frame: float = 2.0
    """Extra Adam steps per new frame of the update, on top of `steps`: make run's updates of ~120 new frames train
    280 steps (40 before, a third of a visit per frame), an update of a few frames stays near 40. Measured on make
    run's 600 views replayed as a fixed capture (README, "3D Gaussian splatting"): 23.85 dB held-out PSNR with 40 steps,
    24.90 with 2 per frame and keyframe_sample 64 (25.15 with seed_pixel_stride 2 besides)."""
    frames_per_step: int = 1
    """Frames rendered (and their losses summed) per Adam step."""
    keyframe_sample: int = 64
    """Older keyframes drawn at random from the pool to train beside the new frames (fights forgetting; on the studio
    sweep 16 gave 23.2 dB held-out PSNR against 22.0 with 4; on the apartment sweep with 200 steps, 64 gave 26.7 dB
    after the second update against 26.0 with 16)."""
    new_frame_share: float = 0.35
    """Fraction of steps that train on a new frame; the rest train on the sampled older keyframes. On the studio sweep
    with the steps above, 0.5 lost 1.0 dB of held-out PSNR over its last two iterations (forgetting; 24.1 -> 23.1),
    0.35 lost 0.5 and ended at 23.6."""
    lr_means: float = 5e-4
    """Adam learning rate of the means, metres. Kept low: with 2e-3 the means drifted off the surface (a fifth of them
    more than 5 cm from the true surface after 8 updates), so the ASH-guided prune cut holes (studio sweep 18.6 dB;
    22.7 dB with 5e-4)."""
    lr_log_scales: float = 5e-3
    """Adam learning rate of log(scale)."""
    lr_quats: float = 1e-3
    """Adam learning rate of the (unnormalised) quaternions."""
    lr_opacity_logits: float = 5e-2
    """Adam learning rate of the opacity logits."""
    lr_sh_dc: float = 5e-3
    """Adam learning rate of the degree-0 SH coefficients."""
    lr_sh_rest: float = 2.5e-4
    """Adam learning rate of the higher SH bands."""
    lambda_depth: float = 0.5
    """Weight of the L1 depth loss (metres) beside the L1 colour loss."""
    ssim_weight: float = 0.2
    """Weight w of SSIM in the colour loss (1 - w) L1 + w (1 - SSIM), 3DGS's 0.2; 0 skips SSIM (on the studio sweep
    0.2 gave +0.2 dB at no measurable cost)."""
    seed_alpha_threshold: float = 0.5
    """Seed new Gaussians where the current render's alpha is below this."""
    seed_depth_error: float = 0.1
    """Also seed where |rendered depth - measured depth| exceeds this many metres (and alpha is high)."""
    seed_pixel_stride: int = 4
    """Seed one Gaussian per stride x stride pixel block of the seed mask. 2 gave +0.25 dB held-out PSNR on make run's
    views replayed (25.15 against 24.90) for 2.5x the Gaussians (220k against 86k) and steps about twice as slow, and
    V1's wider coverage reached the max_gaussians cap within three iterations: 4 stays the default."""
    seed_scale_factor: float = 0.5
    """Initial scale = factor * stride * depth / focal (so neighbouring seeds overlap a little)."""
    seed_opacity: float = 0.7
    """Opacity of new Gaussians."""
    min_scale: float = 1e-3
    """Lower bound of initial scales, metres."""
    max_scale: float = 0.2
    """Upper bound of initial scales, metres; larger Gaussians are pruned after optimisation too."""
    densify_fraction: float = 0.0
    """Share of the map densified once per update (3DGS-style clone/split of the Gaussians with the largest mean
    view-space gradient over the steps before densify_at); 0 turns densification off."""
    densify_at: float = 0.5
    """When to densify, as a fraction of the update's steps (the gradient statistics come from the steps before)."""
    densify_split_scale: float = 0.02
    """Gaussians larger than this (max scale, metres) are split in two smaller ones; smaller ones are cloned."""
    prune_opacity: float = 0.005
    """Gaussians below this opacity after optimisation are removed."""
    image_downscale: int = 1
    """Train on frames downscaled by this integer factor (2 is 4x cheaper); seeding uses the same images."""
    near: float = 0.05
    """Near plane of the training renders, metres."""
    far: float = 12.0
    """Far plane of the training renders, metres; measured depth beyond it is ignored."""
    backend: str = "auto"
    """Rasterizer backend: auto (gsplat on CUDA, else the compiled CPU one when built, else torch), cpp, torch or gsplat."""
    seed: int = 0
    """Random seed of keyframe sampling and seed subsampling."""
    enabled: bool = True
    """Train the global 3DGS map in the run (update_gaussians and prune stages)."""
    threads: int = 1
    """Torch threads of the Gaussian stages (one leaves the other core to update_tsdf running beside it)."""

    def validate(self) -> None:
        _require(0 <= self.sh_degree <= 3, "gaussians.sh_degree must be 0..3")
        _require(self.max_gaussians >= 1, "gaussians.max_gaussians must be at least 1")
        _require(self.steps_per_new_frame >= 0, "gaussians.steps_per_new_frame must be >= 0")
        _require(self.steps >= 0 and self.frames_per_step >= 1 and self.keyframe_sample >= 0, "gaussians.steps, frames_per_step, keyframe_sample must be >= 0 (frames_per_step >= 1)")
        _require(0 <= self.new_frame_share <= 1, "gaussians.new_frame_share must be in [0, 1]")
        _require(0 <= self.densify_fraction <= 1 and 0 < self.densify_at < 1 and self.densify_split_scale > 0,
                 "gaussians.densify_fraction must be in [0, 1], densify_at in (0, 1), densify_split_scale > 0")
        _require(self.seed_pixel_stride >= 1 and self.image_downscale >= 1, "gaussians.seed_pixel_stride and image_downscale must be >= 1")
        _require(0 < self.near < self.far, "gaussians needs 0 < near < far")
        _require(self.backend in ("auto", "cpp", "torch", "gsplat"), "gaussians.backend must be auto, cpp, torch or gsplat")
        _require(self.threads >= 1, "gaussians.threads must be at least 1")


@dataclass(frozen=True)
class UncertaintyConfig:
    """Per-pixel projection loss cached into hashed occupied voxels (H_occ), after GS-Planner."""

    voxel_size: float = 0.05
    """Edge of the hashed occupied voxels, metres."""
    lambda_depth: float = 0.5
    """L_proj = L_color + lambda_depth * L_depth (the paper's 0.5)."""
    pixel_stride: int = 2
    """Use every stride-th pixel of each frame (per axis) to build the cache."""
    max_depth: float = 12.0
    """Measured depth beyond this (metres) is ignored."""
    image_downscale: int = 2
    """Render frames downscaled by this integer factor before computing the loss (2: a quarter of the pixels;
    the loss is cached in 5 cm voxels, coarser than a pixel at these ranges)."""
    backend: str = "auto"
    """Rasterizer backend."""

    def validate(self) -> None:
        _require(0.005 <= self.voxel_size <= 0.5, "uncertainty.voxel_size must be in [0.005, 0.5] m")
        _require(self.pixel_stride >= 1 and self.image_downscale >= 1, "uncertainty.pixel_stride and image_downscale must be >= 1")
        _require(self.lambda_depth >= 0 and self.max_depth > 0, "uncertainty.lambda_depth must be >= 0 and max_depth > 0")


PRUNE_CADENCES = ("iteration", "frames")


@dataclass(frozen=True)
class PruneConfig:
    """ASH-guided pruning: Gaussians far from every TSDF surface point are removed."""

    max_distance: float = 0.05
    """A Gaussian whose mean is farther than this (metres) from the nearest surface point is pruned."""
    every_frames: int = 30
    """Prune once at least this many frames arrived since the last pass (the paper: every 30 frames)."""
    cadence: str = "frames"
    """Where the pass runs: 'frames' (the default and the paper's every 30 frames: inside update_gaussians, which
    trains the new frames in chunks that end at every multiple of every_frames frames of the run and prunes after
    each such chunk against this iteration's TSDF surface; the prune stage is then absent from the DAG) or
    'iteration' (the `prune` stage after each iteration's 3DGS update, once every_frames frames arrived since the
    last pass: about one pass per iteration; the default of every cell kept before 2026-12-24)."""

    def validate(self) -> None:
        _require(self.max_distance > 0, "prune.max_distance must be positive")
        _require(self.every_frames >= 1, "prune.every_frames must be at least 1")
        _require(self.cadence in PRUNE_CADENCES, f"prune.cadence must be one of {', '.join(PRUNE_CADENCES)}, not "
                 f"{self.cadence!r}")


@dataclass(frozen=True)
class RefineConfig:
    """The final 3DGS refinement: once the capture has ended, Adam steps on every frame of the run (drawn uniformly)."""

    steps: int = 1000
    """Adam steps of the final refinement (0 turns it off). The online updates leave the map under-trained (each
    frame is visited about once); on make run's finished V1 map (600 frames) 300 more steps gave +2.4 dB held-out
    PSNR, 600 +3.3 and 1200 +4.2, about 0.05 s per step here. The planner never sees the refined map: it changes
    the final map and its metrics, not the views."""
    seed: int = 0
    """Random seed of the frame draws."""

    def validate(self) -> None:
        _require(self.steps >= 0, "refine.steps must be >= 0 (0 turns the final refinement off)")


@dataclass(frozen=True)
class ReconTaskConfig:
    """Reconstruction tasks (Algorithm 1): POIs on uncertain surface points, one best viewpoint per POI."""

    source: str = "semantic"
    """The reconstruction task generator: 'semantic' (the paper: POIs per reconstruction instance O_rec), 'surface'
    (variant V3, AIISRFE-like: POIs over all surface points S and their uncertainty U_gs, no instances),
    'incompleteness' (ACAMS: incomplete objects, see the acams section) or 'none' (exploration tasks only)."""
    n_down: int = 5
    """N_down: every n_down-th point of an instance (in the order of S) is kept; 1 keeps all."""
    d_poi: float = 1.2
    """d_POI (m): POIs are picked greedily by decreasing uncertainty, each at least this far (3D) from those picked."""
    c_min: float = 0.2
    """Instances with objectness C^1 below this are left out (their label is CLIP noise)."""
    c_max: float = 0.6
    """Instances with objectness C^1 above this are left out (already well reconstructed)."""
    min_uncertainty: float = 0.0
    """A point is a POI candidate only when its uncertainty is above this; an instance without such points gets no task."""
    max_pois_per_instance: int = 0
    """At most this many POIs per instance, the most uncertain first; 0: no limit (the paper)."""
    max_pois: int = 64
    """At most this many POIs over all instances per iteration, the most uncertain first (a safety cap for the
    'surface' source, whose POIs cover the whole scene); 0: no limit."""
    radii: tuple[float, ...] = (1.0, 1.5, 2.0)
    """Radii (m) of the rings of candidate viewpoints around a POI, in the plane at camera height."""
    angle_step_deg: float = 30.0
    """Angular step (degrees) between candidates on a ring; each candidate's yaw points at the POI."""
    aim_pitch: bool = True
    """Pitch each candidate toward its POI (clipped to the camera's limits); False keeps pitch 0."""
    pitch_offsets_deg: tuple[float, ...] = (0.0,)
    """Offsets (degrees) added to the aimed pitch; each offset is a separate candidate (clipped to the limits)."""
    gain_decay: float = 0.5
    """The 0.5 of exp(-0.5 d_vk) in the information gain g(v), per metre."""
    max_gain_points: int = 256
    """The gain sums over at most this many of a POI's target points (every k-th, the sum scaled by k)."""
    surface_radius: float = 5.0
    """'surface' source: the target points of a POI are the downsampled points within this distance (m) of it."""
    min_gain: float = 0.0
    """A POI whose best viewpoint's gain is not above this gets no task."""
    max_poi_visits: int = 0
    """A surface point within poi_visit_radius of this many POIs whose viewpoints robots reached no longer becomes a
    POI (it still counts in the gains); 0: no limit (Algorithm 1 as in the paper). Without it a POI that a view does
    not make less uncertain is picked again every iteration: on studio's V6 runs 15-42 % of the reconstruction tasks
    reached lay within 0.5 m of two or more POIs reached before. Like frontiers.max_visits and ms3dsr.max_visits."""
    poi_visit_radius: float = 0.5
    """Distance (m) within which a reached POI counts as a visit of a surface point (max_poi_visits)."""
    ray_step_cells: float = 1.0
    """Step of the occlusion ray cast through occupied cells, in cells."""
    task_id_base: int = 1_000_000
    """Reconstruction task ids are task_id_base + k (exploration task ids are frontier cluster ids, far below)."""

    def validate(self) -> None:
        _require(self.source in RECON_SOURCES, f"recon_tasks.source must be one of {RECON_SOURCES}, not {self.source!r}")
        _require(self.n_down >= 1, "recon_tasks.n_down must be at least 1")
        _require(self.d_poi > 0, "recon_tasks.d_poi must be positive")
        _require(0.0 <= self.c_min <= self.c_max <= 1.0, "recon_tasks needs 0 <= c_min <= c_max <= 1")
        _require(self.min_uncertainty >= 0, "recon_tasks.min_uncertainty must be non-negative")
        _require(self.max_pois_per_instance >= 0 and self.max_pois >= 0, "recon_tasks.max_pois* must be >= 0 (0: no limit)")
        _require(len(self.radii) >= 1 and all(r > 0 for r in self.radii), "recon_tasks.radii must be positive")
        _require(0 < self.angle_step_deg <= 180, "recon_tasks.angle_step_deg must be in (0, 180]")
        _require(len(self.pitch_offsets_deg) >= 1 and all(abs(p) <= 90 for p in self.pitch_offsets_deg),
                 "recon_tasks.pitch_offsets_deg needs at least one offset in [-90, 90]")
        _require(self.gain_decay >= 0, "recon_tasks.gain_decay must be non-negative")
        _require(self.max_gain_points >= 1, "recon_tasks.max_gain_points must be at least 1")
        _require(self.surface_radius > 0, "recon_tasks.surface_radius must be positive")
        _require(self.min_gain >= 0, "recon_tasks.min_gain must be non-negative")
        _require(0 <= self.max_poi_visits <= 255, "recon_tasks.max_poi_visits must be in [0, 255] (0: no limit)")
        _require(self.poi_visit_radius > 0, "recon_tasks.poi_visit_radius must be positive (metres)")
        _require(0.2 <= self.ray_step_cells <= 2.0, "recon_tasks.ray_step_cells must be in [0.2, 2]")
        _require(self.task_id_base >= 1, "recon_tasks.task_id_base must be positive")


@dataclass(frozen=True)
class ModeConfig:
    """Mode assignment: how many robots explore (global task shares), which ones (local task counts)."""

    enabled: bool = True
    """Split the robots into exploration and reconstruction modes and cluster each mode's tasks among its robots
    (the paper, V5-V6); False puts all tasks and robots in one pool."""
    d_local: float = 6.0
    """d_local (m): a robot counts the exploration and reconstruction tasks within this xy distance."""
    min_robots_per_mode: int = 0
    """When both kinds of task exist and there are at least two robots, each mode gets at least this many robots
    (0: the rounded share alone decides, as in the paper; 1 keeps a robot on a minority kind)."""

    split: str = "component"
    """Where the global share is taken: 'component' (per part of the known free space the robots can drive through:
    each part's robots split by the tasks they reach) or 'global' (one split of the whole fleet, the paper's reading
    for one connected space). With 'global', robots in separate parts early on took the reconstruction mode where
    few reconstruction tasks lay while most lay with explorers: 24 of 30 reconstruction tasks went unassigned in
    make run's second iteration."""
    share: str = "tasks"
    """How many robots reconstruct: 'tasks' (the paper: the fleet, or each part of it, is split by the ratio of its
    exploration and reconstruction task counts) or 'exploration_first' (every robot that reaches an exploration task
    explores; a robot reconstructs only when none is left for it, so reconstruction uses the views left after the
    exploration). Measured reason for the second: on house V6 trails V1 by 0.082 recall with the paper's split, its
    exploring robots as productive as V1's but fewer (bench/RESULTS.md)."""

    def validate(self) -> None:
        _require(self.d_local > 0, "modes.d_local must be positive")
        _require(self.share in ("tasks", "exploration_first"),
                 f"modes.share must be 'tasks' or 'exploration_first', not {self.share!r}")
        _require(self.min_robots_per_mode in (0, 1), "modes.min_robots_per_mode must be 0 or 1")
        _require(self.split in ("component", "global"), f"modes.split must be 'component' or 'global', not {self.split!r}")


@dataclass(frozen=True)
class ImprovedKMeansConfig:
    """Task clustering per mode: sum_r w_D D_r + w_g gamma(R_r, w_r) + w_N (N_r - N_mean)^2 + w_B |D_r - D_mean|."""

    weight_internal: float = 1.0
    """w_D: weight of D_r, the summed distance (m) of a cluster's tasks to its centroid."""
    weight_robot: float = 1.0
    """w_g: weight of gamma(R_r, w_r), the distance (m) from the matched robot to the centroid."""
    weight_count: float = 1.0
    """w_N: weight of (N_r - N_mean)^2, the task-count balance (tasks squared)."""
    weight_balance: float = 1.0
    """w_B: weight of |D_r - D_mean|, the internal-distance balance (m)."""
    capacity_model: str = "improved"
    """'improved' (the paper: task-count and internal-distance balance) or 'dong' (Dong et al. 2019, variant V5:
    task-count balance only, i.e. w_B = 0)."""
    n_init: int = 3
    """Starting clusterings: the plain K-means of `scanfleet.stages.cluster` (same seed), robot-seeded Lloyd, and
    n_init - 2 more k-means++ restarts; each is improved by local search and the lowest objective wins."""
    lloyd_iter: int = 50
    """Lloyd iterations of each start."""
    max_moves: int = 400
    """Upper bound on accepted single-task moves and swaps of one local search."""
    swap_neighbours: int = 6
    """Swaps are tried between a task and this many of its nearest tasks in other clusters."""
    seed: int = 0
    """Seed of the k-means++ seeding; the result is deterministic for a seed."""

    def validate(self) -> None:
        weights = (self.weight_internal, self.weight_robot, self.weight_count, self.weight_balance)
        _require(all(w >= 0 for w in weights), "improved_kmeans weights must be non-negative")
        _require(self.capacity_model in ("improved", "dong"),
                 f"improved_kmeans.capacity_model must be 'improved' or 'dong', not {self.capacity_model!r}")
        _require(self.n_init >= 1 and self.lloyd_iter >= 1, "improved_kmeans.n_init and lloyd_iter must be at least 1")
        _require(self.max_moves >= 0 and self.swap_neighbours >= 0, "improved_kmeans.max_moves and swap_neighbours must be >= 0")


@dataclass(frozen=True)
class BsplineConfig:
    """B-spline trajectories after Fast-Planner / FUEL: one uniform cubic B-spline through the legs, optimised by L-BFGS-B."""

    knot_spacing: float = 0.3
    """Path length (m) per knot interval of the initial spline (control points follow the path this far apart)."""
    weight_smoothness: float = 1.0
    """Weight of the squared jerk of the control points (third differences, m^2)."""
    weight_clearance: float = 10.0
    """Weight of the squared clearance deficit (m^2) below footprint radius + clearance_margin, on dense samples."""
    weight_feasibility: float = 1.0
    """Weight of the squared excess of |v|^2 over v_max^2 and |a|^2 over a_max^2 at the control points."""
    weight_fidelity: float = 0.01
    """Weight of the squared distance (m^2) of the control points to their initial positions on the path (keeps the
    spline near the planned path where the clearance term is inactive)."""
    weight_waypoint: float = 100.0
    """Weight of the squared distance (m^2) of the spline, at each task's allocated time, to the task's position."""
    waypoint_tolerance: float = 0.1
    """A spline that passes a task farther than this (m) is replaced by one rest-to-rest spline per leg."""
    clearance_margin: float = 0.1
    """Clearance (m) kept on top of the footprint radius by the penalty (the collision check needs the radius alone)."""
    v_max: float = 0.5
    """Speed limit (m/s); the robot's own v_max applies when that is lower."""
    a_max: float = 0.5
    """Acceleration limit (m/s^2); the robot's own a_max applies when that is lower."""
    sample_spacing: float = 0.05
    """Spacing (m) of the samples of the spline where the ESDF is read (penalty and collision check)."""
    lookahead: float = 1.5
    """A leg that runs past the executed length L_exec is optimised only this far (m) beyond it."""
    max_iter: int = 30
    """L-BFGS-B iterations per spline (on the apartment, 30 and 120 give trajectories within 1 % in length and time)."""
    max_time_scale: float = 4.0
    """Time is reallocated (the leg slowed down) up to this factor until the velocity and acceleration limits hold."""
    retime: bool = True
    """Time the fitted spline per segment (`scanfleet.stages.trajectories.speed_profile`: v_max, a_max over tangential
    and centripetal acceleration together, at rest where L_exec ends, each leg slow enough for the turn to its task);
    False: the old uniform stretch of the knots (slower, and a robot that waits at a task to finish turning stops
    there at once), kept only to reproduce older runs."""

    def validate(self) -> None:
        _require(0.05 <= self.knot_spacing <= 2.0, "bspline.knot_spacing must be in [0.05, 2] m")
        _require(min(self.weight_smoothness, self.weight_clearance, self.weight_feasibility, self.weight_fidelity,
                     self.weight_waypoint) >= 0,
                 "bspline weights must be non-negative")
        _require(self.clearance_margin >= 0, "bspline.clearance_margin must be non-negative")
        _require(self.v_max > 0 and self.a_max > 0, "bspline.v_max and bspline.a_max must be positive")
        _require(0.005 <= self.sample_spacing <= 0.5, "bspline.sample_spacing must be in [0.005, 0.5] m")
        _require(self.lookahead >= 0, "bspline.lookahead must be non-negative")
        _require(self.waypoint_tolerance > 0, "bspline.waypoint_tolerance must be positive")
        _require(self.max_iter >= 1, "bspline.max_iter must be at least 1")
        _require(self.max_time_scale >= 1, "bspline.max_time_scale must be at least 1")


@dataclass(frozen=True)
class AcamsConfig:
    """The ACAMS baseline (Guo et al. 2022, re-implemented; `scanfleet.stages.acams`): incomplete-object
    reconstruction tasks, explorer / reconstructor modes, a modified MDMTSP solved by iterative insertion."""

    min_incompleteness: float = 0.1
    """An instance gets reconstruction tasks when at least this share of its surface points lies within
    incomplete_radius of a 3D frontier cell (our stand-in for ACAMS's point-cloud-completion incompleteness score)."""
    incomplete_radius: float = 0.25
    """A surface point within this distance (m) of a known-free cell next to unknown space counts as incomplete."""
    makespan_weight: float = 1.0
    """w in the MDMTSP objective J = sum_r C_r + w max_r C_r (C_r the open tour time of robot r, s)."""
    mode_rounds: int = 2
    """Rounds of the mode-switching search: each round tries switching every robot's mode and keeps the best improving switch."""
    resolve_tours: bool = True
    """Re-solve the robot's open ATSP after each insertion (the solver recomputes TSP costs while it assigns)."""
    held_karp_max_tasks: int = 8
    """Tours up to this many tasks are re-solved exactly (Held-Karp), longer ones by OR-tools."""

    def validate(self) -> None:
        _require(0.0 <= self.min_incompleteness <= 1.0, "acams.min_incompleteness must be in [0, 1]")
        _require(self.incomplete_radius > 0, "acams.incomplete_radius must be positive")
        _require(self.makespan_weight >= 0, "acams.makespan_weight must be non-negative")
        _require(self.mode_rounds >= 0, "acams.mode_rounds must be non-negative")
        _require(1 <= self.held_karp_max_tasks <= 12, "acams.held_karp_max_tasks must be in [1, 12]")


@dataclass(frozen=True)
class Ms3dsrConfig:
    """The MS3DSR baseline (Hardouin et al. 2023, re-implemented; `scanfleet.stages.ms3dsr`): viewpoints from
    surface elements at the frontier of the reconstructed surface, TSP-greedy multi-agent next-best-view allocation."""

    surface: str = "tsdf"
    """Where the surface frontier comes from: 'tsdf' (the TSDF mesh's vertices and normals, as Hardouin et al.) or
    'occupancy' (occupied 0.1 m cells beside frontier cells, the earlier stand-in)."""
    surface_sample: float = 0.05
    """With surface 'tsdf': the TSDF vertices are averaged per voxel of this size (m) before grouping."""
    element_size: float = 0.5
    """Surface-frontier cells are grouped into surface elements on a lattice of this edge (m), per normal sector."""
    normal_sectors: int = 8
    """Sectors of the horizontal normal direction; cells of one lattice cell and sector make one element."""
    min_element_cells: int = 3
    """Elements with fewer surface-frontier cells are left out."""
    max_normal_tilt_deg: float = 60.0
    """Elements whose normal is tilted more than this from the horizontal (floors, ceilings, table tops) are left
    out: a ground robot cannot stand on their normal."""
    view_distances: tuple[float, ...] = (1.5, 1.0, 2.0)
    """Distances (m) along the element's normal tried for its viewpoint, in order of preference."""
    view_angle_offsets_deg: tuple[float, ...] = (0.0, 20.0, -20.0, 40.0, -40.0)
    """Rotations (degrees) of the normal about z tried when the viewpoint on the normal is not in free space."""
    gain_radius: float = 1.5
    """The gain of a viewpoint counts the visible surface-frontier cells within this distance (m) of its element."""
    min_gain: float = 3.0
    """A viewpoint that sees fewer surface-frontier cells than this is no task."""
    max_gain_points: int = 256
    """The gain counts at most this many target cells (every k-th, scaled by k)."""
    ray_step_cells: float = 1.0
    """Step of the occlusion ray cast, in cells."""
    max_elements: int = 96
    """At most this many elements per iteration, the largest first."""
    max_visits: int = 2
    """An element whose viewpoint was reached this many times without being cleared is dropped; 0 keeps it forever."""
    cost_weight: float = 0.05
    """lambda (1/s) of the utility g exp(-lambda c) by which robots take their next viewpoint."""
    overlap_radius: float = 1.0
    """Viewpoints within this distance (m) and 60 degrees of yaw of a taken one see much the same: their gain is discounted."""
    overlap_discount: float = 0.8
    """Share of the gain removed from the viewpoints that overlap a taken one."""
    max_viewpoints_per_robot: int = 3
    """Viewpoints a robot takes per iteration (its next best views), ordered by the tour solver."""
    task_id_base: int = 2_000_000
    """Task ids are task_id_base + k (above the reconstruction tasks' base, so no frontier cluster is marked visited)."""

    def validate(self) -> None:
        _require(self.surface in ("tsdf", "occupancy"), f"ms3dsr.surface must be 'tsdf' or 'occupancy', not {self.surface!r}")
        _require(self.surface_sample > 0, "ms3dsr.surface_sample must be positive")
        _require(self.element_size > 0, "ms3dsr.element_size must be positive")
        _require(1 <= self.normal_sectors <= 64, "ms3dsr.normal_sectors must be in [1, 64]")
        _require(self.min_element_cells >= 1, "ms3dsr.min_element_cells must be at least 1")
        _require(0 <= self.max_normal_tilt_deg < 90, "ms3dsr.max_normal_tilt_deg must be in [0, 90)")
        _require(len(self.view_distances) >= 1 and all(d > 0 for d in self.view_distances), "ms3dsr.view_distances must be positive")
        _require(len(self.view_angle_offsets_deg) >= 1 and all(abs(a) <= 180 for a in self.view_angle_offsets_deg),
                 "ms3dsr.view_angle_offsets_deg needs at least one angle in [-180, 180]")
        _require(self.gain_radius > 0, "ms3dsr.gain_radius must be positive")
        _require(self.min_gain >= 0, "ms3dsr.min_gain must be non-negative")
        _require(self.max_gain_points >= 1 and self.max_elements >= 1, "ms3dsr.max_gain_points and max_elements must be at least 1")
        _require(0.2 <= self.ray_step_cells <= 2.0, "ms3dsr.ray_step_cells must be in [0.2, 2]")
        _require(0 <= self.max_visits <= 255, "ms3dsr.max_visits must be in [0, 255]")
        _require(self.cost_weight >= 0 and self.overlap_radius >= 0, "ms3dsr.cost_weight and overlap_radius must be non-negative")
        _require(0 <= self.overlap_discount <= 1, "ms3dsr.overlap_discount must be in [0, 1]")
        _require(self.max_viewpoints_per_robot >= 1, "ms3dsr.max_viewpoints_per_robot must be at least 1")
        _require(self.task_id_base >= 1, "ms3dsr.task_id_base must be positive")


@dataclass(frozen=True)
class LimitsConfig:
    """Resource caps: stop with a ResourceLimitError instead of being killed for memory (0 = no cap)."""

    max_map_mb: float = 0.0
    """TSDF map memory in MB (2^20 B): hash capacity x scanfleet.limits.tsdf_block_bytes, growth peak included."""
    max_rss_mb: float = 0.0
    """This process's resident memory in MB, checked after every stage."""

    def validate(self) -> None:
        _require(self.max_map_mb >= 0 and self.max_rss_mb >= 0, "limits.max_map_mb and limits.max_rss_mb must be >= 0 (0: no cap)")


@dataclass(frozen=True)
class MetricsConfig:
    """Geometry metrics between the reconstructed TSDF mesh and the ground truth."""

    samples_per_m2: float = 1000.0
    """Surface samples per m^2 on each mesh (by area) for accuracy, completion and recall; distances are exact
    point-to-triangle, so the density sets the statistic's noise, not a floor under it (about 3 cm apart at 1000)."""
    recall_threshold: float = 0.05
    """Distance in metres under which a ground-truth point counts as recalled."""
    n_test_views: int = 100
    """Held-out views for PSNR/SSIM of the 3DGS map: seeded random free-space poses, sampled once per scene and
    cached with it (`scanfleet.evaluation.views`), never ingested."""
    observable_station_spacing: float = 0.5
    """Spacing in metres of the camera stations on the reachable floor from which the observable ground truth is
    ray-cast (`scanfleet.evaluation.observable`)."""
    oracle_station_spacing: float = 1.0
    """Spacing in metres of the oracle ceiling's stations (24 views each, `scanfleet.flows.oracle`): 1 m gives
    studio about 900 views and house about 4300; a coarser one makes a cheaper, lower ceiling."""

    def validate(self) -> None:
        _require(self.samples_per_m2 > 0, "metrics.samples_per_m2 must be positive")
        _require(self.oracle_station_spacing > 0, "metrics.oracle_station_spacing must be positive")
        _require(self.n_test_views >= 0, "metrics.n_test_views must not be negative")
        _require(self.observable_station_spacing > 0, "metrics.observable_station_spacing must be positive")
        _require(self.recall_threshold > 0, "metrics.recall_threshold must be positive")


@dataclass(frozen=True)
class RunConfig:
    """The whole configuration of one run."""

    scene: str = "apartment"
    """A built-in scene name (see `scanfleet scenes`) or a path to a mesh (PLY/OBJ/GLB); for a replay, the
    ground truth to measure against, or '' for none."""
    robots: int = 4
    """Number of robots."""
    seed: int = 0
    """Seed of the scene generator, noise models and every random choice."""
    preset: str = "default"
    """The preset these values started from: smoke, default or paper."""
    variant: str = "V6"
    """The name of the variant whose values the config started from (scanfleet.variants: V1 frontier swarm ... V6 the
    full method, or a re-implemented baseline, ACAMS or MS3DSR); a label for reports: the values are the fields."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    scene_import: SceneImportConfig = field(default_factory=SceneImportConfig)
    ingest: IngestConfig = field(default_factory=IngestConfig)
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)
    frontiers: FrontierConfig = field(default_factory=FrontierConfig)
    esdf: EsdfConfig = field(default_factory=EsdfConfig)
    tasks: ExplorationTaskConfig = field(default_factory=ExplorationTaskConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    paths: PathConfig = field(default_factory=PathConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    gaussians: GaussianUpdateConfig = field(default_factory=GaussianUpdateConfig)
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    prune: PruneConfig = field(default_factory=PruneConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    recon_tasks: ReconTaskConfig = field(default_factory=ReconTaskConfig)
    modes: ModeConfig = field(default_factory=ModeConfig)
    improved_kmeans: ImprovedKMeansConfig = field(default_factory=ImprovedKMeansConfig)
    bspline: BsplineConfig = field(default_factory=BsplineConfig)
    acams: AcamsConfig = field(default_factory=AcamsConfig)
    ms3dsr: Ms3dsrConfig = field(default_factory=Ms3dsrConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def validate(self) -> "RunConfig":
        """Check every section; raise ConfigError naming the problem. Returns self."""
        _require(bool(self.scene) or self.capture.source == "replay", "scene must be a scene name or a mesh path")
        _require(1 <= self.robots <= 64, f"robots must be between 1 and 64, not {self.robots}")
        _require(self.preset in PRESETS, f"preset must be one of {sorted(PRESETS)}, not {self.preset!r}")
        _require(bool(str(self.variant).strip()), "variant must name the variant the config started from (V1-V6, ACAMS, MS3DSR)")
        for f in fields(self):
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(value):
                value.validate()
        return self

    def planning(self, floor_z: float | None = None) -> PlanningConfig:
        """The planner's sections together (the ESDF's floor height set from the scene when given)."""
        esdf = self.esdf if floor_z is None else replace(self.esdf, floor_z=float(floor_z))
        return PlanningConfig(self.frontiers, esdf, self.tasks, self.cluster, self.paths)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict, exactly as it reads back from JSON (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def section_json(self, name: str) -> str:
        """Canonical JSON of one section, used in stage cache keys."""
        return json.dumps(dataclasses.asdict(getattr(self, name)), sort_keys=True)


# Fields added after results cells were kept (bench/results/), with their defaults: a config holding one of them at its
# default gets the run id it had before the field existed (`run_id_dict`), so a sweep continues from its kept cells.
# capture.stall_iterations changes a run only once it stalls: of the 251 cells kept after the meshing fix one did
# (111 iterations where the others take 1-12), and that cell was removed and made again with the stop.
# recon_tasks.max_poi_visits at 0 is the planner the kept cells ran; poi_visit_radius acts only when it is on.
# prune.cadence is listed with 'iteration', the value the cells kept before it existed ran, though its default is now
# 'frames': those cells keep their ids under `--set prune.cadence=iteration`, and a run at the default 'frames' keeps
# the id it had as `--set prune.cadence=frames` when that was a departure measured (bench/results_tuning/).
DIGEST_NEUTRAL_DEFAULTS: dict[str, Any] = {"modes.share": "tasks", "capture.start_layout": "spread",
                                           "prune.cadence": "iteration", "metrics.oracle_station_spacing": 1.0,
                                           "capture.stall_iterations": 3, "recon_tasks.max_poi_visits": 0,
                                           "recon_tasks.poi_visit_radius": 0.5}


def run_id_dict(config: "RunConfig") -> dict[str, Any]:
    """The config dict a run id hashes: to_dict() without the DIGEST_NEUTRAL_DEFAULTS fields that hold their listed value."""
    data = config.to_dict()
    for dotted, default in DIGEST_NEUTRAL_DEFAULTS.items():
        section, field_name = dotted.split(".")
        if data.get(section, {}).get(field_name) == default:
            del data[section][field_name]
    return data


# Presets are overrides on the defaults. smoke: tiny and fast for tests; default: what `make run`
# uses; paper: the paper's budgets (600 views, four robots) at a larger image size.
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {
        "scene": "studio",
        "robots": 2,
        "sensor.width": 64,
        "sensor.height": 40,
        "capture.views_per_iteration": 6,
        "capture.view_budget": 48,
        "capture.sweep_spacing": 1.5,
        "tsdf.voxel_size": 0.05,
        "tsdf.block_count": 4000,
        "metrics.samples_per_m2": 200.0,
        "metrics.n_test_views": 20,
        "metrics.observable_station_spacing": 1.0,
        # a 64 x 40 frame needs no 512 px MobileSAM input: a quarter of the encoder's cost, box prompts only
        "segment.packaged.encoder_size": 256,
        "segment.packaged.grid_points": 0,
        # the tests' smoke runs check the wiring, not the 3DGS quality: 40 steps per update, not 40 + 2 per new frame
        "gaussians.steps_per_new_frame": 0.0,
        "refine.steps": 20,
    },
    "default": {},
    "paper": {
        "sensor.width": 320,
        "sensor.height": 192,
        "capture.view_budget": 600,
        "tsdf.voxel_size": 0.02,
        "tsdf.block_count": 80000,
        "metrics.samples_per_m2": 2000.0,
    },
}


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


def _section_types() -> dict[str, type]:
    return {f.name: f.type for f in fields(RunConfig)}


def _resolve_type(owner: type, name: str) -> Any:
    hints = typing.get_type_hints(owner)
    return hints[name]


def _coerce(value: Any, target: Any, key: str) -> Any:
    """Convert a CLI/file value to the field's declared type, or raise ConfigError."""
    origin = typing.get_origin(target)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(target) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _coerce(value, args[0], key)
    if isinstance(target, type) and dataclasses.is_dataclass(target):  # a table, e.g. one [[replay.robots]] entry
        if isinstance(value, target):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table of {', '.join(f.name for f in fields(target))}, not {value!r}")
        names = [f.name for f in fields(target)]
        result = target()
        for name, item in value.items():
            if name not in names:
                raise ConfigError(f"unknown key {name!r} in {key}" + _suggest_key(f"{key}.", name, names))
            result = replace(result, **{name: _coerce(item, _resolve_type(target, name), f"{key}.{name}")})
        return result
    if origin is tuple:
        if isinstance(value, str):  # "a,b" or "[a, b]" / "(a, b)" as typed on a command line
            text = value.strip()
            if text[:1] + text[-1:] in ("[]", "()"):
                text = text[1:-1]
            items = [v.strip() for v in text.split(",")] if text.strip() else []
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise ConfigError(f"{key}: expected a list (or comma-separated values), not {value!r}")
        item_type = typing.get_args(target)[0]
        return tuple(_coerce(v, item_type, key) for v in items)
    try:
        if target is bool:
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in ("1", "true", "yes", "on"):
                return True
            if text in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if target is int:
            if isinstance(value, bool):
                raise ValueError(value)
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(str(value).replace("_", "")) if isinstance(value, str) else int(value)
        if target is float:
            if isinstance(value, bool):
                raise ValueError(value)
            number = float(value)
            if number != number or number in (float("inf"), float("-inf")):
                raise ValueError(value)
            return number
        if target is str:
            return str(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{key}: cannot read {value!r} as {getattr(target, '__name__', target)}") from None
    raise ConfigError(f"{key}: unsupported field type {target}")


def _set_path(obj: Any, parts: list[str], value: Any, key: str) -> Any:
    """A copy of the dataclass obj with the field at the dotted path parts set (coerced to its declared type)."""
    names = [f.name for f in fields(obj)]
    name = parts[0]
    prefix = key[: len(key) - len(".".join(parts))]
    if name not in names:
        raise ConfigError(f"unknown config key {key!r}" + _suggest_key(prefix, name, names))
    current = getattr(obj, name)
    if dataclasses.is_dataclass(current):
        if len(parts) == 1:
            raise ConfigError(f"{key!r} is a config section; set one of its keys, for example {key}.{fields(current)[0].name}=...")
        return replace(obj, **{name: _set_path(current, parts[1:], value, key)})
    if len(parts) > 1:
        raise ConfigError(f"unknown config key {key!r}: {prefix}{name} is a value, not a section")
    return replace(obj, **{name: _coerce(value, _resolve_type(type(obj), name), key)})


def _suggest_key(prefix: str, name: str, options: list[str]) -> str:
    close = difflib.get_close_matches(name, options, n=1, cutoff=0.5)
    return f"; did you mean {prefix + close[0]!r}?" if close else f"; valid keys here: {', '.join(prefix + o for o in sorted(options))}"


def apply_overrides(config: RunConfig, overrides: dict[str, Any]) -> RunConfig:
    """Return config with dotted-key overrides applied ('tsdf.voxel_size': 0.02, 'segment.sim.seed': 3, 'robots': 2), validated."""
    for key, value in overrides.items():
        config = _set_path(config, key.split("."), value, key)
    return config.validate()


def parse_set_options(items: list[str]) -> dict[str, str]:
    """Parse repeated `--set section.key=value` strings into a dict."""
    result: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value, for example --set tsdf.voxel_size=0.02")
        key, value = item.split("=", 1)
        result[key.strip()] = value.strip()
    return result


def parse_seeds(items: list[str]) -> list[int]:
    """Parse repeated `--seed` values, each an integer or an inclusive range `A..B`, into sorted distinct seeds."""
    seeds: set[int] = set()
    for item in items:
        text = str(item).strip()
        first, sep, last = text.partition("..")
        try:
            low, high = (int(first), int(last)) if sep else (int(text), int(text))
        except ValueError:
            raise ConfigError(f"--seed {item!r}: expected an integer or an inclusive range such as 0..4") from None
        if low > high:
            raise ConfigError(f"--seed {item!r}: the range is empty; write the lower seed first, for example {high}..{low}")
        seeds.update(range(low, high + 1))
    return sorted(seeds)


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON or TOML config file into flat dotted overrides."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"config file {path} is not UTF-8 text; save it as UTF-8 JSON or TOML") from None
    try:
        if path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # noqa: BLE001 - any parse error becomes a ConfigError
        raise ConfigError(f"config file {path} could not be parsed: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a table/object at its top level")
    try:
        return _flatten(data)
    except RecursionError:
        raise ConfigError(f"config file {path} is nested too deeply; config keys are at most section.sub.key") from None


def robots_with_cli_entries(robots: tuple[ReplayRobotConfig, ...], starts: list[str], extrinsics: list[str]) -> list[dict]:
    """replay.robots with `--robot-start NS=...` / `--robot-extrinsic NS=...` applied (a namespace's entry is updated or added)."""
    entries = [dataclasses.asdict(r) for r in robots]

    def entry(namespace: str) -> dict:
        for e in entries:
            if e["namespace"].strip("/") == namespace.strip("/"):
                return e
        entries.append(dataclasses.asdict(ReplayRobotConfig(namespace=namespace)))
        return entries[-1]

    for option, items, key in (("--robot-start", starts, "start"), ("--robot-extrinsic", extrinsics, "t265_to_camera")):
        for item in items:
            if "=" not in item:
                raise ConfigError(f"{option} {item!r}: expected NAMESPACE=numbers, for example {option} /tb1=2.0,0.5,0,90")
            namespace, numbers = item.split("=", 1)
            entry(namespace.strip())[key] = _coerce(numbers, tuple[float, ...], option)
    return entries


def config_from_dict(data: dict[str, Any]) -> RunConfig:
    """Rebuild a RunConfig from its to_dict() form (for example a run's manifest); validated."""
    flat = _flatten(data)
    preset = flat.pop("preset", "default")
    return apply_overrides(RunConfig(preset=preset), flat)
