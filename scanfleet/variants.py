"""The paper's ablation variants V1-V6 and the two re-implemented baselines (ACAMS, MS3DSR) as named compositions
of task sources, collaboration and trajectories.

Each variant fixes (see `VARIANTS`):
- `run_overrides`: dotted overrides of existing RunConfig sections (`tasks.use_pitch`, `paths.trajectory_backend`),
  accepted by `scanfleet.config.apply_overrides` today;
- `method_overrides`: dotted overrides of the method sections of `scanfleet.stages.method_config`
  (`recon_tasks.*`, `modes.*`, `improved_kmeans.*`, `bspline.*`), applied by `Variant.method_config`
  (and by `apply_overrides` once those sections are part of RunConfig);
- `task_source`: the exploration task generator, 'frontiers' (FUEL frontier clusters, `scanfleet.stages.tasks`)
  or 'surface_elements' (MS3DSR's viewpoints on surface elements, `scanfleet.stages.ms3dsr`);
- `recon_source`: the reconstruction task generator, None (exploration only), 'surface' (surface
  uncertainty, `surface_tasks`), 'semantic' (Algorithm 1, `reconstruction_tasks`) or 'incompleteness'
  (ACAMS's incomplete objects, `scanfleet.stages.acams.incompleteness_tasks`);
- `mode_assignment`: True splits robots into exploration and reconstruction modes (`assign_modes`) and
  clusters each mode's tasks among its robots; False merges all tasks and robots into one pool;
- `clustering`: 'plain' (K-means + Hungarian, `scanfleet.stages.cluster`), 'dong' (Dong et al. 2019's
  capacity model) or 'improved' (the paper's improved K-means), see `cluster_by_mode`; or a baseline's own
  assignment, 'acams' (modes and the modified MDMTSP) or 'ms3dsr' (TSP-greedy allocation), see
  `scanfleet.stages.baselines.baseline_assignment`;
- `trajectory_backend`: 'polyline' (the smoothed grid path) for V1-V5 and 'bspline' for V6 in this build: on
  apartment the B-spline V1 covered 0.94 of the free space against 0.998 with the polyline (recall 0.76 against
  0.86), so the B-spline stays with the full method until it is tuned; `--set paths.trajectory_backend=...` changes it.

`plan_variant_iteration` chains one planning iteration of a variant (ESDF, frontiers, exploration
tasks, reconstruction tasks, modes, clustering, paths) with the paper's timings T_task, T_colla, T_sr,
for the bench and as the wiring the pipeline's stages follow.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Mapping, NamedTuple

import numpy as np
import pyarrow as pa

from scanfleet.errors import ConfigError
from scanfleet.config import MethodConfig

log = logging.getLogger(__name__)

TASK_SOURCES = ("frontiers", "surface_elements")
RECON_SOURCES = (None, "surface", "semantic", "incompleteness")
CLUSTERINGS = ("plain", "dong", "improved", "acams", "ms3dsr")
BASELINES = ("ACAMS", "MS3DSR")
"""The re-implemented planners of the paper's Table II (not ablation variants)."""
METHOD_SECTIONS = ("recon_tasks", "modes", "improved_kmeans", "bspline")


@dataclass(frozen=True)
class Variant:
    """One named composition of the method's parts (fields documented in the module docs)."""

    name: str
    description: str
    recon_source: str | None
    mode_assignment: bool
    clustering: str
    trajectory_backend: str = "bspline"
    run_overrides: Mapping[str, Any] = field(default_factory=dict)
    method_overrides: Mapping[str, Any] = field(default_factory=dict)
    task_source: str = "frontiers"

    def __post_init__(self) -> None:
        if self.task_source not in TASK_SOURCES:
            raise ConfigError(f"variant {self.name}: task_source must be one of {TASK_SOURCES}, not {self.task_source!r}")
        if self.recon_source not in RECON_SOURCES:
            raise ConfigError(f"variant {self.name}: recon_source must be one of {RECON_SOURCES}, not {self.recon_source!r}")
        if self.clustering not in CLUSTERINGS:
            raise ConfigError(f"variant {self.name}: clustering must be one of {CLUSTERINGS}, not {self.clustering!r}")
        run = {"paths.trajectory_backend": self.trajectory_backend, **dict(self.run_overrides)}
        object.__setattr__(self, "run_overrides", MappingProxyType(run))
        object.__setattr__(self, "method_overrides", MappingProxyType(dict(self.method_overrides)))

    def overrides(self) -> dict[str, Any]:
        """All dotted overrides of the variant (run sections and method sections), e.g. for a manifest."""
        return {**self.run_overrides, **self.method_overrides}

    def apply(self, config):
        """A RunConfig with the variant's run overrides applied (validated)."""
        from scanfleet.config import apply_overrides

        return apply_overrides(config, dict(self.run_overrides))

    def method_config(self, base: MethodConfig | None = None) -> MethodConfig:
        """The method sections with the variant's method overrides applied (validated)."""
        return apply_method_overrides(base or MethodConfig(), dict(self.method_overrides))

    def planning(self, planning):
        """A PlanningConfig with the variant's run overrides applied to its sections (tasks, paths, ...)."""
        updates: dict[str, dict[str, Any]] = {}
        for key, value in self.run_overrides.items():
            section, name = key.split(".", 1)
            updates.setdefault(section, {})[name] = value
        sections = {s: replace(getattr(planning, s), **vals) for s, vals in updates.items()}
        return replace(planning, **sections).validate()


def apply_method_overrides(method: MethodConfig, overrides: dict[str, Any]) -> MethodConfig:
    """MethodConfig with dotted overrides ('recon_tasks.source': 'surface') applied, validated; ConfigError on unknown keys."""
    updates: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        section, _, name = key.partition(".")
        if section not in METHOD_SECTIONS or not name:
            raise ConfigError(f"unknown method config key {key!r}; sections are {METHOD_SECTIONS}")
        names = {f.name for f in dataclasses.fields(getattr(method, section))}
        if name not in names:
            raise ConfigError(f"unknown method config key {key!r}; {section} has {sorted(names)}")
        updates.setdefault(section, {})[name] = value
    return replace(method, **{s: replace(getattr(method, s), **vals) for s, vals in updates.items()}).validate()


VARIANTS: dict[str, Variant] = {
    "V1": Variant(
        "V1", "FUEL swarm: exploration tasks only, camera pitch fixed at 0, all tasks in one pool, plain K-means",
        recon_source=None, mode_assignment=False, clustering="plain", trajectory_backend="polyline",
        run_overrides={"tasks.use_pitch": False}),
    "V2": Variant(
        "V2", "V1 + camera pitch chosen per exploration viewpoint",
        recon_source=None, mode_assignment=False, clustering="plain", trajectory_backend="polyline",
        run_overrides={"tasks.use_pitch": True}),
    "V3": Variant(
        "V3", "AIISRFE swarm: exploration + surface-uncertainty reconstruction tasks (no semantics), merged, plain K-means",
        recon_source="surface", mode_assignment=False, clustering="plain", trajectory_backend="polyline",
        run_overrides={"tasks.use_pitch": True},
        method_overrides={"recon_tasks.source": "surface"}),
    "V4": Variant(
        "V4", "exploration + semantic-guided reconstruction tasks (Algorithm 1), merged, plain K-means",
        recon_source="semantic", mode_assignment=False, clustering="plain", trajectory_backend="polyline",
        run_overrides={"tasks.use_pitch": True},
        method_overrides={"recon_tasks.source": "semantic"}),
    "V5": Variant(
        "V5", "V4 + mode assignment; each mode's tasks clustered with Dong et al. 2019's capacity model (count balance only)",
        recon_source="semantic", mode_assignment=True, clustering="dong", trajectory_backend="polyline",
        run_overrides={"tasks.use_pitch": True},
        method_overrides={"recon_tasks.source": "semantic", "improved_kmeans.capacity_model": "dong"}),
    "V6": Variant(
        "V6", "the full method: V5 with the improved K-means (count and internal-distance balance) and B-spline trajectories",
        recon_source="semantic", mode_assignment=True, clustering="improved", run_overrides={"tasks.use_pitch": True},
        method_overrides={"recon_tasks.source": "semantic", "improved_kmeans.capacity_model": "improved"}),
    "ACAMS": Variant(
        "ACAMS", "re-implementation of Guo et al. 2022: frontier exploration + incomplete-object reconstruction tasks, "
        "explorer/reconstructor modes, modified MDMTSP by iterative insertion with TSP re-solves",
        recon_source="incompleteness", mode_assignment=False, clustering="acams", trajectory_backend="polyline",
        run_overrides={"tasks.use_pitch": True}),
    "MS3DSR": Variant(
        "MS3DSR", "re-implementation of Hardouin et al. 2023: viewpoints on surface-frontier elements along their "
        "normals, multi-agent next-best-view routing with TSP-greedy allocation",
        recon_source=None, mode_assignment=False, clustering="ms3dsr", trajectory_backend="polyline",
        task_source="surface_elements", run_overrides={"tasks.use_pitch": True}),
}

DEFAULT_VARIANT = "V6"


def get_variant(name: str) -> Variant:
    """The variant of that name (case-insensitive); ConfigError naming the valid ones otherwise."""
    key = str(name).strip().upper()
    if key not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}; choose one of {', '.join(VARIANTS)}")
    return VARIANTS[key]


# ---------------------------------------------------------------------------------------------
# One planning iteration of a variant
# ---------------------------------------------------------------------------------------------

class SurfaceInputs(NamedTuple):
    """What the reconstruction tasks read: surface points S (M, 3) m, uncertainty U (M,), instances table, point_instance (M,)."""

    S: np.ndarray
    U: np.ndarray
    instances: pa.Table | None
    point_instance: np.ndarray | None


class VariantIterationPlan(NamedTuple):
    """Everything one iteration of a variant makes; timings holds T_task, T_colla (s), T_sr (s per robot) and parts."""

    frontier_state: object
    esdf: object
    tasks: pa.Table
    pois: pa.Table
    modes: pa.Table | None
    assignment: pa.Table
    paths: object  # PathPlan
    timings: dict


def plan_variant_iteration(variant: Variant, grid, frontier_state, robot_states: np.ndarray, planning, robot_cfg, sensor,
                           method: MethodConfig | None = None, surface: SurfaceInputs | None = None,
                           start_time_s=0.0, acams=None, ms3dsr=None) -> VariantIterationPlan:
    """ESDF, frontiers, exploration and reconstruction tasks, modes, clustering and paths of robots (R, 5) for one variant.

    `planning` is a PlanningConfig (the variant's run overrides are applied to it), `method` the method
    sections (the variant's method overrides applied on top). T_task covers the ESDF, frontiers,
    exploration viewpoints and reconstruction tasks; T_colla the reachability, modes and clustering;
    T_sr each robot's tour and trajectory (the shared grid graph is `paths_shared_s`). `acams` and `ms3dsr` are the
    baselines' config sections (defaults when None).
    """
    from scanfleet.config import AcamsConfig, Ms3dsrConfig
    from scanfleet.stages.baselines import ASSIGNMENTS, baseline_assignment
    from scanfleet.schema import empty_table
    from scanfleet.stages.bspline import bspline_backend_registered
    from scanfleet.stages.esdf import components_at, compute_esdf
    from scanfleet.stages.frontiers import record_visits, update_frontiers
    from scanfleet.stages.improved_kmeans import cluster_by_mode
    from scanfleet.stages.modes import assign_modes
    from scanfleet.stages.paths import plan_paths
    from scanfleet.stages.recon_tasks import POIS, generate_reconstruction_tasks
    from scanfleet.stages.tasks import generate_tasks

    planning = variant.planning(planning)
    method = variant.method_config(method)
    states = np.asarray(robot_states, float).reshape(-1, 5)
    t0 = time.perf_counter()
    esdf = compute_esdf(grid, planning.esdf, robot_cfg, states[:, :2])
    t1 = time.perf_counter()
    frontier_state = update_frontiers(grid, frontier_state, planning.frontiers, floor_z=planning.esdf.floor_z)
    t2 = time.perf_counter()
    acams, ms3dsr = acams or AcamsConfig(), ms3dsr or Ms3dsrConfig()
    if variant.task_source == "surface_elements":
        from scanfleet.stages.ms3dsr import surface_element_tasks

        exploration = surface_element_tasks(grid, esdf, ms3dsr, planning.frontiers, planning.esdf.floor_z, robot_cfg,
                                            sensor).tasks
    else:
        exploration = generate_tasks(grid, frontier_state, esdf, planning.tasks, robot_cfg, sensor).tasks
    t3 = time.perf_counter()
    if variant.recon_source == "incompleteness":
        from scanfleet.stages.acams import incompleteness_tasks

        if surface is not None and surface.point_instance is not None:
            rec_out = incompleteness_tasks(surface.S, surface.point_instance, surface.instances, grid, esdf, acams,
                                           method.recon_tasks, robot_cfg, sensor)
            reconstruction, pois = rec_out.tasks, rec_out.pois
        else:
            reconstruction, pois = empty_table("tasks"), POIS.empty_table()
    elif variant.recon_source is not None and surface is not None:
        rec_out = generate_reconstruction_tasks(variant.recon_source, surface.S, surface.U, surface.instances,
                                                surface.point_instance, grid, esdf, method.recon_tasks, robot_cfg, sensor)
        reconstruction, pois = rec_out.tasks, rec_out.pois
    else:
        reconstruction, pois = empty_table("tasks"), POIS.empty_table()
    t4 = time.perf_counter()
    tasks = pa.concat_tables([exploration, reconstruction]) if reconstruction.num_rows else exploration
    reachable = None
    if tasks.num_rows:
        xy = np.stack([tasks["x"].to_numpy(), tasks["y"].to_numpy()], axis=1)
        task_comp = components_at(esdf, xy, planning.paths.snap_radius)
        robot_comp = components_at(esdf, states[:, :2], planning.paths.snap_radius)
        reachable = (task_comp[:, None] == robot_comp[None, :]) & (task_comp[:, None] > 0)
    modes = None
    if variant.mode_assignment:
        n_exp = exploration.num_rows
        modes = assign_modes(exploration, reconstruction, states, method.modes,
                             None if reachable is None else reachable[:n_exp],
                             None if reachable is None else reachable[n_exp:]).modes
    t5 = time.perf_counter()
    if variant.clustering in ASSIGNMENTS:
        cluster_out = baseline_assignment(variant.clustering, tasks, states, esdf, acams, ms3dsr, planning.paths, robot_cfg)
        modes = cluster_out.modes
    else:
        cluster_out = cluster_by_mode(tasks, modes, states, method.improved_kmeans, variant.clustering, reachable,
                                      planning.cluster)
    t6 = time.perf_counter()
    if planning.paths.trajectory_backend == "bspline":
        with bspline_backend_registered(esdf, method.bspline):
            plan = plan_paths(esdf, states, tasks, cluster_out.assignment, planning.paths, robot_cfg, start_time_s)
    else:
        plan = plan_paths(esdf, states, tasks, cluster_out.assignment, planning.paths, robot_cfg, start_time_s)
    base = method.recon_tasks.task_id_base
    record_visits(frontier_state, [t for t in plan.tasks_reached if t < base])  # exploration ids are cluster ids
    timings = {"T_task": t4 - t0, "T_colla": t6 - t4, "T_sr": list(plan.timings["T_sr"]),
               "paths_shared_s": plan.timings["graph_s"], "esdf_s": t1 - t0, "frontiers_s": t2 - t1,
               "viewpoints_s": t3 - t2, "recon_tasks_s": t4 - t3, "modes_s": t5 - t4, "cluster_s": t6 - t5,
               "n_exploration_tasks": float(exploration.num_rows), "n_reconstruction_tasks": float(reconstruction.num_rows)}
    return VariantIterationPlan(frontier_state, esdf, tasks, pois, modes, cluster_out.assignment, plan, timings)
