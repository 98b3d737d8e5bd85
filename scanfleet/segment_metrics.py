"""Segmentation metrics against the simulator's ground truth, on the surface points S.

Every surface point gets the ground-truth instance of the nearest scene triangle
(`gt_point_instances`). A predicted instance matches a ground-truth one when their point sets on S
have IoU >= 0.5 (each ground-truth instance takes its best predicted one). Then:

- instance recall: matched / evaluated ground-truth objects. Evaluated objects are those whose
  size (by default the second-largest extent of their bounding box, so a 0.3 m book seen only
  as a 2 cm spine does not count) exceeds `min_size` and that own at least `min_gt_points` points of
  S (they were seen); structure (wall, floor, ceiling) is left out.
- instance precision: predicted instances that match some ground-truth instance / predicted
  instances, leaving out those with most of their points on structure: a wall instance of the
  scene runs through several rooms, so its pieces seen from each room cannot reach IoU 0.5
  (ScanNet's benchmark leaves walls and floors out too). `precision_all` counts every prediction.
- label accuracy: share of matched evaluated objects whose predicted label equals the category.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import pyarrow as pa

from scanfleet.errors import InputError

log = logging.getLogger(__name__)

STRUCTURE_LABELS = ("wall", "floor", "ceiling")


def gt_point_instances(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, face_instance: np.ndarray,
                       max_distance: float = 0.1) -> np.ndarray:
    """(M,) int32 instance id of the scene triangle nearest each point (M, 3) metres; 0 past max_distance or no instance."""
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0, np.int32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    closest = scene.compute_closest_points(o3d.core.Tensor(pts))
    prim = closest["primitive_ids"].numpy().astype(np.int64)
    dist = np.linalg.norm(closest["points"].numpy() - pts, axis=1)
    out = np.asarray(face_instance, dtype=np.int32)[np.clip(prim, 0, len(face_instance) - 1)]
    out[(dist > max_distance) | (prim < 0) | (prim >= len(face_instance))] = 0
    return out


def object_sizes(instances: pa.Table, kind: str = "second") -> dict[int, float]:
    """{instance id: size (m)} from a scene instances table with bbox_min_/bbox_max_ columns; kind 'max' or 'second' extent."""
    try:
        lo = np.stack([instances.column(f"bbox_min_{a}").to_numpy() for a in "xyz"], axis=1)
        hi = np.stack([instances.column(f"bbox_max_{a}").to_numpy() for a in "xyz"], axis=1)
    except KeyError as exc:
        raise InputError(f"the instances table lacks bounding-box columns ({exc}); pass sizes explicitly") from None
    ext = np.sort(np.nan_to_num(hi - lo, nan=0.0), axis=1)
    size = ext[:, 2] if kind == "max" else ext[:, 1]
    return dict(zip(instances.column("instance_id").to_pylist(), size.tolist()))


@dataclass
class SegmentMetrics:
    """Instance recall and precision at an IoU threshold, and label accuracy of the matched objects."""

    recall: float
    precision: float
    label_accuracy: float
    gt_objects: int
    matched_objects: int
    predicted: int
    matched_predicted: int
    iou_threshold: float
    precision_all: float = float("nan")
    predicted_on_structure: int = 0
    matches: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict[str, float]:
        """The figures as a flat dict (for logs and the metrics table)."""
        return {"instance_recall": self.recall, "instance_precision": self.precision, "label_accuracy": self.label_accuracy,
                "gt_objects": self.gt_objects, "matched_objects": self.matched_objects, "predicted_instances": self.predicted,
                "matched_predicted": self.matched_predicted, "instance_precision_all": self.precision_all,
                "predicted_on_structure": self.predicted_on_structure}


def instance_metrics(pred_instance: np.ndarray, gt_instance: np.ndarray, pred_labels: Mapping[int, str],
                     gt_labels: Mapping[int, str], gt_sizes: Mapping[int, float] | None = None, min_size: float = 0.3,
                     min_gt_points: int = 20, iou_threshold: float = 0.5,
                     structure_labels: Sequence[str] = STRUCTURE_LABELS) -> SegmentMetrics:
    """Recall/precision at IoU on the surface points from per-point predicted (M,) and ground-truth (M,) ids (0 = none)."""
    pred = np.asarray(pred_instance, dtype=np.int64)
    gt = np.asarray(gt_instance, dtype=np.int64)
    if pred.shape != gt.shape:
        raise InputError(f"predicted ids {pred.shape} and ground-truth ids {gt.shape} are not per point of the same S")
    pairs = (pred > 0) & (gt > 0)
    pair_keys, inter = np.unique(np.stack([pred[pairs], gt[pairs]], axis=1), axis=0, return_counts=True) if pairs.any() \
        else (np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    pred_ids, pred_counts = np.unique(pred[pred > 0], return_counts=True)
    gt_ids, gt_counts = np.unique(gt[gt > 0], return_counts=True)
    pred_size = dict(zip(pred_ids.tolist(), pred_counts.tolist()))
    gt_size = dict(zip(gt_ids.tolist(), gt_counts.tolist()))
    iou = {}
    for (p, g), n in zip(pair_keys.tolist(), inter.tolist()):
        iou[(p, g)] = n / (pred_size[p] + gt_size[g] - n)
    best_for_gt: dict[int, tuple[float, int]] = {}
    matched_pred = set()
    for (p, g), v in iou.items():
        if v >= iou_threshold:
            matched_pred.add(p)
        if v > best_for_gt.get(g, (-1.0, 0))[0]:
            best_for_gt[g] = (v, p)
    evaluated = [g for g in gt_ids.tolist() if gt_size[g] >= min_gt_points and gt_labels.get(g, "") not in structure_labels
                 and (gt_sizes is None or gt_sizes.get(g, 0.0) > min_size)]
    matches = []
    correct = 0
    n_matched = 0
    for g in evaluated:
        v, p = best_for_gt.get(g, (0.0, 0))
        ok = v >= iou_threshold
        label_ok = ok and pred_labels.get(p) == gt_labels.get(g)
        n_matched += ok
        correct += label_ok
        matches.append({"gt_id": g, "category": gt_labels.get(g, ""), "gt_points": gt_size[g], "pred_id": p if v > 0 else 0,
                        "pred_label": pred_labels.get(p, "") if v > 0 else "", "iou": v, "matched": ok, "label_correct": label_ok})
    structure_ids = [g for g in gt_ids.tolist() if gt_labels.get(g, "") in structure_labels]
    on_structure = np.isin(gt, structure_ids) if structure_ids else np.zeros(len(gt), bool)
    structure_share = {p: 0.0 for p in pred_ids.tolist()}
    if on_structure.any():
        sp, sc = np.unique(pred[(pred > 0) & on_structure], return_counts=True)
        for p, c in zip(sp.tolist(), sc.tolist()):
            structure_share[p] = c / pred_size[p]
    objects_pred = [p for p in pred_ids.tolist() if structure_share[p] < 0.5]
    n_pred = len(pred_ids)
    return SegmentMetrics(
        recall=n_matched / len(evaluated) if evaluated else float("nan"),
        precision=sum(p in matched_pred for p in objects_pred) / len(objects_pred) if objects_pred else float("nan"),
        label_accuracy=correct / n_matched if n_matched else float("nan"),
        gt_objects=len(evaluated), matched_objects=n_matched, predicted=len(objects_pred),
        matched_predicted=sum(p in matched_pred for p in objects_pred), iou_threshold=iou_threshold, matches=matches,
        precision_all=len(matched_pred) / n_pred if n_pred else float("nan"), predicted_on_structure=n_pred - len(objects_pred))


def segment_metrics_rows(metrics: SegmentMetrics) -> list[tuple[str, float, str, str]]:
    """(name, value, unit, doc) rows in the form of the run's `metrics` table."""
    t = metrics.iou_threshold
    return [
        ("instance_recall", metrics.recall, "ratio", f"ground-truth objects matched by a 3D instance at IoU >= {t} on S"),
        ("instance_precision", metrics.precision, "ratio", f"3D instances matching a ground-truth instance at IoU >= {t} on S"),
        ("label_accuracy", metrics.label_accuracy, "ratio", "matched objects whose label is their category"),
        ("gt_objects_evaluated", float(metrics.gt_objects), "count", "ground-truth objects counted in the recall"),
        ("predicted_instances", float(metrics.predicted), "count", "3D instances owning surface points, not mostly on structure"),
        ("instance_precision_all", metrics.precision_all, "ratio", f"3D instances matching at IoU >= {t}, structure pieces included"),
    ]
