"""Trajectory backends of plan_paths: the legs of a robot's executed path, timed and sampled into views.

A backend takes the robot's start viewpoint (5,), its legs (`Leg`: polyline to a task and the task),
the robot model and the PathConfig, and returns a `SampledTrajectory`. Both backends share the motion
model here: a geometric path is timed by `speed_profile` (the fastest motion under v_max and a total
acceleration a_max, tangential and lateral together, per path segment), it starts and ends at rest, it
comes to rest where the iteration's executed length L_exec ends, and `sample_motion` turns the timed
paths into rows every trajectory_dt with views every sample_dt. 'bspline' (`scanfleet.stages.bspline`,
the default for every method) fits an optimised B-spline through the legs; 'polyline' (here, a
debugging backend) drives the grid path's straight segments with a trapezoidal speed profile, at rest at
each vertex (a corner of a polyline cannot be taken at speed under an acceleration limit).
`plan_paths` picks one by `paths.trajectory_backend`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scanfleet.config import PathConfig
from scanfleet.stages.robots import RobotModel

LATERAL_SHARE = math.sqrt(0.5)
"""Share of a_max the lateral (centripetal) acceleration may use in a curve: the rest, at least sqrt(0.5) a_max,
stays for speeding up and braking there, so that |a_tangential|^2 + |a_lateral|^2 <= a_max^2 everywhere."""


def polyline_length(points: np.ndarray) -> float:
    """Length (m) of a polyline (m, 2+)."""
    points = np.asarray(points, float)
    return float(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1).sum()) if len(points) > 1 else 0.0


@dataclass
class Leg:
    """One leg of the executed path: polyline (m, 2) metres from the previous node to the task, and the task."""

    points: np.ndarray
    target: np.ndarray  # (5,) viewpoint of the task
    task_id: int


@dataclass
class SampledTrajectory:
    """Times t_s (T,) and viewpoints (T, 5) of the motion (row 0 = start, t = 0), which rows are views, length (m)."""

    t_s: np.ndarray
    states: np.ndarray
    is_view: np.ndarray
    length_m: float
    tasks_reached: list[int]
    cut: tuple[int, float] | None = None  # (segment, profile time s) where the view cap or L_exec stopped a moving robot


@dataclass
class MotionProfile:
    """Motion along a path: times (S,) s from 0, positions (S, 2) m, cumulative length (S,) m, speeds (S,) m/s and
    event times (K,) s. Between two samples the tangential acceleration is constant (speed^2 linear in length).

    Event k is the moment task k of the profile is passed (the last may be the end of a truncated path).
    """

    times: np.ndarray
    xy: np.ndarray
    s: np.ndarray
    event_times: np.ndarray
    kind: str  # 'bspline', 'polyline' or 'still'
    speeds: np.ndarray | None = None
    curvature: np.ndarray | None = None  # (S,) 1/m of the path at the samples (0 for straight segments)
    speed_cap: np.ndarray | None = None  # (S - 1,) m/s per segment (None: v_max only)
    stops: np.ndarray | None = None  # (S,) bool, where the robot is at rest
    event_s: np.ndarray | None = None  # (K,) arc lengths of the events
    limits: tuple[float, float] = (0.0, 0.0)  # (v_max, a_max) the profile was timed with

    def stopped_at(self, stop_length: float) -> "MotionProfile":
        """The same path retimed to come to rest at arc length stop_length (m) and end there (a timed profile only)."""
        if self.speeds is None or self.curvature is None or self.event_s is None:
            raise ValueError("stopped_at needs a profile timed by speed_profile")
        s, xy, kappa, new_stops = insert_stop(self.s, self.xy, self.curvature, stop_length)
        old_stops = np.zeros(len(self.s), bool) if self.stops is None else self.stops
        cap = self.speed_cap
        if len(s) != len(self.s):  # a sample was inserted at k: the two halves of the old segment keep its cap
            k = int(np.nonzero(new_stops)[0][0])
            old_stops = np.insert(old_stops, k, False)
            cap = None if cap is None else np.insert(cap, k, cap[k - 1])
        stops = new_stops | old_stops
        keep = s <= stop_length + 1e-9
        s, xy, kappa, stops = s[keep], xy[keep], kappa[keep], stops[keep]
        cap = None if cap is None else cap[: len(s) - 1]
        times, speeds = speed_profile(s, kappa, *self.limits, cap, stops)
        event_s = np.minimum(self.event_s, s[-1])
        return MotionProfile(times, xy, s, np.interp(event_s, s, times), self.kind, speeds, kappa, cap, stops, event_s,
                             self.limits)

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def length_at(self, tau: float) -> float:
        """Arc length (m) reached at time tau (s): exact for the constant acceleration between samples."""
        tau = min(max(tau, 0.0), self.duration)
        if len(self.times) < 2:
            return float(self.s[0]) if len(self.s) else 0.0
        i = int(min(max(np.searchsorted(self.times, tau, side="right") - 1, 0), len(self.times) - 2))
        t0, t1 = self.times[i], self.times[i + 1]
        if t1 <= t0:
            return float(self.s[i + 1])
        if self.speeds is None:
            return float(self.s[i] + (self.s[i + 1] - self.s[i]) * (tau - t0) / (t1 - t0))
        v0, v1 = self.speeds[i], self.speeds[i + 1]
        dt = tau - t0
        return float(min(self.s[i] + v0 * dt + 0.5 * (v1 - v0) / (t1 - t0) * dt * dt, self.s[i + 1]))

    def at(self, tau: float) -> tuple[float, float, float]:
        """(x, y, s) at time tau (s) within the profile."""
        s = self.length_at(tau)
        if len(self.s) < 2:
            return float(self.xy[0, 0]), float(self.xy[0, 1]), s
        return float(np.interp(s, self.s, self.xy[:, 0])), float(np.interp(s, self.s, self.xy[:, 1])), s

    def time_at_length(self, s: float) -> float:
        """First time (s) at which the cumulative length reaches s (m)."""
        idx = int(np.searchsorted(self.s, s, side="left"))
        if idx <= 0:
            return 0.0
        if idx >= len(self.s):
            return self.duration
        s0, s1 = self.s[idx - 1], self.s[idx]
        t0, t1 = self.times[idx - 1], self.times[idx]
        if s1 <= s0 or t1 <= t0:
            return float(t1)
        if self.speeds is None:
            return float(t0 + (s - s0) / (s1 - s0) * (t1 - t0))
        v0, v1 = self.speeds[idx - 1], self.speeds[idx]
        acc = (v1 - v0) / (t1 - t0)
        d = s - s0
        if abs(acc) < 1e-12:
            return float(t0 + d / max(v0, 1e-12))
        root = math.sqrt(max(v0 * v0 + 2.0 * acc * d, 0.0))
        return float(min(max(t0 + (root - v0) / acc, t0), t1))


def speed_profile(s: np.ndarray, curvature: np.ndarray, v_max: float, a_max: float, speed_cap: np.ndarray | None = None,
                  stops: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Times (S,) s and speeds (S,) m/s of the fastest rest-to-rest motion along a path with arc lengths s (S,) m.

    Per segment between samples: the speed is at most v_max and the segment's speed_cap (S - 1,) (none when None),
    the lateral acceleration v^2 kappa (curvature (S,) 1/m, the larger of the segment's two ends) at most
    LATERAL_SHARE a_max, and the tangential acceleration at most what the acceleration circle leaves,
    sqrt(a_max^2 - lateral^2); the robot is at rest at the samples flagged in stops (S,) and at both ends.
    The forward pass bounds v^2 by accelerating, the backward pass by braking; the time of a segment is
    2 ds / (v_a + v_b) (constant acceleration), the classic path-velocity decomposition.
    """
    s = np.asarray(s, float)
    n = len(s)
    if n < 2 or s[-1] <= 1e-12:
        return np.zeros(n), np.zeros(n)
    ds = np.diff(s)
    kappa = np.abs(np.asarray(curvature, float))
    kappa_seg = np.maximum(kappa[1:], kappa[:-1])
    v2_seg = np.full(n - 1, v_max * v_max)
    if speed_cap is not None:
        v2_seg = np.minimum(v2_seg, np.asarray(speed_cap, float) ** 2)
    curved = kappa_seg > 1e-12
    v2_seg[curved] = np.minimum(v2_seg[curved], LATERAL_SHARE * a_max / kappa_seg[curved])
    a_tan = np.sqrt(np.maximum(a_max * a_max - (v2_seg * kappa_seg) ** 2, 0.0))
    v2 = np.concatenate([[v2_seg[0]], np.minimum(v2_seg[1:], v2_seg[:-1]), [v2_seg[-1]]])
    v2[0] = v2[-1] = 0.0
    if stops is not None:
        v2[np.asarray(stops, bool)] = 0.0
    for i in range(1, n):  # accelerate
        v2[i] = min(v2[i], v2[i - 1] + 2.0 * a_tan[i - 1] * ds[i - 1])
    for i in range(n - 2, -1, -1):  # brake
        v2[i] = min(v2[i], v2[i + 1] + 2.0 * a_tan[i] * ds[i])
    v = np.sqrt(np.maximum(v2, 0.0))
    dt = np.zeros(n - 1)
    moving = ds > 1e-12
    both_rest = moving & (v[1:] + v[:-1] <= 1e-12)
    regular = moving & ~both_rest
    dt[regular] = 2.0 * ds[regular] / (v[1:] + v[:-1])[regular]
    dt[both_rest] = 2.0 * np.sqrt(ds[both_rest] / np.maximum(a_tan[both_rest], 1e-9))  # a tiny hop between two stops
    return np.concatenate([[0.0], np.cumsum(dt)]), v


def profile_accelerations(s: np.ndarray, speeds: np.ndarray, curvature: np.ndarray) -> np.ndarray:
    """Largest |acceleration| (S - 1,) m/s^2 on each segment of a timed path: tangential (v_b^2 - v_a^2) / 2 ds and
    lateral v^2 kappa (the larger end speed and curvature of the segment) together."""
    s, v, kappa = (np.asarray(a, float) for a in (s, speeds, curvature))
    if len(s) < 2:
        return np.zeros(0)
    ds = np.maximum(np.diff(s), 1e-12)
    tangential = np.abs(np.diff(v * v)) / (2.0 * ds)
    lateral = np.maximum(v[1:], v[:-1]) ** 2 * np.maximum(kappa[1:], kappa[:-1])
    return np.hypot(tangential, lateral)


def resample_path(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points (S, 2) at arc lengths s (S,) along a polyline (m, 2)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def cut_path(points: np.ndarray, length: float) -> np.ndarray:
    """The first `length` metres of a polyline (m, 2)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    keep = cum < length
    end = resample_path(points, np.array([length]))
    return np.concatenate([points[keep], end])


def leg_paths(start: np.ndarray, legs: list[Leg], cfg: PathConfig, lookahead: float) -> tuple[list[tuple[Leg, np.ndarray]], bool]:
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
            out.append((leg, cut_path(pts, budget)))
            return out, True
        out.append((leg, pts))
        planned += length
        cur = pts[-1]
    return out, False


def cusp_samples(xy: np.ndarray, min_turn_rad: float = 0.5 * np.pi) -> np.ndarray:
    """(S,) flags of the samples of a sampled path (S, 2) m where it turns back by more than min_turn_rad.

    A spline through a task that the next leg leaves the way it came has a cusp there: its tangent vanishes
    between two samples, so the sampled curvature misses it and the profile would reverse at speed. The robot
    has to stop there (zero-length chords are skipped, so a cusp split by a repeated point is found too).
    """
    xy = np.asarray(xy, float)
    out = np.zeros(len(xy), bool)
    chords = np.diff(xy, axis=0)
    length = np.linalg.norm(chords, axis=1)
    idx = np.flatnonzero(length > 1e-9)
    if len(idx) < 2:
        return out
    unit = chords[idx] / length[idx, None]
    sharp = (unit[:-1] * unit[1:]).sum(axis=1) < np.cos(min_turn_rad)
    out[idx[1:][sharp]] = True  # chord j starts at sample j: the turn is where the later chord starts
    return out


def insert_stop(s: np.ndarray, xy: np.ndarray, curvature: np.ndarray, stop_length: float | None):
    """Arc lengths, points and curvatures with a sample at stop_length (m) inserted, and the (S,) flags of stops there."""
    stops = np.zeros(len(s), bool)
    if stop_length is None or stop_length >= s[-1] - 1e-9 or stop_length <= 1e-9:
        return s, xy, curvature, stops
    k = int(np.searchsorted(s, stop_length))
    if abs(s[k] - stop_length) > 1e-9:
        point = np.array([np.interp(stop_length, s, xy[:, 0]), np.interp(stop_length, s, xy[:, 1])])
        s = np.insert(s, k, stop_length)
        xy = np.insert(xy, k, point, axis=0)
        curvature = np.insert(curvature, k, max(curvature[k - 1], curvature[k]))
        stops = np.zeros(len(s), bool)
    stops[k] = True
    return s, xy, curvature, stops


def polyline_profile(points: np.ndarray, v_max: float, a_max: float, event_lengths: np.ndarray,
                     stop_length: float | None = None) -> MotionProfile:
    """Trapezoidal speed profile along a polyline (m, 2): straight segments, at rest at every vertex; events at event_lengths (K,) m."""
    points = np.asarray(points, float)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 1e-12:
        return MotionProfile(np.zeros(1), points[:1].copy(), np.zeros(1), np.zeros(len(event_lengths)), "still", np.zeros(1),
                             np.zeros(1))
    vertices = s.copy()
    # dense samples (each straight segment at least 8) so that the views of a segment see its trapezoid
    dense = np.unique(np.concatenate([vertices, *[np.linspace(a, b, max(8, int(math.ceil((b - a) / 0.05)) + 1))
                                                    for a, b in zip(vertices[:-1], vertices[1:]) if b - a > 1e-12]]))
    xy = resample_path(points, dense)
    kappa = np.zeros(len(dense))
    dense, xy, kappa, stops = insert_stop(dense, xy, kappa, stop_length)
    stops[np.isin(dense, vertices)] = True
    times, speeds = speed_profile(dense, kappa, v_max, a_max, stops=stops)
    event_s = np.asarray(event_lengths, float)
    return MotionProfile(times, xy, dense, np.interp(event_s, dense, times), "polyline", speeds, kappa, None, stops, event_s,
                         (v_max, a_max))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _toward(value: float, target: float, max_step: float) -> float:
    delta = target - value
    return target if abs(delta) <= max_step else value + math.copysign(max_step, delta)


def sample_motion(start: np.ndarray, segments: list[tuple[MotionProfile, list[tuple[Leg, bool]]]], model: RobotModel,
                  cfg: PathConfig) -> SampledTrajectory:
    """Rows every trajectory_dt (and views every sample_dt, at each task passed and at the end) along timed profiles.

    segments: per profile, its events in order as (leg, is_task) (is_task False: the end of a truncated path).
    The position follows the profile in time; yaw and pitch turn toward the next task's at their rate limits
    (a robot still turning when it reaches a task waits there); the executed length stops at l_exec; at most
    max_views_per_robot views.
    """
    x, y, z, yaw, pitch = (float(c) for c in start)
    t = travelled = 0.0
    rows = [(0.0, x, y, z, yaw, pitch, False)]
    reached: list[int] = []
    next_view = cfg.sample_dt
    eps = 1e-9
    n_views = 0
    max_time = cfg.max_views_per_robot * cfg.sample_dt + 1.0
    stop = False
    cut = None
    for index, (prof, events) in enumerate(segments):
        tau = s_now = 0.0
        for (leg, is_task), tau_event in zip(events, prof.event_times):
            goal_yaw, goal_pitch = _wrap(float(leg.target[3])), float(leg.target[4])
            arrived = False
            while not arrived:
                if travelled >= cfg.l_exec - eps or t >= max_time or n_views >= cfg.max_views_per_robot:
                    # stopped while moving (by the view cap, or at L_exec where the profile's own stop lies further
                    # on: a leg's spline is longer than its grid path): sample_to_rest brings the robot to rest in time
                    if prof.speeds is not None and tau < prof.duration - eps:
                        speed = float(np.interp(tau, prof.times, prof.speeds))
                        cut = (index, tau) if speed > 1e-3 else None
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
    return SampledTrajectory(data[:, 0], data[:, 1:], np.array([r[6] for r in rows]), travelled, reached, cut)


def sample_to_rest(start: np.ndarray, segments: list[tuple[MotionProfile, list[tuple[Leg, bool]]]], model: RobotModel,
                   cfg: PathConfig, tries: int = 4) -> SampledTrajectory:
    """sample_motion, with a robot that the view cap (max_views_per_robot) or L_exec would stop while moving brought
    to rest in time instead: its profile is retimed to stop where it would be a braking time before the cut (doubled on each
    of `tries` tries: braking itself takes views), and if it still is cut, it stops where its profile last was at rest
    before the cut (a cusp or a task it waited at), or at the end of the segment before."""
    segments = list(segments)
    traj = sample_motion(start, segments, model, cfg)
    for attempt in range(tries + 1):
        if traj.cut is None:
            break
        index, tau = traj.cut
        prof, events = segments[index]
        if attempt < tries:
            v_max, a_max = prof.limits
            back = (0.5 * v_max / a_max if a_max > 0 else 0.0) * 2 ** attempt
            stop_s = prof.length_at(max(tau - back, 0.0))
        else:  # a stop earlier along the profile that cannot be cut while moving: where it last stood still
            at_rest = np.flatnonzero((prof.times < tau) & (prof.speeds < 1e-3)) if prof.speeds is not None else []
            stop_s = float(prof.s[at_rest[-1]]) if len(at_rest) else 0.0
        if stop_s <= 1e-6:
            segments = segments[:index]
        else:
            flags = [(leg, is_task and prof.event_s[k] <= stop_s + 1e-9) for k, (leg, is_task) in enumerate(events)]
            segments = segments[:index] + [(prof.stopped_at(stop_s), flags)]
        traj = sample_motion(start, segments, model, cfg)
    return traj


def polyline_backend(start: np.ndarray, legs: list[Leg], model: RobotModel, cfg: PathConfig) -> SampledTrajectory:
    """The debugging backend: the legs' polylines (cut at l_exec), trapezoidal speed under v_max / a_max, at rest at each vertex."""
    paths, truncated = leg_paths(start, legs, cfg, 0.0)
    if not paths:
        return sample_motion(start, [], model, cfg)
    joined = np.concatenate([paths[0][1]] + [p[1:] for _, p in paths[1:]])
    lengths = np.cumsum([polyline_length(p) for _, p in paths])
    profile = polyline_profile(joined, model.v_max, model.a_max, lengths, stop_length=cfg.l_exec)
    events = [(leg, not (truncated and k == len(paths) - 1)) for k, (leg, _) in enumerate(paths)]
    return sample_to_rest(start, [(profile, events)], model, cfg)


TrajectoryBackend = Callable[[np.ndarray, list[Leg], RobotModel, PathConfig], SampledTrajectory]
