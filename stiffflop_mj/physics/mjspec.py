"""Small helpers for building MjSpec models: frame quaternions, float lists, vector checks, measuring
an arm spec, and the filter for MuJoCo's spurious flex warning."""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

__all__ = ["quiet_flex_warning"]

Array = NDArray[np.float64]


@contextlib.contextmanager
def quiet_flex_warning() -> Iterator[None]:
    """Silence MuJoCo's spurious "flex ... has no equality constraints or passive forces" warning.

    It is emitted when compiling or saving a model with trilinear flexes whose elasticity is given by
    ``young``; the compiled model does hold the elastic stiffness (``model.flex_stiffness``).
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"(?s).*no equality constraints or passive forces")
        yield


def check_vec(value: Sequence[float], n: int, name: str, *, positive: bool = False) -> tuple[float, ...]:
    """``value`` as a tuple of n finite floats (all > 0 if ``positive``); ValueError naming ``name``."""
    try:
        vec = tuple(float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected {n} numbers, got {value!r}") from err
    if len(vec) != n or not all(math.isfinite(v) for v in vec):
        raise ValueError(f"{name}: expected {n} finite numbers, got {value!r}")
    if positive and min(vec) <= 0.0:
        raise ValueError(f"{name}: all entries must be > 0, got {value!r}")
    return vec



def quat_from_matrix(mat: Array) -> list[float]:
    """Unit quaternion [w, x, y, z] of a rotation matrix (3, 3)."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mat, dtype=np.float64).reshape(9))
    return [float(v) for v in quat]


def quat_z_to(axis: Array) -> list[float]:
    """Quaternion of a frame whose z axis is ``axis`` and whose x axis stays in the world x-z plane."""
    z = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    y = np.cross(z, [1.0, 0.0, 0.0])
    if np.linalg.norm(y) < 1e-9:
        y = np.cross(z, [0.0, 0.0, 1.0])
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return quat_from_matrix(np.column_stack([x, y, z]))


def camera_quat(pos: Array, target: Array) -> list[float]:
    """Quaternion of a camera at ``pos`` looking at ``target`` with the image up roughly world +z."""
    back = np.asarray(pos, dtype=float) - np.asarray(target, dtype=float)
    back /= np.linalg.norm(back)
    x = np.cross([0.0, 0.0, 1.0], back)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(back, x)
    return quat_from_matrix(np.column_stack([x, y, back]))


def rot_z(angle: float) -> list[float]:
    """Quaternion of a rotation by ``angle`` [rad] about z."""
    return [math.cos(angle / 2.0), 0.0, 0.0, math.sin(angle / 2.0)]


def floats(values: Sequence[float] | Array) -> list[float]:
    """Plain Python floats (what MjSpec attributes take)."""
    return [float(v) for v in values]


@dataclass(frozen=True)
class ArmInfo:
    """An arm spec measured in its mount frame at qpos0 (what a scene needs to place the arm around it)."""

    nq: int
    nv: int
    length_m: float  # tip distance from the arm's world origin at qpos0, along the arm's z axis
    radius_m: float  # radius of the arm's geoms on the tip body
    tip_body: str
    tip_pos: tuple[float, float, float]  # tip point in the tip body's frame


_ROUND_GEOMS = tuple(
    int(t)
    for t in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE,
              mujoco.mjtGeom.mjGEOM_ELLIPSOID)
)


def mount_body(arm_spec: mujoco.MjSpec) -> mujoco.MjsBody:
    """The single world-level (mount) body of an arm spec; ValueError otherwise."""
    body = arm_spec.worldbody.first_body()
    if body is None:
        raise ValueError("arm_spec: the arm has no bodies")
    if arm_spec.worldbody.next_body(body) is not None:
        raise ValueError("arm_spec: expected the arm to hang from a single world-level (mount) body")
    return body


def measure_arm(arm_spec: mujoco.MjSpec) -> ArmInfo:
    """Measure the arm in its mount frame at qpos0: length along the mount's +z, radius at the tip."""
    with quiet_flex_warning():
        model = arm_spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mount = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, mount_body(arm_spec).name)
    tip_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tip")
    if tip_site >= 0:
        body_id = int(model.site_bodyid[tip_site])
        tip_world = data.site_xpos[tip_site].copy()
        tip_local = model.site_pos[tip_site].copy()
    else:  # no tip site: use the last body of the chain
        body_id = model.nbody - 1
        tip_world = data.xpos[body_id].copy()
        tip_local = np.zeros(3)
    tip_in_mount = data.xmat[mount].reshape(3, 3).T @ (tip_world - data.xpos[mount])
    radii = [
        float(model.geom_size[g, 0])
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body_id and int(model.geom_type[g]) in _ROUND_GEOMS
    ]
    if not radii:
        raise ValueError("arm_spec: the tip body has no capsule/cylinder/sphere geom to size the trocar by")
    length = float(tip_in_mount[2])
    if length <= 0.0:
        raise ValueError(f"arm_spec: the arm must extend along +z of its mount body, tip z = {length:.4f} m")
    return ArmInfo(
        nq=model.nq,
        nv=model.nv,
        length_m=length,
        radius_m=max(radii),
        tip_body=model.body(body_id).name,
        tip_pos=(float(tip_local[0]), float(tip_local[1]), float(tip_local[2])),
    )
