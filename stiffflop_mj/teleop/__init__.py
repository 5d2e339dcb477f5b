"""Live teleoperation of the tip with nullspace body control (paper §2.2).

params (``TeleopParams``) -> pose (``ArmPose``, the kinematics of one configuration) -> controller (the
prioritized nullspace step) -> session (the loop and its log) -> recording (a session as a demonstration,
and its replay); inputs (scripted, keyboard, Studio buttons), scene (the surgical scene the viewers show,
with the soft organs' contact forces), viewers (the MuJoCo viewer and Studio), web (the surgeon's console
page, with page) and physics_check (a session executed on the MuJoCo arm) around them.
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
from stiffflop_mj.teleop.page import (
    KEY_ACTIONS,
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
    recording_step,
    session_demonstration,
    session_json_path,
    session_record,
    write_session_json,
)
from stiffflop_mj.teleop.scene import (
    BODIES_PER_LINK,
    MAX_VIA_MARKERS,
    SessionView,
    build_view_spec,
    middle_disk,
    view_layout,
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
from stiffflop_mj.teleop.web import (
    ConsoleServer,
    FrameStream,
    console_status,
    run_web,
)

__all__ = [
    "ACTIONS",
    "ArmPose",
    "BODIES_PER_LINK",
    "ConsoleServer",
    "FrameStream",
    "KEY_ACTIONS",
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
    "console_status",
    "cross_basis",
    "default_script",
    "middle_disk",
    "physics_check",
    "physics_line",
    "recording_step",
    "run_keyboard",
    "run_session",
    "run_studio",
    "run_web",
    "session_demonstration",
    "session_json_path",
    "session_record",
    "studio_panel",
    "view_layout",
    "viewer_status",
    "write_session_json",
]
