"""Kinematics layer: the constant-curvature model (paper §4), IK and nullspace tasks. Pure numpy (no mujoco)."""

from stiffflop_mj.kinematics.arm import (
    ContinuumArm,
)
from stiffflop_mj.kinematics.ik import (
    IKDidNotConverge,
    TrackResult,
    solve_position,
    solve_trajectory,
    solve_within_limits,
    step_tasks,
    track,
)
from stiffflop_mj.kinematics.link import (
    euler_to_matrix,
    link_params,
    link_point,
    link_rotation,
    link_shape,
    link_tip,
)
from stiffflop_mj.kinematics.tasks import (
    KeepOutTask,
    PointTask,
    ShapeLimits,
    TipTask,
    TrocarTask,
)

__all__ = [
    "ContinuumArm",
    "IKDidNotConverge",
    "KeepOutTask",
    "PointTask",
    "ShapeLimits",
    "TipTask",
    "TrackResult",
    "TrocarTask",
    "euler_to_matrix",
    "link_params",
    "link_point",
    "link_rotation",
    "link_shape",
    "link_tip",
    "solve_position",
    "solve_trajectory",
    "solve_within_limits",
    "step_tasks",
    "track",
]
