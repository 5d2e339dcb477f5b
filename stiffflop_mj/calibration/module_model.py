"""The one-segment MuJoCo module of a calibration: the deformable section and its rigid tip fixture,
built with ``mujoco.MjSpec`` from a ``physics.module.ModuleParams``, and the replay of a recording in it.

The deformable section is the arm's chain (``physics.arm_model``): N disks, per link an axial slide and
two bending hinges (order alternating), springs of N K_b per hinge and (N-1) K_a per slide, Kelvin-Voigt
damping ``k relaxation_time_s``, an armature ``k (4 ms)^2`` and dry friction (``frictionloss``)
``bend_friction_nm`` per hinge and ``axial_friction_n`` per slide (each joint of the chain carries the
whole chamber moment and force, so the per-joint value is the module's; ``ModuleParams``), made a stiff
stick (impedance ``FRICTION_IMPEDANCE``, time constant two steps: MuJoCo's default soft friction lets a
light joint slip under a moment below it, as a damper would). Body ``fixture`` is welded to the last disk
(mass ``fixture_mass_kg`` at its middle) and carries site ``tip`` at ``tip_point_m`` in its frame (origin at
the deformable end; the tracked point) and site ``load`` on its axis at ``fixture_length_m`` (where the
measured tip force and moment act: the sensor mount's end). Chamber j is a fixed tendon (coefficients
r_j sin psi_j on hinge_x, -r_j cos psi_j on hinge_y, 1 on slides) pushed by an actuator of gain A_j;
its control is the effective pressure p (1 + c p), filtered by ``pressure_timeconst_s`` if set; with
``creep_fraction`` f != 0 the chamber's force is split into (1 - f) A_j acting so and f A_j filtered by
``creep_time_s`` (a second actuator on the same tendon). Gravity
is ``9.81 gravity_dir`` in the base frame (the world here).

``replay`` steps the model through the recording: the pressures and tip loads of sample i act over the
interval that ends at sample i (the module follows a pressure step within one 50 ms sample), the tip
force and moment at site ``load`` (given in the model base frame), the tip point read at every sample.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.physics.module import ModuleParams

__all__ = ["ModuleModel", "build_module_spec"]

Array = NDArray[np.float64]
ARMATURE_TIMECONST_S = 0.004
GRAVITY_M_PER_S2 = 9.81
# solimp of the joints' dry friction, MuJoCo's highest: a stuck joint slips at 1e-4 of its unresisted
# acceleration, so a bend held by friction creeps back over about a minute (the default, 0.9, slips at 0.1
# of it, which caps the hysteresis of a light chain at a fraction of friction / K)
FRICTION_IMPEDANCE = 0.9999


def build_module_spec(module: ModuleParams, *, n_bodies: int = 5, timestep_s: float = 0.005) -> mujoco.MjSpec:
    """The module as an MjSpec (module docstring); base frame = world frame."""
    if not isinstance(n_bodies, int) or n_bodies < 2:
        raise ValueError(f"n_bodies must be an integer >= 2, got {n_bodies!r}")
    spec = mujoco.MjSpec()
    spec.modelname = "stiffflop_module"
    spec.compiler.autolimits = True
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.gravity = [GRAVITY_M_PER_S2 * g for g in module.gravity_dir]
    N, ds = n_bodies, module.length_m / n_bodies
    k_h = module.bend_stiffness_nm_per_rad * N
    k_s = module.axial_stiffness_n_per_m * (N - 1)
    tau_a, tau_r = ARMATURE_TIMECONST_S, module.relaxation_time_s
    m_disk = module.mass_kg / N
    rad = module.outer_radius_m
    inertia = [m_disk * (3 * rad**2 + ds**2) / 12.0] * 2 + [0.5 * m_disk * rad**2]
    parent, offset = spec.worldbody, 0.5 * ds
    names: list[tuple[str, str]] = []
    stick = {"solimp_friction": [FRICTION_IMPEDANCE, FRICTION_IMPEDANCE, 0.001, 0.5, 2.0],
             "solref_friction": [2.0 * timestep_s, 1.0]}
    for k in range(1, N + 1):
        body = parent.add_body(name=f"disk{k}", pos=[0.0, 0.0, offset], mass=m_disk, inertia=inertia,
                               ipos=[0.0, 0.0, 0.0], explicitinertial=True)
        if k >= 2:
            body.add_joint(name=f"slide{k}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, 0.0, 1.0],
                           stiffness=k_s, damping=k_s * tau_r, armature=k_s * tau_a**2,
                           frictionloss=module.axial_friction_n, **stick)
            names.append((f"slide{k}", "slide"))
        axes = [("x", [1.0, 0.0, 0.0]), ("y", [0.0, 1.0, 0.0])]
        for ax, axis in axes if k % 2 == 1 else axes[::-1]:
            body.add_joint(name=f"hinge_{ax}{k}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis, stiffness=k_h,
                           damping=k_h * tau_r, armature=k_h * tau_a**2, frictionloss=module.bend_friction_nm,
                           **stick)
            names.append((f"hinge_{ax}{k}", ax))
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[rad, 0.3 * ds, 0.0], contype=0,
                      conaffinity=0, density=0.0)
        parent, offset = body, ds
    lf = module.fixture_length_m
    fixture = parent.add_body(name="fixture", pos=[0.0, 0.0, 0.5 * ds])
    m_f = max(module.fixture_mass_kg, 1e-6)
    fixture.mass = m_f
    fixture.inertia = [m_f * (3 * rad**2 + lf**2) / 12.0] * 2 + [0.5 * m_f * rad**2]
    fixture.ipos = [0.0, 0.0, 0.5 * lf]
    fixture.explicitinertial = True
    fixture.add_site(name="end", pos=[0.0, 0.0, 0.0])
    fixture.add_site(name="load", pos=[0.0, 0.0, lf])
    fixture.add_site(name="tip", pos=[float(v) for v in module.tip_point_m])
    for j, psi in enumerate(module.chamber_angles_rad, start=1):
        r = module.chamber_radius_m[j - 1]
        tendon = spec.add_tendon(name=f"chamber{j}")
        for name, kind in names:
            coef = {"slide": 1.0, "x": r * math.sin(psi), "y": -r * math.cos(psi)}[kind]
            if abs(coef) > 1e-15:
                tendon.wrap_joint(name, coef)
        area, creep = module.chamber_area_m2[j - 1], module.creep_fraction
        _chamber_actuator(spec, f"chamber{j}", area * (1.0 - creep), module.pressure_timeconst_s)
    if module.creep_fraction != 0:  # after the three chambers: actuators 0-2 stay the chambers' fast part
        for j in range(1, 4):
            area = module.chamber_area_m2[j - 1] * module.creep_fraction
            _chamber_actuator(spec, f"chamber{j}_creep", area, module.creep_time_s, tendon=f"chamber{j}")
    return spec


def _chamber_actuator(spec: mujoco.MjSpec, name: str, area_m2: float, timeconst_s: float | None, *,
                      tendon: str | None = None) -> None:
    """A force on a chamber's tendon, ``area_m2`` times its control (the effective pressure) [N], filtered
    with ``timeconst_s`` [s] if given."""
    act = spec.add_actuator(name=name, target=tendon or name, trntype=mujoco.mjtTrn.mjTRN_TENDON)
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.biastype = mujoco.mjtBias.mjBIAS_NONE
    gain = np.zeros(10)
    gain[0] = area_m2
    act.gainprm = gain
    if timeconst_s is not None:
        act.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT
        dyn = np.zeros(10)
        dyn[0] = timeconst_s
        act.dynprm = dyn


class ModuleModel:
    """A compiled module and its replay of recordings (module docstring)."""

    def __init__(self, module: ModuleParams, *, n_bodies: int = 5, timestep_s: float = 0.005) -> None:
        self.module = module
        self.model = build_module_spec(module, n_bodies=n_bodies, timestep_s=timestep_s).compile()
        self.data = mujoco.MjData(self.model)
        self._tip = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self._load = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "load")
        self._fixture = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "fixture")

    def replay(self, time_s: Array, pressures_pa: Array, force_n: Array | None = None,
               moment_nm: Array | None = None, *, settle_s: float = 0.5,
               loads_frame: str = "base") -> tuple[Array, Array]:
        """Tip points (T, 3) [m] and fixture orientations (T, 3, 3) in the base frame at the sample times.

        pressures_pa (T, 3) gauge [Pa]; force_n, moment_nm (T, 3) [N, N m] at site ``load``, in the base
        frame (``loads_frame="base"``) or in the fixture's own frame, turning with it (``"fixture"``: a
        follower load); sample i's inputs act from sample i - 1 to i. The module first rests settle_s at
        the first sample's inputs.
        """
        if loads_frame not in ("base", "fixture"):
            raise ValueError(f"loads_frame must be 'base' or 'fixture', got {loads_frame!r}")
        follower = loads_frame == "fixture"
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        u = self.module.effective_pressure(pressures_pa)
        u = np.tile(u, (1, m.nu // u.shape[1]))  # the chambers' fast part, then their creep (if any)
        T = time_s.shape[0]
        tips = np.empty((T, 3))
        rots = np.empty((T, 3, 3))
        dt = m.opt.timestep
        steps = np.maximum(1, np.round(np.diff(time_s) / dt).astype(int))
        body = self._fixture

        def apply(i: int) -> None:
            d.ctrl[:] = u[i]
            if force_n is not None:
                f = force_n[i]
                moment = 0.0 if moment_nm is None else moment_nm[i]
                if follower:  # fixture frame -> base frame, with the fixture's current orientation
                    turn = d.xmat[body].reshape(3, 3)
                    f = turn @ f
                    if moment_nm is not None:
                        moment = turn @ moment_nm[i]
                lever = d.site_xpos[self._load] - d.xipos[body]
                d.xfrc_applied[body, :3] = f
                d.xfrc_applied[body, 3:] = np.cross(lever, f) + moment

        mujoco.mj_forward(m, d)
        apply(0)
        mujoco.mj_step(m, d, nstep=max(1, round(settle_s / dt)))
        for i in range(T):
            if i > 0:  # the inputs of sample i act over the interval that ends at sample i
                apply(i)  # (the force's lever is taken at the start of the interval)
                mujoco.mj_step(m, d, nstep=int(steps[i - 1]))
            mujoco.mj_kinematics(m, d)
            tips[i] = d.site_xpos[self._tip]
            rots[i] = d.xmat[body].reshape(3, 3)
        if not np.all(np.isfinite(tips)) or d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
            raise ValueError("module replay diverged (non-finite state): parameters out of range")
        return tips, rots
