"""The arm in the surgical scene on video: trajectories of internal variables and the default clip.

* ``render_trajectory(q_traj, params, out_path, ...)``: a video of a sequence of internal variables
  q (T, 3K) [m, arm base frame] on the arm inside the scene. ``mode="kinematic"`` (default) places the
  chain on the analytic constant-curvature shape of each q (each segment's bend Theta and elongation dL
  spread uniformly over its hinges and slides; no dynamics, the organs stay at rest); ``mode="physics"``
  drives the simulated arm there with the ``ShapeController`` (feedforward + feedback, gravity, contacts,
  the pulsating organ), so the video shows what the physics does with the trajectory.
* ``clip_states(...)``: the default demonstration clip (insertion through the trocar, bending over the
  liver, touching the pulsating balloon, jamming, release), as a generator of states at the frame times.
* ``task_markers(task)``: a task's via-points and sphere as markers drawn into the frames.

Frames and files: :mod:`stiffflop_mj.viz.frames`. The ``stiffflop render`` command: :mod:`stiffflop_mj.cli.render`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.control import ShapeController, shape_from_q
from stiffflop_mj.physics.scene import SceneParams, load_scene_model, scene_hooks
from stiffflop_mj.physics.sim import Simulation, place_chain
from stiffflop_mj.viz.frames import Marker, check_cameras, check_frame_size, iter_frames, write_video

if TYPE_CHECKING:
    from stiffflop_mj.transfer.task import Task

__all__ = [
    "EMPTY_CAVITY",
    "ClipEvent",
    "clip_scene",
    "clip_states",
    "default_insertion_m",
    "render_trajectory",
    "task_markers",
]

EMPTY_CAVITY = SceneParams(organs=(), pulsating=None)  # the scene without organs (trajectory videos)


def task_markers(task: Task, *, path_m: ArrayLike | None = None) -> list[Marker]:
    """Markers of a task (``task.Task``): relevant via-points (green), irrelevant candidates (grey), the
    proscribed sphere (translucent red) and, optionally, a path (T, 3) as small blue dots (e.g. the
    surgeon's cut at the tip). All in the arm base frame [m]."""
    out = [Marker(tuple(v), 0.005, (0.1, 0.85, 0.2, 1.0)) for v in np.asarray(task.via_points_m).reshape(-1, 3)]
    out += [Marker(tuple(v), 0.005, (0.6, 0.6, 0.6, 1.0)) for v in np.asarray(task.irrelevant_m).reshape(-1, 3)]
    if task.sphere_center_m is not None:
        out.append(Marker(tuple(task.sphere_center_m), float(task.sphere_radius_m), (0.9, 0.15, 0.1, 0.35)))
    if path_m is not None:
        pts = np.asarray(path_m, dtype=float).reshape(-1, 3)
        step = max(1, len(pts) // 40)
        out += [Marker(tuple(p), 0.0015, (0.2, 0.4, 1.0, 1.0)) for p in pts[::step]]
    return out



# --------------------------------------------------------------------------------------------------
# Scene set-up shared by trajectories and the clip
# --------------------------------------------------------------------------------------------------
def default_insertion_m(params: ArmParams, scene_params: SceneParams) -> float:
    """Insertion depth [m] that brings the arm's base just past the inner end of the cannula (+5 mm)."""
    standoff = (params.arm_length_m + 0.5 * scene_params.trocar_length_m
                if scene_params.base_standoff_m is None else scene_params.base_standoff_m)
    depth = standoff + 0.5 * scene_params.trocar_length_m + 0.005
    lo, hi = params.insertion_range_m
    return float(min(max(depth, lo), hi))


def _check_q_traj(q_traj: ArrayLike, params: ArmParams) -> NDArray[np.float64]:
    q = np.asarray(q_traj, dtype=np.float64)
    K = params.n_segments
    if q.ndim != 2 or q.shape[1] != 3 * K or q.shape[0] < 1:
        raise ValueError(f"q_traj: expected shape (T >= 1, {3 * K}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("q_traj: contains NaN or inf")
    arm, L0 = params.arm, params.rest_length_m
    lengths, bends = arm.lengths(q), arm.bends(q)
    lo, hi = 0.5 * L0, 2.0 * (1.0 + params.max_elongation) * L0  # a picture may stretch the limits a little
    ok = np.all((lengths >= lo) & (lengths <= hi) & (bends <= params.max_bend_rad * (1.0 + 1e-6)), axis=-1)
    if not np.all(ok):  # e.g. rows in units of L0 rather than metres, or bent beyond the limit
        bad = np.flatnonzero(~ok)[:5].tolist()
        raise ValueError(f"q_traj: rows {bad} are not shapes of this arm (each link's arc length within "
                         f"[{lo:g}, {hi:g}] m for L0 = {L0:g} m, its bend at most {params.max_bend_rad:.3g} rad; "
                         "q in metres)")
    return q


def _resample(q: NDArray[np.float64], n_frames: int) -> NDArray[np.float64]:
    """Linear resampling of (T, D) onto n_frames evenly spaced samples over the same time span."""
    if q.shape[0] == 1 or n_frames == q.shape[0]:
        return q if n_frames == q.shape[0] else np.repeat(q[:1], n_frames, axis=0)
    src = np.linspace(0.0, 1.0, q.shape[0])
    dst = np.linspace(0.0, 1.0, n_frames)
    return np.stack([np.interp(dst, src, q[:, j]) for j in range(q.shape[1])], axis=1)


def _kinematic_states(model: mujoco.MjModel, depth: float, shapes: NDArray) -> Iterator[mujoco.MjData]:
    """The chain placed on each shape (T, K, 3) in turn, inserted to ``depth`` [m]; no dynamics."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.qpos[model.jnt_qposadr[model.joint("insertion").id]] = depth
    data.ctrl[model.actuator("insertion").id] = depth
    for shape in shapes:
        place_chain(model, data, shape)
        yield data


def _physics_states(
    model: mujoco.MjModel, params: ArmParams, sp: SceneParams, targets: NDArray, *, depth: float, fps: float,
    seed: int, settle_s: float,
) -> Iterator[mujoco.MjData]:
    """The simulated arm settled at targets[0] for ``settle_s``, then tracking the targets (T, 3K) linearly
    interpolated between frames (1 / fps apart) with the shape controller at 100 Hz; one state per frame."""
    sim = Simulation(model, params=params, seed=seed, hooks=scene_hooks(model, sp, seed=seed))
    sim.set_insertion(depth)
    sim.data.qpos[model.jnt_qposadr[model.joint("insertion").id]] = depth
    ctrl = ShapeController(sim)
    n_ctrl = max(1, round(0.01 / sim.timestep))
    dt = n_ctrl * sim.timestep

    def states() -> Iterator[mujoco.MjData]:
        place_chain(model, sim.data, shape_from_q(targets[0], params.rest_length_m))
        for _ in range(round(settle_s / dt)):
            ctrl.track(sim, targets[0], dt)
            sim.step(n_ctrl)
        t0 = sim.time
        frame_dt = 1.0 / fps
        yield sim.data
        for j in range(1, len(targets)):
            rate = (targets[j] - targets[j - 1]) / frame_dt
            while sim.time - t0 < j * frame_dt - 1e-9:
                w = min(1.0, (sim.time - t0 - (j - 1) * frame_dt) / frame_dt)
                ctrl.track(sim, targets[j - 1] + w * (targets[j] - targets[j - 1]), dt, q_rate=rate)
                sim.step(n_ctrl)
            yield sim.data

    return states()


def render_trajectory(
    q_traj: ArrayLike,
    params: ArmParams,
    out_path: str | Path,
    *,
    fps: float = 30.0,
    camera: str | Sequence[str] = "overview",
    duration_s: float | None = None,
    mode: str = "kinematic",
    insertion_m: float | None = None,
    scene_params: SceneParams | None = None,
    width: int = 640,
    height: int = 480,
    seed: int = 0,
    settle_s: float = 0.5,
    markers: Sequence[Marker] = (),
) -> int:
    """Video (MP4) of the arm following internal variables q_traj (T, 3K) [m, base frame]; returns frames.
    ``markers`` (e.g. ``task_markers(task)``) are drawn in the arm base frame.

    The T rows are spread evenly over ``duration_s`` (default: one row per frame, T / fps seconds) and
    linearly interpolated to the frame times. The arm is inserted to ``insertion_m`` (default
    ``default_insertion_m``: base just inside the cavity). ``mode``: ``"kinematic"`` sets the analytic
    shape on the chain at every frame (exact, fast, no contacts); ``"physics"`` settles the arm at q_traj[0]
    for ``settle_s``, then tracks the interpolated q(t) with the ``ShapeController`` at 100 Hz in the full
    scene (gravity, contacts, the seeded pulsating organ if any). ``scene_params=None`` renders in the empty
    cavity (trocar, floor and walls, no organs: ``EMPTY_CAVITY``), so that trajectories defined without the
    organs in mind neither pass through them nor get pushed by them; pass ``SceneParams()`` for the organs.
    """
    if not isinstance(params, ArmParams):
        raise ValueError(f"params: expected ArmParams, got {type(params).__name__}")
    q = _check_q_traj(q_traj, params)
    if mode not in ("kinematic", "physics"):
        raise ValueError(f"mode: expected 'kinematic' or 'physics', got {mode!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: must be > 0, got {fps!r}")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be > 0 or None, got {duration_s!r}")
    sp = EMPTY_CAVITY if scene_params is None else scene_params
    depth = default_insertion_m(params, sp) if insertion_m is None else float(insertion_m)
    duration = q.shape[0] / fps if duration_s is None else float(duration_s)
    targets = _resample(q, max(1, round(duration * fps)))
    shapes = shape_from_q(targets, params.rest_length_m)  # also rejects folded links
    model = load_scene_model(params, sp)
    check_frame_size(model, width, height)
    check_cameras(model, camera)
    lo, hi = params.insertion_range_m
    if not lo <= depth <= hi:
        raise ValueError(f"insertion_m: must lie in [{lo:g}, {hi:g}] m, got {depth!r}")
    if mode == "kinematic":
        states = _kinematic_states(model, depth, shapes)
    else:
        states = _physics_states(model, params, sp, targets, depth=depth, fps=fps, seed=seed, settle_s=settle_s)
    frames = iter_frames(model, states, camera=camera, width=width, height=height, markers=markers,
                         marker_frame="base")  # fmt: skip
    return write_video(frames, out_path, fps)


# --------------------------------------------------------------------------------------------------
# The default clip
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ClipEvent:
    """A phase change of the default clip, at ``time_s`` [s] of the clip."""

    time_s: float
    what: str


_JAMMED_RGBA = np.array([0.45, 0.55, 0.80, 1.0])
_ZERO_G_TETHER = 50.0  # [N/m] organ node tether of the zero-gravity clip


def _smooth(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def _clip_targets(sim: Simulation, params: ArmParams, sp: SceneParams, depth: float) -> tuple[NDArray, NDArray]:
    """IK targets (base frame) above and pressing into the pulsating organ (or the first organ)."""
    from stiffflop_mj.kinematics.ik import IKDidNotConverge, solve_position

    m, d = sim.model, sim.data
    name = sp.pulsating if sp.pulsating is not None else sp.organs[0].name
    organ = sp.organ(name)
    ins = m.jnt_qposadr[m.joint("insertion").id]
    saved = d.qpos.copy()
    d.qpos[ins] = depth
    mujoco.mj_kinematics(m, d)
    base_pos = d.site("base").xpos.copy()
    base_rot = d.site("base").xmat.reshape(3, 3).copy()
    d.qpos[:] = saved
    mujoco.mj_forward(m, d)
    center = np.array([*organ.center_xy_m, sp.plate_thickness_m + organ.radii_m[2] + organ.vertex_radius_m])
    toward = base_pos - center
    toward /= np.linalg.norm(toward)
    # Approach from above the organ's side facing the port (mean of "up" and "towards the base").
    approach = toward + np.array([0.0, 0.0, 1.0])
    approach /= np.linalg.norm(approach)
    surface = center + approach * np.array(organ.radii_m)
    above = surface + 0.025 * approach
    press = surface - 0.006 * approach
    arm = params.arm

    def reach(target: NDArray, q0: NDArray | None) -> NDArray:
        # A short arm may not reach the organ from the default insertion: aim at the nearest reachable
        # point on the way to it (the target pulled towards the base) instead.
        local = base_rot.T @ (target - base_pos)
        for pull in np.linspace(1.0, 0.3, 8):
            try:
                return solve_position(arm, pull * local, q0=q0)
            except IKDidNotConverge:
                continue
        return arm.rest_q()

    q_above = reach(above, None)
    q_press = reach(press, q_above)
    return q_above, q_press


# phase -> start of the phase, as a fraction of the clip's duration
_CLIP_MARKS = {"insert": 0.0, "bend": 0.25, "press": 0.50, "jam": 0.62, "release": 0.85}


def _clip_target(u: float, q_rest: NDArray, q_above: NDArray, q_press: NDArray) -> NDArray:
    """The shape target (3K,) [m] at clip fraction u: rest, bend to above the organ, press, hold, back off."""
    marks = _CLIP_MARKS
    if u < marks["bend"]:
        return q_rest
    if u < marks["press"]:
        w = _smooth((u - marks["bend"]) / (marks["press"] - marks["bend"]))
        return q_rest + w * (q_above - q_rest)
    if u < marks["jam"]:
        w = _smooth((u - marks["press"]) / (marks["jam"] - marks["press"]))
        return q_above + w * (q_press - q_above)
    if u < marks["release"]:
        return q_press
    return q_above


def _enter_phase(sim: Simulation, ctrl: ShapeController, phase: str, visuals: NDArray, colours: NDArray) -> None:
    """Jam every segment (drawn in a cooler colour) on "jam"; unjam and reset the controller on "release"."""
    segments = range(1, sim.params.n_segments + 1)
    if phase == "jam":
        for seg in segments:
            sim.jam(seg)
        sim.model.geom_rgba[visuals] = _JAMMED_RGBA
    elif phase == "release":
        for seg in segments:
            sim.unjam(seg)
        sim.model.geom_rgba[visuals] = colours
        ctrl.reset()


def clip_states(
    params: ArmParams | None = None,
    scene_params: SceneParams | None = None,
    *,
    duration_s: float = 10.0,
    fps: float = 30.0,
    seed: int = 0,
    events: list[ClipEvent] | None = None,
) -> tuple[mujoco.MjModel, Iterator[mujoco.MjData]]:
    """The default clip: (scene model, generator of its states at t = i / fps, i = 0 .. duration*fps - 1).

    Phases (fractions of ``duration_s``): 0-25 % insertion through the trocar with the controller holding
    the arm straight; 25-50 % bending over the liver to above the pulsating balloon (IK target, shape
    controller); 50-62 % pressing into the balloon; 62-85 % all segments jammed (drawn in blue), pressures
    frozen, the balloon pulsating against the stiffened arm; 85-100 % unjam and back off. Phase changes are
    appended to ``events``.
    """
    params = ArmParams() if params is None else params
    sp = SceneParams() if scene_params is None else scene_params
    if not isinstance(params, ArmParams):
        raise ValueError(f"params: expected ArmParams, got {type(params).__name__}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be > 0, got {duration_s!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: must be > 0, got {fps!r}")
    if not sp.organs:
        raise ValueError("scene_params: the clip needs at least one organ")
    model = load_scene_model(params, sp)
    sim = Simulation(model, params=params, seed=seed, hooks=scene_hooks(model, sp, seed=seed))
    ctrl = ShapeController(sim)
    depth = default_insertion_m(params, sp)
    q_rest = params.arm.rest_q()
    q_above, q_press = _clip_targets(sim, params, sp, depth)
    log = events if events is not None else []
    n_ctrl = max(1, round(0.01 / sim.timestep))
    dt = n_ctrl * sim.timestep
    visuals = np.array([g for g in range(model.ngeom) if model.geom(g).name.endswith("_visual")
                        and model.geom(g).name.startswith("seg")], dtype=np.int64)
    colours = model.geom_rgba[visuals].copy()

    def states() -> Iterator[mujoco.MjData]:
        phase = ""
        frame_dt = 1.0 / fps
        for i in range(max(1, round(duration_s * fps))):
            while sim.time < i * frame_dt - 1e-9:
                u = sim.time / duration_s
                now = max((k for k, v in _CLIP_MARKS.items() if u >= v), key=lambda k: _CLIP_MARKS[k])
                if now != phase:
                    _enter_phase(sim, ctrl, now, visuals, colours)
                    log.append(ClipEvent(sim.time, now))
                    phase = now
                sim.set_insertion(depth * _smooth(u / _CLIP_MARKS["bend"]))
                if phase != "jam":  # jammed: pressures frozen, the shape is held by the granular jamming
                    ctrl.track(sim, _clip_target(u, q_rest, q_above, q_press), dt)
                sim.step(n_ctrl)
            yield sim.data

    return model, states()


def clip_scene(params: ArmParams) -> SceneParams:
    """The clip's scene for ``params``: without gravity nothing holds the organs on their plates, so they
    are tethered to their rest positions like connective tissue."""
    return SceneParams() if params.gravity else SceneParams(organ_tether_n_per_m=_ZERO_G_TETHER)
