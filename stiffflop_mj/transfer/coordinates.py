"""The policy's output coordinates: the paper's segment tips Q_i, or the chamber pressures that hold them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm

__all__ = ["POLICY_SPACES", "PolicyCoordinates"]

Array = NDArray[np.float64]

POLICY_SPACES = ("q", "pressure")


@dataclass(frozen=True, eq=False)
class PolicyCoordinates:
    """The policy's output coordinates y (T, 3K) and the arm's internal variables q (T, 3K) [m].

    "q" (the paper's): y = q / L0, the segment tips Q_i in units of the rest length. "pressure": y = c u,
    with u the chamber pressures / p_max that hold q against the springs (``control.pressures_from_q``;
    the chambers' range is then a box in y, shifted by the motion's loads) and c the RMS norm of the
    columns of d(q / L0)/du along the retargeted motion, so a unit step in y moves a segment tip by about
    L0 in both spaces and the same exploration settings apply.
    """

    space: str
    rest_length_m: float
    scale: float = 1.0
    params: Any = None  # arm_model.ArmParams of the arm, for "pressure"

    def to_q(self, y: Array) -> Array:
        """y (..., 3K) -> q (..., 3K) [m]. Pressures beyond the arm's kinematic limits map onto them
        (``control.q_from_pressures(within_limits=True)``), so that no request wraps around."""
        if self.space == "q":
            return np.asarray(y, dtype=float) * self.rest_length_m
        from stiffflop_mj.physics.control import q_from_pressures

        return q_from_pressures(self.params, np.asarray(y, dtype=float) / self.scale, within_limits=True)

    def from_q(self, q: Array) -> Array:
        """q (..., 3K) [m] -> y (..., 3K)."""
        if self.space == "q":
            return np.asarray(q, dtype=float) / self.rest_length_m
        from stiffflop_mj.physics.control import pressures_from_q

        return pressures_from_q(self.params, q) * self.scale

    def label(self, d: int) -> str:
        """Axis label of output coordinate d, plotted times ``plot_scale``."""
        if self.space == "q":
            return f"Q{d // 3 + 1},{'xyz'[d % 3]} [L0]"
        return f"p{d // 3 + 1},{d % 3 + 1} / p_max"

    @property
    def plot_scale(self) -> float:
        """Factor from y to the plotted unit (L0, or p_max for the pressures)."""
        return 1.0 if self.space == "q" else 1.0 / self.scale

    @classmethod
    def make(cls, space: str, arm: ContinuumArm, q: Array) -> PolicyCoordinates:
        """The coordinates of ``space`` for an arm, scaled on the motion q (T, 3K) [m] ("pressure")."""
        if space not in POLICY_SPACES:
            raise ValueError(f"policy_space: one of {', '.join(map(repr, POLICY_SPACES))}, got {space!r}")
        if space == "q":
            return cls("q", arm.rest_length_m)
        from stiffflop_mj.physics.arm_model import ArmParams
        from stiffflop_mj.physics.control import pressures_from_q, q_from_pressures

        params = ArmParams.for_arm(arm)
        u, h = pressures_from_q(params, q), 1e-6
        sq_norms = [
            np.sum(((q_from_pressures(params, u + h * e) - q_from_pressures(params, u - h * e)) / (2 * h)) ** 2, -1)
            for e in np.eye(u.shape[-1])
        ]
        return cls("pressure", arm.rest_length_m, float(np.sqrt(np.mean(sq_norms))) / arm.rest_length_m, params)
