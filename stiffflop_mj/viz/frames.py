"""RGB frames of a MuJoCo model and the files they go to: MP4 video (streamed) and PNG snapshots.

No side effects on import; the caller chooses the GL backend (e.g. ``MUJOCO_GL=egl``).

* ``iter_frames(model, source, ...)`` / ``render_frames(...)``: RGB frames (H, W, 3) uint8 of a model,
  from an iterable of ``MjData`` states (a generator may step the physics between yields) or from a
  callback ``frame_index -> MjData | None``. Several cameras (``"overview,tip"``) are tiled side by side;
  ``Marker`` spheres can be drawn into every frame.
* ``write_video(frames, path, fps)`` (MP4, H.264, streamed: frames are not kept) and ``write_png``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Frame",
    "Marker",
    "Source",
    "check_cameras",
    "check_frame_size",
    "iter_frames",
    "render_frames",
    "write_png",
    "write_video",
]

Frame = NDArray[np.uint8]
Source = Iterable[mujoco.MjData] | Callable[[int], "mujoco.MjData | None"]


def check_cameras(model: mujoco.MjModel, camera: str | Sequence[str]) -> list[str]:
    """Camera names of ``camera`` (a name, comma-separated names or a sequence), each one the model has."""
    names = [c.strip() for c in camera.split(",")] if isinstance(camera, str) else [str(c) for c in camera]
    if not names or any(not n for n in names):
        raise ValueError(f"camera: expected camera names, got {camera!r}")
    known = [model.camera(i).name for i in range(model.ncam)]
    for name in names:
        if name not in known:
            raise ValueError(f"camera: no camera named {name!r}; the model has {known}")
    return names


def check_frame_size(model: mujoco.MjModel, width: int, height: int) -> tuple[int, int]:
    """(width, height) [px] as integers >= 8 that fit the model's offscreen buffer; ValueError otherwise."""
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
    cams = check_cameras(model, camera)
    w, h = check_frame_size(model, width, height)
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

