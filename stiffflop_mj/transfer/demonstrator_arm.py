"""The demonstrator: a gravity-compensated 7-DOF WAM-like rigid arm, and the simulated hand that moves it.

The paper recorded a kinesthetic demonstration on a Barrett WAM; :class:`DemonstratorArm` stands in for
it (``build_demonstrator_spec``: an ``MjSpec`` with seven hinges, gravity compensation on every link, no
contacts). A human hand is modelled as a Cartesian impedance at the end-effector (:class:`HandImpedance`:
a spring-damper force and a weak rotational spring that holds the tool's orientation, both mapped through
the Jacobian transpose, plus a weak posture term in the nullspace; the joints have their own viscous
damping). The recording itself is ``demonstrator.record_demonstration``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "EE_SITE",
    "JOINT_NAMES",
    "JOINT_RANGES_RAD",
    "NOMINAL_Q_RAD",
    "DemonstratorArm",
    "HandImpedance",
    "build_demonstrator_spec",
]

Array = NDArray[np.float64]

JOINT_NAMES = tuple(f"j{i}" for i in range(1, 8))
EE_SITE = "ee"
# WAM joint limits [rad] (Barrett documentation, rounded inwards).
JOINT_RANGES_RAD = ((-2.6, 2.6), (-2.0, 2.0), (-2.8, 2.8), (-0.9, 3.1), (-4.7, 1.3), (-1.6, 1.6), (-3.0, 3.0))
# Preferred posture (elbow bent, upper arm tilted forward, off the shoulder singularity): IK seed and
# nullspace target when the start posture is chosen. (7,) [rad]
NOMINAL_Q_RAD = np.array([0.0, 0.8, 0.0, 1.6, 0.0, 0.4, 0.0])
NOMINAL_Q_RAD.setflags(write=False)


@dataclass(frozen=True)
class DemonstratorArm:
    """WAM-like 7-DOF arm (joint axes z y z y z y z, pointing up at q = 0). Lengths [m], masses [kg].

    Link lengths follow the Barrett WAM (shoulder 0.346 m above the base, upper arm 0.55, elbow offset
    0.045, forearm 0.30, wrist 0.06) plus a 0.09 m handle-and-tool, so the arm length from the shoulder
    to the tool tip is 1.0 m.
    """

    shoulder_height_m: float = 0.346
    upper_arm_m: float = 0.55
    elbow_offset_m: float = 0.045
    forearm_m: float = 0.30
    wrist_m: float = 0.06
    tool_m: float = 0.09
    link_masses_kg: tuple[float, ...] = (10.8, 3.9, 1.8, 2.4, 0.12, 0.42, 0.37)
    joint_damping_nms_per_rad: tuple[float, ...] = (0.6, 0.6, 0.3, 0.3, 0.05, 0.05, 0.02)
    armature_kgm2: tuple[float, ...] = (0.1, 0.1, 0.05, 0.05, 0.01, 0.01, 0.005)
    timestep_s: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("shoulder_height_m", "upper_arm_m", "forearm_m", "wrist_m", "tool_m", "timestep_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be > 0, got {v}")
        if not (math.isfinite(self.elbow_offset_m) and self.elbow_offset_m >= 0):
            raise ValueError(f"elbow_offset_m: must be >= 0, got {self.elbow_offset_m}")
        for name in ("link_masses_kg", "joint_damping_nms_per_rad", "armature_kgm2"):
            v = getattr(self, name)
            if len(v) != 7 or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"{name}: expected 7 non-negative values, got {v}")
        if min(self.link_masses_kg) <= 0:
            raise ValueError(f"link_masses_kg: must be > 0, got {self.link_masses_kg}")

    @property
    def length_m(self) -> float:
        """Arm length from the shoulder to the tool tip (straight, q = 0) [m]."""
        return round(self.upper_arm_m + self.forearm_m + self.wrist_m + self.tool_m, 12)

    @property
    def shoulder_m(self) -> Array:
        return np.array([0.0, 0.0, self.shoulder_height_m])



def build_demonstrator_spec(arm: DemonstratorArm = DemonstratorArm()) -> mujoco.MjSpec:
    """MjSpec of the demonstrator: fixed base, 7 hinges, gravity compensation on every body, no contacts."""
    spec = mujoco.MjSpec()
    spec.modelname = "wam_like_demonstrator"
    spec.option.timestep = arm.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # joint ranges below are in radians
    world = spec.worldbody
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1])
    world.add_camera(name="overview", pos=[2.2, -2.2, 1.6], xyaxes=[0.707, 0.707, 0, -0.3, 0.3, 0.9])

    def geom(
        body: mujoco.MjsBody, fromto: list[float], radius: float, mass: float, rgba: list[float]
    ) -> None:
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=fromto,
            size=[radius, 0, 0],
            mass=mass,
            rgba=rgba,
            contype=0,
            conaffinity=0,
        )

    grey, light, dark = [0.55, 0.55, 0.6, 1], [0.85, 0.85, 0.88, 1], [0.2, 0.2, 0.25, 1]
    base = world.add_body(name="base")
    base.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        pos=[0, 0, arm.shoulder_height_m / 2 - 0.05],
        size=[0.09, arm.shoulder_height_m / 2 - 0.05, 0],
        rgba=dark,
        contype=0,
        conaffinity=0,
    )
    axes = ([0, 0, 1], [0, 1, 0]) * 4
    positions = (
        [0, 0, arm.shoulder_height_m],  # j1 shoulder yaw
        [0, 0, 0],  # j2 shoulder pitch
        [0, 0, 0],  # j3 upper-arm twist
        [arm.elbow_offset_m, 0, arm.upper_arm_m],  # j4 elbow
        [-arm.elbow_offset_m, 0, arm.forearm_m],  # j5 wrist yaw
        [0, 0, 0],  # j6 wrist pitch
        [0, 0, 0],  # j7 wrist roll
    )
    shapes = (
        ([0, 0, -0.04, 0, 0, 0.04], 0.08, grey),
        ([0, -0.05, 0, 0, 0.05, 0], 0.07, grey),
        ([0, 0, 0.0, 0, 0, arm.upper_arm_m - 0.02], 0.045, light),
        ([0, 0, 0, -arm.elbow_offset_m, 0, arm.forearm_m - 0.02], 0.035, light),
        ([0, 0, -0.02, 0, 0, 0.02], 0.03, grey),
        ([0, -0.03, 0, 0, 0.03, 0], 0.028, grey),
        ([0, 0, 0, 0, 0, arm.wrist_m + arm.tool_m], 0.012, dark),
    )
    parent = world
    for i in range(7):
        body = parent.add_body(name=f"link{i + 1}", pos=positions[i], gravcomp=1.0)
        body.add_joint(
            name=JOINT_NAMES[i],
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=axes[i],
            range=JOINT_RANGES_RAD[i],
            damping=arm.joint_damping_nms_per_rad[i],
            armature=arm.armature_kgm2[i],
        )
        fromto, radius, rgba = shapes[i]
        geom(body, fromto, radius, arm.link_masses_kg[i], rgba)
        parent = body
    parent.add_site(name=EE_SITE, pos=[0, 0, arm.wrist_m + arm.tool_m], size=[0.01, 0, 0])
    return spec


@dataclass(frozen=True)
class HandImpedance:
    """The simulated hand: Cartesian spring-damper at the end-effector and weak posture term.

    The translational stiffness is that of a firm grip (a few kN/m); the rotational spring only keeps
    the tool roughly at its initial orientation, as a hand holding a handle loosely does. A person moving
    a passive arm anticipates its inertia: ``anticipation`` scales a feedforward force Lambda(q) a_ref
    (Lambda = (J M^-1 J^T)^-1, the end-effector's apparent mass) added to the spring-damper force.
    """

    stiffness_n_per_m: float = 6000.0
    damping_ns_per_m: float = 250.0
    rot_stiffness_nm_per_rad: float = 3.0
    rot_damping_nms_per_rad: float = 0.4
    posture_stiffness_nm_per_rad: float = 2.0
    posture_damping_nms_per_rad: float = 0.3
    anticipation: float = 1.0  # share of the arm's inertial force the hand supplies ahead (internal model)

    def __post_init__(self) -> None:
        for name, v in vars(self).items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")

