"""Headless rendering of the surgical scene: frames, MP4/PNG files, trajectory videos, ``stiffflop render``.

Library (no side effects on import; the caller chooses the GL backend, e.g. ``MUJOCO_GL=egl``):

* ``iter_frames(model, source, ...)`` / ``render_frames(...)``: RGB frames (H, W, 3) uint8 of a model,
  from an iterable of ``MjData`` states (a generator may step the physics between yields) or from a
  callback ``frame_index -> MjData | None``. Several cameras (``"overview,tip"``) are tiled side by side.
* ``write_video(frames, path, fps)`` (MP4, H.264, streamed: frames are not kept) and ``write_png``.
* ``render_trajectory(q_traj, params, out_path, ...)``: a video of a sequence of internal variables
  q (T, 3K) [m, arm base frame] on the arm inside the scene. ``mode="kinematic"`` (default) places the
  chain on the analytic constant-curvature shape of each q (each segment's bend Theta and elongation dL
  spread uniformly over its hinges and slides; no dynamics, the organs stay at rest); ``mode="physics"`` drives the
  simulated arm there with the ``ShapeController`` (feedforward + feedback, gravity, contacts, the
  pulsating organ), so the video shows what the physics does with the trajectory.
* ``clip_states(...)``: the default demonstration clip (insertion through the trocar, bending over the
  liver, touching the pulsating balloon, jamming, release), as a generator of states at the frame times.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import math
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.scene import PulsatingOrgan, SceneParams, build_scene_spec

if TYPE_CHECKING:
    from stiffflop_mj.transfer.task import Task

__all__ = [
    "EMPTY_CAVITY",
    "ClipEvent",
    "Marker",
    "add_arguments",
    "clip_states",
    "default_insertion_m",
    "iter_frames",
    "render_frames",
    "render_trajectory",
    "run",
    "task_markers",
    "write_png",
    "write_video",
]

Frame = NDArray[np.uint8]

EMPTY_CAVITY = SceneParams(organs=(), pulsating=None)  # the scene without organs (trajectory videos)
Source = Iterable[mujoco.MjData] | Callable[[int], "mujoco.MjData | None"]


# --------------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------------
def _cameras(model: mujoco.MjModel, camera: str | Sequence[str]) -> list[str]:
    names = [c.strip() for c in camera.split(",")] if isinstance(camera, str) else [str(c) for c in camera]
    if not names or any(not n for n in names):
        raise ValueError(f"camera: expected camera names, got {camera!r}")
    known = [model.camera(i).name for i in range(model.ncam)]
    for name in names:
        if name not in known:
            raise ValueError(f"camera: no camera named {name!r}; the model has {known}")
    return names


def _check_size(model: mujoco.MjModel, width: int, height: int) -> tuple[int, int]:
    if isinstance(width, bool) or isinstance(height, bool) or int(width) != width or int(height) != height:
        raise ValueError(f"width/height: expected integers, got {width!r}, {height!r}")
    w, h = int(width), int(height)
    if w < 8 or h < 8:
        raise ValueError(f"width/height: must be >= 8 pixels, got {w}x{h}")
    ow, oh = int(model.vis.global_.offwidth), int(model.vis.global_.offheight)
    if w > ow or h > oh:
        raise ValueError(f"width/height: {w}x{h} exceeds the model's offscreen buffer {ow}x{oh} "
                         "(visual/global offwidth/offheight)")
    return w, h


def _states(source: Source, max_frames: int | None) -> Iterator[mujoco.MjData]:
    if callable(source):
        i = 0
        while max_frames is None or i < max_frames:
            data = source(i)
            if data is None:
                return
            yield data
            i += 1
    else:
        for i, data in enumerate(source):
            if max_frames is not None and i >= max_frames:
                return
            yield data


@dataclass(frozen=True)
class Marker:
    """A sphere drawn into every frame (not part of the physics): position (3,) [m] in the arm base frame
    (``render_trajectory``) or the world (``iter_frames``), radius [m], RGBA color."""

    position_m: tuple[float, float, float]
    radius_m: float
    rgba: tuple[float, float, float, float] = (0.1, 0.8, 0.2, 1.0)

    def __post_init__(self) -> None:
        pos = tuple(float(x) for x in np.asarray(self.position_m, dtype=float).reshape(-1))
        if len(pos) != 3 or not all(math.isfinite(x) for x in pos):
            raise ValueError(f"Marker.position_m: expected 3 finite coordinates, got {self.position_m!r}")
        try:
            radius = float(self.radius_m)
        except (TypeError, ValueError) as err:
            raise ValueError(f"Marker.radius_m: must be a number > 0, got {self.radius_m!r}") from err
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"Marker.radius_m: must be > 0, got {self.radius_m!r}")
        object.__setattr__(self, "radius_m", radius)
        rgba = tuple(float(x) for x in np.asarray(self.rgba, dtype=float).reshape(-1))
        if len(rgba) != 4 or not all(0.0 <= x <= 1.0 for x in rgba):
            raise ValueError(f"Marker.rgba: expected 4 values in [0, 1], got {self.rgba!r}")
        object.__setattr__(self, "rgba", rgba)
        object.__setattr__(self, "position_m", pos)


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


def _add_markers(scene: mujoco.MjvScene, markers: Sequence[Marker], origin: NDArray, rot: NDArray) -> None:
    for m in markers:
        if scene.ngeom >= scene.maxgeom:
            return
        pos = origin + rot @ np.asarray(m.position_m)
        mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([m.radius_m, 0, 0]),
                            pos, np.eye(3).reshape(-1), np.asarray(m.rgba, dtype=np.float32))
        scene.ngeom += 1


def iter_frames(
    model: mujoco.MjModel,
    source: Source,
    *,
    camera: str | Sequence[str] = "overview",
    width: int = 640,
    height: int = 480,
    max_frames: int | None = None,
    scene_option: mujoco.MjvOption | None = None,
    markers: Sequence[Marker] = (),
    marker_frame: str | None = None,
) -> Iterator[Frame]:
    """Yield one RGB frame (height, n_cameras * width, 3) uint8 per state of ``source``.

    ``source``: an iterable of ``MjData`` (rendered as they come; positions must be current, e.g. after
    ``mj_step``/``mj_forward``) or a callback ``f(i) -> MjData | None`` called with i = 0, 1, ... until it
    returns None or ``max_frames`` frames were made. ``camera``: a name or comma-separated names.
    ``markers`` are drawn in the world, or in the frame of site ``marker_frame`` (e.g. the arm's "base").
    """
    site = None if marker_frame is None else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, marker_frame)
    if site is not None and site < 0:
        raise ValueError(f"marker_frame: no site named {marker_frame!r} in the model")
    cams = _cameras(model, camera)
    w, h = _check_size(model, width, height)
    if max_frames is not None and (int(max_frames) != max_frames or max_frames < 0):
        raise ValueError(f"max_frames: expected an integer >= 0 or None, got {max_frames!r}")
    renderer = mujoco.Renderer(model, height=h, width=w)
    try:
        for data in _states(source, max_frames):
            tiles = []
            for cam in cams:
                if scene_option is None:
                    renderer.update_scene(data, camera=cam)
                else:
                    renderer.update_scene(data, camera=cam, scene_option=scene_option)
                if markers:
                    if site is None:
                        origin, rot = np.zeros(3), np.eye(3)
                    else:
                        origin, rot = data.site_xpos[site], data.site_xmat[site].reshape(3, 3)
                    _add_markers(renderer.scene, markers, origin, rot)
                tiles.append(renderer.render())
            yield tiles[0] if len(tiles) == 1 else np.concatenate(tiles, axis=1)
    finally:
        renderer.close()


def render_frames(model: mujoco.MjModel, source: Source, **options: Any) -> list[Frame]:
    """All frames of ``iter_frames(model, source, **options)`` as a list (mind the memory for long clips)."""
    return list(iter_frames(model, source, **options))


def write_video(frames: Iterable[Frame], path: str | Path, fps: float, *, quality: float = 7.0) -> int:
    """Encode RGB frames (H, W, 3) uint8 to an H.264 MP4 at ``fps``, streaming; returns the frame count.

    H and W must be even (yuv420p). The parent directory is created.
    """
    import imageio.v2 as imageio

    out = Path(path)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"path: expected a .mp4 file, got {str(path)!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: must be > 0, got {fps!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    count = 0
    try:
        for frame in frames:
            arr = np.asarray(frame)
            if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
                raise ValueError(f"frames: expected (H, W, 3) uint8 images, got {arr.shape} {arr.dtype}")
            if arr.shape[0] % 2 or arr.shape[1] % 2:
                raise ValueError(f"frames: MP4 needs even width and height, got {arr.shape[1]}x{arr.shape[0]}")
            if writer is None:
                writer = imageio.get_writer(str(out), fps=float(fps), codec="libx264", quality=quality,
                                            macro_block_size=1, pixelformat="yuv420p")
            writer.append_data(arr)
            count += 1
    finally:
        if writer is not None:
            writer.close()
    if count == 0:
        raise ValueError("frames: no frames to write")
    return count


def write_png(frame: Frame, path: str | Path) -> Path:
    """Write one RGB frame to a PNG file (parent directory created); returns the path."""
    import imageio.v2 as imageio

    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"path: expected a .png file, got {str(path)!r}")
    arr = np.asarray(frame)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
        raise ValueError(f"frame: expected an (H, W, 3) uint8 image, got {arr.shape} {arr.dtype}")
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(str(out), arr)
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


def _scene(params: ArmParams, scene_params: SceneParams) -> mujoco.MjModel:
    from stiffflop_mj.physics.scene import _quiet_flex_warning

    with _quiet_flex_warning():
        return build_scene_spec(params, scene_params).compile()


def _hooks(model: mujoco.MjModel, scene_params: SceneParams, seed: int) -> tuple[PulsatingOrgan, ...]:
    if scene_params.pulsating is None:
        return ()
    return (PulsatingOrgan(model, scene_params.pulsating, seed=seed),)


def _check_q_traj(q_traj: ArrayLike, params: ArmParams) -> NDArray[np.float64]:
    q = np.asarray(q_traj, dtype=np.float64)
    K = params.n_segments
    if q.ndim != 2 or q.shape[1] != 3 * K or q.shape[0] < 1:
        raise ValueError(f"q_traj: expected shape (T >= 1, {3 * K}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("q_traj: contains NaN or inf")
    return q


def _resample(q: NDArray[np.float64], n_frames: int) -> NDArray[np.float64]:
    """Linear resampling of (T, D) onto n_frames evenly spaced samples over the same time span."""
    if q.shape[0] == 1 or n_frames == q.shape[0]:
        return q if n_frames == q.shape[0] else np.repeat(q[:1], n_frames, axis=0)
    src = np.linspace(0.0, 1.0, q.shape[0])
    dst = np.linspace(0.0, 1.0, n_frames)
    return np.stack([np.interp(dst, src, q[:, j]) for j in range(q.shape[1])], axis=1)


def _shapes(q: NDArray[np.float64], params: ArmParams) -> NDArray[np.float64]:
    """Shape coordinates (T, K, 3) = (Theta_x, Theta_y [rad], dL [m]) of q (T, 3K): Theta = beta (-sin a, cos a)."""
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.kinematics.link import link_params

    arm = ContinuumArm(n_links=params.n_segments, rest_length_m=params.rest_length_m,
                       max_elongation=params.max_elongation, max_bend_rad=params.max_bend_rad)
    Q = q.reshape(q.shape[0], -1, 3)
    _, alpha, beta = link_params(Q)
    lengths = arm.lengths(q)
    return np.stack([-beta * np.sin(alpha), beta * np.cos(alpha), lengths - params.rest_length_m], axis=-1)


def _place_chain(model: mujoco.MjModel, data: mujoco.MjData, shape: NDArray[np.float64]) -> None:
    """Put the chain on the constant-curvature shape s (K, 3): Theta / N per disk, dL / (N - 1) per slide."""
    from stiffflop_mj.physics.sim import chain_addresses

    hinge_q, slide_q, hinge_v, slide_v = chain_addresses(model)
    N = hinge_q.shape[1]
    data.qpos[hinge_q] = np.broadcast_to(shape[:, None, :2] / N, hinge_q.shape)
    data.qpos[slide_q] = np.broadcast_to(shape[:, 2:3] / (N - 1), slide_q.shape)
    data.qvel[hinge_v] = 0.0
    data.qvel[slide_v] = 0.0
    mujoco.mj_forward(model, data)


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
    n_frames = max(1, round(duration * fps))
    targets = _resample(q, n_frames)
    shapes = _shapes(targets, params)  # also rejects folded links
    model = _scene(params, sp)
    _check_size(model, width, height)
    _cameras(model, camera)
    lo, hi = params.insertion_range_m
    if not lo <= depth <= hi:
        raise ValueError(f"insertion_m: must lie in [{lo:g}, {hi:g}] m, got {depth!r}")

    if mode == "kinematic":
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        data.qpos[model.jnt_qposadr[model.joint("insertion").id]] = depth
        data.ctrl[model.actuator("insertion").id] = depth

        def states() -> Iterator[mujoco.MjData]:
            for j in range(n_frames):
                _place_chain(model, data, shapes[j])
                yield data
    else:
        from stiffflop_mj.physics.control import ShapeController
        from stiffflop_mj.physics.sim import Simulation

        sim = Simulation(model, params=params, seed=seed, hooks=_hooks(model, sp, seed))
        sim.set_insertion(depth)
        sim.data.qpos[model.jnt_qposadr[model.joint("insertion").id]] = depth
        ctrl = ShapeController(sim)
        n_ctrl = max(1, round(0.01 / sim.timestep))
        dt = n_ctrl * sim.timestep

        def states() -> Iterator[mujoco.MjData]:
            _place_chain(model, sim.data, shapes[0])
            for _ in range(round(settle_s / dt)):
                ctrl.track(sim, targets[0], dt)
                sim.step(n_ctrl)
            t0 = sim.time
            frame_dt = 1.0 / fps
            yield sim.data
            for j in range(1, n_frames):
                rate = (targets[j] - targets[j - 1]) / frame_dt
                while sim.time - t0 < j * frame_dt - 1e-9:
                    w = min(1.0, (sim.time - t0 - (j - 1) * frame_dt) / frame_dt)
                    ctrl.track(sim, targets[j - 1] + w * (targets[j] - targets[j - 1]), dt, q_rate=rate)
                    sim.step(n_ctrl)
                yield sim.data

    frames = iter_frames(model, states(), camera=camera, width=width, height=height, markers=markers,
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


def _clip_targets(sim: Any, params: ArmParams, sp: SceneParams, depth: float) -> tuple[NDArray, NDArray]:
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
    from stiffflop_mj.physics.control import ShapeController
    from stiffflop_mj.physics.sim import Simulation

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
    model = _scene(params, sp)
    sim = Simulation(model, params=params, seed=seed, hooks=_hooks(model, sp, seed))
    ctrl = ShapeController(sim)
    depth = default_insertion_m(params, sp)
    q_rest = params.arm.rest_q()
    q_above, q_press = _clip_targets(sim, params, sp, depth)
    log = events if events is not None else []
    n_frames = max(1, round(duration_s * fps))
    n_ctrl = max(1, round(0.01 / sim.timestep))
    dt = n_ctrl * sim.timestep
    K = params.n_segments
    marks = {"insert": 0.0, "bend": 0.25, "press": 0.50, "jam": 0.62, "release": 0.85}
    visuals = np.array([g for g in range(model.ngeom) if model.geom(g).name.endswith("_visual")
                        and model.geom(g).name.startswith("seg")], dtype=np.int64)
    colours = model.geom_rgba[visuals].copy()

    def target(u: float) -> NDArray:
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

    def states() -> Iterator[mujoco.MjData]:
        phase = ""
        frame_dt = 1.0 / fps
        for i in range(n_frames):
            while sim.time < i * frame_dt - 1e-9:
                u = sim.time / duration_s
                now = max((k for k, v in marks.items() if u >= v), key=lambda k: marks[k])
                if now != phase:
                    if now == "jam":
                        for seg in range(1, K + 1):
                            sim.jam(seg)
                        model.geom_rgba[visuals] = _JAMMED_RGBA  # show the stiffened arm in a cooler colour
                    elif now == "release":
                        for seg in range(1, K + 1):
                            sim.unjam(seg)
                        model.geom_rgba[visuals] = colours
                        ctrl.reset()
                    log.append(ClipEvent(sim.time, now))
                    phase = now
                sim.set_insertion(depth * _smooth(u / marks["bend"]))
                if phase != "jam":  # jammed: pressures frozen, the shape is held by the granular jamming
                    ctrl.track(sim, target(u), dt)
                sim.step(n_ctrl)
            yield sim.data

    return model, states()


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/render/stiffflop.mp4"),
                        help="output FILE.mp4 (video) or FILE.png (snapshot); default out/render/stiffflop.mp4")
    parser.add_argument("--camera", default="overview",
                        help="camera name(s), comma-separated to tile: overview, side, tip (default overview)")
    parser.add_argument("--width", type=int, default=640, help="frame width per camera [px] (default 640)")
    parser.add_argument("--height", type=int, default=480, help="frame height [px] (default 480)")
    parser.add_argument("--duration", type=float, default=10.0, help="clip length [s] (default 10)")
    parser.add_argument("--fps", type=float, default=30.0, help="frames per second (default 30)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pulsating organ (default 0)")
    parser.add_argument("--at", type=float, default=None,
                        help="PNG mode: clip time of the snapshot [s] (default 70%% of --duration: jammed on "
                             "the balloon)")
    parser.add_argument("--segments", type=int, default=3, help="number of segments K (default 3)")
    parser.add_argument("--bodies", type=int, default=10, help="rigid bodies per segment N (default 10)")
    parser.add_argument("--gravity", choices=("on", "off"), default="on", help="gravity (default on)")
    parser.add_argument("--trajectory", type=Path, default=None,
                        help="render this (T, 3K) .npy trajectory of internal variables [m, base frame] "
                             "instead of the default clip (MP4 only)")
    parser.add_argument("--mode", choices=("kinematic", "physics"), default="kinematic",
                        help="with --trajectory: set the shapes kinematically or drive the physics")
    parser.add_argument("--with-organs", action="store_true",
                        help="with --trajectory: keep the organs in the cavity (default: empty cavity)")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".png"):
        raise ValueError(f"--out: expected a .mp4 or .png file, got {str(out)!r}")
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration: must be > 0, got {args.duration}")
    if not (math.isfinite(args.fps) and args.fps > 0):
        raise ValueError(f"--fps: must be > 0, got {args.fps}")
    params = ArmParams(n_segments=args.segments, n_bodies=args.bodies, gravity=args.gravity == "on")
    # Without gravity nothing holds the organs on their plates: tether them like connective tissue.
    scene_params = SceneParams() if params.gravity else SceneParams(organ_tether_n_per_m=_ZERO_G_TETHER)
    if args.trajectory is not None:
        if suffix != ".mp4":
            raise ValueError("--trajectory renders a video: give --out FILE.mp4")
        q = np.load(args.trajectory, allow_pickle=False)
        n = render_trajectory(q, params, out, fps=args.fps, camera=args.camera, mode=args.mode,
                              scene_params=scene_params if args.with_organs else EMPTY_CAVITY,
                              width=args.width, height=args.height, seed=args.seed)
        print(f"stiffflop render: wrote {out} ({n} frames, trajectory {args.trajectory}, {args.mode})")
        return 0
    events: list[ClipEvent] = []
    model, states = clip_states(params, scene_params, duration_s=args.duration, fps=args.fps, seed=args.seed,
                                events=events)
    _check_size(model, args.width, args.height)
    _cameras(model, args.camera)
    total = max(1, round(args.duration * args.fps))
    if suffix == ".png":
        at = 0.7 * args.duration if args.at is None else float(args.at)
        if not 0.0 <= at <= args.duration:
            raise ValueError(f"--at: must lie in [0, --duration], got {at}")
        index = min(total - 1, round(at * args.fps))
        last = collections.deque(itertools.islice(states, index + 1), maxlen=1)  # simulate to the snapshot
        if not last:
            raise ValueError("--at: no frame to render")
        frame = render_frames(model, list(last), camera=args.camera, width=args.width, height=args.height)[0]
        write_png(frame, out)
        print(f"stiffflop render: wrote {out} (t = {index / args.fps:.2f} s, camera {args.camera})")
        return 0

    def progress(frames: Iterable[Frame]) -> Iterator[Frame]:
        step = max(1, total // 10)
        for i, frame in enumerate(frames, start=1):
            if i % step == 0 or i == total:
                print(f"\rrendering {i}/{total} frames", end="", file=sys.stderr, flush=True)
            yield frame
        print(file=sys.stderr)

    n = write_video(progress(iter_frames(model, states, camera=args.camera, width=args.width,
                                         height=args.height)), out, args.fps)
    phases = ", ".join(f"{e.what}@{e.time_s:.1f}s" for e in events)
    print(f"stiffflop render: wrote {out} ({n} frames at {args.fps:g} fps, camera {args.camera}; {phases})")
    return 0

