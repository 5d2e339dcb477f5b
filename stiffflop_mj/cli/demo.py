"""`stiffflop demo`: record a demonstration on the rigid 7-DOF arm and write it to CSV.

The CSV is in the format of ``stiffflop_mj.transfer.demonstration`` (metres, demonstrator frame, with its
``demonstrator_arm_length_m`` header entry); the command prints one line summarizing the recording.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from stiffflop_mj.kinematics import ContinuumArm
from stiffflop_mj.transfer import (
    PathStyle,
    default_task_path,
    load_task,
    record_demonstration,
    summarize,
    write_demo_csv,
)

__all__ = ["add_arguments", "check_output_file", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``stiffflop demo``."""
    parser.add_argument("--task", type=Path, default=default_task_path("tip"),
                        help="task geometry JSON (default: the shipped tasks/tip.json)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated hand's path (default: 0)")
    parser.add_argument("--out", type=Path, required=True,
                        help="CSV file to write (t,x,y,z,qw,qx,qy,qz; required); its folder is created")
    low, high = PathStyle().graze_depth_fraction
    parser.add_argument("--graze-depth", type=float, nargs=2, metavar=("LOW", "HIGH"), default=[low, high],
                        help="how deep the path's closest approach enters the proscribed sphere, as a fraction "
                             "of its radius drawn in [LOW, HIGH]; negative values pass it outside, positive "
                             f"ones enter it, e.g. 0.08 0.20 (default: {low:g} {high:g}, "
                             f"{-100 * high:g}-{-100 * low:g}%% of the radius outside)")  # fmt: skip


def check_output_file(path: Path, option: str = "--out") -> None:
    """Refuse, before any work, an output file path that cannot be written: a folder, or below a file or
    an unwritable folder. ValueError '<option> <path>: <problem>'."""
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; give a file name such as {path / 'demo.csv'}")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ValueError(f"{option} {path}: not writable")


def run(args: argparse.Namespace) -> int:
    """Record a demonstration on the rigid arm, write it to CSV, print a one-line summary."""
    if args.seed < 0:
        raise ValueError(f"--seed: must be >= 0, got {args.seed}")
    check_output_file(args.out)
    task = load_task(args.task)
    style = PathStyle(graze_depth_fraction=(args.graze_depth[0], args.graze_depth[1]))
    arm = ContinuumArm()
    try:
        task.check_reach(arm.reach_m)
    except ValueError as err:
        raise ValueError(f"{args.task}: {err}") from None
    y, _ = arm.forward(arm.rest_q())
    result = record_demonstration(
        task,
        seed=args.seed,
        rest_tip_m=np.asarray(y, dtype=float),
        soft_arm_length_m=arm.length_m,
        style=style,
        task_reference=str(args.task),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_demo_csv(result.demonstration, args.out)
    print(f"demo -> {args.out}: {summarize(result, task)}")
    return 0
