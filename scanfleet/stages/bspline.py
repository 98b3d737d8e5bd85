"""B-spline trajectory backend for plan_paths, after Fast-Planner / FUEL.

The legs of the executed path (the shortcut grid paths from the robot to its next tasks, up to L_exec
plus `lookahead`) are joined into one path, and a uniform cubic B-spline in time is fitted through it:
it starts and ends at rest (its first and last three control points are the path's end points) and
passes each task at its allocated time. Time allocation: each leg gets its t_lb (the larger of length /
v_max, |dyaw| / yaw rate and |dpitch| / pitch rate from the previous task), the first and last legs
another v_max / a_max to accelerate and stop; the initial control points follow the path at those times,
one knot interval per `knot_spacing` metres at full speed. L-BFGS-B (scipy.optimize) then moves the free
control points to minimise

    w_s * sum |P_{i+3} - 3 P_{i+2} + 3 P_{i+1} - P_i|^2                      (jerk of the control polygon)
  + w_c * sum_samples max(0, r + margin + res/2 - d_ESDF(p))^2               (clearance, dense samples)
  + w_f * sum max(0, |V_i|^2 - v_max^2)^2 + max(0, |A_i|^2 - a_max^2)^2     (velocity / acceleration)
  + w_w * sum_tasks |p(t_k) - task_k|^2 + w_p * sum |P_i - P_i^0|^2          (pass the tasks, stay near the path)

with d_ESDF the ESDF's distance field (to obstacle and, by default, unknown cell centres) read by
bilinear interpolation, with its gradient, and V_i, A_i the control points of the spline's derivatives,
which bound its speed and acceleration (convex hull property). The geometry is checked on samples every
`sample_spacing` m / 2: clearance (ESDF distance minus half a cell) at least the footprint radius, each
task passed within `waypoint_tolerance`, and the knot stretch that would make max |V_i| <= v_max and
max |A_i| <= a_max within `max_time_scale` (a wiggly fit fails it). If the check fails, each leg gets its
own rest-to-rest spline, and a leg whose spline still fails falls back to the polyline (trapezoidal
speed, at rest at its vertices; logged).

Time allocation per segment (`bspline.retime`, the default): the spline's samples, with the curvature
from its first and second derivatives, are timed by `scanfleet.stages.trajectories.speed_profile` (the
fastest motion under v_max and a_max over tangential and centripetal acceleration together, at rest at
both ends and where L_exec ends), each leg no faster than length / turn time so that yaw and pitch,
turning toward the task's at their rate limits while the robot drives, are there when it is.
`sample_to_rest` then samples it like the polyline backend: a view every `sample_dt` s, at each task
passed and at the end, at most `max_views_per_robot` views (a robot the cap would stop while moving is
brought to rest before it). `retime=False` keeps the old uniform stretch of the knots.

The backend's signature is that of `polyline_backend` (start, legs, model, cfg); the ESDF and the
BsplineConfig come as keyword arguments (`scanfleet.stages.paths.trajectory_backend` binds them from
the config plan_paths is given). Without an ESDF it falls back to the polyline backend with a warning.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from scanfleet.config import BsplineConfig, PathConfig
from scanfleet.stages.esdf import Esdf
from scanfleet.stages.trajectories import (Leg, MotionProfile, SampledTrajectory, cusp_samples, insert_stop, leg_paths, polyline_backend,
                                           polyline_length, polyline_profile, profile_accelerations, resample_path,
                                           sample_to_rest, speed_profile)
from scanfleet.stages.robots import RobotModel

log = logging.getLogger(__name__)

# p(u) = [1, u, u^2, u^3] @ _M @ [P_i, P_i+1, P_i+2, P_i+3] on knot interval i, u in [0, 1)
_M = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0
_BIG_DISTANCE = 10.0  # stands in for an infinite ESDF distance (m)


# ---------------------------------------------------------------------------------------------
# Spline and field helpers
# ---------------------------------------------------------------------------------------------

def basis_matrix(n_ctrl: int, params: np.ndarray, derivative: int = 0) -> np.ndarray:
    """(S, n_ctrl) matrix mapping control points to the spline (or its derivative in knot units) at params (S,) in [0, n_ctrl - 3]."""
    n_seg = n_ctrl - 3
    params = np.clip(np.asarray(params, float), 0.0, n_seg)
    seg = np.minimum(np.floor(params).astype(int), n_seg - 1)
    u = params - seg
    one, zero = np.ones_like(u), np.zeros_like(u)
    if derivative == 0:
        powers = np.stack([one, u, u * u, u ** 3], axis=1)
    elif derivative == 1:
        powers = np.stack([zero, one, 2 * u, 3 * u * u], axis=1)
    else:
        powers = np.stack([zero, zero, 2 * one, 6 * u], axis=1)
    weights = powers @ _M  # (S, 4)
    B = np.zeros((len(params), n_ctrl))
    rows = np.arange(len(params))
    for q in range(4):
        B[rows, seg + q] = weights[:, q]
    return B


def difference_matrix(n: int, order: int) -> np.ndarray:
    """(n - order, n) finite-difference matrix of the given order."""
    D = np.eye(n)
    for _ in range(order):
        D = D[1:] - D[:-1]
    return D


def distance_field(esdf: Esdf) -> np.ndarray:
    """The ESDF's distance (nx, ny) as float64 with infinite values clipped to +-10 m (for esdf_distance)."""
    return np.clip(np.nan_to_num(esdf.distance.astype(float), posinf=_BIG_DISTANCE, neginf=-_BIG_DISTANCE),
                   -_BIG_DISTANCE, _BIG_DISTANCE)


def esdf_distance(esdf: Esdf, xy: np.ndarray, field_: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear ESDF distance (S,) m at points xy (S, 2) m and its gradient (S, 2); field_ from distance_field (computed when None)."""
    field_ = distance_field(esdf) if field_ is None else field_
    nx, ny = field_.shape
    g = (np.asarray(xy, float) - esdf.origin) / esdf.resolution - 0.5  # cell-centre coordinates
    if nx < 2 or ny < 2:
        ii = np.clip(np.round(g[:, 0]).astype(int), 0, nx - 1)
        jj = np.clip(np.round(g[:, 1]).astype(int), 0, ny - 1)
        return field_[ii, jj], np.zeros((len(g), 2))
    gx = np.clip(g[:, 0], 0.0, nx - 1.0)
    gy = np.clip(g[:, 1], 0.0, ny - 1.0)
    i0 = np.minimum(np.floor(gx).astype(int), nx - 2)
    j0 = np.minimum(np.floor(gy).astype(int), ny - 2)
    fx, fy = gx - i0, gy - j0
    v00, v10 = field_[i0, j0], field_[i0 + 1, j0]
    v01, v11 = field_[i0, j0 + 1], field_[i0 + 1, j0 + 1]
    d = v00 * (1 - fx) * (1 - fy) + v10 * fx * (1 - fy) + v01 * (1 - fx) * fy + v11 * fx * fy
    ddx = ((v10 - v00) * (1 - fy) + (v11 - v01) * fy) / esdf.resolution
    ddy = ((v01 - v00) * (1 - fx) + (v11 - v10) * fx) / esdf.resolution
    inside_x = (g[:, 0] >= 0) & (g[:, 0] <= nx - 1)
    inside_y = (g[:, 1] >= 0) & (g[:, 1] <= ny - 1)
    return d, np.stack([ddx * inside_x, ddy * inside_y], axis=1)


# ---------------------------------------------------------------------------------------------
# Fitting a spline through a path
# ---------------------------------------------------------------------------------------------

@dataclass
class SplineReport:
    """One fitted spline (over the tasks task_ids): 'bspline', 'polyline' (fallback, with the reason) or 'still'."""

    task_ids: list[int]
    kind: str
    reason: str = ""
    min_clearance: float = float("inf")
    max_speed: float = 0.0
    max_acceleration: float = 0.0
    max_waypoint_error: float = 0.0
    time_scale: float = 1.0
    iterations: int = 0


@dataclass
class BsplineReport:
    """How one robot's trajectory was made: 'single' (one spline through all legs) or 'per_leg', and the splines."""

    mode: str = "single"
    splines: list[SplineReport] = field(default_factory=list)
    truncated: bool = False

    @property
    def fallbacks(self) -> int:
        """Legs that fell back to the polyline."""
        return sum(len(r.task_ids) for r in self.splines if r.kind == "polyline")


def fit_spline(points: np.ndarray, waypoint_s: np.ndarray, durations: np.ndarray, esdf: Esdf, model: RobotModel,
               bcfg: BsplineConfig, field_: np.ndarray | None = None, turn_times: np.ndarray | None = None,
               stop_length: float | None = None) -> tuple[MotionProfile | None, SplineReport]:
    """Rest-to-rest B-spline along a path (m, 2) m passing the waypoints at arc lengths (K,) m after durations (K,) s.

    Timed per segment (bcfg.retime): no leg k is driven in less than turn_times[k] s (the turn toward its task),
    and the robot comes to rest at arc length stop_length (m; L_exec) when given. Returns its motion profile
    (event k at waypoint k), or None and the reason in the report (see the module docs).
    """
    report = SplineReport(task_ids=[], kind="bspline")
    v_max = min(bcfg.v_max, model.v_max)
    a_max = min(bcfg.a_max, model.a_max)
    length = polyline_length(points)
    t_knots = np.concatenate([[0.0], np.cumsum(durations)])
    s_knots = np.concatenate([[0.0], np.asarray(waypoint_s, float)])
    total = float(t_knots[-1])
    h0 = bcfg.knot_spacing / v_max
    n_seg = max(4, int(math.ceil(total / h0)))
    h = total / n_seg
    n_ctrl = n_seg + 3
    t_ctrl = np.clip((np.arange(n_ctrl) - 1.0) * h, 0.0, total)  # Greville-like time of each control point
    P0 = resample_path(points, np.interp(t_ctrl, t_knots, s_knots))
    P0[:3] = points[0]
    P0[-3:] = points[-1]
    W = resample_path(points, s_knots[1:])
    Bw = basis_matrix(n_ctrl, t_knots[1:] / h)
    free = slice(3, n_ctrl - 3)
    n_free = n_ctrl - 6
    res = esdf.resolution
    dist_field = distance_field(esdf) if field_ is None else field_
    threshold = model.footprint_radius + bcfg.clearance_margin + 0.5 * res
    n_samples = max(16, int(math.ceil(length / bcfg.sample_spacing)) + 1)
    B = basis_matrix(n_ctrl, np.linspace(0.0, n_seg, n_samples))
    D3 = difference_matrix(n_ctrl, 3)
    Q = D3.T @ D3
    D1 = difference_matrix(n_ctrl, 1) / h
    D2 = difference_matrix(n_ctrl, 2) / (h * h)
    ws, wc, wf = bcfg.weight_smoothness, bcfg.weight_clearance, bcfg.weight_feasibility
    wp, ww = bcfg.weight_fidelity, bcfg.weight_waypoint
    P = P0.copy()

    def cost(z: np.ndarray) -> tuple[float, np.ndarray]:
        P[free] = z.reshape(n_free, 2)
        QP = Q @ P
        f = ws * float((P * QP).sum())
        grad = 2.0 * ws * QP
        d, dgrad = esdf_distance(esdf, B @ P, dist_field)
        deficit = np.maximum(threshold - d, 0.0)
        f += wc * float((deficit ** 2).sum())
        grad += B.T @ (-2.0 * wc * deficit[:, None] * dgrad)
        for Dk, limit in ((D1, v_max), (D2, a_max)):
            V = Dk @ P
            excess = np.maximum((V * V).sum(axis=1) - limit * limit, 0.0)
            f += wf * float((excess ** 2).sum())
            grad += Dk.T @ (4.0 * wf * excess[:, None] * V)
        miss = Bw @ P - W
        f += ww * float((miss ** 2).sum())
        grad += Bw.T @ (2.0 * ww * miss)
        diff = P - P0
        f += wp * float((diff[free] ** 2).sum())
        grad[free] += 2.0 * wp * diff[free]
        return f, grad[free].reshape(-1)

    if n_free > 0:
        result = minimize(cost, P0[free].reshape(-1), jac=True, method="L-BFGS-B", options={"maxiter": bcfg.max_iter})
        P[free] = result.x.reshape(n_free, 2)
        report.iterations = int(result.nit)
    # time reallocation: stretching h by k divides |V| by k and |A| by k^2
    speed = float(np.linalg.norm(D1 @ P, axis=1).max())
    acc = float(np.linalg.norm(D2 @ P, axis=1).max())
    scale = max(1.0, speed / v_max, math.sqrt(acc / a_max)) * (1.0 + 1e-9)
    report.time_scale = scale
    report.max_speed, report.max_acceleration = speed / scale, acc / scale ** 2
    report.max_waypoint_error = float(np.linalg.norm(Bw @ P - W, axis=1).max())
    if scale > bcfg.max_time_scale:
        report.kind, report.reason = "polyline", f"needs {scale:.2f}x the allocated time"
        return None, report
    if report.max_waypoint_error > bcfg.waypoint_tolerance:
        report.kind, report.reason = "polyline", f"passes a task {report.max_waypoint_error:.3f} m off"
        return None, report
    polygon = float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())
    check = np.linspace(0.0, n_seg, max(32, int(math.ceil(2.0 * polygon / bcfg.sample_spacing)) + 1))
    xy = basis_matrix(n_ctrl, check) @ P
    clearance = esdf_distance(esdf, xy, dist_field)[0] - 0.5 * res
    report.min_clearance = float(clearance.min())
    if report.min_clearance < model.footprint_radius - 1e-6:
        report.kind, report.reason = "polyline", f"clearance {report.min_clearance:.3f} m below the footprint radius"
        return None, report
    xy[0], xy[-1] = points[0], points[-1]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    if not bcfg.retime:  # the old uniform stretch of the knots
        return MotionProfile(check * h * scale, xy, s, t_knots[1:] * scale, "bspline"), report
    d1 = basis_matrix(n_ctrl, check, 1) @ P
    d2 = basis_matrix(n_ctrl, check, 2) @ P
    norm = np.linalg.norm(d1, axis=1)
    kappa = np.zeros(len(check))
    ok = norm > 1e-9  # the ends, at rest, have no tangent
    kappa[ok] = np.abs(d1[ok, 0] * d2[ok, 1] - d1[ok, 1] * d2[ok, 0]) / norm[ok] ** 3
    event_s = np.interp(t_knots[1:] / h, check, s)
    s, xy, kappa, stops = insert_stop(s, xy, kappa, stop_length)
    stops |= cusp_samples(xy)  # out and back through a task: at rest where the path reverses
    cap = None
    if turn_times is not None:
        starts = np.concatenate([[0.0], event_s[:-1]])
        leg_caps = np.full(len(event_s), np.inf)
        slow = np.asarray(turn_times, float) > 1e-9
        leg_caps[slow] = 0.999 * (event_s - starts)[slow] / np.asarray(turn_times, float)[slow]
        mid = 0.5 * (s[1:] + s[:-1])
        cap = leg_caps[np.minimum(np.searchsorted(event_s, mid), len(event_s) - 1)]
    times, speeds = speed_profile(s, kappa, v_max, a_max, cap, stops)
    report.time_scale = float(times[-1] / max(total, 1e-9))
    report.max_speed = float(speeds.max())
    report.max_acceleration = float(profile_accelerations(s, speeds, kappa).max(initial=0.0))
    return MotionProfile(times, xy, s, np.interp(event_s, s, times), "bspline", speeds, kappa, cap, stops, event_s,
                         (v_max, a_max)), report


def optimise_leg(points: np.ndarray, esdf: Esdf, model: RobotModel, bcfg: BsplineConfig) -> tuple[MotionProfile | None, SplineReport]:
    """Rest-to-rest B-spline along one path (m, 2) m with only its end as a waypoint (time: length / v_max + 2 v_max / a_max)."""
    v = min(bcfg.v_max, model.v_max)
    length = polyline_length(points)
    with _single_blas_thread():
        return fit_spline(points, np.array([length]), np.array([length / v + 2.0 * v / min(bcfg.a_max, model.a_max)]), esdf,
                          model, bcfg)


def _still_profile(xy: np.ndarray, n_events: int) -> MotionProfile:
    return MotionProfile(np.zeros(1), np.asarray(xy, float).reshape(1, 2).copy(), np.zeros(1), np.zeros(n_events), "still")


# ---------------------------------------------------------------------------------------------
# The backend
# ---------------------------------------------------------------------------------------------

_blas_controller = None


def _single_blas_thread():
    """Context limiting BLAS to one thread (L-BFGS-B on ~40 variables is 5-10x slower with idle-spinning BLAS threads
    on a busy machine); a no-op without threadpoolctl."""
    global _blas_controller
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - optional
        return contextlib.nullcontext()
    if _blas_controller is None:
        _blas_controller = ThreadpoolController()
    return _blas_controller.limit(limits=1, user_api="blas")


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _allocated_times(start: np.ndarray, legs: list[Leg], lengths: np.ndarray, model: RobotModel, v: float) -> np.ndarray:
    """t_lb of each leg (s): max(length / v, |dyaw| / yaw rate, |dpitch| / pitch rate) from the previous task."""
    prev = np.asarray(start, float)
    out = []
    for leg, length in zip(legs, lengths):
        tgt = np.asarray(leg.target, float)
        out.append(max(length / v, abs(_wrap(tgt[3] - prev[3])) / model.yaw_rate, abs(tgt[4] - prev[4]) / model.pitch_rate))
        prev = tgt
    return np.array(out)


def bspline_trajectory(start: np.ndarray, legs: list[Leg], model: RobotModel, cfg: PathConfig, esdf: Esdf,
                       bcfg: BsplineConfig | None = None) -> tuple[SampledTrajectory, BsplineReport]:
    """The B-spline trajectory from viewpoint start (5,) through the legs, sampled like polyline_backend, and how it was made."""
    with _single_blas_thread():
        return _bspline_trajectory(start, legs, model, cfg, esdf, bcfg or BsplineConfig())


def _turn_times(start: np.ndarray, legs: list[Leg], model: RobotModel) -> np.ndarray:
    """Time (s) each leg needs to turn yaw and pitch from the previous task's (or the start's) to its task's."""
    prev = np.asarray(start, float)
    out = []
    for leg in legs:
        tgt = np.asarray(leg.target, float)
        out.append(max(abs(_wrap(tgt[3] - prev[3])) / model.yaw_rate, abs(tgt[4] - prev[4]) / model.pitch_rate))
        prev = tgt
    return np.array(out)


def _bspline_trajectory(start: np.ndarray, legs: list[Leg], model: RobotModel, cfg: PathConfig, esdf: Esdf,
                        bcfg: BsplineConfig) -> tuple[SampledTrajectory, BsplineReport]:
    start = np.asarray(start, float)
    report = BsplineReport()
    v = min(bcfg.v_max, model.v_max)
    a_max = min(bcfg.a_max, model.a_max)
    ramp = v / a_max
    paths, truncated = leg_paths(start, legs, cfg, bcfg.lookahead)
    report.truncated = truncated
    # segments: (profile, [(leg, is_task)] in event order)
    segments: list[tuple[MotionProfile, list[tuple[Leg, bool]]]] = []
    if paths:
        lengths = np.array([polyline_length(p) for _, p in paths])
        flags = [(leg, not (truncated and k == len(paths) - 1)) for k, (leg, _) in enumerate(paths)]
        ids = [leg.task_id for leg, _ in paths]
        turns = _turn_times(start, [leg for leg, _ in paths], model)
        turns[[not is_task for _, is_task in flags]] = 0.0  # a cut leg does not reach its task this iteration
        field_ = distance_field(esdf)
        if lengths.sum() < 1e-6:
            segments.append((_still_profile(start[:2], len(paths)), flags))
            report.splines.append(SplineReport(ids, "still"))
        else:
            joined = np.concatenate([paths[0][1]] + [p[1:] for _, p in paths[1:]])
            durations = _allocated_times(start, [leg for leg, _ in paths], lengths, model, v)
            durations[0] += ramp
            durations[-1] += ramp
            profile, rep = fit_spline(joined, np.cumsum(lengths), durations, esdf, model, bcfg, field_,
                                      turn_times=turns, stop_length=cfg.l_exec)
            rep.task_ids = ids
            if profile is not None:
                segments.append((profile, flags))
                report.splines.append(rep)
            else:
                log.debug("bspline: one spline through tasks %s failed (%s); one spline per leg", ids, rep.reason)
                report.mode = "per_leg"
                before = 0.0  # executed length before this leg
                for (leg, pts), flag, length in zip(paths, flags, lengths):
                    if length < 1e-6:
                        segments.append((_still_profile(pts[-1], 1), [flag]))
                        report.splines.append(SplineReport([leg.task_id], "still"))
                        continue
                    stop = cfg.l_exec - before
                    profile, rep = fit_spline(pts, np.array([length]), np.array([length / v + 2 * ramp]), esdf, model, bcfg,
                                              field_, stop_length=stop)
                    rep.task_ids = [leg.task_id]
                    if profile is None:
                        log.info("bspline: leg to task %d falls back to the polyline (%s)", leg.task_id, rep.reason)
                        profile = polyline_profile(pts, v, a_max, np.array([length]), stop_length=stop)
                    segments.append((profile, [flag]))
                    report.splines.append(rep)
                    before += float(profile.s[-1]) if len(profile.s) else length  # the spline's length, not the grid path's
    return sample_to_rest(start, segments, model, cfg), report


_warned_no_esdf = False


def bspline_backend(start: np.ndarray, legs: list[Leg], model: RobotModel, cfg: PathConfig, *, esdf: Esdf | None = None,
                    bspline_cfg: BsplineConfig | None = None) -> SampledTrajectory:
    """The 'bspline' trajectory backend (signature of polyline_backend): optimised B-spline legs, sampled every sample_dt."""
    global _warned_no_esdf
    if esdf is None:
        if not _warned_no_esdf:
            log.warning("bspline backend: no ESDF given (keyword esdf=); using the polyline backend")
            _warned_no_esdf = True
        return polyline_backend(start, legs, model, cfg)
    trajectory, report = bspline_trajectory(start, legs, model, cfg, esdf, bspline_cfg)
    if report.fallbacks:
        log.debug("bspline: %d of %d legs fell back to the polyline", report.fallbacks, len(legs))
    return trajectory

