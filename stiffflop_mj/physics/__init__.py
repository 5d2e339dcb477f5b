"""Physics layer: the arm and scene as MjSpec models, simulation, actuation, shape control (per step from
Python, or inside the model as chamber servos run by ``mujoco.rollout``), consistency."""

from stiffflop_mj.physics.arm_model import (
    CHAMBER_ANGLES_RAD,
    GENERATED_HEADER,
    ArmParams,
    arm_xml,
    build_arm_spec,
    default_arm_path,
    write_arm_xml,
)
from stiffflop_mj.physics.consistency import (
    evaluate,
    random_configurations,
)
from stiffflop_mj.physics.control import (
    DriveResult,
    ShapeController,
    actuation_limits,
    clip_to_actuation,
    execute,
    fast_execute_params,
    motion_joint_loads,
    motion_loads,
    planned_motion,
    pressures_from_q,
    q_from_pressures,
    q_from_shape,
    shape_from_q,
)
from stiffflop_mj.physics.mjspec import (
    quiet_flex_warning,
)
from stiffflop_mj.physics.module import (
    ModuleParams,
    arm_params_from_module,
    read_module_json,
    write_module_json,
)
from stiffflop_mj.physics.organs import (
    OrganParams,
    PulsatingOrgan,
)
from stiffflop_mj.physics.scene import (
    SceneParams,
    build_scene_spec,
    default_scene_path,
    load_scene_model,
    organ_names,
    scene_for_task,
    scene_hooks,
    scene_xml,
    write_scene_xml,
)
from stiffflop_mj.physics.servo import (
    ChainSag,
    ServoRollouts,
    execute_in_simulation,
    servo_plan,
)
from stiffflop_mj.physics.sim import (
    Hook,
    Simulation,
    SimulationDiverged,
    chain_addresses,
    fit_q,
    place_chain,
)
from stiffflop_mj.physics.stability import (
    integral_gain_limit_per_s,
    stable_integral_gain_per_s,
)

__all__ = [
    "ArmParams",
    "CHAMBER_ANGLES_RAD",
    "ChainSag",
    "DriveResult",
    "GENERATED_HEADER",
    "Hook",
    "ModuleParams",
    "OrganParams",
    "PulsatingOrgan",
    "SceneParams",
    "ServoRollouts",
    "ShapeController",
    "Simulation",
    "SimulationDiverged",
    "actuation_limits",
    "arm_params_from_module",
    "arm_xml",
    "build_arm_spec",
    "build_scene_spec",
    "chain_addresses",
    "clip_to_actuation",
    "default_arm_path",
    "default_scene_path",
    "evaluate",
    "execute",
    "execute_in_simulation",
    "fast_execute_params",
    "fit_q",
    "integral_gain_limit_per_s",
    "load_scene_model",
    "motion_joint_loads",
    "motion_loads",
    "planned_motion",
    "organ_names",
    "place_chain",
    "pressures_from_q",
    "q_from_pressures",
    "q_from_shape",
    "quiet_flex_warning",
    "random_configurations",
    "read_module_json",
    "scene_for_task",
    "scene_hooks",
    "scene_xml",
    "servo_plan",
    "shape_from_q",
    "stable_integral_gain_per_s",
    "write_arm_xml",
    "write_module_json",
    "write_scene_xml",
]
