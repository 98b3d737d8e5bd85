"""A run's geometry metrics against its scene: against the whole mesh and against the observable ground truth."""

from __future__ import annotations

from scanfleet.evaluation.observable import ObservableSettings, observable_ground_truth
from scanfleet.metrics import Metric, Surface, surface_metrics


def scene_surfaces(scene, config) -> tuple[Surface, Surface, float]:
    """The scene's full mesh and observable mesh as Surfaces, and the observable share of its area."""
    observable = observable_ground_truth(scene, ObservableSettings.from_config(config), progress=False)
    full = Surface(scene.vertices, scene.triangles)
    culled = Surface(scene.vertices, observable.triangles(scene))
    areas = scene.face_areas
    share = float(areas[observable.face_observable].sum() / areas.sum()) if areas.sum() > 0 else float("nan")
    return full, culled, share


def geometry_against_scene(reconstruction, scene, config, surfaces=None) -> list[Metric]:
    """Accuracy, completion (means and medians, cm), precision and recall of a reconstruction (mesh or points) against
    the scene's whole mesh (no suffix) and its observable ground truth (`*_observable`), exact distances.

    surfaces: scene_surfaces(scene, config), when the caller measures several reconstructions of one scene."""
    full, culled, share = surfaces or scene_surfaces(scene, config)
    rec = Surface.of(reconstruction)
    m = config.metrics
    metrics = surface_metrics(rec, full, m.samples_per_m2, m.recall_threshold, config.seed, "", "ground truth")
    metrics += surface_metrics(rec, culled, m.samples_per_m2, m.recall_threshold, config.seed, "_observable",
                               "observable ground truth")
    metrics.append(Metric("observable_area_share", share, "ratio",
                          "share of the ground-truth area a robot's camera can observe (the observable ground truth)"))
    return metrics

