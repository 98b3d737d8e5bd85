"""The iteration DAG as data: every cached stage declared once, in the order a run walks them.

A `StageSpec` names a stage's inputs (artifacts of earlier stages, `stage.artifact`, or values from
outside the store in angle brackets), its outputs (artifacts with a schema in `scanfleet.schema`),
the config sections whose values join its cache key and the code modules whose source does. The
stage wrappers (`scanfleet.run.perception`, `scanfleet.run.planning`) build their cache keys from
these declarations only, so a definition a stage depends on cannot be left out of its key.
`render_text`, `render_dot` and `render_mermaid` draw the DAG (`scanfleet dag`, the README).
"""

from __future__ import annotations

import hashlib
import importlib
import json
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from scanfleet.config import RunConfig
from scanfleet.hashing import sha256_file
from scanfleet.store import code_version


@dataclass(frozen=True)
class StageSpec:
    """One cached stage: what it reads and writes, and what makes its cache key."""

    name: str
    inputs: tuple[str, ...]
    """Artifacts it reads (`stage.artifact`), or outside values (`<name>`)."""
    outputs: tuple[str, ...]
    """Artifacts it always writes (each has a schema in scanfleet.schema)."""
    config_sections: tuple[str, ...]
    """RunConfig sections whose values join the cache key."""
    code: tuple[str, ...]
    """Modules whose source joins the cache key."""
    optional_outputs: tuple[str, ...] = ()
    """Artifacts it writes only in some configurations (a baseline's, MS3DSR's state, POIs)."""
    floor_z: bool = False
    """The scene's floor height joins the cache key (the planner's stages read it)."""
    when: str = "always"
    """When the stage runs in an iteration (documentation, drawn by `scanfleet dag`)."""
    data: tuple[str, ...] = ()
    """Package data files (under scanfleet/) whose content joins the cache key, e.g. a stored label table."""

    def config_json(self, config: RunConfig, floor_z: float | None = None) -> str:
        """Canonical JSON of the stage's config sections (one section alone: that section's JSON)."""
        if len(self.config_sections) == 1 and not self.floor_z:
            return config.section_json(self.config_sections[0])
        data = {s: config.section_json(s) for s in self.config_sections}
        if self.floor_z:
            data["floor_z"] = float(floor_z)
        return json.dumps(data, sort_keys=True)

    def code_version(self) -> str:
        """Hash of the source of the stage's code modules and of its data files."""
        version = code_version(*(code_module(name) for name in self.code))
        if not self.data:
            return version
        digest = hashlib.sha256(version.encode())
        for name in self.data:
            digest.update(f"{name}\0{sha256_file(PACKAGE_ROOT / name)}".encode())
        return digest.hexdigest()[:16]

    def all_outputs(self) -> tuple[str, ...]:
        """Outputs, the optional ones included."""
        return self.outputs + self.optional_outputs


PACKAGE_ROOT = Path(__file__).resolve().parents[1]
"""The scanfleet package folder; StageSpec.data paths are relative to it."""


def code_module(name: str) -> ModuleType:
    """The module of a declared code dependency."""
    return importlib.import_module(name)


# The baselines' code and sections join the keys of the planner stages whatever the method: their
# config sections are tiny and their modules rarely change, and a key that depends on which
# method runs would again be a second channel for the method's definition.
_PLANNER_CODE = ("scanfleet.run.planning",)

STAGES: tuple[StageSpec, ...] = (
    StageSpec("ingest", ("<capture views>", "<frame source>"), ("viewpoints", "frames"), ("ingest",),
              ("scanfleet.stages.ingest", "scanfleet.frames")),
    StageSpec("update_tsdf", ("ingest.frames", "update_tsdf.tsdf_voxels (previous iteration)"),
              ("tsdf_voxels", "occupancy_cells"), ("tsdf", "occupancy"),
              ("scanfleet.stages.tsdf", "scanfleet.stages.occupancy")),
    StageSpec("update_gaussians", ("ingest.frames", "prune.gaussians | update_gaussians.gaussians (previous)",
                                   "update_gaussians.occupied_voxels (previous)",
                                   "update_tsdf.tsdf_voxels (prune.cadence 'frames')"),
              ("gaussians", "occupied_voxels", "training_log"), ("gaussians", "uncertainty", "prune"),
              ("scanfleet.stages.gaussians.update", "scanfleet.stages.gaussians.uncertainty",
               "scanfleet.stages.gaussians.prune", "scanfleet.run.perception"),
              when="gaussians.enabled (with prune.cadence 'frames' it prunes every prune.every_frames frames inside)"),
    StageSpec("prune", ("update_gaussians.gaussians", "update_tsdf.tsdf_voxels"), ("gaussians", "prune_log"), ("prune",),
              ("scanfleet.stages.gaussians.prune", "scanfleet.run.perception"),
              when="gaussians.enabled, prune.cadence 'iteration' and prune.every_frames frames since the last pass"),
    StageSpec("segment", ("ingest.frames", "update_gaussians.occupied_voxels | update_tsdf.tsdf_voxels",
                          "segment.segment_state_instances (previous)", "segment.segment_instance_voxels (previous)",
                          "segment.segment_keyframes (previous)"),
              ("segment_instances", "segment_instance_points", "segment_rec_instances", "segment_instance_voxels",
               "segment_state_instances", "segment_keyframes", "segment_report", "surface_points"), ("segment",),
              ("scanfleet.stages.segment", "scanfleet.stages.proposals", "scanfleet.run.perception", "scanfleet.models.mobile_sam",
               "scanfleet.models.detector", "scanfleet.models.classifier", "scanfleet.models.label_map", "scanfleet.models.packages"),
              data=("data/label_map.tsv", "data/scannet200_labels.tsv"),
              when="a scene's detector, or an image proposer (segment.proposer 'packaged' | 'clip'; 'auto' on replays)"),
    StageSpec("generate_tasks", ("update_tsdf.occupancy_cells", "update_tsdf.tsdf_voxels (MS3DSR's surface)", "<robots>", "plan_paths.tours (previous)",
                                 "generate_tasks.frontier_cells (previous)", "generate_tasks.pois (previous)",
                                 "generate_tasks.poi_visits (previous)",
                                 "update_gaussians.occupied_voxels",
                                 "segment.segment_instances", "segment.surface_points"),
              ("frontiers", "tasks", "frontier_cells", "frontier_clusters", "planning_times"),
              ("frontiers", "esdf", "tasks", "robot", "sensor", "recon_tasks", "acams", "ms3dsr"),
              ("scanfleet.stages.frontiers", "scanfleet.stages.tasks", "scanfleet.stages.esdf", "scanfleet.stages.recon_tasks",
               "scanfleet.stages.acams", "scanfleet.stages.ms3dsr", *_PLANNER_CODE),
              optional_outputs=("pois", "poi_visits", "surface_elements", "surface_element_visits"), floor_z=True, when="planning"),
    StageSpec("assign_modes", ("generate_tasks.tasks", "<robots>", "update_tsdf.occupancy_cells"),
              ("modes", "planning_times"), ("modes", "esdf", "paths", "robot"),
              ("scanfleet.stages.modes", "scanfleet.stages.esdf", *_PLANNER_CODE), floor_z=True, when="planning"),
    StageSpec("cluster", ("generate_tasks.tasks", "assign_modes.modes", "<robots>", "update_tsdf.occupancy_cells"),
              ("assignment", "planning_times"), ("cluster", "esdf", "paths", "robot", "improved_kmeans", "acams", "ms3dsr"),
              ("scanfleet.stages.cluster", "scanfleet.stages.improved_kmeans", "scanfleet.stages.baselines",
               "scanfleet.stages.acams", "scanfleet.stages.ms3dsr", "scanfleet.stages.esdf", *_PLANNER_CODE),
              optional_outputs=("modes",), floor_z=True, when="planning"),
    StageSpec("plan_paths", ("generate_tasks.tasks", "cluster.assignment", "<robots>", "update_tsdf.occupancy_cells"),
              ("tours", "trajectories", "next_views", "robots", "planning_times"), ("paths", "esdf", "robot", "bspline"),
              ("scanfleet.stages.paths", "scanfleet.stages.trajectories", "scanfleet.stages.bspline", *_PLANNER_CODE),
              floor_z=True, when="planning"),
)
"""The cached stages of one iteration, in the order the run walks them."""

FINAL_STAGES: tuple[StageSpec, ...] = (
    StageSpec("refine_gaussians", ("prune.gaussians | update_gaussians.gaussians (last iteration)",
                                   "ingest.frames (every iteration)"),
              ("gaussians", "training_log"), ("gaussians", "refine"),
              ("scanfleet.stages.gaussians.refine", "scanfleet.stages.gaussians.update", "scanfleet.run.refinement"),
              when="once after the last iteration: gaussians.enabled and refine.steps > 0"),
)
"""The cached stages run once after the last iteration (stored in its folder), before the final metrics."""

STAGE = {spec.name: spec for spec in STAGES + FINAL_STAGES}

OUTPUT_SCHEMA = {"next_views": "viewpoints"}
"""Outputs stored under another artifact's schema (the next views are viewpoints)."""


def stage(name: str) -> StageSpec:
    """The declaration of a stage by name."""
    return STAGE[name]


def render_text() -> str:
    """The DAG as plain text: per stage (the iteration's, then the final ones), when it runs, its inputs and outputs."""
    lines = []
    for spec in STAGES + FINAL_STAGES:
        if spec is FINAL_STAGES[0]:
            lines.append("-- after the last iteration --")
        lines.append(f"{spec.name}  [{spec.when}]")
        lines.append(f"  inputs:  {', '.join(spec.inputs)}")
        outputs = list(spec.outputs) + [f"({o})" for o in spec.optional_outputs]
        lines.append(f"  outputs: {', '.join(outputs)}")
        lines.append(f"  config:  {', '.join(spec.config_sections)}")
        lines.append(f"  code:    {', '.join(spec.code)}")
    return "\n".join(lines)


def edges() -> list[tuple[str, str, str, bool]]:
    """(from stage, to stage, artifact, from the previous iteration) for every declared input naming a stage's artifact."""
    names = set(STAGE)
    out = []
    for spec in STAGES:
        for item in spec.inputs:
            previous = "(previous" in item
            for alternative in item.split("|"):
                ref = alternative.strip().split(" ")[0]
                source, _, artifact = ref.partition(".")
                edge = (source, spec.name, artifact, previous)
                if source in names and artifact and source != spec.name and edge not in out:
                    out.append(edge)
    return out


def render_dot() -> str:
    """The DAG as graphviz DOT text (stages as boxes, edges labelled with the artifact)."""
    lines = ["digraph iteration {", "  rankdir=LR;", "  node [shape=box];"]
    lines += [f'  {spec.name} [label="{spec.name}\\n[{spec.when}]"];' for spec in STAGES]
    lines += [f'  {a} -> {b} [label="{artifact}"{", style=dashed" if previous else ""}];' for a, b, artifact, previous in edges()]
    lines.append("}")
    return "\n".join(lines)


def render_mermaid() -> str:
    """The DAG as a Mermaid flowchart (the README's diagram; dashed: read from the previous iteration)."""
    lines = ["flowchart LR"]
    lines += [f"  {a} {'-.->' if previous else '-->'}|{artifact}| {b}" for a, b, artifact, previous in edges()]
    return "\n".join(lines)


def save_png(path) -> None:
    """Draw the DAG to a PNG with matplotlib: stages left to right in walk order, one arrow per stage pair
    labelled with its artifacts (dashed: read from the previous iteration)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layout = {"ingest": (0, 0), "update_tsdf": (2.5, 1.3), "update_gaussians": (2.5, -1.3), "prune": (5, -1.3),
              "segment": (5, 1.3), "generate_tasks": (7.5, 0), "assign_modes": (10, 1.3), "cluster": (12.5, 0),
              "plan_paths": (15, 0)}
    position = {spec.name: layout.get(spec.name, (17.5, 0)) for spec in STAGES}
    labels: dict[tuple[str, str, bool], list[str]] = {}
    said: set[tuple[str, str]] = set()  # an artifact is named on the first arrow that carries it
    for a, b, artifact, previous in edges():
        names = labels.setdefault((a, b, previous), [])
        if (a, artifact) not in said:
            names.append(artifact)
            said.add((a, artifact))
    fig, ax = plt.subplots(figsize=(18, 5))
    for (a, b, previous), artifacts in labels.items():
        (x0, y0), (x1, y1) = position[a], position[b]
        bend = 0.35 if previous else (0.12 if abs(x1 - x0) > 2.5 else 0.0)
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                    arrowprops={"arrowstyle": "-|>", "color": "0.55" if previous else "0.35", "shrinkA": 28, "shrinkB": 28,
                                "linestyle": "--" if previous else "-", "connectionstyle": f"arc3,rad={bend}"})
        ax.text((x0 + x1) / 2, (y0 + y1) / 2 + (0.45 if previous else 0.12), "\n".join(artifacts), fontsize=6.5,
                ha="center", va="bottom", color="0.25")
    for spec in STAGES:
        x, y = position[spec.name]
        ax.text(x, y, spec.name, ha="center", va="center",
                fontsize=8.5, bbox={"boxstyle": "round,pad=0.4", "fc": "#e8f0fe", "ec": "#3367d6"})
    ax.set_xlim(-1.2, max(x for x, _ in position.values()) + 1.2)
    ax.set_ylim(-2.6, 2.6)
    ax.axis("off")
    ax.set_title("one iteration: the cached stages of scanfleet.run.dag.STAGES", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
