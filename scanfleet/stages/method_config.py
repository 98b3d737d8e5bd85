"""Frozen configuration of the paper's method stages: reconstruction tasks, mode assignment, improved K-means, B-spline.

Defaults are the paper's where it gives a value (N_down = 5, d_POI = 1.2 m, C_min = 0.2, C_max = 0.6,
gain decay 0.5 in g(v) = sum sigma_k exp(-0.5 d_vk), d_local = 6 m, equal weights of the four terms of
the improved K-means objective, v_max 0.5 m/s). Every class has a `validate()` that raises ConfigError
like the sections of `scanfleet.config`; they are meant to move into `RunConfig` as the sections
`recon_tasks`, `modes`, `improved_kmeans` and `bspline` (the names `scanfleet.variants` uses).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from scanfleet.errors import ConfigError


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


@dataclass(frozen=True)
class ReconTaskConfig:
    """Reconstruction tasks (Algorithm 1): POIs on uncertain surface points, one best viewpoint per POI."""

    source: str = "semantic"
    """'semantic' (the paper: POIs per reconstruction instance O_rec) or 'surface' (variant V3, AIISRFE-like:
    POIs over all surface points S and their uncertainty U_gs, no instances)."""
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
    ray_step_cells: float = 1.0
    """Step of the occlusion ray cast through occupied cells, in cells."""
    task_id_base: int = 1_000_000
    """Reconstruction task ids are task_id_base + k (exploration task ids are frontier cluster ids, far below)."""

    def validate(self) -> None:
        _require(self.source in ("semantic", "surface"), f"recon_tasks.source must be 'semantic' or 'surface', not {self.source!r}")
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
        _require(0.2 <= self.ray_step_cells <= 2.0, "recon_tasks.ray_step_cells must be in [0.2, 2]")
        _require(self.task_id_base >= 1, "recon_tasks.task_id_base must be positive")


@dataclass(frozen=True)
class ModeConfig:
    """Mode assignment: how many robots explore (global task shares), which ones (local task counts)."""

    d_local: float = 6.0
    """d_local (m): a robot counts the exploration and reconstruction tasks within this xy distance."""
    min_robots_per_mode: int = 0
    """When both kinds of task exist and there are at least two robots, each mode gets at least this many robots
    (0: the rounded share alone decides, as in the paper; 1 keeps a robot on a minority kind)."""

    def validate(self) -> None:
        _require(self.d_local > 0, "modes.d_local must be positive")
        _require(self.min_robots_per_mode in (0, 1), "modes.min_robots_per_mode must be 0 or 1")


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
    task-count balance only, i.e. w_B = 0); `cluster_by_mode(method='dong')` sets 'dong' itself."""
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
    """Acceleration limit (m/s^2)."""
    sample_spacing: float = 0.05
    """Spacing (m) of the samples of the spline where the ESDF is read (penalty and collision check)."""
    lookahead: float = 1.5
    """A leg that runs past the executed length L_exec is optimised only this far (m) beyond it."""
    max_iter: int = 30
    """L-BFGS-B iterations per spline (on the apartment, 30 and 120 give trajectories within 1 % in length and time)."""
    max_time_scale: float = 4.0
    """Time is reallocated (the leg slowed down) up to this factor until the velocity and acceleration limits hold."""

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
class MethodConfig:
    """The four method sections together."""

    recon_tasks: ReconTaskConfig = field(default_factory=ReconTaskConfig)
    modes: ModeConfig = field(default_factory=ModeConfig)
    improved_kmeans: ImprovedKMeansConfig = field(default_factory=ImprovedKMeansConfig)
    bspline: BsplineConfig = field(default_factory=BsplineConfig)

    def validate(self) -> "MethodConfig":
        """Check every section; raise ConfigError naming the problem. Returns self."""
        for section in (self.recon_tasks, self.modes, self.improved_kmeans, self.bspline):
            section.validate()
        return self
