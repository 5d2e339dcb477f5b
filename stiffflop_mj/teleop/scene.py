"""The model the teleoperation viewers show, built with ``mujoco.MjSpec``, and its per-step update.

``build_view_spec`` holds mocap bodies only (nothing is simulated): backbone spheres ``bb{i}`` (8 per
link), via-point markers ``via{k}`` (parked below the floor while unused), the tip target ``target``, the
port ring, the abdominal wall plane (z = port height, translucent) and the proscribed sphere; cameras
``overview`` and ``side``. Every geom is in the ``visual`` default class (group 2, no contacts).
``SessionView.show(q, target, via_points)`` places the mocap bodies on the arm's backbone.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.teleop.params import TeleopParams
from stiffflop_mj.teleop.pose import ArmPose
from stiffflop_mj.viz.frames import render_frames

Array = NDArray[np.float64]

__all__ = ["BODIES_PER_LINK", "MAX_VIA_MARKERS", "SessionView", "build_view_spec"]

MAX_VIA_MARKERS = 16
BODIES_PER_LINK = 8
_LINK_RGBA = ([0.95, 0.85, 0.55, 1.0], [0.85, 0.75, 0.45, 1.0], [0.75, 0.65, 0.35, 1.0])
_SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE


def _add_visual_default(spec: mujoco.MjSpec) -> mujoco.MjsDefault:
    visual = spec.add_default("visual", spec.default)
    visual.geom.group = 2
    visual.geom.contype = 0
    visual.geom.conaffinity = 0
    visual.geom.density = 0.0
    return visual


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
                   size=[1.6 * arm_radius_m, 0.004, 0.0], rgba=[0.3, 0.3, 0.35, 0.6])  # fmt: skip
    if params.sphere_center_m is not None:
        world.add_geom(name="proscribed", default=visual, type=_SPHERE, pos=list(params.sphere_center_m),
                       size=[float(params.sphere_radius_m), 0.0, 0.0], rgba=[0.85, 0.15, 0.15, 0.35])  # type: ignore[arg-type]


def build_view_spec(params: TeleopParams, *, arm_radius_m: float = 0.008) -> mujoco.MjSpec:
    """The viewer's model for a session's arm and scene (see the module docstring); sizes in m."""
    K = params.n_links
    n_bb = K * BODIES_PER_LINK + 1
    spec = mujoco.MjSpec()
    spec.modelname = "stiffflop_teleop"
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.visual.quality.shadowsize = 2048
    _add_visual_default(spec)
    _add_static_scene(spec, params, arm_radius_m)
    for i in range(n_bb):
        rgba = _LINK_RGBA[min(i // BODIES_PER_LINK, K - 1) % len(_LINK_RGBA)]
        _add_marker(spec, f"bb{i}", arm_radius_m, rgba, [0.0, 0.0, 0.0])
    for k in range(MAX_VIA_MARKERS):
        _add_marker(spec, f"via{k}", 1.4 * arm_radius_m, [0.1, 0.9, 0.2, 0.45], [0.0, 0.0, -1.0])
    _add_marker(spec, "target", 1.2 * arm_radius_m, [0.2, 0.4, 1.0, 0.4], [0.0, 0.0, 0.0])
    look = np.asarray(params.port_m) + np.array([0.03, 0.0, 0.6 * params.arm_length_m])
    spec.worldbody.add_camera(
        name="overview", mode=mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY, targetbody=f"bb{n_bb // 2}",
        pos=[float(x) for x in look + [0.25, -0.35, 0.15]],
    )  # fmt: skip
    side = spec.worldbody.add_camera(name="side", pos=[float(x) for x in look + [0.0, -0.45, 0.0]])
    side.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    side.alt.xyaxes = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    return spec


class SessionView:
    """The viewer's model and data; ``show(q, target, via_points)`` updates the mocap bodies."""

    def __init__(self, params: TeleopParams) -> None:
        self.params = params
        self.model = build_view_spec(params).compile()
        self.data = mujoco.MjData(self.model)
        self._arm = params.arm()
        K = params.n_links
        self._s = np.linspace(0.0, K, K * BODIES_PER_LINK + 1)
        self._bb = [self._mocap(f"bb{i}") for i in range(self._s.size)]
        self._via = [self._mocap(f"via{k}") for k in range(MAX_VIA_MARKERS)]
        self._target = self._mocap("target")

    def _mocap(self, name: str) -> int:
        return int(self.model.body_mocapid[self.model.body(name).id])

    def show(self, q: Array, target_m: Array | None = None, via_points: Sequence[Array] = ()) -> None:
        """Place the backbone at q (3K + 6,), the target (3,) [m] and up to MAX_VIA_MARKERS via-points."""
        self.data.mocap_pos[self._bb] = ArmPose(self._arm, q).points(self._s)
        for k, slot in enumerate(self._via):
            self.data.mocap_pos[slot] = via_points[k] if k < len(via_points) else (0.0, 0.0, -1.0)
        if target_m is not None:
            self.data.mocap_pos[self._target] = target_m
        mujoco.mj_forward(self.model, self.data)

    def render(self, *, camera: str = "overview", width: int = 640, height: int = 480) -> NDArray[np.uint8]:
        """An RGB frame (H, W, 3) of the current state (needs an offscreen GL context, e.g. MUJOCO_GL=egl)."""
        return render_frames(self.model, [self.data], camera=camera, width=width, height=height)[0]
