"""Settings of a teleoperation session: the arm with its 6-DOF base, the scene and the controller gains.

Lengths in meters in the task frame of ``experiments/tasks/*.json`` (origin at the entry into the cavity,
arm along +z). The trocar port sits at ``port_m``; the base starts ``standoff_m`` behind it, so the
backbone passes through the port inside its first link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm

if TYPE_CHECKING:
    from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = ["TeleopParams"]


def _vec3(value: Any, name: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected 3 numbers [x, y, z], got {value!r}") from err
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name}: expected 3 finite numbers [x, y, z], got {value!r}")
    return v  # type: ignore[return-value]


def _check_number(params: object, name: str, *, strict: bool) -> None:
    v = getattr(params, name)
    ok = isinstance(v, int | float) and math.isfinite(v) and (v > 0 if strict else v >= 0)
    if not ok:
        raise ValueError(f"{name}: must be a finite number {'>' if strict else '>='} 0, got {v!r}")


@dataclass(frozen=True)
class TeleopParams:
    """Arm, scene and controller settings of a teleoperation session (lengths in m, in the task frame).

    sphere_center_m / sphere_radius_m: the proscribed sphere (None: none); sphere_margin_m: the body is
    pushed out once closer than radius + margin; tip_fixture: the tip target is kept out of the sphere;
    gains are fractions of the error corrected per control step (1 = full Gauss-Newton step);
    iters_per_step: DLS corrections per control step; max_step: step cap as a fraction of L0;
    via_release_s: the via-point search stops that far [links] before the tip; n_search: backbone samples
    per link for the nearest-point searches; use_*: switch the trocar, sphere and via-point tasks (for
    comparisons); actuation_limits / pressure_margin: keep every chamber's static pressure within
    [0.02, 1 - pressure_margin - 0.02] p_max (``stiffflop_mj.teleop.controller``).
    """

    n_links: int = 3
    rest_length_m: float = 0.05
    max_elongation: float = 0.8
    port_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    standoff_m: float = 0.02
    sphere_center_m: tuple[float, float, float] | None = None
    sphere_radius_m: float | None = None
    sphere_margin_m: float = 0.004
    tip_fixture: bool = True
    control_rate_hz: float = 100.0
    max_tip_speed_m_per_s: float = 0.05
    iters_per_step: int = 1
    damping: float = 1e-3
    max_step: float = 0.2
    via_gain: float = 0.5
    via_release_s: float = 0.05
    posture_gain: float = 0.02
    n_search: int = 24
    use_trocar: bool = True
    use_sphere: bool = True
    use_via_points: bool = True
    actuation_limits: bool = True
    pressure_margin: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.n_links, int) or self.n_links < 1:
            raise ValueError(f"n_links: must be an integer >= 1, got {self.n_links!r}")
        object.__setattr__(self, "port_m", _vec3(self.port_m, "port_m"))
        for name in ("rest_length_m", "control_rate_hz", "max_tip_speed_m_per_s", "damping", "max_step"):
            _check_number(self, name, strict=True)
        for name in ("standoff_m", "sphere_margin_m", "max_elongation", "posture_gain", "via_release_s"):
            _check_number(self, name, strict=False)
        if not self.standoff_m < self.rest_length_m:
            raise ValueError(
                f"standoff_m: must be < rest_length_m ({self.rest_length_m}) so the port lies on the first "
                f"link, got {self.standoff_m}"
            )
        if not 0 <= self.pressure_margin < 0.5:
            raise ValueError(f"pressure_margin: must lie in [0, 0.5), got {self.pressure_margin!r}")
        if not 0 < self.via_gain <= 1:
            raise ValueError(f"via_gain: must lie in (0, 1], got {self.via_gain!r}")
        if not isinstance(self.iters_per_step, int) or self.iters_per_step < 1:
            raise ValueError(f"iters_per_step: must be an integer >= 1, got {self.iters_per_step!r}")
        if not isinstance(self.n_search, int) or self.n_search < 2:
            raise ValueError(f"n_search: must be an integer >= 2, got {self.n_search!r}")
        if (self.sphere_center_m is None) != (self.sphere_radius_m is None):
            raise ValueError("sphere_center_m / sphere_radius_m: give both or neither")
        if self.sphere_center_m is not None:
            object.__setattr__(self, "sphere_center_m", _vec3(self.sphere_center_m, "sphere_center_m"))
            r = self.sphere_radius_m
            if not (isinstance(r, int | float) and math.isfinite(r) and r > 0):
                raise ValueError(f"sphere_radius_m: must be a finite number > 0, got {r!r}")

    @property
    def dt_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.control_rate_hz

    @property
    def has_sphere(self) -> bool:
        """Whether a proscribed sphere is set."""
        return self.sphere_center_m is not None

    @property
    def arm_length_m(self) -> float:
        """Rest length of the arm K L0 [m]."""
        return self.n_links * self.rest_length_m

    def arm(self) -> ContinuumArm:
        """The kinematic arm with its 6-DOF base: q = [eta0, Q0, Q1..QK] (3K + 6)."""
        return ContinuumArm(
            n_links=self.n_links, rest_length_m=self.rest_length_m, max_elongation=self.max_elongation,
            with_base=True,
        )  # fmt: skip

    def start_q(self) -> Array:
        """Straight arm along +z with the base ``standoff_m`` behind the port: (3K + 6,)."""
        q = self.arm().rest_q()
        q[3:6] = np.asarray(self.port_m) - np.array([0.0, 0.0, self.standoff_m])
        return q

    @classmethod
    def from_task(cls, task: Task, **overrides: Any) -> TeleopParams:
        """Settings with the task's proscribed sphere; ``overrides`` sets any other field."""
        kwargs: dict[str, Any] = {
            "sphere_center_m": tuple(float(x) for x in task.sphere_center_m),
            "sphere_radius_m": float(task.sphere_radius_m),
        }
        kwargs.update(overrides)
        return cls(**kwargs)
