"""Soft phantom organs of the surgical scene: their parameters, how they are built, and their pulsation.

An organ is a trilinear ``flexcomp``-style ellipsoid with Saint Venant-Kirchhoff elasticity, named
``organ_<name>`` (organ body and flex), resting on a sensor plate: body and touch sensor ``plate_<name>``
(the sensor's site is also ``plate_<name>``); the touch sensor reads the normal force [N] the organ (and
whatever presses on it) exerts on the plate. An organ meets its own plate through an invisible plane
``plate_<name>_top`` at the plate's top face (see :mod:`stiffflop_mj.physics.scene` for why planes).

MuJoCo has no shell pressure, so an organ's inflation is emulated by :class:`PulsatingOrgan`, a
simulation hook that applies the generalized forces of a uniform internal pressure on the organ's surface.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.physics.mjspec import check_vec

__all__ = ["OrganParams", "PulsatingOrgan"]

Array = NDArray[np.float64]

TRILINEAR_NODES = 8  # trilinear flex: one hexahedral cell, 8 corner nodes with 3 slides each

# Collision bits (contype/conaffinity). Ordinary geoms (floor, trocar) are 1/1 and the arm is 1/0; the
# organs (2) meet the walls and their plates through planes (4, and one bit per plate from 8 on) that
# nothing else touches, while the wall and plate boxes (0/1) meet the arm only.
BIT_DEFAULT = 1
BIT_ORGAN = 2
BIT_ORGAN_WALL = 4
FIRST_PLATE_BIT = 3
MAX_ORGANS = 31 - FIRST_PLATE_BIT


@dataclass(frozen=True)
class OrganParams:
    """One soft phantom organ: a trilinear flex ellipsoid resting on its sensor plate.

    ``center_xy_m`` places it on the cavity floor; its height follows from the plate and ``radii_m``.
    ``count`` is the number of surface-grid vertices per axis (odd, so the ellipsoid spans ``radii_m``
    exactly); the deformation itself is trilinear (8 nodes), which keeps the organ cheap and stable.
    """

    name: str
    center_xy_m: tuple[float, float]
    radii_m: tuple[float, float, float]
    young_pa: float = 3.0e4
    poisson: float = 0.4
    damping_s: float = 0.002
    mass_kg: float = 0.08
    count: tuple[int, int, int] = (5, 5, 5)
    vertex_radius_m: float = 0.002
    rgba: tuple[float, float, float, float] = (0.75, 0.25, 0.25, 1.0)

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"name: expected a non-empty identifier, got {self.name!r}")
        object.__setattr__(self, "center_xy_m", check_vec(self.center_xy_m, 2, "center_xy_m"))
        object.__setattr__(self, "radii_m", check_vec(self.radii_m, 3, "radii_m", positive=True))
        object.__setattr__(self, "rgba", check_vec(self.rgba, 4, "rgba"))
        if not self.young_pa > 0.0:
            raise ValueError(f"young_pa: must be > 0, got {self.young_pa}")
        if not 0.0 <= self.poisson < 0.5:
            raise ValueError(f"poisson: must be in [0, 0.5), got {self.poisson}")
        if not self.damping_s >= 0.0:
            raise ValueError(f"damping_s: must be >= 0, got {self.damping_s}")
        if not self.mass_kg > 0.0:
            raise ValueError(f"mass_kg: must be > 0, got {self.mass_kg}")
        if not self.vertex_radius_m > 0.0:
            raise ValueError(f"vertex_radius_m: must be > 0, got {self.vertex_radius_m}")
        counts = tuple(self.count)
        if len(counts) != 3 or any(int(c) != c or c < 3 or c % 2 == 0 for c in counts):
            raise ValueError(f"count: expected 3 odd integers >= 3, got {self.count!r}")
        object.__setattr__(self, "count", tuple(int(c) for c in counts))


def default_organs() -> tuple[OrganParams, ...]:
    """The liver and the balloon of the default scene."""
    return (
        OrganParams(
            name="liver",
            center_xy_m=(-0.01, 0.02),
            radii_m=(0.065, 0.045, 0.025),
            young_pa=3.0e4,
            mass_kg=0.10,
            rgba=(0.55, 0.16, 0.14, 1.0),
        ),
        OrganParams(
            name="balloon",
            center_xy_m=(0.08, -0.075),
            radii_m=(0.032, 0.032, 0.032),
            young_pa=8.0e3,
            poisson=0.3,
            mass_kg=0.04,
            rgba=(0.85, 0.35, 0.45, 1.0),
        ),
    )


def organ_center_z(organ: OrganParams, plate_thickness_m: float) -> float:
    """Height of an organ's centre at rest [m]: its lowest vertex sphere just above its plate."""
    return plate_thickness_m + organ.radii_m[2] + organ.vertex_radius_m + 1e-4


def add_organ(
    spec: mujoco.MjSpec, organ: OrganParams, index: int, *, plate_thickness_m: float, plate_margin: float,
    tether_n_per_m: float,
) -> int:
    """Sensor plate + soft organ (the ``index``-th, which sets its plate's collision bit); returns its dofs.

    The plate is ``plate_thickness_m`` thick and ``plate_margin`` times the organ's radii wide; with
    ``tether_n_per_m`` > 0 every organ node is tied to its rest position by a spring of that stiffness.
    """
    x, y = organ.center_xy_m
    rx, ry, rz = organ.radii_m
    t = plate_thickness_m
    plate = spec.worldbody.add_body(name=f"plate_{organ.name}", pos=[x, y, t / 2])
    half = [plate_margin * rx, plate_margin * ry, t / 2]
    plate.add_geom(name=f"plate_{organ.name}", type=mujoco.mjtGeom.mjGEOM_BOX, size=half, material="plate",
                   contype=0, conaffinity=BIT_DEFAULT)
    plate_bit = 1 << (FIRST_PLATE_BIT + index)
    plate.add_geom(name=f"plate_{organ.name}_top", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[0.0, 0.0, t / 2],
                   size=[half[0], half[1], 0.01], contype=plate_bit, conaffinity=0, group=3,
                   rgba=[0.0, 0.0, 0.0, 0.0])
    # The touch site covers the plate top; contacts between the plate and the organ lie inside it.
    site_half_h = t / 2 + 2.0 * organ.vertex_radius_m + 0.002
    plate.add_site(
        name=f"plate_{organ.name}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, 0.0, site_half_h - t / 2],
        size=[half[0] + 0.001, half[1] + 0.001, site_half_h], group=4, rgba=[0.2, 0.8, 0.2, 0.2],
    )
    spec.add_sensor(name=f"plate_{organ.name}", type=mujoco.mjtSensor.mjSENS_TOUCH,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"plate_{organ.name}")

    body = spec.worldbody.add_body(name=f"organ_{organ.name}", pos=[x, y, organ_center_z(organ, t)])
    spacing = [2.0 * r / (c - 1) for r, c in zip(organ.radii_m, organ.count, strict=True)]
    flex = body.make_flex(
        f"organ_{organ.name}", type="ellipsoid", dim=3, dof="trilinear", count=list(organ.count),
        spacing=spacing, radius=organ.vertex_radius_m, mass=organ.mass_kg,
    )
    flex.young = organ.young_pa
    flex.poisson = organ.poisson
    flex.damping = organ.damping_s
    flex.selfcollide = mujoco.mjtFlexSelf.mjFLEXSELF_NONE
    flex.contype = BIT_ORGAN
    flex.conaffinity = BIT_DEFAULT | BIT_ORGAN | BIT_ORGAN_WALL | plate_bit
    flex.rgba = list(organ.rgba)
    flex.friction = [0.8, 0.005, 0.0001]
    if tether_n_per_m > 0.0:
        for node in body.bodies:
            for joint in node.joints:
                joint.stiffness = [tether_n_per_m, 0.0, 0.0]  # (linear, higher-order terms)
    return 3 * TRILINEAR_NODES


class PulsatingOrgan:
    """Simulation hook that inflates and deflates an organ pseudo-randomly, like the balloon test rig.

    The gauge pressure ``p(t)`` [Pa] moves between random levels in ``[min_pressure_pa, max_pressure_pa]``
    with smooth (cosine) transitions lasting a random time in ``period_range_s`` - a deterministic function
    of ``data.time`` and ``seed``. Each call ``hook(model, data)`` writes, into ``data.xfrc_applied`` of the
    organ's 8 trilinear node bodies, the generalized force of that pressure acting on the organ's current
    surface: vertex force ``p * dV/dx_v`` (a third of the area-weighted normals of the adjacent surface
    triangles), mapped to the nodes by the trilinear weights. The net force is zero; only inflation acts.
    Call it before each ``mj_step`` (as a ``Simulation`` hook).
    """

    _CHUNK = 64

    def __init__(
        self,
        model: mujoco.MjModel,
        organ_name: str,
        *,
        seed: int,
        min_pressure_pa: float = 0.0,
        max_pressure_pa: float = 2000.0,
        period_range_s: tuple[float, float] = (0.4, 1.5),
    ) -> None:
        name = organ_name if organ_name.startswith("organ_") else f"organ_{organ_name}"
        flex_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, name)
        if flex_id < 0:
            raise ValueError(f"organ_name: the model has no flex named {name!r}")
        if int(model.flex_dim[flex_id]) != 3 or int(model.flex_nodenum[flex_id]) != TRILINEAR_NODES:
            raise ValueError(f"organ_name: flex {name!r} is not a 3-D trilinear flex")
        if not 0.0 <= min_pressure_pa <= max_pressure_pa:
            raise ValueError(
                f"min_pressure_pa/max_pressure_pa: need 0 <= min <= max, got {min_pressure_pa}, "
                f"{max_pressure_pa}"
            )
        lo, hi = (float(v) for v in period_range_s)
        if not 0.0 < lo <= hi:
            raise ValueError(f"period_range_s: need 0 < low <= high, got {period_range_s}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"seed: expected an integer, got {seed!r}")
        self.name = name
        self.seed = int(seed)
        self.min_pressure_pa = float(min_pressure_pa)
        self.max_pressure_pa = float(max_pressure_pa)
        self.period_range_s = (lo, hi)
        vadr, vnum = int(model.flex_vertadr[flex_id]), int(model.flex_vertnum[flex_id])
        self._verts = slice(vadr, vadr + vnum)
        sadr, snum = int(model.flex_shelldataadr[flex_id]), int(model.flex_shellnum[flex_id])
        self._tris = np.asarray(model.flex_shell[sadr : sadr + 3 * snum], dtype=np.int64).reshape(snum, 3)
        nadr = int(model.flex_nodeadr[flex_id])
        self._node_bodies = np.asarray(model.flex_nodebodyid[nadr : nadr + TRILINEAR_NODES], dtype=np.int64)
        xi = np.asarray(model.flex_vert0[vadr : vadr + vnum], dtype=np.float64)
        weights = np.empty((vnum, TRILINEAR_NODES))
        for n in range(TRILINEAR_NODES):  # node n = 4 i + 2 j + k at corner (i, j, k) of the unit cell
            i, j, k = (n >> 2) & 1, (n >> 1) & 1, n & 1
            wx = xi[:, 0] if i else 1 - xi[:, 0]
            wy = xi[:, 1] if j else 1 - xi[:, 1]
            wz = xi[:, 2] if k else 1 - xi[:, 2]
            weights[:, n] = wx * wy * wz
        incidence = np.zeros((vnum, snum))  # vertex-triangle incidence
        for col in range(3):
            incidence[self._tris[:, col], np.arange(snum)] = 1.0
        self._weights = weights
        self._node_tri = weights.T @ incidence  # (8, n_triangles)
        # The shell's winding is fixed: find once whether it is outward (reference coordinates in the unit cell
        # map to the organ by a positive scaling, which keeps the sign of the enclosed volume).
        self._outward = 1.0
        ref = self._cross(xi)
        self._outward = 1.0 if np.einsum("ij,ij->", xi[self._tris[:, 0]] - xi.mean(axis=0), ref) > 0 else -1.0
        self._gather = _cross_gather(self._tris)
        self._data: mujoco.MjData | None = None  # the MjData the hook's views below are of
        self._rng = np.random.default_rng(self.seed)
        self._knot_t = np.zeros(1)
        self._knot_level = self._rng.uniform(0.0, 1.0, size=1)
        self._extend(0.0)

    def _extend(self, t: float) -> None:
        while self._knot_t[-1] <= t:
            durations = self._rng.uniform(*self.period_range_s, size=self._CHUNK)
            levels = self._rng.uniform(0.0, 1.0, size=self._CHUNK)
            self._knot_t = np.concatenate([self._knot_t, self._knot_t[-1] + np.cumsum(durations)])
            self._knot_level = np.concatenate([self._knot_level, levels])
        self._knot_list = self._knot_t.tolist()
        self._level_list = self._knot_level.tolist()

    def _pressure_scalar(self, t: float) -> float:
        if not (t >= 0.0 and math.isfinite(t)):
            raise ValueError(f"t: times must be finite and >= 0, got {t}")
        if t >= self._knot_t[-1]:
            self._extend(t)
        i = bisect.bisect_right(self._knot_list, t) - 1
        t0, t1 = self._knot_list[i], self._knot_list[i + 1]
        blend = 0.5 - 0.5 * math.cos(math.pi * (t - t0) / (t1 - t0))
        lv0, lv1 = self._level_list[i], self._level_list[i + 1]
        return self.min_pressure_pa + (self.max_pressure_pa - self.min_pressure_pa) * (lv0 + (lv1 - lv0) * blend)

    def pressure_pa(self, t: float | Array) -> float | Array:
        """Gauge pressure at time(s) ``t`` [s] -> [Pa] (same shape as ``t``)."""
        if isinstance(t, float | int) and not isinstance(t, bool):
            return self._pressure_scalar(float(t))
        t_arr = np.asarray(t, dtype=np.float64)
        if np.any(t_arr < 0.0) or not np.all(np.isfinite(t_arr)):
            raise ValueError("t: times must be finite and >= 0")
        self._extend(float(t_arr.max(initial=0.0)))
        idx = np.searchsorted(self._knot_t, t_arr, side="right") - 1
        t0, t1 = self._knot_t[idx], self._knot_t[idx + 1]
        u = (t_arr - t0) / (t1 - t0)
        blend = 0.5 - 0.5 * np.cos(np.pi * u)
        level = self._knot_level[idx] + (self._knot_level[idx + 1] - self._knot_level[idx]) * blend
        p = self.min_pressure_pa + (self.max_pressure_pa - self.min_pressure_pa) * level
        return float(p) if np.ndim(p) == 0 else p

    def _cross(self, x: Array) -> Array:
        """Outward cross products (b - a) x (c - a) of the surface triangles (twice their area normals)."""
        a = x[self._tris[:, 0]]
        e1 = x[self._tris[:, 1]] - a
        e2 = x[self._tris[:, 2]] - a
        cross = np.empty_like(e1)
        cross[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
        cross[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
        cross[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        return cross if self._outward > 0 else -cross

    def _cross_and_volume(self, data: mujoco.MjData) -> tuple[Array, float]:
        x = data.flexvert_xpos[self._verts]
        cross = self._cross(x)
        return cross, float(np.einsum("ij,ij->", x[self._tris[:, 0]] - x.mean(axis=0), cross)) / 6.0

    def volume_m3(self, data: mujoco.MjData) -> float:
        """Current volume enclosed by the organ's surface [m^3] (needs positions from mj_forward/mj_step)."""
        return self._cross_and_volume(data)[1]

    def nodal_forces(self, data: mujoco.MjData, pressure_pa: float) -> Array:
        """Generalized forces of ``pressure_pa`` on the 8 trilinear nodes (8, 3) [N].

        dV/dx_v = sum over the triangles at v of (area normal) / 3 = (cross product) / 6; node force =
        trilinear weights^T @ (p dV/dx).
        """
        cross, _ = self._cross_and_volume(data)
        return (pressure_pa / 6.0) * (self._node_tri @ cross)

    def _bind(self, data: mujoco.MjData) -> None:
        """Views of ``data`` the hook reads (its vertices, flat) and writes (its nodes' applied wrenches, a
        slice when the node bodies are consecutive), and the hook's work buffers; once per MjData."""
        x = data.flexvert_xpos[self._verts].reshape(-1)
        if not np.shares_memory(x, data.flexvert_xpos):
            raise RuntimeError("flexvert_xpos: expected contiguous rows")  # a view of rows is contiguous
        b = self._node_bodies
        consecutive = bool(np.array_equal(b, np.arange(b[0], b[0] + b.size)))
        n = self._tris.shape[0]
        self._x = x
        self._xfrc = data.xfrc_applied[int(b[0]) : int(b[0]) + b.size] if consecutive else None
        self._buf = (np.empty(self._gather.shape), np.empty((2, 2, 3, n)), np.empty((2, 3, n)), np.empty((n, 3)),
                     np.empty((TRILINEAR_NODES, 3)))  # fmt: skip
        self._data = data

    def _hook_cross(self) -> Array:
        """``_cross`` of the bound data's vertices (the same operations on the same values, bit for bit), into
        the hook's buffers: one gather of the corners' coordinates, one subtraction, the products, one difference."""
        g, e, prod, cross, _ = self._buf
        self._x.take(self._gather, out=g, mode="clip")  # (a, b, c) x (coordinates i, j) x (3, n)
        np.subtract(g[1:], g[0], out=e)  # e1, e2 (b - a, c - a) at coordinates i and j
        np.multiply(e[0], e[1, ::-1], out=prod)  # e1_i e2_j and e1_j e2_i
        np.subtract(prod[0], prod[1], out=cross.T)
        if self._outward < 0:
            np.negative(cross, out=cross)
        return cross

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        p = self._pressure_scalar(float(data.time))
        if data is not self._data:
            self._bind(data)
        nodes = np.matmul(self._node_tri, self._hook_cross(), out=self._buf[4])
        if self._xfrc is None:
            data.xfrc_applied[self._node_bodies, :3] = (p / 6.0) * nodes
            data.xfrc_applied[self._node_bodies, 3:] = 0.0
        else:
            np.multiply(p / 6.0, nodes, out=self._xfrc[:, :3])
            self._xfrc[:, 3:] = 0.0


def _cross_gather(tris: NDArray[np.int64]) -> NDArray[np.int64]:
    """Flat indices (3, 2, 3, n) into vertex positions (V * 3,) of the corners a, b, c of the triangles
    tris (n, 3), at coordinates i = (1, 2, 0) and j = (2, 0, 1): component k of (b - a) x (c - a) is
    e1_i e2_j - e1_j e2_i with i, j the k-th entries."""
    i, j = np.array([1, 2, 0]), np.array([2, 0, 1])
    corners = 3 * tris.T[:, None, None, :]  # (3, 1, 1, n)
    return corners + np.stack([i, j])[None, :, :, None]

