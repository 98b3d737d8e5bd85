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
which bound its speed and acceleration (convex hull property). Time is then reallocated (the knot
interval stretched) until max |V_i| <= v_max and max |A_i| <= a_max. The result is checked on samples
every `sample_spacing` m: clearance (ESDF distance minus half a cell) at least the footprint radius, each
task passed within `waypoint_tolerance`, a time scale within `max_time_scale`. If the check fails, each
leg gets its own rest-to-rest spline, and a leg whose spline still fails falls back to the polyline at
v_max (logged).

Sampling is that of the polyline backend: the position follows the spline in time, yaw and pitch turn
toward the next task's at their rate limits (the allocation leaves the time for it; otherwise the robot
waits at the task), a view is taken every `sample_dt` s, at each task passed and at the end, the
executed length stops at `l_exec`, at most `max_views_per_robot` views.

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
from scanfleet.stages.trajectories import Leg, SampledTrajectory, polyline_backend, polyline_length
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


def _resample_path(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points (S, 2) at arc lengths s (S,) along a polyline (m, 2)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def _cut_path(points: np.ndarray, length: float) -> np.ndarray:
    """The first `length` metres of a polyline (m, 2)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    keep = cum < length
    end = _resample_path(points, np.array([length]))
    return np.concatenate([points[keep], end])


# ---------------------------------------------------------------------------------------------
# Fitting a spline through a path
# ---------------------------------------------------------------------------------------------

@dataclass
class MotionProfile:
    """Motion along a path: times (S,) s from 0, positions (S, 2) m, cumulative length (S,) m, and event times (K,) s.

    Event k is the moment task k of the profile is passed (the last may be the end of a truncated path).
    """

    times: np.ndarray
    xy: np.ndarray
    s: np.ndarray
    event_times: np.ndarray
    kind: str  # 'bspline', 'polyline' or 'still'

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, tau: float) -> tuple[float, float, float]:
        """(x, y, s) at time tau (s) within the profile."""
        tau = min(max(tau, 0.0), self.duration)
        return (float(np.interp(tau, self.times, self.xy[:, 0])), float(np.interp(tau, self.times, self.xy[:, 1])),
                float(np.interp(tau, self.times, self.s)))

    def time_at_length(self, s: float) -> float:
        """First time (s) at which the cumulative length reaches s (m)."""
        idx = int(np.searchsorted(self.s, s, side="left"))
        if idx <= 0:
            return 0.0
        if idx >= len(self.s):
            return self.duration
        s0, s1 = self.s[idx - 1], self.s[idx]
        f = 0.0 if s1 <= s0 else (s - s0) / (s1 - s0)
        return float(self.times[idx - 1] + f * (self.times[idx] - self.times[idx - 1]))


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
               bcfg: BsplineConfig, field_: np.ndarray | None = None) -> tuple[MotionProfile | None, SplineReport]:
    """Rest-to-rest B-spline along a path (m, 2) m passing the waypoints at arc lengths (K,) m after durations (K,) s.

    Returns its motion profile (event k at waypoint k), or None and the reason in the report (see the module docs).
    """
    report = SplineReport(task_ids=[], kind="bspline")
    v_max = min(bcfg.v_max, model.v_max)
    a_max = bcfg.a_max
    length = polyline_length(points)
    t_knots = np.concatenate([[0.0], np.cumsum(durations)])
    s_knots = np.concatenate([[0.0], np.asarray(waypoint_s, float)])
    total = float(t_knots[-1])
    h0 = bcfg.knot_spacing / v_max
    n_seg = max(4, int(math.ceil(total / h0)))
    h = total / n_seg
    n_ctrl = n_seg + 3
    t_ctrl = np.clip((np.arange(n_ctrl) - 1.0) * h, 0.0, total)  # Greville-like time of each control point
    P0 = _resample_path(points, np.interp(t_ctrl, t_knots, s_knots))
    P0[:3] = points[0]
    P0[-3:] = points[-1]
    W = _resample_path(points, s_knots[1:])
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
    times, events = check * h * scale, t_knots[1:] * scale
    if bcfg.retime:
        new_times = retime_path(xy, s, v_max, a_max)
        events = np.interp(np.interp(events, times, s), s, new_times)
        report.time_scale = float(new_times[-1] / max(total, 1e-9))
        times = new_times
    return MotionProfile(times, xy, s, events, "bspline"), report


def retime_path(xy: np.ndarray, s: np.ndarray, v_max: float, a_max: float, window: float = 0.1) -> np.ndarray:
    """Times (S,) s along a path (S, 2) m with arc lengths s (S,) m: the fastest rest-to-rest motion under v_max (m/s),
    |tangential acceleration| <= a_max and lateral acceleration v^2 kappa <= a_max (m/s^2).

    The classic path-velocity split, written here because no library we use does it: the curvature kappa is the
    heading change over `window` m of path; a forward and a backward pass bound v^2 by v^2 +- 2 a_max ds. The uniform
    stretch of the spline's knots slows a whole leg for one tight spot (apartment: 0.33 against the polyline's 0.46 m/s).
    """
    n = len(s)
    if n < 2 or s[-1] <= 1e-9:
        return np.zeros(n)
    heading = np.unwrap(np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0])))
    heading = np.concatenate([heading[:1], heading])  # one per point
    lo = np.searchsorted(s, s - 0.5 * window, side="left")
    hi = np.minimum(np.searchsorted(s, s + 0.5 * window, side="right") - 1, n - 1)
    kappa = np.abs(heading[hi] - heading[lo]) / np.maximum(s[hi] - s[lo], 1e-6)
    v2 = np.minimum(v_max ** 2, a_max / np.maximum(kappa, 1e-9))
    v2[0] = v2[-1] = 0.0
    ds = np.diff(s)
    for i in range(1, n):  # accelerate
        v2[i] = min(v2[i], v2[i - 1] + 2.0 * a_max * ds[i - 1])
    for i in range(n - 2, -1, -1):  # brake
        v2[i] = min(v2[i], v2[i + 1] + 2.0 * a_max * ds[i])
    v = np.sqrt(np.maximum(v2, 0.0))
    mean_v = 0.5 * (v[1:] + v[:-1])
    dt = np.zeros(n - 1)
    moving = mean_v > 1e-9
    dt[moving] = ds[moving] / mean_v[moving]
    return np.concatenate([[0.0], np.cumsum(dt)])


def optimise_leg(points: np.ndarray, esdf: Esdf, model: RobotModel, bcfg: BsplineConfig) -> tuple[MotionProfile | None, SplineReport]:
    """Rest-to-rest B-spline along one path (m, 2) m with only its end as a waypoint (time: length / v_max + 2 v_max / a_max)."""
    v = min(bcfg.v_max, model.v_max)
    length = polyline_length(points)
    with _single_blas_thread():
        return fit_spline(points, np.array([length]), np.array([length / v + 2.0 * v / bcfg.a_max]), esdf, model, bcfg)


def _polyline_profile(points: np.ndarray, v: float) -> MotionProfile:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return MotionProfile(s / v, points.copy(), s, np.array([s[-1] / v]), "polyline")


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


def _toward(value: float, target: float, max_step: float) -> float:
    delta = target - value
    return target if abs(delta) <= max_step else value + math.copysign(max_step, delta)


def _leg_paths(start: np.ndarray, legs: list[Leg], cfg: PathConfig, lookahead: float) -> tuple[list[tuple[Leg, np.ndarray]], bool]:
    """The legs' polylines (m_k, 2) chained from start, up to l_exec + lookahead; and whether the last one was cut."""
    out: list[tuple[Leg, np.ndarray]] = []
    cur = np.asarray(start[:2], float)
    planned = 0.0
    for leg in legs:
        if planned >= cfg.l_exec - 1e-9:
            break
        pts = np.asarray(leg.points, float)[:, :2] if len(leg.points) >= 2 else np.stack([cur, np.asarray(leg.target[:2], float)])
        pts = np.concatenate([cur[None], pts[1:] if np.hypot(*(pts[0] - cur)) < 1e-6 else pts])
        pts = pts[np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])]
        length = polyline_length(pts)
        budget = cfg.l_exec + lookahead - planned
        if length > budget + 1e-9:
            out.append((leg, _cut_path(pts, budget)))
            return out, True
        out.append((leg, pts))
        planned += length
        cur = pts[-1]
    return out, False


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


def _bspline_trajectory(start: np.ndarray, legs: list[Leg], model: RobotModel, cfg: PathConfig, esdf: Esdf,
                        bcfg: BsplineConfig) -> tuple[SampledTrajectory, BsplineReport]:
    start = np.asarray(start, float)
    report = BsplineReport()
    v = min(bcfg.v_max, model.v_max)
    ramp = v / bcfg.a_max
    paths, truncated = _leg_paths(start, legs, cfg, bcfg.lookahead)
    report.truncated = truncated
    # segments: (profile, [(leg, is_task)] in event order)
    segments: list[tuple[MotionProfile, list[tuple[Leg, bool]]]] = []
    if paths:
        lengths = np.array([polyline_length(p) for _, p in paths])
        flags = [(leg, not (truncated and k == len(paths) - 1)) for k, (leg, _) in enumerate(paths)]
        ids = [leg.task_id for leg, _ in paths]
        field_ = distance_field(esdf)
        if lengths.sum() < 1e-6:
            segments.append((_still_profile(start[:2], len(paths)), flags))
            report.splines.append(SplineReport(ids, "still"))
        else:
            joined = np.concatenate([paths[0][1]] + [p[1:] for _, p in paths[1:]])
            durations = _allocated_times(start, [leg for leg, _ in paths], lengths, model, v)
            durations[0] += ramp
            durations[-1] += ramp
            profile, rep = fit_spline(joined, np.cumsum(lengths), durations, esdf, model, bcfg, field_)
            rep.task_ids = ids
            if profile is not None:
                segments.append((profile, flags))
                report.splines.append(rep)
            else:
                log.debug("bspline: one spline through tasks %s failed (%s); one spline per leg", ids, rep.reason)
                report.mode = "per_leg"
                for (leg, pts), flag, length in zip(paths, flags, lengths):
                    if length < 1e-6:
                        segments.append((_still_profile(pts[-1], 1), [flag]))
                        report.splines.append(SplineReport([leg.task_id], "still"))
                        continue
                    profile, rep = fit_spline(pts, np.array([length]), np.array([length / v + 2 * ramp]), esdf, model, bcfg, field_)
                    rep.task_ids = [leg.task_id]
                    if profile is None:
                        log.info("bspline: leg to task %d falls back to the polyline (%s)", leg.task_id, rep.reason)
                        profile = _polyline_profile(pts, model.v_max)
                    segments.append((profile, [flag]))
                    report.splines.append(rep)
    # sampling in time, as polyline_backend does
    x, y, z, yaw, pitch = (float(c) for c in start)
    t = travelled = 0.0
    rows = [(0.0, x, y, z, yaw, pitch, False)]
    reached: list[int] = []
    next_view = cfg.sample_dt
    eps = 1e-9
    n_views = 0
    max_time = cfg.max_views_per_robot * cfg.sample_dt + 1.0
    stop = False
    for prof, events in segments:
        tau = s_now = 0.0
        for (leg, is_task), tau_event in zip(events, prof.event_times):
            goal_yaw, goal_pitch = _wrap(float(leg.target[3])), float(leg.target[4])
            arrived = False
            while not arrived:
                if travelled >= cfg.l_exec - eps or t >= max_time or n_views >= cfg.max_views_per_robot:
                    stop = True
                    break
                h = min(cfg.trajectory_dt, next_view - t)
                dyaw = _wrap(goal_yaw - yaw)
                need = max(tau_event - tau, abs(dyaw) / model.yaw_rate, abs(goal_pitch - pitch) / model.pitch_rate)
                if not is_task:
                    need = tau_event - tau
                if need <= h + eps:
                    h, arrived = max(need, 0.0), True
                tau_new = min(tau + h, tau_event)
                nx_, ny_, s_new = prof.at(tau_new)
                if travelled + (s_new - s_now) > cfg.l_exec + eps:  # stop exactly at L_exec
                    s_new = s_now + (cfg.l_exec - travelled)
                    tau_new = max(prof.time_at_length(s_new), tau)
                    h = tau_new - tau
                    nx_, ny_, _ = prof.at(tau_new)
                    arrived = False
                travelled += max(s_new - s_now, 0.0)
                s_now, tau = s_new, tau_new
                x, y = nx_, ny_
                if arrived and is_task:
                    yaw, pitch = goal_yaw, goal_pitch
                    reached.append(leg.task_id)
                else:
                    yaw = _wrap(yaw + math.copysign(min(abs(dyaw), model.yaw_rate * h), dyaw))
                    pitch = _toward(pitch, goal_pitch, model.pitch_rate * h)
                t += h
                is_view = t >= next_view - eps or (arrived and is_task and cfg.view_at_tasks)
                if h > eps or is_view:
                    rows.append((t, x, y, z, yaw, pitch, is_view))
                if is_view:
                    next_view = t + cfg.sample_dt
                    n_views += 1
            if stop or not is_task:
                stop = True
                break
        if stop:
            break
    if not rows[-1][6] and len(rows) > 1 and n_views < cfg.max_views_per_robot:
        rows[-1] = (*rows[-1][:6], True)  # the last pose of the iteration is always captured
    data = np.array([r[:6] for r in rows], float)
    return SampledTrajectory(data[:, 0], data[:, 1:], np.array([r[6] for r in rows]), travelled, reached), report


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

