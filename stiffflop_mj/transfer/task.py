"""Task geometry of a skill-transfer experiment: via-points, distractors, the proscribed sphere.

A task file is JSON, lengths in metres in the soft arm's base frame (base at the origin, arm along +z)::

    {"via_points": [[x, y, z], ...],          # relevant candidates (at least one)
     "irrelevant": [[x, y, z], ...],          # irrelevant candidate via-points (may be empty)
     "sphere": {"center": [x, y, z], "radius": r},
     "alpha": a,                              # bandwidth of r = exp(-alpha ||y - y_v||) [1/m]
     "duration_s": T, "steps": N,             # motion duration and number of time steps
     "cut": [[x, y, z], ...]}                 # optional: polyline (>= 2 points) of the tip's cutting
                                              # motion, used by the mid-point experiment (paper 5.2)

``name``, ``description``, ``comment``, ``notes`` and keys starting with ``_`` are free text and ignored;
any other key is refused. Every coordinate and the radius are metres no larger than ``MAX_COORDINATE_M``
(10 m) in magnitude: a larger value is in other units or a typo, and is refused.

``load_task`` refuses malformed files with a one-line ValueError ``<path>: <field>: <problem>``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stiffflop_mj import data_path
from stiffflop_mj.transfer.objectives import inside_sphere

__all__ = [
    "MAX_COORDINATE_M",
    "TASKS_DIR",
    "Task",
    "default_task_path",
    "load_task",
    "save_task",
]

Array = NDArray[np.float64]

TASKS_DIR = data_path("tasks")
MAX_COORDINATE_M = 10.0  # beyond any plausible arm: a larger coordinate [m] is refused as wrong units
_KEYS = ("via_points", "irrelevant", "sphere", "alpha", "duration_s", "steps")
_OPTIONAL = ("cut",)
_DOC_KEYS = ("name", "description", "comment", "notes")  # free text, ignored (as is any key starting with _)


def _points(value: Any, name: str, *, min_count: int) -> Array:
    """Validate a list of 3-D points -> read-only (n, 3) array [m]."""
    if not isinstance(value, list | tuple | np.ndarray):
        raise ValueError(f"{name}: expected a list of [x, y, z] points, got {type(value).__name__}")
    rows = list(value)
    if len(rows) < min_count:
        raise ValueError(f"{name}: expected at least {min_count} point(s), got {len(rows)}")
    out = np.empty((len(rows), 3))
    for i, row in enumerate(rows):
        out[i] = _vector(row, f"{name}[{i}]")
    out.setflags(write=False)
    return out


def _vector(value: Any, name: str) -> Array:
    """Validate one finite 3-D point -> read-only (3,) array [m]."""
    if isinstance(value, str) or not hasattr(value, "__len__"):
        raise ValueError(f"{name}: expected [x, y, z], got {value!r}")
    if len(value) != 3:
        raise ValueError(f"{name}: expected 3 coordinates [x, y, z], got {len(value)}")
    out = np.empty(3)
    for k, c in enumerate(value):
        out[k] = _length(c, f"{name}[{k}]")
    out.setflags(write=False)
    return out


def _length(value: Any, name: str) -> float:
    """A finite coordinate or length [m] within +-MAX_COORDINATE_M."""
    x = _number(value, name)
    if abs(x) > MAX_COORDINATE_M:
        raise ValueError(f"{name}: {x:g} m is beyond any plausible arm (|value| <= {MAX_COORDINATE_M:g} m; "
                         "task lengths are metres)")
    return x


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:  # an integer beyond the float range
        raise ValueError(f"{name}: must be finite, got an integer of {len(str(abs(int(value))))} digits") from None
    if not math.isfinite(x):
        raise ValueError(f"{name}: must be finite, got {x}")
    return x


def _check_distinct(via_m: Array, irrelevant_m: Array) -> None:
    """Every candidate its own point (a repeated one would be two candidates with the same reward)."""
    names = [f"via_points[{i}]" for i in range(len(via_m))] + [f"irrelevant[{i}]" for i in range(len(irrelevant_m))]
    points = np.vstack([via_m, irrelevant_m])
    for b in range(1, len(points)):
        same = np.flatnonzero(np.all(points[:b] == points[b], axis=1))
        if same.size:
            raise ValueError(f"{names[b]} {points[b].tolist()} is the same point as {names[int(same[0])]}: every "
                             "candidate must be its own point")


@dataclass(frozen=True, eq=False)
class Task:
    """Geometry and timing of one task, in the soft arm's base frame [m].

    via_points_m: (P, 3) relevant candidate via-points; irrelevant_m: (Q, 3) irrelevant candidates
    (Q may be 0); sphere_center_m: (3,); sphere_radius_m > 0; alpha_per_m > 0 (bandwidth of Eq. 7);
    duration_s > 0; steps >= 2 time steps; cut_m: optional (M, 3) polyline, M >= 2.
    """

    via_points_m: Array
    irrelevant_m: Array
    sphere_center_m: Array
    sphere_radius_m: float
    alpha_per_m: float
    duration_s: float
    steps: int
    cut_m: Array | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "via_points_m", _points(np.asarray(self.via_points_m).tolist(), "via_points", min_count=1))
        irr = self.irrelevant_m
        if isinstance(irr, np.ndarray):
            irr = irr.reshape(0, 3).tolist() if irr.size == 0 else irr.tolist()  # (0,) or (0, 3): none
        set_(self, "irrelevant_m", _points(irr, "irrelevant", min_count=0).reshape(-1, 3))
        set_(self, "sphere_center_m", _vector(np.asarray(self.sphere_center_m).tolist(), "sphere.center"))
        r = _length(self.sphere_radius_m, "sphere.radius")
        if r <= 0:
            raise ValueError(f"sphere.radius: must be > 0 m, got {r}")
        set_(self, "sphere_radius_m", r)
        a = _number(self.alpha_per_m, "alpha")
        if a <= 0:
            raise ValueError(f"alpha: must be > 0 (1/m), got {a}")
        set_(self, "alpha_per_m", a)
        d = _number(self.duration_s, "duration_s")
        if d <= 0:
            raise ValueError(f"duration_s: must be > 0 s, got {d}")
        set_(self, "duration_s", d)
        n = self.steps
        if (
            isinstance(n, bool)
            or not isinstance(n, int | np.integer)
            and not (isinstance(n, float) and n.is_integer())
        ):
            raise ValueError(f"steps: expected an integer, got {n!r}")
        if int(n) < 2:
            raise ValueError(f"steps: must be >= 2, got {int(n)}")
        set_(self, "steps", int(n))
        if self.cut_m is not None:
            set_(self, "cut_m", _points(np.asarray(self.cut_m).tolist(), "cut", min_count=2))
            if np.any(np.linalg.norm(np.diff(self.cut_m, axis=0), axis=1) <= 0):
                raise ValueError("cut: consecutive points must differ")
        _check_distinct(self.via_points_m, self.irrelevant_m)
        inside = inside_sphere(self.via_points_m, self.sphere_center_m, r)
        if np.any(inside):
            i = int(np.flatnonzero(inside)[0])
            raise ValueError(f"via_points[{i}] {self.via_points_m[i].tolist()} lies inside the proscribed "
                             f"sphere (center {self.sphere_center_m.tolist()}, radius {r} m): the task cannot be met")

    def check_reach(self, tip_reach_m: float, via_reach_m: float | None = None, *, point: str = "tip") -> None:
        """Refuse points the arm must touch and cannot: via-points farther than ``via_reach_m`` from the base
        (the reach of the controlled ``point``; default ``tip_reach_m``) and cut points farther than
        ``tip_reach_m`` [m]. Irrelevant candidates may lie anywhere. ValueError naming the point, its
        distance and the reach."""
        via_reach = tip_reach_m if via_reach_m is None else via_reach_m
        groups = [("via_points", self.via_points_m, via_reach, point)]
        if self.cut_m is not None:
            groups.append(("cut", self.cut_m, tip_reach_m, "tip"))
        for name, pts, reach, who in groups:
            dist = np.linalg.norm(pts, axis=1)
            far = np.flatnonzero(dist > reach)
            if far.size:
                i = int(far[0])
                raise ValueError(f"{name}[{i}] {pts[i].tolist()} is {dist[i]:.3f} m from the arm's base, beyond "
                                 f"the {who}'s reach of {reach:.3f} m (every link straight and fully elongated)")

    @property
    def times_s(self) -> Array:
        """Sample times t_n = n T / (N - 1), n = 0..N-1: (steps,) [s]."""
        return np.linspace(0.0, self.duration_s, self.steps)

    @property
    def candidates_m(self) -> Array:
        """All candidate via-points, relevant first then irrelevant: (P + Q, 3) [m]."""
        return np.concatenate([self.via_points_m, self.irrelevant_m], axis=0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict in the task-file schema (``load_task`` reads it back)."""
        out: dict[str, Any] = {
            "via_points": self.via_points_m.tolist(),
            "irrelevant": self.irrelevant_m.tolist(),
            "sphere": {"center": self.sphere_center_m.tolist(), "radius": self.sphere_radius_m},
            "alpha": self.alpha_per_m,
            "duration_s": self.duration_s,
            "steps": self.steps,
        }
        if self.cut_m is not None:
            out["cut"] = self.cut_m.tolist()
        return out

    @classmethod
    def from_dict(cls, data: Any) -> Task:
        """Build from the task-file schema; ValueError naming the field for anything malformed."""
        if not isinstance(data, dict):
            raise ValueError(f"expected a JSON object at the top level, got {type(data).__name__}")
        missing = [k for k in _KEYS if k not in data]
        if missing:
            raise ValueError(f"missing key(s): {', '.join(missing)}")
        unknown = sorted(k for k in set(data) - set(_KEYS) - set(_OPTIONAL) - set(_DOC_KEYS) if k[:1] != "_")
        if unknown:
            allowed = ", ".join(_KEYS + _OPTIONAL)
            raise ValueError(f"unknown key(s): {', '.join(unknown)} (allowed: {allowed})")
        sphere = data["sphere"]
        if not isinstance(sphere, dict):
            raise ValueError(f"sphere: expected an object with 'center' and 'radius', got {sphere!r}")
        for k in ("center", "radius"):
            if k not in sphere:
                raise ValueError(f"sphere: missing key '{k}'")
        return cls(
            via_points_m=_points(data["via_points"], "via_points", min_count=1),
            irrelevant_m=_points(data["irrelevant"], "irrelevant", min_count=0).reshape(-1, 3),
            sphere_center_m=_vector(sphere["center"], "sphere.center"),
            sphere_radius_m=_number(sphere["radius"], "sphere.radius"),
            alpha_per_m=_number(data["alpha"], "alpha"),
            duration_s=_number(data["duration_s"], "duration_s"),
            steps=data["steps"],
            cut_m=None if data.get("cut") is None else _points(data["cut"], "cut", min_count=2),
        )


def load_task(path: str | Path) -> Task:
    """Read a task JSON file. Raises FileNotFoundError, or ValueError '<path>: <field>: <problem>'."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"task file not found: {path}") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not a task JSON file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON: {err}") from None
    try:
        return Task.from_dict(data)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def save_task(task: Task, path: str | Path) -> None:
    """Write a task to JSON (the schema ``load_task`` reads)."""
    Path(path).write_text(json.dumps(task.to_dict(), indent=2) + "\n")


def default_task_path(name: str = "tip") -> Path:
    """Path of a task shipped in experiments/tasks/: 'tip' -> experiments/tasks/tip.json."""
    if not name or "/" in name or "\\" in name:
        raise ValueError(f"name: expected a bare task name like 'tip', got {name!r}")
    return TASKS_DIR / (name if name.endswith(".json") else f"{name}.json")
