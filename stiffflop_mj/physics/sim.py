"""Simulation of the soft arm (alone or inside a scene): pressures in, backbone and fitted Q_i out.

``Simulation`` wraps an ``MjModel``/``MjData`` pair holding the arm built by ``arm_model.build_arm_spec``
(names may carry an attach prefix, found automatically). Readouts are in the **arm base frame** (site
``base``: origin at the proximal end of segment 1, z along the rest arm; it moves with the insertion
slide), the frame of ``stiffflop_mj.kinematics.arm`` with ``with_base=False``.

Measured internal variables (``measured_q``) are fitted from positions so that the analytic forward
kinematics of the measured q reproduces the simulated segment-end points exactly:
``Q_1 = p(seg1_end)``, ``R_01 = link_rotation(Q_1)``, ``Q_2 = R_01^T (p(seg2_end) - p(seg1_end))``, and so on
(the chain's own end orientations are not used, so the fit is exact in position by construction).

Anything non-finite in the state, or any growth of a ``data.warning`` counter, raises
``SimulationDiverged`` with the simulated time; nothing silently continues.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics.arm_model import ArmParams, build_arm_spec
from stiffflop_mj.physics.shape_fit import fit_q, fit_shape

__all__ = ["Hook", "Simulation", "SimulationDiverged", "arm_prefix", "chain_addresses", "fit_q", "place_chain"]

Array = NDArray[np.float64]
Hook = Callable[[mujoco.MjModel, mujoco.MjData], None]


class SimulationDiverged(RuntimeError):
    """The physics became non-finite or MuJoCo raised a warning (instability, full buffers) at time_s."""

    def __init__(self, time_s: float, reason: str) -> None:
        super().__init__(f"simulation diverged at t = {time_s:.4f} s: {reason}")
        self.time_s = float(time_s)
        self.reason = reason


def arm_prefix(model: mujoco.MjModel) -> str:
    """The attach prefix of the arm's names ('' when the arm was not renamed)."""
    for i in range(model.nsite):
        name = model.site(i).name
        if name.endswith("tip"):
            prefix = name[: -len("tip")]
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, prefix + "seg1_end") >= 0:
                return prefix
    raise ValueError("model: no arm found (needs sites 'tip' and 'seg1_end', as built by build_arm_spec)")


def chain_addresses(model: mujoco.MjModel) -> tuple[NDArray[np.int64], ...]:
    """qpos and dof addresses of the arm's joints: hinge_qpos (K, N, 2) [x, y], slide_qpos (K, N-1),
    hinge_dof (K, N, 2), slide_dof (K, N-1)."""
    prefix = arm_prefix(model)
    K = 0
    while mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{prefix}seg{K + 1}_end") >= 0:
        K += 1
    N = 0
    while mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}seg1/disk{N + 1}") >= 0:
        N += 1

    def joint(name: str) -> int:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + name)
        if j < 0:
            raise ValueError(f"model: missing arm joint {prefix + name!r}")
        return j

    hinge = np.array([[[joint(f"seg{i}/hinge_{a}{k}") for a in "xy"] for k in range(1, N + 1)]
                      for i in range(1, K + 1)])
    slide = np.array([[joint(f"seg{i}/slide{k}") for k in range(2, N + 1)] for i in range(1, K + 1)],
                     dtype=np.int64).reshape(K, N - 1)
    return (model.jnt_qposadr[hinge], model.jnt_qposadr[slide], model.jnt_dofadr[hinge],
            model.jnt_dofadr[slide])


def place_chain(model: mujoco.MjModel, data: mujoco.MjData, shape: ArrayLike) -> None:
    """Pose the arm's chain on the constant-curvature shape (K, 3) = (Theta_x, Theta_y [rad], dL [m]) per
    segment (no dynamics): Theta / N on each disk's hinge pair, dL / (N - 1) on each slide; the chain's
    velocities are zeroed and ``mj_forward`` is run."""
    hinge_q, slide_q, hinge_v, slide_v = chain_addresses(model)
    s = np.asarray(shape, dtype=np.float64)
    N = hinge_q.shape[1]
    data.qpos[hinge_q] = np.broadcast_to(s[:, None, :2] / N, hinge_q.shape)
    data.qpos[slide_q] = np.broadcast_to(s[:, 2:3] / (N - 1), slide_q.shape)
    data.qvel[hinge_v] = 0.0
    data.qvel[slide_v] = 0.0
    mujoco.mj_forward(model, data)


def skip_collisions_if_contact_free(model: mujoco.MjModel) -> bool:
    """Turn off collision detection (``mjDSBL_CONTACT``) when no two geoms or flexes can touch: no
    explicit pair and every conaffinity 0, as for the arm alone (its geoms collide with others, never with
    each other). The physics is the same (no contact could arise); the step is cheaper. Returns whether."""
    if model.npair or model.geom_conaffinity.any() or (model.nflex and model.flex_conaffinity.any()):
        return False
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return True


class Simulation:
    """The soft arm in MuJoCo. Lengths in m, pressures in Pa, forces in N, time in s.

    ``model=None`` builds the arm alone from ``params`` (collision detection off: nothing to touch). With a
    model (e.g. the surgical scene), ``params`` defaults to ``ArmParams`` with the model's K and N and must
    match the model's calibration.
    ``hooks`` are called as ``hook(model, data)`` before every ``mj_step`` (e.g. a pulsating organ).
    ``pressure_noise_pa`` adds seeded zero-mean Gaussian noise to every pressure command (regulator noise).
    Jamming edits ``model.jnt_stiffness``, ``model.dof_damping`` and ``model.qpos_spring`` in place;
    ``reset()`` restores them.
    """

    def __init__(self, model: mujoco.MjModel | None = None, *, params: ArmParams | None = None, seed: int = 0,
                 hooks: Iterable[Hook] = (), pressure_noise_pa: float = 0.0) -> None:
        if model is None:
            params = ArmParams() if params is None else params
            if not isinstance(params, ArmParams):
                raise ValueError(f"params must be an ArmParams, got {type(params).__name__}")
            model = build_arm_spec(params).compile()
            skip_collisions_if_contact_free(model)
        elif not isinstance(model, mujoco.MjModel):
            raise ValueError(f"model must be a mujoco.MjModel or None, got {type(model).__name__}")
        if not (np.isfinite(pressure_noise_pa) and pressure_noise_pa >= 0):
            raise ValueError(f"pressure_noise_pa must be >= 0, got {pressure_noise_pa!r}")
        self.model = model
        self.data = mujoco.MjData(model)
        self.prefix = arm_prefix(model)
        self.hooks: tuple[Hook, ...] = tuple(hooks)
        for hook in self.hooks:
            if not callable(hook):
                raise ValueError(f"hooks must be callables hook(model, data), got {hook!r}")
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self.pressure_noise_pa = float(pressure_noise_pa)
        self._index(params)
        self.reset()

    # ---- set-up -------------------------------------------------------------------------------------
    def _id(self, kind: mujoco.mjtObj, name: str) -> int:
        return mujoco.mj_name2id(self.model, kind, self.prefix + name)

    def _index(self, params: ArmParams | None) -> None:
        m, obj = self.model, mujoco.mjtObj
        K = 0
        while self._id(obj.mjOBJ_SITE, f"seg{K + 1}_end") >= 0:
            K += 1
        N = 0
        while self._id(obj.mjOBJ_BODY, f"seg1/disk{N + 1}") >= 0:
            N += 1
        if params is None:
            params = ArmParams(n_segments=K, n_bodies=N)
        if not isinstance(params, ArmParams):
            raise ValueError(f"params must be an ArmParams, got {type(params).__name__}")
        if (params.n_segments, params.n_bodies) != (K, N):
            raise ValueError(f"params: n_segments={params.n_segments}, n_bodies={params.n_bodies} differ "
                             f"from the model's K={K}, N={N}")
        self.params = params
        self.n_segments, self.n_bodies = K, N
        self._site_base = self._id(obj.mjOBJ_SITE, "base")
        self._site_tip = self._id(obj.mjOBJ_SITE, "tip")
        self._site_end = np.array([self._id(obj.mjOBJ_SITE, f"seg{i}_end") for i in range(1, K + 1)])
        self._disk = np.array([[self._id(obj.mjOBJ_BODY, f"seg{i}/disk{k}") for k in range(1, N + 1)]
                               for i in range(1, K + 1)])
        self._act = np.array([[self._id(obj.mjOBJ_ACTUATOR, f"seg{i}/chamber{j}") for j in range(1, 4)]
                              for i in range(1, K + 1)])
        if np.any(self._act < 0) or np.any(self._disk < 0) or self._site_base < 0:
            raise ValueError("model: the arm is incomplete (missing chamber actuators, disks or base site)")
        self.servo = bool(np.any(m.actuator_biastype[self._act] == mujoco.mjtBias.mjBIAS_AFFINE))
        if self.servo != (params.servo_stiffness_ratio > 0):
            raise ValueError("params: servo_stiffness_ratio does not match the model's chamber actuators")
        hi = (m.actuator_forcerange[self._act, 1] / params.chamber_area_m2 if self.servo
              else m.actuator_ctrlrange[self._act, 1])
        if not np.allclose(hi, params.p_max_pa, rtol=1e-6):
            raise ValueError(f"params: p_max_pa={params.p_max_pa} differs from the model's range {hi.max()}")
        hinge = self._id(obj.mjOBJ_JOINT, "seg1/hinge_x1")
        if not np.isclose(m.jnt_stiffness[hinge], params.hinge_stiffness_nm_per_rad, rtol=1e-4):
            raise ValueError("params: the hinge stiffness differs from the model; pass its ArmParams")
        self._ins_joint = self._id(obj.mjOBJ_JOINT, "insertion")
        self._ins_act = self._id(obj.mjOBJ_ACTUATOR, "insertion")
        self._key = self._id(obj.mjOBJ_KEY, "home")
        # joints of each segment (for jamming)
        seg_joints = []
        for i in range(K):
            ids = [j for j in range(m.njnt) if m.jnt_bodyid[j] in set(self._disk[i].tolist())]
            seg_joints.append(np.array(ids))
        self._seg_joints = seg_joints
        self._seg_qpos = [m.jnt_qposadr[j] for j in seg_joints]
        self._seg_dofs = [m.jnt_dofadr[j] for j in seg_joints]
        self._hinge_qpos, self._slide_qpos, self._hinge_dof, self._slide_dof = chain_addresses(m)
        self._stiffness0 = m.jnt_stiffness.copy()
        self._damping0 = m.dof_damping.copy()
        self._spring0 = m.qpos_spring.copy()
        self._jammed = np.zeros(K, dtype=bool)
        # is_arm_geom[g] for a contact's geom ids; the extra last entry (False) is for g = -1 (a flex side)
        self._is_arm_geom = np.append(np.isin(m.geom_bodyid, self._disk.ravel()), False)
        # organs (flexes or bodies named organ_*) and plate sensors, from the scene
        self._organ_flex: dict[int, str] = {}
        for f in range(m.nflex):
            name = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_FLEX, f) or "").split("/")[-1]
            if name.startswith("organ_"):
                self._organ_flex[f] = name
        self._organ_body: dict[int, str] = {}
        flex_names = sorted(self._organ_flex.values(), key=len, reverse=True)
        for b in range(m.nbody):
            name = m.body(b).name.split("/")[-1]
            if name.startswith("organ_"):
                owner = next((fn for fn in flex_names if name.startswith(fn)), name)
                self._organ_body[b] = owner
        self._plates: dict[str, tuple[int, int]] = {}
        for s in range(m.nsensor):
            name = m.sensor(s).name.split("/")[-1]
            if name.startswith("plate_"):
                self._plates[name] = (int(m.sensor_adr[s]), int(m.sensor_dim[s]))

    # ---- state --------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the ``home`` keyframe (straight arm, zero pressures), unjammed, t = 0."""
        m, d = self.model, self.data
        m.jnt_stiffness[:] = self._stiffness0
        m.dof_damping[:] = self._damping0
        m.qpos_spring[:] = self._spring0
        self._jammed[:] = False
        if self._key >= 0:
            mujoco.mj_resetDataKeyframe(m, d, self._key)
        else:
            mujoco.mj_resetData(m, d)
        self.rng = np.random.default_rng(self.seed)
        mujoco.mj_forward(m, d)
        self._warnings = np.array(d.warning.number)

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        """Physics step [s]."""
        return float(self.model.opt.timestep)

    def set_pressures(self, pressures: ArrayLike) -> None:
        """Command chamber pressures, (K, 3) or (3K,) [Pa], each in [0, p_max] (not on a servo model)."""
        self._check_pressure_model()
        p = np.asarray(pressures, dtype=np.float64)
        K = self.n_segments
        if p.shape not in ((K, 3), (3 * K,)):
            raise ValueError(f"pressures: expected shape ({K}, 3) or ({3 * K},), got {p.shape}")
        p = p.reshape(K, 3)
        if not np.all(np.isfinite(p)):
            raise ValueError("pressures: contains NaN or inf")
        p_max = self.params.p_max_pa
        if np.any(p < -1e-9 * p_max) or np.any(p > p_max * (1 + 1e-9)):
            raise ValueError(
                f"pressures: must lie in [0, p_max = {p_max:g}] Pa, got [{p.min():g}, {p.max():g}]")
        p = np.clip(p, 0.0, p_max)
        if self.pressure_noise_pa > 0:
            p = np.clip(p + self.rng.normal(0.0, self.pressure_noise_pa, p.shape), 0.0, p_max)
        self.data.ctrl[self._act] = p

    def _check_pressure_model(self) -> None:
        if self.servo:
            raise ValueError("model: its chambers are length servos (servo_stiffness_ratio > 0), "
                             "commanded by set-points (physics.servo), not pressures")

    def _set_pressures_clipped(self, p: Array) -> None:
        """set_pressures for a (K, 3) array already clipped to [0, p_max] (control loops)."""
        self._check_pressure_model()
        if self.pressure_noise_pa > 0:
            p = np.clip(p + self.rng.normal(0.0, self.pressure_noise_pa, p.shape), 0.0, self.params.p_max_pa)
        self.data.ctrl[self._act] = p

    def pressures(self) -> Array:
        """Commanded chamber pressures (K, 3) [Pa]."""
        return self.data.ctrl[self._act].copy()

    def step(self, n: int = 1) -> None:
        """Advance n physics steps (hooks run before each); raises SimulationDiverged."""
        if not isinstance(n, int | np.integer) or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        m, d = self.model, self.data
        t0 = d.time
        if self.hooks:
            for _ in range(n):
                for hook in self.hooks:
                    hook(m, d)
                mujoco.mj_step(m, d)
        elif n:
            mujoco.mj_step(m, d, nstep=int(n))
        self._check(t0 + n * m.opt.timestep)

    def step_controls(self, actuators: slice | NDArray[np.int64], controls: Array) -> None:
        """One physics step per row of controls (n, m): ``data.ctrl[actuators]`` (m entries: ids or a slice)
        set to the row, then the hooks, then ``mj_step``, as ``data.ctrl[actuators] = row; step(1)`` row by
        row. Divergence is checked once after the last row rather than after every step (the steps are the
        same): a ``SimulationDiverged`` is raised at the end of the rows, up to n - 1 steps after the one
        that diverged, with the time of then."""
        m, d = self.model, self.data
        t0 = d.time
        hooks, mj_step, ctrl = self.hooks, mujoco.mj_step, d.ctrl
        for row in controls:
            ctrl[actuators] = row
            for hook in hooks:
                hook(m, d)
            mj_step(m, d)
        self._check(t0 + len(controls) * m.opt.timestep)

    def _check(self, expected_time: float) -> None:
        d = self.data
        numbers = d.warning.number
        if (numbers > self._warnings).any():
            grew = np.flatnonzero(numbers > self._warnings)
            self._warnings = np.array(numbers)
            names = ", ".join(mujoco.mjtWarning(int(i)).name for i in grew)
            raise SimulationDiverged(max(d.time, expected_time), f"MuJoCo warning {names}")
        if not math.isfinite(float(d.qpos.sum()) + float(d.qvel.sum())):
            raise SimulationDiverged(d.time, "non-finite state")

    def settle(self, *, tol_m_per_s: float = 2e-4, max_time_s: float = 3.0, min_time_s: float = 0.05,
               check_every_s: float = 0.02) -> bool:
        """Step until every segment end moves slower than tol (True) or max_time_s elapses (False)."""
        n = max(1, round(check_every_s / self.timestep))
        dt = n * self.timestep
        elapsed = 0.0
        prev = self._ends_world()
        while elapsed < max_time_s - 1e-12:
            self.step(n)
            elapsed += dt
            now = self._ends_world()
            speed = float(np.max(np.linalg.norm(now - prev, axis=-1))) / dt
            prev = now
            if elapsed >= min_time_s and speed < tol_m_per_s:
                return True
        return False

    # ---- readouts -----------------------------------------------------------------------------------
    def _base_frame(self) -> tuple[Array, Array]:
        d = self.data
        return d.site_xpos[self._site_base].copy(), d.site_xmat[self._site_base].reshape(3, 3).copy()

    def _ends_world(self) -> Array:
        return self.data.site_xpos[self._site_end].copy()

    def to_base(self, points_world: ArrayLike) -> Array:
        """World points (..., 3) -> arm base frame (..., 3)."""
        o, R = self._base_frame()
        return (np.asarray(points_world, dtype=np.float64) - o) @ R

    def segment_ends(self) -> Array:
        """Ends of all segments in the base frame, base first: (K+1, 3) [m]."""
        o, R = self._base_frame()
        out = np.zeros((self.n_segments + 1, 3))
        out[1:] = (self._ends_world() - o) @ R
        return out

    def _polylines(self) -> Array:
        """Chain points per segment in the base frame: (K, N+2, 3): segment start, disks, segment end."""
        d = self.data
        o, R = self._base_frame()
        pts = np.empty((self.n_segments, self.n_bodies + 2, 3))
        pts[:, 1:-1] = d.xpos[self._disk]
        pts[:, -1] = d.site_xpos[self._site_end]
        pts[0, 0] = o
        pts[1:, 0] = d.site_xpos[self._site_end[:-1]]
        return (pts - o) @ R

    def chain_polylines(self) -> Array:
        """Chain points per segment in the base frame (K, N+2, 3) (for ``backbone_from_polylines``)."""
        return self._polylines()

    @staticmethod
    def _sample(poly: Array, gamma: Array) -> Array:
        """Points at arc-length fractions gamma (m,) in [0, 1] of polylines (..., K, P, 3) -> (..., K, m, 3).

        Piecewise-linear in arc length: np.interp per polyline and coordinate for one state (K, P, 3), its
        arithmetic vectorized over all polylines (the same numbers, bit for bit) for a batch of states."""
        d = np.diff(poly, axis=-2)
        seg = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])  # (..., K, P-1)
        cum = np.empty(seg.shape[:-1] + (seg.shape[-1] + 1,))
        cum[..., 0] = 0.0
        np.cumsum(seg, axis=-1, out=cum[..., 1:])
        frac = cum / cum[..., -1:]
        if poly.ndim == 3:  # one state: fewer numpy calls this way
            out = np.empty((poly.shape[0], gamma.size, 3))
            for i in range(poly.shape[0]):
                for c in range(3):
                    out[i, :, c] = np.interp(gamma, frac[i], poly[i, :, c])
            return out
        P = frac.shape[-1]
        j = np.full(frac.shape[:-1] + gamma.shape, -1, dtype=np.int64)  # (..., K, m): last knot <= gamma
        for k in range(P - 1):  # the last knot (1, or NaN) would only add what the minimum takes off again
            j += frac[..., k, None] <= gamma
        np.minimum(j, P - 2, out=j)
        # gathers on the flattened polylines (the same values as take_along_axis, fewer numpy calls)
        flat = (j + P * np.arange(j.size // gamma.size).reshape(j.shape[:-1] + (1,))).ravel()
        fr, pts = frac.reshape(-1), poly.reshape(-1, 3)
        flat1 = flat + 1
        x0 = fr.take(flat).reshape(j.shape)[..., None]
        x1 = fr.take(flat1).reshape(j.shape)[..., None]
        y0 = pts.take(flat, axis=0).reshape(j.shape + (3,))
        y1 = pts.take(flat1, axis=0).reshape(j.shape + (3,))
        with np.errstate(divide="ignore", invalid="ignore"):
            out = (y1 - y0) / (x1 - x0) * (gamma[:, None] - x0) + y0
            inside = x1 > x0
            if not inside.all():  # a polyline piece of zero length: its first point
                out = np.where(inside, out, y0)
        out[..., gamma >= 1.0, :] = poly[..., -1:, :]  # np.interp returns the last point exactly there
        return out

    @classmethod
    def backbone_from_polylines(cls, polylines: Array, n_per_link: int) -> Array:
        """Backbones (..., K*n+1, 3) from chain polylines (..., K, N+2, 3) (``_polylines`` of each state)."""
        gamma = np.arange(1, n_per_link + 1) / n_per_link
        pts = cls._sample(polylines, gamma)
        lead = pts.shape[:-3]
        pts = pts.reshape(lead + (-1, 3))
        return np.concatenate([np.zeros(lead + (1, 3)), pts], axis=-2)

    def backbone(self, n_per_link: int = 20, *, frame: str = "base") -> Array:
        """Backbone sampled uniformly in arc length per segment, base first: (K*n+1, 3) [m]."""
        if not isinstance(n_per_link, int | np.integer) or n_per_link < 1:
            raise ValueError(f"n_per_link must be an integer >= 1, got {n_per_link!r}")
        if frame not in ("base", "world"):
            raise ValueError(f"frame must be 'base' or 'world', got {frame!r}")
        out = self.backbone_from_polylines(self._polylines(), n_per_link)
        if frame == "world":
            o, R = self._base_frame()
            out = o + out @ R.T
        return out

    def point(self, s: float) -> Array:
        """Backbone point at s in [0, K] (arc-length fraction within segment floor(s)), base frame (3,)."""
        K = self.n_segments
        if not (np.isfinite(s) and 0.0 <= s <= K):
            raise ValueError(f"s must lie in [0, {K}], got {s!r}")
        i = min(int(np.floor(s)), K - 1)
        return self._sample(self._polylines()[i : i + 1], np.array([s - i]))[0, 0]

    def tip(self) -> Array:
        """Tip position in the base frame (3,) [m]."""
        return self.to_base(self.data.site_xpos[self._site_tip])

    def midpoint(self) -> Array:
        """Backbone mid-point (s = K/2) in the base frame (3,) [m]."""
        return self.point(0.5 * self.n_segments)

    def measured_shape(self) -> Array:
        """Shape coordinates (K, 3) (Theta_x, Theta_y [rad], dL [m]) of the measured q (see control)."""
        return fit_shape(self.segment_ends(), self.params.rest_length_m)

    def measured_q(self) -> Array:
        """Fitted internal variables [Q_1..Q_K] (3K,) [m], paper convention (see the module docstring)."""
        return fit_q(self.segment_ends())

    # ---- jamming ------------------------------------------------------------------------------------
    def _segment_index(self, segment: int) -> int:
        if not isinstance(segment, int | np.integer) or not 1 <= segment <= self.n_segments:
            raise ValueError(f"segment must be an integer in [1, {self.n_segments}], got {segment!r}")
        return int(segment) - 1

    def jam(self, segment: int) -> None:
        """Stiffen segment (1-based) by jam_factor, holding its current shape under the current loads.

        The spring rest pose is moved so that the stiffer springs exert the same forces at the current
        pose as before: q_ref' = q - (q - q_ref) / factor. Load changes then deflect it factor times less.
        """
        i = self._segment_index(segment)
        if self._jammed[i]:
            self.unjam(segment)
        m, d, f = self.model, self.data, self.params.jam_factor
        j, qa, da = self._seg_joints[i], self._seg_qpos[i], self._seg_dofs[i]
        m.jnt_stiffness[j] = self._stiffness0[j] * f
        m.dof_damping[da] = self._damping0[da] * f
        m.qpos_spring[qa] = d.qpos[qa] - (d.qpos[qa] - self._spring0[qa]) / f
        self._jammed[i] = True

    def unjam(self, segment: int) -> None:
        """Restore segment's (1-based) stiffness, damping and straight rest pose."""
        i = self._segment_index(segment)
        m = self.model
        j, qa, da = self._seg_joints[i], self._seg_qpos[i], self._seg_dofs[i]
        m.jnt_stiffness[j] = self._stiffness0[j]
        m.dof_damping[da] = self._damping0[da]
        m.qpos_spring[qa] = self._spring0[qa]
        self._jammed[i] = False

    def jammed(self) -> NDArray[np.bool_]:
        """Which segments are jammed (K,)."""
        return self._jammed.copy()

    # ---- base insertion -----------------------------------------------------------------------------
    @property
    def has_insertion(self) -> bool:
        """Whether the model has the base insertion slide."""
        return self._ins_joint >= 0 and self._ins_act >= 0

    @property
    def insertion_m(self) -> float:
        """Current insertion depth along the mount's z axis [m]."""
        if not self.has_insertion:
            raise ValueError("this model has no insertion slide (ArmParams.base='none')")
        return float(self.data.qpos[self.model.jnt_qposadr[self._ins_joint]])

    def set_insertion(self, depth_m: float) -> None:
        """Command the insertion depth [m] (position servo), within the slide's range."""
        if not self.has_insertion:
            raise ValueError("this model has no insertion slide (ArmParams.base='none')")
        lo, hi = self.model.actuator_ctrlrange[self._ins_act]
        if not (np.isfinite(depth_m) and lo <= depth_m <= hi):
            raise ValueError(f"depth_m must lie in [{lo:g}, {hi:g}] m, got {depth_m!r}")
        self.data.ctrl[self._ins_act] = depth_m

    # ---- external loads and contacts ----------------------------------------------------------------
    def set_tip_force(self, force_n: ArrayLike, *, frame: str = "base") -> None:
        """Apply a constant external force [N] (3,) at the tip, in the base or world frame; zeros clear it."""
        f = np.asarray(force_n, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"force_n must be a finite (3,) vector, got shape {f.shape}")
        if frame not in ("base", "world"):
            raise ValueError(f"frame must be 'base' or 'world', got {frame!r}")
        d = self.data
        if frame == "base":
            f = self._base_frame()[1] @ f
        body = self._disk[-1, -1]
        lever = d.site_xpos[self._site_tip] - d.xipos[body]
        d.xfrc_applied[body, :3] = f
        d.xfrc_applied[body, 3:] = np.cross(lever, f)

    def organ_names(self) -> list[str]:
        """Names of the organs found in the model (flexes or bodies named organ_*)."""
        return sorted(set(self._organ_flex.values()) | set(self._organ_body.values()))

    def contact_forces(self) -> dict[str, float]:
        """Normal contact force [N] between the arm and each organ_*, and the reading of each plate_* sensor.

        Plate sensors of dimension 1 (touch) report their value, larger ones the norm. {} for the arm alone.
        """
        m, d = self.model, self.data
        out = {name: 0.0 for name in self.organ_names()}
        if out and d.ncon:
            # only contacts with an arm geom can count (vectorized filter: this runs every step in hooks)
            touching = np.flatnonzero(self._is_arm_geom[d.contact.geom[: d.ncon]].any(axis=1))
            wrench = np.zeros(6)
            for c in touching:
                con = d.contact[c]
                organ = None
                for side in (0, 1):
                    g, fl = int(con.geom[side]), int(con.flex[side])
                    if fl >= 0 and fl in self._organ_flex:
                        organ = self._organ_flex[fl]
                    elif g >= 0 and not self._is_arm_geom[g] and int(m.geom_bodyid[g]) in self._organ_body:
                        organ = self._organ_body[int(m.geom_bodyid[g])]
                if organ is not None:
                    mujoco.mj_contactForce(m, d, int(c), wrench)
                    out[organ] += abs(float(wrench[0]))
        for name, (adr, dim) in self._plates.items():
            values = d.sensordata[adr : adr + dim]
            out[name] = float(values[0]) if dim == 1 else float(np.linalg.norm(values))
        return out

    # ---- helpers for controllers --------------------------------------------------------------------
    def _chain_arrays(self, hinge: ArrayLike, slide: ArrayLike, what: str) -> tuple[Array, Array]:
        th = np.asarray(hinge, dtype=np.float64)
        sl = np.asarray(slide, dtype=np.float64)
        K, N = self.n_segments, self.n_bodies
        if th.shape != (K, N, 2) or sl.shape != (K, N - 1):
            raise ValueError(f"expected hinge {what} ({K}, {N}, 2) and slide {what} ({K}, {N - 1}), "
                             f"got {th.shape} and {sl.shape}")
        if not (np.all(np.isfinite(th)) and np.all(np.isfinite(sl))):
            raise ValueError(f"chain {what}: contain NaN or inf")
        return th, sl

    def set_chain_shape(self, hinge_angles_rad: ArrayLike, slides_m: ArrayLike) -> None:
        """Place the chain directly (no dynamics): per segment the hinge (x, y) angles (K, N, 2) [rad] and the
        slide extensions (K, N-1) [m]; the arm's velocities are zeroed. Used to start a rollout at a shape."""
        th, sl = self._chain_arrays(hinge_angles_rad, slides_m, "angles")
        d = self.data
        d.qpos[self._hinge_qpos] = th
        d.qpos[self._slide_qpos] = sl
        for dofs in self._seg_dofs:
            d.qvel[dofs] = 0.0
        mujoco.mj_forward(self.model, d)

    def set_chain_velocity(self, hinge_rates_rad_per_s: ArrayLike, slide_rates_m_per_s: ArrayLike) -> None:
        """Set the chain's joint velocities directly: hinge (K, N, 2) [rad/s], slides (K, N-1) [m/s]."""
        th, sl = self._chain_arrays(hinge_rates_rad_per_s, slide_rates_m_per_s, "rates")
        d = self.data
        d.qvel[self._hinge_dof] = th
        d.qvel[self._slide_dof] = sl
        mujoco.mj_forward(self.model, d)
