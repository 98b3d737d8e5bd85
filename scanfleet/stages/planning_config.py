"""Frozen configuration of the exploration planner stages (frontiers, ESDF, tasks, clustering, paths).

Defaults are the paper's (and FUEL's) where the paper gives a value: PCA split width 2 m, viewpoint
radii 1.5-2.5 m in 15 degree steps, execution length L_exec = 6 m, a view every 0.4 s of travel.
Heights are relative to the floor (`EsdfConfig.floor_z`, world z of the floor). These sections are
meant to move into `scanfleet.config.RunConfig` later; every class has a `validate()` that raises
`ConfigError` like the sections there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from scanfleet.errors import ConfigError


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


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
        _require(len(self.radii) >= 1 and all(r > 0 for r in self.radii), "tasks.radii must be positive")
        _require(0 < self.angle_step_deg <= 180, "tasks.angle_step_deg must be in (0, 180]")
        _require(0 < self.pitch_step_deg <= 90, "tasks.pitch_step_deg must be in (0, 90]")
        _require(self.max_gain_cells >= 1, "tasks.max_gain_cells must be at least 1")
        _require(self.gain_range > 0, "tasks.gain_range must be positive")
        _require(self.min_gain >= 0, "tasks.min_gain must be non-negative")
        _require(0.2 <= self.ray_step_cells <= 2.0, "tasks.ray_step_cells must be in [0.2, 2]")


@dataclass(frozen=True)
class ClusterConfig:
    """Baseline multi-robot assignment: K-means on task positions, Hungarian matching to robots."""

    n_init: int = 4
    """K-means restarts (k-means++ seeding); the lowest inertia wins."""
    max_iter: int = 50
    """Lloyd iterations per restart."""
    seed: int = 0
    """Seed of the k-means++ seeding (the result is deterministic for a seed)."""

    def validate(self) -> None:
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
    trajectory_backend: str = "polyline"
    """How the executed path is timed and sampled: 'polyline' (smoothed grid path, rate-limited yaw/pitch); 'bspline' comes later."""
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
