"""Candidate objective functions of the skill (paper §5.1, Eq. 7), the masked return (Eq. 3), and the
success rule.

Arrays in, arrays out. Candidates are ordered ``[relevant via-points..., irrelevant via-points..., sphere]``;
:func:`candidate_names` gives their labels. Which of them matters when is *not* known here: that is the
mask learned from the demonstration.

The rules every part of the package judges a motion by live here and nowhere else:

- **the sphere rule** (:func:`sphere_clearance_m`, :func:`sphere_avoidance`): the body is the surface of
  radius ``body_radius_m`` around its backbone polyline (the soft arm's body; a point's ball for the
  demonstrator's tool); a time step *violates* the task when that surface comes strictly closer to the
  sphere's centre than its radius, anywhere along the backbone, between sample points included
  (:func:`inside_sphere` is the same rule for bare points: a task's via-points);
- **the success rule** (:func:`succeeded`, :meth:`Evaluation.succeeded`): a motion succeeds when the
  controlled point comes within ``SUCCESS_TOLERANCE`` (2 %) of the arm length of *every* relevant
  via-point and no time step violates the sphere rule. Irrelevant candidates play no part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = [
    "SUCCESS_TOLERANCE",
    "Evaluation",
    "candidate_names",
    "candidate_rewards",
    "evaluate_motion",
    "graze_sphere",
    "inside_sphere",
    "masked_return",
    "sphere_avoidance",
    "sphere_clearance_m",
    "succeeded",
    "via_point_rewards",
]

SUCCESS_TOLERANCE = 0.02  # closest approach to each relevant via-point, as a fraction of the arm length


def via_point_rewards(points: ArrayLike, via_points: ArrayLike, alpha_per_m: float) -> Array:
    """r_{j,n} = exp(-alpha ||y_n - y_j||) (Eq. 7). points (T, 3), via_points (J, 3) [m] -> (T, J)."""
    p = np.asarray(points, dtype=float)
    v = np.asarray(via_points, dtype=float)
    v = v[None] if v.shape == (3,) else v
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (T, 3), got {p.shape}")
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"via_points: expected shape (J, 3), got {np.shape(via_points)}")
    if not _positive_number(alpha_per_m):
        raise ValueError(f"alpha_per_m: must be a finite number > 0, got {alpha_per_m!r}")
    d = np.linalg.norm(p[:, None, :] - v[None, :, :], axis=-1)
    return np.exp(-alpha_per_m * d)


def inside_sphere(points: ArrayLike, center_m: ArrayLike, radius_m: float) -> NDArray[np.bool_]:
    """The sphere rule: a point is inside when strictly closer to the centre than the radius.

    points (..., 3) [m], center_m (3,) [m], radius_m [m] -> (...) bool.
    """
    p = np.asarray(points, dtype=float)
    c = np.asarray(center_m, dtype=float)
    if p.ndim == 0 or p.shape[-1] != 3 or not np.isfinite(p).all():
        raise ValueError(f"points: expected finite points (..., 3), got shape {p.shape}")
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"center_m: expected a finite point (3,), got {center_m!r}")
    if not _positive_number(radius_m):
        raise ValueError(f"radius_m: must be a finite number > 0, got {radius_m!r}")
    return np.linalg.norm(p - c, axis=-1) < radius_m


def _nearest_on_body(body: ArrayLike, center_m: ArrayLike, body_radius_m: float) -> tuple[Array, Array]:
    """Per time step, the point of the body's polyline (T, P, 3) [m] nearest ``center_m`` (3,): (T, 3) [m],
    and its distance (T,) [m] (P = 1: the tool point itself). Validates the body and its radius."""
    b = np.asarray(body, dtype=float)
    if b.ndim != 3 or b.shape[-1] != 3 or b.shape[1] < 1:
        raise ValueError(f"body: expected shape (T, P, 3) with P >= 1, got {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError("body: contains NaN or inf")
    if not (_positive_number(body_radius_m) or body_radius_m == 0):
        raise ValueError(f"body_radius_m: must be a finite number >= 0, got {body_radius_m!r}")
    c = np.asarray(center_m, dtype=float)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"center_m: expected a finite point (3,), got {center_m!r}")
    if b.shape[1] == 1:
        near = b[:, 0]
    else:
        a, ab = b[:, :-1], np.diff(b, axis=1)  # (T, P-1, 3) segment starts and directions
        ab2 = np.sum(ab * ab, axis=-1)
        s = np.sum((c - a) * ab, axis=-1) / np.where(ab2 > 0, ab2, 1.0)
        closest = a + np.clip(s, 0.0, 1.0)[..., None] * ab
        k = np.linalg.norm(closest - c, axis=-1).argmin(axis=-1)
        near = closest[np.arange(len(b)), k]
    return near, np.linalg.norm(near - c, axis=-1)


def sphere_clearance_m(body: ArrayLike, center_m: ArrayLike, radius_m: float, *, body_radius_m: float) -> Array:
    """Signed distance between the body's surface and the sphere's surface at each time step [m].

    The body is the capsule of radius ``body_radius_m`` around the polyline of its P points (P = 1: a
    ball around a tool point), so the distance is judged on the continuous backbone, between samples
    too. body (T, P, 3) [m], center_m (3,), radius_m, body_radius_m [m] -> (T,); negative: they overlap.
    """
    if not _positive_number(radius_m):
        raise ValueError(f"radius_m: must be a finite number > 0, got {radius_m!r}")
    return _nearest_on_body(body, center_m, body_radius_m)[1] - radius_m - body_radius_m


def _positive_number(x: object) -> bool:
    """Whether x is a finite real number > 0 (not a bool)."""
    return (not isinstance(x, bool) and isinstance(x, int | float | np.integer | np.floating)
            and math.isfinite(x) and x > 0)  # fmt: skip


def graze_sphere(body: ArrayLike, center_m: ArrayLike, radius_m: float, *, body_radius_m: float,
                 max_iter: int = 100) -> Array:
    """The sphere's centre (3,) [m] pushed straight away from the body, its radius kept, until the body's
    surface only grazes it: the mid-point task's rule that the demonstration, mapped onto the soft arm,
    passes the sphere from outside (docs/tasks.md). ``body`` (T, P, 3) [m] is the motion's backbone; a
    sphere already clear of it is returned as it is. Each step moves the centre away from the body's
    nearest point by the overlap, until the overlap is below 1 nm."""
    c = np.asarray(center_m, dtype=float).reshape(3).copy()
    for _ in range(max_iter):
        near, dist = _nearest_on_body(body, c, body_radius_m)
        t = int(np.argmin(dist))
        gap = float(dist[t]) - radius_m - body_radius_m
        if gap >= -1e-9:
            return c
        if dist[t] < 1e-12:
            raise ValueError("graze_sphere: the sphere's centre lies on the backbone; no direction to push it")
        c = c + (c - near[t]) / dist[t] * -gap
    raise ValueError(f"graze_sphere: no grazing position within {max_iter} steps")


def sphere_avoidance(body: ArrayLike, center_m: ArrayLike, radius_m: float, *, body_radius_m: float) -> Array:
    """Binary avoidance reward: 0 at a time step when the body's surface touches the sphere anywhere,
    else 1 (the sphere rule, :func:`sphere_clearance_m` < 0).

    body (T, P, 3) [m] (the backbone polyline, or P = 1 for a tool point), body_radius_m [m] -> (T,).
    """
    return (sphere_clearance_m(body, center_m, radius_m, body_radius_m=body_radius_m) >= 0.0).astype(float)


def succeeded(
    via_point_distance_m: ArrayLike,
    violation_steps: ArrayLike,
    arm_length_m: float,
    *,
    tolerance: float = SUCCESS_TOLERANCE,
) -> NDArray[np.bool_]:
    """The success rule, batched over leading axes: every relevant via-point reached within
    ``tolerance`` x ``arm_length_m`` and no time step with the body in contact with the sphere.

    via_point_distance_m (..., P) [m] closest approach of the controlled point to each relevant
    via-point; violation_steps (...) time steps with the body in contact with the sphere -> (...) bool.
    """
    d = np.asarray(via_point_distance_m, dtype=float)
    v = np.asarray(violation_steps)
    if d.ndim < 1 or d.shape[:-1] != v.shape:
        raise ValueError(f"via_point_distance_m {d.shape} must be (..., P) over violation_steps {v.shape}")
    return np.all(d <= tolerance * arm_length_m, axis=-1) & (v == 0)


def candidate_names(task: Task) -> list[str]:
    """Labels of the candidates in the order used everywhere: via1.., irrelevant1.., sphere."""
    names = [f"via{j + 1}" for j in range(len(task.via_points_m))]
    names += [f"irrelevant{j + 1}" for j in range(len(task.irrelevant_m))]
    return names + ["sphere"]


def candidate_rewards(task: Task, point_path: ArrayLike, body: ArrayLike, *, body_radius_m: float) -> Array:
    """All candidate rewards over a motion: point_path (T, 3) (the controlled point: tip or mid-point),
    body (T, P, 3) with its surface at body_radius_m [m] from the backbone -> (T, n_candidates)."""
    r_via = via_point_rewards(point_path, task.candidates_m, task.alpha_per_m)
    r_sphere = sphere_avoidance(body, task.sphere_center_m, task.sphere_radius_m, body_radius_m=body_radius_m)
    return np.concatenate([r_via, r_sphere[:, None]], axis=1)


def masked_return(mask: ArrayLike, rewards: ArrayLike) -> float:
    """R = sum_n sum_j mask_{n,j} r_{n,j} (Eq. 3). mask and rewards (T, J)."""
    m = np.asarray(mask, dtype=float)
    r = np.asarray(rewards, dtype=float)
    if m.shape != r.shape:
        raise ValueError(f"mask {m.shape} and rewards {r.shape} must have the same shape")
    return float(np.sum(m * r))


@dataclass(frozen=True, eq=False)
class Evaluation:
    """A motion scored against a task: rewards (T, J), the return, and the task figures.

    via_point_distance_m (nv,) and irrelevant_distance_m (ni,): closest approach of the controlled point;
    violation_steps: time steps with the body's surface in contact with the sphere.
    """

    point_path: Array
    rewards: Array
    ret: float
    via_point_distance_m: Array
    irrelevant_distance_m: Array
    violation_steps: int

    def succeeded(self, arm_length_m: float, *, tolerance: float = SUCCESS_TOLERANCE) -> bool:
        """The success rule (module docstring): the controlled point within ``tolerance`` x
        ``arm_length_m`` [m] of every relevant via-point, and no time step with the body in contact with
        the sphere."""
        return bool(succeeded(self.via_point_distance_m, self.violation_steps, arm_length_m, tolerance=tolerance))


def _closest(path: Array, points: Array) -> Array:
    if len(points) == 0:
        return np.zeros(0)
    return np.linalg.norm(path[:, None, :] - points[None, :, :], axis=-1).min(axis=0)


def evaluate_motion(
    task: Task, mask: ArrayLike, point_path: ArrayLike, body: ArrayLike, *, body_radius_m: float
) -> Evaluation:
    """Score a motion: point_path (T, 3), body (T, P, 3) of radius body_radius_m [m], mask (T, J)."""
    path = np.asarray(point_path, dtype=float)
    rewards = candidate_rewards(task, path, body, body_radius_m=body_radius_m)
    return Evaluation(
        point_path=path,
        rewards=rewards,
        ret=masked_return(mask, rewards),
        via_point_distance_m=_closest(path, task.via_points_m),
        irrelevant_distance_m=_closest(path, task.irrelevant_m),
        violation_steps=int(np.sum(rewards[:, -1] == 0.0)),
    )
