"""The model the teleoperation viewers show: the experiments' surgical scene around the session's arm.

``build_view_spec`` starts from the soft arm's own spec (``physics.build_arm_spec``, no insertion slide)
whose world-level ``mount`` body is made a mocap body (the arm's 6-DOF base pose), and puts it into the
surgical scene of the experiments (``physics.build_scene_spec``: cavity, trocar, soft organs on their
sensor plates) laid out around the task by ``physics.scene_for_task`` (``view_layout``): a vertical
trocar whose cannula's inner mouth is the task frame's origin (the entry into the cavity), the liver
under the deepest point of the task. Added to it, visual only (group 2, no contacts): via-point markers
``via{k}`` and the tip target ``target`` (mocap), the proscribed sphere ``proscribed`` and the camera
``console``, which frames the trocar, the arm at the start and the task (via-points, sphere), as does
the viewers' default free camera (the model's ``stat``).

The task frame (``TeleopParams``: arm along +z) maps to the world by ``SessionView.to_world``. Nothing of
the arm is simulated: ``SessionView.show(q, target, via_points)`` sets the mount to the base pose and
places the chain on the links' shapes (``physics.place_chain``); unused via-point markers are hidden
(transparent). ``SessionView.step_organs(dt)`` advances the soft organs' physics with the arm held in
that pose (its chain's dofs made too heavy to move within a step) and returns the arm-organ contact
forces [N] (``physics.Simulation.contact_forces``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics import SceneParams, Simulation, build_scene_spec, quiet_flex_warning, scene_for_task
from stiffflop_mj.physics.arm_model import build_arm_spec
from stiffflop_mj.physics.control import shape_from_q
from stiffflop_mj.physics.mjspec import camera_quat, floats
from stiffflop_mj.physics.sim import chain_addresses, place_chain
from stiffflop_mj.teleop.controller import arm_params
from stiffflop_mj.teleop.params import TeleopParams
from stiffflop_mj.viz.frames import render_frames

Array = NDArray[np.float64]

__all__ = ["BODIES_PER_LINK", "MAX_VIA_MARKERS", "SessionView", "build_view_spec", "middle_disk", "view_layout",
           "zyx_matrix"]

MAX_VIA_MARKERS = 16
BODIES_PER_LINK = 10  # disks per link of the arm the viewer shows
CONSOLE_FOVY_DEG = 40.0
CONSOLE_AZIMUTH_DEG = -70.0  # the console camera sits at this azimuth from the centre of interest ...
CONSOLE_ELEVATION_DEG = 25.0  # ... and this far above it, looking at it
HELD_ARMATURE = 1e3  # [kg m^2 | kg] on the arm's chain dofs in the viewer's model
NEAR_M = 0.005  # the organs are simulated while the arm's surface is this close to one's bounding box ...
SETTLE_S = 1.0  # ... and this long after (the organs relax); farther, no contact can arise: not stepped
_SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE
_VIA_RGBA = (0.1, 0.9, 0.2, 0.6)


def middle_disk(n_links: int, n_bodies: int = BODIES_PER_LINK) -> str:
    """Name of the arm's disk body nearest to the backbone's mid-point s = K/2."""
    s = 0.5 * n_links
    link = min(int(s), n_links - 1)
    disk = min(max(round((s - link) * n_bodies), 1), n_bodies)
    return f"seg{link + 1}/disk{disk}"


def _task_points(params: TeleopParams, points_m: ArrayLike | None) -> Array:
    """The task's points of interest (N, 3) [m]: the given ones, the start tip and the sphere's centre."""
    q = params.start_q()
    tip = np.asarray(q[3:6]) + zyx_matrix(q[:3]) @ np.array([0.0, 0.0, params.arm_length_m])
    pts = [tip[None, :]]
    if points_m is not None:
        pts.append(np.asarray(points_m, dtype=float).reshape(-1, 3))
    return np.vstack(pts)


def view_layout(params: TeleopParams, points_m: ArrayLike | None = None) -> SceneParams:
    """The surgical scene laid out around the task, as the experiments do it (``scene_for_task``): the
    points (N, 3) [m] of the task frame (e.g. its via-points and cut) and the arm's straight start tip."""
    radius = 0.5 * arm_params(params).diameter_m
    return scene_for_task(_task_points(params, points_m), arm_radius_m=radius)


def zyx_matrix(eta: ArrayLike) -> Array:
    """``kinematics.euler_to_matrix`` of one triple eta = [psi, theta, phi] [rad], Rz Ry Rx (3, 3), in
    scalar arithmetic (the viewers pose the base every control step)."""
    psi, theta, phi = (float(x) for x in np.asarray(eta, dtype=float).reshape(3))
    cz, sz, cy, sy, cx, sx = (math.cos(psi), math.sin(psi), math.cos(theta), math.sin(theta), math.cos(phi),
                              math.sin(phi))  # fmt: skip
    return np.array([
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ])  # fmt: skip


def _add_marker(spec: mujoco.MjSpec, name: str, radius_m: float, rgba: Sequence[float]) -> None:
    """A mocap body with one visual sphere, at the world origin until shown."""
    body = spec.worldbody.add_body(name=name, mocap=True, pos=[0.0, 0.0, 0.0])
    body.add_geom(name=f"{name}_geom", type=_SPHERE, size=[radius_m, 0.0, 0.0], rgba=list(rgba),
                  contype=0, conaffinity=0, group=2)  # fmt: skip


def _world_transform(spec: mujoco.MjSpec, scene: SceneParams) -> tuple[Array, Array]:
    """(R (3, 3), o (3,)): world = o + R task, the task origin at the cannula's inner mouth."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(spec.body("mount").quat, dtype=float))
    o = scene.port_center_m + 0.5 * scene.trocar_length_m * scene.port_axis
    return R.reshape(3, 3), o


def _add_console_camera(spec: mujoco.MjSpec, points_world: Array) -> None:
    """A camera from the front (-y) and above that fits the points (N, 3) [m] in its view; the model's
    statistics (``stat.center``, ``stat.extent``) put the viewers' default free camera (at 1.5 extent
    from the centre, MuJoCo's rule) on the same points."""
    lo, hi = points_world.min(axis=0), points_world.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = max(float(np.max(np.linalg.norm(points_world - center, axis=1))), 0.02)
    distance = 1.15 * radius / math.sin(math.radians(0.5 * CONSOLE_FOVY_DEG))
    spec.stat.center = floats(center)
    spec.stat.extent = distance / 1.5
    az, el = math.radians(CONSOLE_AZIMUTH_DEG), math.radians(CONSOLE_ELEVATION_DEG)
    direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    pos = center + distance * direction
    spec.worldbody.add_camera(name="console", pos=floats(pos), quat=camera_quat(pos, center), fovy=CONSOLE_FOVY_DEG)


def build_view_spec(params: TeleopParams, scene: SceneParams | None = None, *,
                    points_m: ArrayLike | None = None) -> mujoco.MjSpec:  # fmt: skip
    """The viewer's model (see the module docstring): ``scene`` (default ``view_layout(params, points_m)``)
    around the session's arm; sizes in m."""
    scene = view_layout(params, points_m) if scene is None else scene
    arm = arm_params(params, n_bodies=BODIES_PER_LINK, base="none", gravity=True)
    spec = build_arm_spec(arm)
    spec.body("mount").mocap = True
    spec = build_scene_spec(scene_params=scene, arm_spec=spec)
    spec.modelname = "stiffflop_teleop"
    spec.comment = ""
    arm_radius_m = 0.5 * arm.diameter_m
    for k in range(MAX_VIA_MARKERS):
        _add_marker(spec, f"via{k}", 0.7 * arm_radius_m, _VIA_RGBA)
    _add_marker(spec, "target", 0.6 * arm_radius_m, (0.2, 0.4, 1.0, 0.5))
    R, o = _world_transform(spec, scene)
    interest = [_task_points(params, points_m), np.asarray(params.port_m)[None, :]]
    if params.sphere_center_m is not None:
        c, r = np.asarray(params.sphere_center_m), float(params.sphere_radius_m)  # type: ignore[arg-type]
        spec.worldbody.add_geom(name="proscribed", type=_SPHERE, pos=floats(o + R @ c), size=[r, 0.0, 0.0],
                                rgba=[0.9, 0.15, 0.1, 0.3], contype=0, conaffinity=0, group=2)  # fmt: skip
        interest.append(c + r * np.vstack([np.eye(3), -np.eye(3)]))
    world = o + np.vstack(interest) @ R.T
    trocar_out = scene.port_center_m - 0.5 * scene.trocar_length_m * scene.port_axis
    _add_console_camera(spec, np.vstack([world, trocar_out[None, :]]))
    return spec


class SessionView:
    """The viewer's model and data in the surgical scene; ``show(q, target, via_points)`` poses the arm
    and the markers (task frame), ``step_organs(dt_s)`` advances the organs and returns contact forces."""

    def __init__(self, params: TeleopParams, scene: SceneParams | None = None, *,
                 points_m: ArrayLike | None = None) -> None:  # fmt: skip
        self.params = params
        self.scene = view_layout(params, points_m) if scene is None else scene
        spec = build_view_spec(params, self.scene, points_m=points_m)
        self.rotation, self.origin_m = _world_transform(spec, self.scene)
        with quiet_flex_warning():
            self.model = spec.compile()
        arm = arm_params(params, n_bodies=BODIES_PER_LINK, base="none", gravity=True)
        self.sim = Simulation(self.model, params=arm)
        self.data = self.sim.data
        self.organs = tuple(self.sim.organ_names())
        self._mount = self._mocap("mount")
        self._via = np.array([self._mocap(f"via{k}") for k in range(MAX_VIA_MARKERS)])
        self._via_geom = np.array([self.model.geom(f"via{k}_geom").id for k in range(MAX_VIA_MARKERS)])
        self._target = self._mocap("target")
        self._shape: Array | None = None
        self._chain = chain_addresses(self.model)
        # the arm is posed, not simulated: an inertia so large that its springs, actuators and gravity do
        # not move it within a step, so the organs meet a body that holds its shape (the contact forces
        # are those of the posed arm pressing on them, not of an arm springing back)
        dofs = np.concatenate([self._chain[2].ravel(), self._chain[3].ravel()])
        self.model.dof_armature[dofs] = HELD_ARMATURE
        self.last_forces: dict[str, float] = {name: 0.0 for name in self.organs}
        self._arm_radius_m = 0.5 * arm.diameter_m
        self._settle_until_s = SETTLE_S  # [model time]: the organs settle at the start
        m = self.model
        self._flex_verts = [slice(int(m.flex_vertadr[f]), int(m.flex_vertadr[f] + m.flex_vertnum[f]))
                            for f in range(m.nflex)]  # fmt: skip

    def _mocap(self, name: str) -> int:
        return int(self.model.body_mocapid[self.model.body(name).id])

    def free_camera(self) -> tuple[Array, float, float, float]:
        """The console camera's view as a MuJoCo free camera: (lookat (3,) [m], distance [m], azimuth,
        elevation [deg]), for viewers that orbit (``MjvCamera``)."""
        lookat = np.asarray(self.model.stat.center, dtype=float).copy()
        return lookat, 1.5 * float(self.model.stat.extent), CONSOLE_AZIMUTH_DEG + 180.0, -CONSOLE_ELEVATION_DEG

    def to_world(self, points_m: ArrayLike) -> Array:
        """Task-frame points (..., 3) [m] in the world frame of the scene."""
        return self.origin_m + np.asarray(points_m, dtype=float) @ self.rotation.T

    def to_task(self, points_m: ArrayLike) -> Array:
        """World points (..., 3) [m] in the task frame."""
        return (np.asarray(points_m, dtype=float) - self.origin_m) @ self.rotation

    def show(self, q: Array, target_m: Array | None = None, via_points: Sequence[Array] = (), *,
             forward: bool = True) -> None:  # fmt: skip
        """Pose the arm at q (3K + 6,) [rad, m] and place the target (3,) [m] and up to MAX_VIA_MARKERS
        via-points (task frame); markers of no via-point are hidden. ``forward=False`` skips
        ``mj_forward`` (for a ``step_organs`` right after, which computes it)."""
        qa = np.asarray(q, dtype=np.float64)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, (self.rotation @ zyx_matrix(qa[:3])).reshape(-1))
        self.data.mocap_pos[self._mount] = self.to_world(qa[3:6])
        self.data.mocap_quat[self._mount] = quat
        n = min(len(via_points), MAX_VIA_MARKERS)
        if n:
            self.data.mocap_pos[self._via[:n]] = self.to_world(np.asarray(via_points[:n], dtype=float))
        self.model.geom_rgba[self._via_geom, 3] = np.where(np.arange(MAX_VIA_MARKERS) < n, _VIA_RGBA[3], 0.0)
        if target_m is not None:
            self.data.mocap_pos[self._target] = self.to_world(target_m)
        self._shape = shape_from_q(qa[6:], self.params.rest_length_m)
        if forward:
            place_chain(self.model, self.data, self._shape)  # runs mj_forward
        else:
            self._hold_chain()

    def _hold_chain(self) -> None:
        """The chain back on the shown shape, at rest (no mj_forward)."""
        hinge_q, slide_q, hinge_v, slide_v = self._chain
        s = self._shape
        N = hinge_q.shape[1]
        self.data.qpos[hinge_q] = np.broadcast_to(s[:, None, :2] / N, hinge_q.shape)  # type: ignore[index]
        self.data.qpos[slide_q] = np.broadcast_to(s[:, 2:3] / (N - 1), slide_q.shape)  # type: ignore[index]
        self.data.qvel[hinge_v] = 0.0
        self.data.qvel[slide_v] = 0.0

    def _near_organ(self, body_m: Array, spacing_m: float) -> bool:
        """Whether the body, sampled (P, 3) [m, task frame] at most ``spacing_m`` apart, comes within
        NEAR_M (beyond the arm's radius) of an organ's bounding box (its vertices, with their radius)."""
        pts = self.to_world(body_m)
        reach = self._arm_radius_m + NEAR_M + 0.5 * spacing_m + float(np.max(self.model.flex_radius, initial=0.0))
        for verts in self._flex_verts:
            xyz = self.data.flexvert_xpos[verts]
            lo, hi = xyz.min(axis=0) - reach, xyz.max(axis=0) + reach
            if np.any(np.all((pts >= lo) & (pts <= hi), axis=1)):
                return True
        return False

    def step_organs(self, dt_s: float, body_m: ArrayLike | None = None, spacing_m: float = 0.01) -> dict[str, float]:
        """Advance the organs by dt_s [s] (whole physics steps, at least one) with the arm held in its
        shown pose; returns (and keeps in ``last_forces``) the arm-organ normal contact force [N] per organ
        (``organ_<name>``) of the last step. The data's derived fields are those of that step.
        With ``body_m`` (the arm's backbone (P, 3) [m], task frame, samples at most ``spacing_m`` apart)
        the physics is skipped while the body is far from every organ and the organs have settled: no
        contact can arise there, the forces are 0 and the organs stay at rest."""
        if self._shape is None:
            raise ValueError("step_organs: show() a configuration first")
        settled = self.data.time >= self._settle_until_s
        if body_m is not None and settled and not self._near_organ(np.asarray(body_m), spacing_m):
            self.data.time += dt_s
            self.last_forces = {name: 0.0 for name in self.organs}
            return dict(self.last_forces)
        for _ in range(max(1, round(dt_s / self.model.opt.timestep))):
            self._hold_chain()
            mujoco.mj_step(self.model, self.data)
        forces = self.sim.contact_forces()
        self._hold_chain()
        self.last_forces = {name: forces[name] for name in self.organs}
        if body_m is not None and self._near_organ(np.asarray(body_m), spacing_m):
            self._settle_until_s = self.data.time + SETTLE_S
        return dict(self.last_forces)

    def render(self, *, camera: str = "console", width: int = 640, height: int = 480) -> NDArray[np.uint8]:
        """An RGB frame (H, W, 3) of the current state (needs an offscreen GL context, e.g. MUJOCO_GL=egl)."""
        return render_frames(self.model, [self.data], camera=camera, width=width, height=height)[0]
