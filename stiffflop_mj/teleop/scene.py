"""The model the teleoperation viewers show, built with ``mujoco.MjSpec``, and its per-step update.

``build_view_spec`` starts from the soft arm's own spec (``physics.build_arm_spec``, no insertion slide,
no gravity) whose world-level ``mount`` body is made a mocap body: the arm's 6-DOF base pose. Around it:
via-point markers ``via{k}`` (mocap, parked below the floor while unused), the tip target ``target``
(mocap), the port ring, the abdominal wall plane (z = port height, translucent), the floor and the
proscribed sphere; cameras ``overview`` and ``side``. The added geoms are in the arm's ``visual`` default
class (group 2, no contacts). Nothing is simulated: ``SessionView.show(q, target, via_points)`` sets the
mount to the base pose (eta0, Q0) and places the chain on the links' shapes (``physics.place_chain``).
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.kinematics.link import euler_to_matrix
from stiffflop_mj.physics.arm_model import build_arm_spec
from stiffflop_mj.physics.control import shape_from_q
from stiffflop_mj.physics.sim import place_chain
from stiffflop_mj.teleop.controller import arm_params
from stiffflop_mj.teleop.params import TeleopParams
from stiffflop_mj.viz.frames import render_frames

Array = NDArray[np.float64]

__all__ = ["BODIES_PER_LINK", "MAX_VIA_MARKERS", "SessionView", "build_view_spec", "middle_disk"]

MAX_VIA_MARKERS = 16
BODIES_PER_LINK = 10  # disks per link of the arm the viewer shows
_SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE


def middle_disk(n_links: int, n_bodies: int = BODIES_PER_LINK) -> str:
    """Name of the arm's disk body nearest to the backbone's mid-point s = K/2."""
    s = 0.5 * n_links
    link = min(int(s), n_links - 1)
    disk = min(max(round((s - link) * n_bodies), 1), n_bodies)
    return f"seg{link + 1}/disk{disk}"


def _add_marker(spec: mujoco.MjSpec, name: str, radius_m: float, rgba: list[float], pos: list[float]) -> None:
    """A mocap body with one sphere."""
    body = spec.worldbody.add_body(name=name, mocap=True, pos=pos)
    body.add_geom(default=spec.find_default("visual"), type=_SPHERE, size=[radius_m, 0.0, 0.0], rgba=rgba)


def _add_static_scene(spec: mujoco.MjSpec, params: TeleopParams, arm_radius_m: float) -> None:
    """Light, floor, abdominal wall, port ring and the proscribed sphere."""
    visual = spec.find_default("visual")
    port = [float(x) for x in params.port_m]
    world = spec.worldbody
    world.add_light(pos=[port[0], port[1] - 0.3, port[2] + 0.6], dir=[0.0, 0.4, -1.0], diffuse=[0.8, 0.8, 0.8])
    spec.add_texture(
        name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.25, 0.27, 0.3], rgb2=[0.3, 0.32, 0.36], width=256, height=256,
    )  # fmt: skip
    spec.add_material(name="grid", textures=["", "grid"], texrepeat=[8, 8])
    world.add_geom(name="floor", default=visual, type=mujoco.mjtGeom.mjGEOM_PLANE, material="grid",
                   pos=[0.0, 0.0, port[2] - 0.05], size=[0.3, 0.3, 0.01])  # fmt: skip
    world.add_geom(name="wall", default=visual, type=mujoco.mjtGeom.mjGEOM_BOX, pos=port,
                   size=[0.12, 0.12, 0.0005], rgba=[0.9, 0.6, 0.6, 0.15])  # fmt: skip
    world.add_geom(name="port", default=visual, type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=port,
                   size=[1.3 * arm_radius_m, 0.004, 0.0], rgba=[0.3, 0.3, 0.35, 0.6])  # fmt: skip
    if params.sphere_center_m is not None:
        world.add_geom(name="proscribed", default=visual, type=_SPHERE, pos=list(params.sphere_center_m),
                       size=[float(params.sphere_radius_m), 0.0, 0.0], rgba=[0.85, 0.15, 0.15, 0.35])  # type: ignore[arg-type]


def build_view_spec(params: TeleopParams) -> mujoco.MjSpec:
    """The viewer's model for a session's arm and scene (see the module docstring); sizes in m."""
    arm = arm_params(params, n_bodies=BODIES_PER_LINK, base="none", gravity=False)
    spec = build_arm_spec(arm)
    spec.modelname = "stiffflop_teleop"
    spec.comment = ""
    spec.body("mount").mocap = True
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.visual.quality.shadowsize = 2048
    arm_radius_m = 0.5 * arm.diameter_m
    _add_static_scene(spec, params, arm_radius_m)
    for k in range(MAX_VIA_MARKERS):
        _add_marker(spec, f"via{k}", 0.7 * arm_radius_m, [0.1, 0.9, 0.2, 0.45], [0.0, 0.0, -1.0])
    _add_marker(spec, "target", 0.6 * arm_radius_m, [0.2, 0.4, 1.0, 0.4], [0.0, 0.0, 0.0])
    look = np.asarray(params.port_m) + np.array([0.03, 0.0, 0.6 * params.arm_length_m])
    spec.worldbody.add_camera(
        name="overview", mode=mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY, targetbody=middle_disk(params.n_links),
        pos=[float(x) for x in look + [0.25, -0.35, 0.15]],
    )  # fmt: skip
    side = spec.worldbody.add_camera(name="side", pos=[float(x) for x in look + [0.0, -0.45, 0.0]])
    side.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    side.alt.xyaxes = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    return spec


class SessionView:
    """The viewer's model and data; ``show(q, target, via_points)`` poses the arm and the markers."""

    def __init__(self, params: TeleopParams) -> None:
        self.params = params
        self.model = build_view_spec(params).compile()
        self.data = mujoco.MjData(self.model)
        self._mount = self._mocap("mount")
        self._via = [self._mocap(f"via{k}") for k in range(MAX_VIA_MARKERS)]
        self._target = self._mocap("target")

    def _mocap(self, name: str) -> int:
        return int(self.model.body_mocapid[self.model.body(name).id])

    def show(self, q: Array, target_m: Array | None = None, via_points: Sequence[Array] = ()) -> None:
        """Pose the arm at q (3K + 6,) [rad, m] and place the target (3,) [m] and up to MAX_VIA_MARKERS
        via-points."""
        qa = np.asarray(q, dtype=np.float64)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, euler_to_matrix(qa[:3]).reshape(-1))
        self.data.mocap_pos[self._mount] = qa[3:6]
        self.data.mocap_quat[self._mount] = quat
        for k, slot in enumerate(self._via):
            self.data.mocap_pos[slot] = via_points[k] if k < len(via_points) else (0.0, 0.0, -1.0)
        if target_m is not None:
            self.data.mocap_pos[self._target] = target_m
        place_chain(self.model, self.data, shape_from_q(qa[6:], self.params.rest_length_m))  # runs mj_forward

    def render(self, *, camera: str = "overview", width: int = 640, height: int = 480) -> NDArray[np.uint8]:
        """An RGB frame (H, W, 3) of the current state (needs an offscreen GL context, e.g. MUJOCO_GL=egl)."""
        return render_frames(self.model, [self.data], camera=camera, width=width, height=height)[0]
