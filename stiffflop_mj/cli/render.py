"""`stiffflop render`: the default clip of the surgical scene (MP4, or a PNG snapshot), or a saved
trajectory of internal variables (MP4)."""

from __future__ import annotations

import argparse
import collections
import itertools
import math
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.viz.frames import (
    check_cameras,
    check_frame_size,
    iter_frames,
    render_frames,
    write_png,
    write_video,
)
from stiffflop_mj.viz.render import EMPTY_CAVITY, ClipEvent, clip_scene, clip_states, render_trajectory

__all__ = ["add_arguments", "load_npy", "run"]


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
                             "instead of the default clip (MP4 only; default: the clip)")
    parser.add_argument("--mode", choices=("kinematic", "physics"), default="kinematic",
                        help="with --trajectory: set the shapes kinematically or drive the physics (default kinematic)")
    parser.add_argument("--with-organs", action="store_true",
                        help="with --trajectory: keep the organs in the cavity (default: empty cavity)")


def load_npy(path: Path, option: str) -> np.ndarray:
    """A numeric array from a .npy file; one-line ValueError naming the option, the file and the problem."""
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError as err:
        raise ValueError(f"{option}: no such file {path}") from err
    except (OSError, ValueError, EOFError) as err:
        raise ValueError(f"{option}: {path} is not a readable .npy array ({str(err).splitlines()[0]})") from err
    if not isinstance(arr, np.ndarray) or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{option}: {path} does not hold a numeric array")
    return arr


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".png"):
        raise ValueError(f"--out: expected a .mp4 or .png file, got {str(out)!r}")
    if out.is_dir():
        raise ValueError(f"--out: {out} is a folder; give a file name")
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration: must be > 0, got {args.duration}")
    if not (math.isfinite(args.fps) and args.fps > 0):
        raise ValueError(f"--fps: must be > 0, got {args.fps}")
    params = ArmParams(n_segments=args.segments, n_bodies=args.bodies, gravity=args.gravity == "on")
    scene_params = clip_scene(params)
    if suffix == ".mp4" and args.at is not None:
        raise ValueError("--at picks the frame of a .png snapshot; a video renders every frame (drop --at)")
    if args.trajectory is not None:
        if suffix != ".mp4":
            raise ValueError("--trajectory renders a video: give --out FILE.mp4")
        q = load_npy(args.trajectory, "--trajectory")
        n = render_trajectory(q, params, out, fps=args.fps, camera=args.camera, mode=args.mode,
                              scene_params=scene_params if args.with_organs else EMPTY_CAVITY,
                              width=args.width, height=args.height, seed=args.seed)
        print(f"stiffflop render: wrote {out} ({n} frames, trajectory {args.trajectory}, {args.mode})")
        return 0
    events: list[ClipEvent] = []
    model, states = clip_states(params, scene_params, duration_s=args.duration, fps=args.fps, seed=args.seed,
                                events=events)
    check_frame_size(model, args.width, args.height)
    check_cameras(model, args.camera)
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

    frames = iter_frames(model, states, camera=args.camera, width=args.width, height=args.height)
    with tqdm(frames, total=total, desc="rendering", unit="frame", file=sys.stderr, leave=False) as bar:
        n = write_video(bar, out, args.fps)
    phases = ", ".join(f"{e.what}@{e.time_s:.1f}s" for e in events)
    print(f"stiffflop render: wrote {out} ({n} frames at {args.fps:g} fps, camera {args.camera}; {phases})")
    return 0

