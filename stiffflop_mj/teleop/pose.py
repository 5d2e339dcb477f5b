"""One configuration of the arm with base, evaluated many times per control step.

``ArmPose`` computes the link-end frames once (``ContinuumArm.link_frames``); every backbone point then
costs one batched ``link_point`` in its link's frame, and the Jacobians come from
``ContinuumArm.jacobian``. The controller's nearest-point searches evaluate a few hundred points per
step, which this keeps to a handful of vectorized calls.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.link import link_point

Array = NDArray[np.float64]

__all__ = ["ArmPose", "cross_basis"]


class ArmPose:
    """Kinematics of one configuration q = [eta0, Q0, Q1..QK] (3K + 6,) of ``arm`` (``with_base=True``)."""

    def __init__(self, arm: ContinuumArm, q: ArrayLike) -> None:
        if not arm.with_base:
            raise ValueError("arm: expected a ContinuumArm with_base=True")
        self.arm = arm
        self.q = np.asarray(q, dtype=np.float64)
        self.K = arm.n_links
        self.Q = arm.links(self.q)
        self.frames_m, self.rotations = arm.link_frames(self.q)  # (K+1, 3), (K+1, 3, 3) in the task frame

    def points(self, s: ArrayLike) -> Array:
        """Backbone points P(s) for s (n,) in [0, K] -> (n, 3) [m]."""
        sa = np.asarray(s, dtype=np.float64)
        idx = np.minimum(np.floor(sa), self.K - 1).astype(np.int64)
        F = link_point(self.Q[idx], sa - idx)
        return self.frames_m[idx] + np.einsum("nij,nj->ni", self.rotations[idx], F)

    def tip(self) -> Array:
        """Tip position (3,) [m]."""
        return self.frames_m[-1].copy()

    def jacobians(self, s: ArrayLike) -> Array:
        """dP(s)/dq for s (n,) -> (n, 3, 3K + 6)."""
        return self.arm.jacobian(self.q, np.asarray(s, dtype=np.float64))


def cross_basis(t: Array) -> Array:
    """Two unit vectors (2, 3) orthogonal to the unit tangent t (3,), as ``ik.TrocarTask`` builds them."""
    a = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(t, a)])
