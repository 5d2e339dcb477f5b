"""Gravity, inertial and Coriolis loads of the arm's chain along a uniform shape (MuJoCo's RNE), projected
on the shape coordinates of each segment: the model-based part of the shape controller's feedforward."""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.sim import chain_addresses

__all__ = ["ChainLoads"]

Array = NDArray[np.float64]


class ChainLoads:
    """Gravity, inertial and Coriolis loads of the chain moving along a uniform analytic shape s(t).

    The shape is spread uniformly over the chain (hinge angles Theta / N, slides dL / (N - 1), and so their
    rates); MuJoCo's RNE gives the generalized forces M qacc + c(q, qvel) (incl. gravity) of every joint,
    projected on the shape coordinates by averaging over the hinge-x, hinge-y and slide joints of each
    segment (the Galerkin projection matching the segment stiffness K_b = k_hinge / N, K_a = k_slide/(N-1)).
    """

    def __init__(self, model: mujoco.MjModel, params: ArmParams) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.params = params
        self._hinge_qpos, self._slide_qpos, self._hinge_dof, self._slide_dof = chain_addresses(model)
        if self._hinge_qpos.shape[:2] != (params.n_segments, params.n_bodies):
            raise ValueError("model: its arm does not match params (n_segments, n_bodies)")
        self._out = np.zeros(model.nv)
        # one gather per state vector: the arm's qpos/dof entries as [hinges (K, N, 2), slides (K, N - 1)]
        # of s.ravel() / [N, N, N - 1] (K times); the other entries stay at qpos0 and zero velocity
        K, N = params.n_segments, params.n_bodies
        cols = np.arange(3 * K).reshape(K, 3)
        self._gather = np.concatenate([np.broadcast_to(cols[:, None, :2], (K, N, 2)).ravel(),
                                       np.broadcast_to(cols[:, 2:3], (K, N - 1)).ravel()])
        self._div = np.tile([N, N, N - 1], K).astype(np.float64)
        self._qpos_idx = np.concatenate([self._hinge_qpos.ravel(), self._slide_qpos.ravel()])
        self._dof_idx = np.concatenate([self._hinge_dof.ravel(), self._slide_dof.ravel()])
        self._n_hinge = K * N * 2
        self.joint_forces = np.zeros(self._dof_idx.size)  # of the last call, ordered as _dof_idx

    def __call__(self, s: Array, v: Array, a: Array) -> Array:
        K, N = self.params.n_segments, self.params.n_bodies
        m, d = self.model, self.data
        g, div = self._gather, self._div
        d.qpos[self._qpos_idx] = (s.ravel() / div)[g]
        d.qvel[self._dof_idx] = (v.ravel() / div)[g]
        d.qacc[self._dof_idx] = (a.ravel() / div)[g]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 1, self._out)
        f = self._out[self._dof_idx]
        self.joint_forces = f
        nh = self._n_hinge
        out = np.empty((K, 3))
        out[:, :2] = np.add.reduce(f[:nh].reshape(K, N, 2), axis=1) / N  # = mean, bit for bit
        out[:, 2] = np.add.reduce(f[nh:].reshape(K, N - 1), axis=1) / (N - 1)
        return out

    def batch(self, s: Array, v: Array, a: Array) -> tuple[Array, Array]:
        """``__call__`` for T states at once: s, v, a (T, K, 3) -> loads (T, K, 3) and joint forces (T, J);
        the same numbers as T calls (the same operations per row, the MuJoCo calls in one loop)."""
        K, N = self.params.n_segments, self.params.n_bodies
        m, d = self.model, self.data
        T = s.shape[0]
        g, div = self._gather, self._div
        qi, di = self._qpos_idx, self._dof_idx
        qpos, qvel, qacc = np.empty((T, m.nq)), np.empty((T, m.nv)), np.empty((T, m.nv))
        qpos[...], qvel[...], qacc[...] = d.qpos, d.qvel, d.qacc  # whole state vectors: plain copies in the loop
        qpos[:, qi] = (s.reshape(T, -1) / div)[:, g]
        qvel[:, di] = (v.reshape(T, -1) / div)[:, g]
        qacc[:, di] = (a.reshape(T, -1) / div)[:, g]
        full = np.empty((T, m.nv))
        dq, dv, da = d.qpos, d.qvel, d.qacc
        kinematics, com_pos, com_vel, rne = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_comVel, mujoco.mj_rne
        for pos, vel, acc, out in zip(qpos, qvel, qacc, full, strict=True):
            dq[...] = pos  # the cheapest copy into an existing array
            dv[...] = vel
            da[...] = acc
            kinematics(m, d)
            com_pos(m, d)
            com_vel(m, d)
            rne(m, d, 1, out)
        f = full[:, di]
        nh = self._n_hinge
        out = np.empty((T, K, 3))
        out[:, :, :2] = np.add.reduce(f[:, :nh].reshape(T, K, N, 2), axis=2) / N
        out[:, :, 2] = np.add.reduce(f[:, nh:].reshape(T, K, N - 1), axis=2) / (N - 1)
        return out, f
