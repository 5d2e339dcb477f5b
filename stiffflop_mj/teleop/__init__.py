"""Live teleoperation of the tip with nullspace body control (paper §2.2).

params (``TeleopParams``) -> pose (``ArmPose``, the kinematics of one configuration) -> controller (the
prioritized nullspace step) -> session (the loop and its log) -> recording (a session as a demonstration,
and its replay); inputs (scripted, keyboard, Studio buttons), scene (the viewer's MjSpec model), viewers
(the live front ends) and physics_check (a session executed on the MuJoCo arm) around them.
"""

from stiffflop_mj.teleop.controller import (
    PRESSURE_FLOOR,
    StepInfo,
    TeleopController,
    arm_params,
)
from stiffflop_mj.teleop.inputs import (
    ACTIONS,
    KEY_HELP,
    KEYMAP,
    KeyboardInput,
    ScriptedInput,
    TipCommand,
    TipInput,
    studio_panel,
)
from stiffflop_mj.teleop.params import (
    TeleopParams,
)
from stiffflop_mj.teleop.physics_check import (
    physics_check,
    physics_line,
)
from stiffflop_mj.teleop.pose import (
    ArmPose,
    cross_basis,
)
from stiffflop_mj.teleop.recording import (
    MARKS_KEY,
    ReplayInput,
    session_demonstration,
)
from stiffflop_mj.teleop.scene import (
    BODIES_PER_LINK,
    MAX_VIA_MARKERS,
    SessionView,
    build_view_spec,
    middle_disk,
)
from stiffflop_mj.teleop.session import (
    SessionLog,
    default_script,
    run_session,
)
from stiffflop_mj.teleop.viewers import (
    run_keyboard,
    run_studio,
    viewer_status,
)

__all__ = [
    "ACTIONS",
    "ArmPose",
    "BODIES_PER_LINK",
    "KEYMAP",
    "KEY_HELP",
    "KeyboardInput",
    "MARKS_KEY",
    "MAX_VIA_MARKERS",
    "PRESSURE_FLOOR",
    "ReplayInput",
    "ScriptedInput",
    "SessionLog",
    "SessionView",
    "StepInfo",
    "TeleopController",
    "TeleopParams",
    "TipCommand",
    "TipInput",
    "arm_params",
    "build_view_spec",
    "cross_basis",
    "default_script",
    "middle_disk",
    "physics_check",
    "physics_line",
    "run_keyboard",
    "run_session",
    "run_studio",
    "session_demonstration",
    "studio_panel",
    "viewer_status",
]
