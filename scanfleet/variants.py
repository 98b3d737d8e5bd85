"""The paper's ablation variants V1-V6 and the two re-implemented baselines (ACAMS, MS3DSR), as data.

A variant is a named set of config values: nothing else reaches the code. Every difference between
two variants is a config field that a stage reads:

- `tasks.source`: the exploration task generator, 'frontiers' (FUEL frontier clusters,
  `scanfleet.stages.tasks`) or 'surface_elements' (MS3DSR's viewpoints on surface elements);
- `tasks.use_pitch`: the camera pitch chosen per exploration viewpoint (V2 on) or kept at 0 (V1);
- `recon_tasks.source`: the reconstruction task generator, 'none' (exploration only), 'surface' (surface
  uncertainty U_gs over all of S, AIISRFE-like), 'semantic' (Algorithm 1 over O_rec) or 'incompleteness'
  (ACAMS's incomplete objects);
- `modes.enabled`: robots split into exploration and reconstruction modes (`assign_modes`), each mode's
  tasks clustered among its robots; off: all tasks and robots in one pool;
- `cluster.method`: 'plain' (K-means + Hungarian, `scanfleet.stages.cluster`), 'improved_kmeans' (the
  paper's, per mode; `improved_kmeans.capacity_model` 'dong' is Dong et al. 2019's count-only balance),
  or a baseline's own assignment, 'acams' (modified MDMTSP) or 'ms3dsr' (TSP-greedy allocation);
- `segment.objectness_control`: 'observed' (the paper's C^1) for every variant but the control V6-CONTROL,
  whose 'shuffled' C^1 (each iteration's values permuted among the instances) keeps O_rec's size and cuts its
  link to what was seen, so a sweep can say how much the semantic gate itself adds;
- `segment.proposer`: left to 'auto' (the simulated detector on built-in scenes) for every variant but V6-PACKAGED,
  which segments with the packaged image models (MobileSAM masks, COCO detector and ImageNet classifier labels), so
  a sweep can say what V6 keeps of its quality when its semantics come from the RGB images instead of the simulator;
- `modes.share`: 'tasks' (the paper's split of the robots by the task counts) for every variant but V6-EXPLORE-FIRST,
  whose robots reconstruct only when no exploration task is left for them;
- `paths.trajectory_backend`: 'bspline' for every variant and both baselines (one motion model, so that Table I
  and Table II compare planners, not motion models; issue 15). 'polyline' is a debugging backend under the same
  v_max / a_max limits.

`scanfleet.configure.build_config` applies a variant's values after the preset and before a config
file and `--set`, so either can still change any of them. One planning iteration of any variant is
`scanfleet.run.planning.plan_iteration`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

from scanfleet.errors import ConfigError

BASELINES = ("ACAMS", "MS3DSR")
"""The re-implemented planners of the paper's Table II (not ablation variants)."""
CONTROLS = ("V6-CONTROL", "V6-GLOBAL", "V6-PACKAGED", "V6-EXPLORE-FIRST")
"""Controls: V6 with one ingredient cut from the observations, one departure from the paper undone, its perception
from the images instead of the simulator, or its mode share changed on a measured reason (not the paper's ablations)."""


@dataclass(frozen=True)
class Variant:
    """A named set of dotted config values, with a one-line description."""

    name: str
    description: str
    values: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", MappingProxyType(dict(self.values)))


# What every ablation variant shares; each variant below states only what it changes.
_FRONTIER_SWARM = {"tasks.source": "frontiers", "tasks.use_pitch": True, "recon_tasks.source": "none", "modes.enabled": False,
                   "cluster.method": "plain", "improved_kmeans.capacity_model": "improved",
                   "paths.trajectory_backend": "bspline", "segment.objectness_control": "observed", "modes.split": "component",
                   "segment.proposer": "auto", "modes.share": "tasks"}

VARIANTS: dict[str, Variant] = {
    "V1": Variant("V1", "FUEL swarm: exploration tasks only, camera pitch fixed at 0, all tasks in one pool, plain K-means",
                  {**_FRONTIER_SWARM, "tasks.use_pitch": False}),
    "V2": Variant("V2", "V1 + camera pitch chosen per exploration viewpoint", _FRONTIER_SWARM),
    "V3": Variant("V3", "AIISRFE swarm: exploration + surface-uncertainty reconstruction tasks (no semantics), merged, plain K-means",
                  {**_FRONTIER_SWARM, "recon_tasks.source": "surface"}),
    "V4": Variant("V4", "exploration + semantic-guided reconstruction tasks (Algorithm 1), merged, plain K-means",
                  {**_FRONTIER_SWARM, "recon_tasks.source": "semantic"}),
    "V5": Variant("V5", "V4 + mode assignment; each mode's tasks clustered with Dong et al. 2019's capacity model (count balance only)",
                  {**_FRONTIER_SWARM, "recon_tasks.source": "semantic", "modes.enabled": True, "cluster.method": "improved_kmeans",
                   "improved_kmeans.capacity_model": "dong"}),
    "V6": Variant("V6", "the full method: V5 with the improved K-means (count and internal-distance balance)",
                  {**_FRONTIER_SWARM, "recon_tasks.source": "semantic", "modes.enabled": True, "cluster.method": "improved_kmeans"}),
    "ACAMS": Variant("ACAMS", "re-implementation of Guo et al. 2022: frontier exploration + incomplete-object reconstruction tasks, "
                     "explorer/reconstructor modes, modified MDMTSP by iterative insertion with TSP re-solves",
                     {**_FRONTIER_SWARM, "recon_tasks.source": "incompleteness", "cluster.method": "acams"}),
    "MS3DSR": Variant("MS3DSR", "re-implementation of Hardouin et al. 2023: viewpoints on surface-frontier elements along their "
                      "normals, multi-agent next-best-view routing with TSP-greedy allocation",
                      {**_FRONTIER_SWARM, "tasks.source": "surface_elements", "cluster.method": "ms3dsr"}),
    "V6-CONTROL": Variant("V6-CONTROL", "control: V6 with objectness cut from what was seen (each iteration's C^1 values "
                          "shuffled among the instances, so O_rec keeps its size but not its meaning)",
                          {**_FRONTIER_SWARM, "recon_tasks.source": "semantic", "modes.enabled": True,
                           "cluster.method": "improved_kmeans", "segment.objectness_control": "shuffled"}),
    "V6-GLOBAL": Variant("V6-GLOBAL", "departure check: V6 with one fleet-wide mode split (modes.split 'global', the paper's "
                         "reading for one connected space) instead of one split per part of the free space",
                         {**_FRONTIER_SWARM, "recon_tasks.source": "semantic", "modes.enabled": True,
                          "cluster.method": "improved_kmeans", "modes.split": "global"}),
    "V6-PACKAGED": Variant("V6-PACKAGED", "perception check: V6 with its 2D proposals from the packaged image models "
                           "(segment.proposer 'packaged': MobileSAM masks, COCO detector and ImageNet classifier labels) "
                           "instead of the simulator's ground-truth masks",
                           {**_FRONTIER_SWARM, "recon_tasks.source": "semantic", "modes.enabled": True,
                            "cluster.method": "improved_kmeans", "segment.proposer": "packaged"}),
    "V6-EXPLORE-FIRST": Variant("V6-EXPLORE-FIRST", "change check: V6 whose robots reconstruct only when no exploration "
                                "task is left for them (modes.share 'exploration_first') instead of the paper's split by "
                                "the task counts",
                                {**_FRONTIER_SWARM, "recon_tasks.source": "semantic", "modes.enabled": True,
                                 "cluster.method": "improved_kmeans", "modes.share": "exploration_first"}),
}

DEFAULT_VARIANT = "V6"


def get_variant(name: str) -> Variant:
    """The variant of that name (case-insensitive); ConfigError naming the valid ones otherwise."""
    key = str(name).strip().upper()
    if key not in VARIANTS:
        raise ConfigError(f"unknown variant {name!r}; choose one of {', '.join(VARIANTS)}")
    return VARIANTS[key]


def variant_overrides(name: str) -> dict[str, Any]:
    """The dotted config values that make a config the named variant, its name included."""
    variant = get_variant(name)
    return {"variant": variant.name, **variant.values}
