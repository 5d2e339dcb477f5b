"""`stiffflop teleop`: drive the soft arm's tip live while the nullspace controller keeps the body in the
trocar, through the marked via-points and out of the proscribed sphere (``stiffflop_mj.teleop``).

    stiffflop teleop --input keyboard --record session.csv     # MuJoCo viewer (needs a display)
    stiffflop teleop --input web --record session.csv          # the console page: open the printed URL
    stiffflop teleop --input studio --http-port 8080            # headless: open http://localhost:8080/
    stiffflop teleop --input replay --replay session.csv        # play a recorded session back

A recorded session is a demonstration CSV (t, x, y, z of the tip in the task frame [m], plus metadata)
that ``stiffflop experiment --demo`` reads.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from stiffflop_mj.cli.experiment import HelpFormatter
from stiffflop_mj.teleop import (
    KeyboardInput,
    ReplayInput,
    SessionLog,
    SessionView,
    TeleopController,
    TeleopParams,
    TipInput,
    default_script,
    physics_check,
    physics_line,
    recording_step,
    run_keyboard,
    run_session,
    run_studio,
    run_web,
    session_demonstration,
    write_session_json,
)
from stiffflop_mj.transfer import Task, default_task_path, load_task, write_demo_csv
from stiffflop_mj.transfer.demonstration import MIN_ROWS
from stiffflop_mj.viz.frames import iter_frames, write_png, write_video

__all__ = ["INPUTS", "MAX_RATE_HZ", "add_arguments", "run"]

MAX_RATE_HZ = 1000.0  # the highest control rate a session accepts [Hz]

INPUTS = ("scripted", "replay", "web", "keyboard", "studio")
INTERACTIVE = ("web", "keyboard", "studio")
SCRIPT_DURATION_S = 5.0
VIDEO_FPS = 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``stiffflop teleop``."""
    parser.description = (
        "Drive the soft arm's tip live while the nullspace controller keeps the body in the trocar,\n"
        "through the marked via-points and out of the proscribed sphere; optionally record the session\n"
        "as a demonstration CSV (for `stiffflop experiment --demo`).\n\n"
        "  stiffflop teleop --input web --record session.csv        # the console page in a browser\n"
        "  stiffflop teleop --input keyboard --record session.csv   # MuJoCo viewer (needs a display)\n"
        "  stiffflop teleop --input studio --http-port 8080          # headless: http://localhost:8080/\n"
        "  stiffflop teleop --input replay --replay session.csv      # play a recorded session back"
    )
    parser.formatter_class = HelpFormatter
    add = parser.add_argument
    add("--input", choices=INPUTS, default="scripted",
        help="tip input: scripted surgeon (headless), replay of a recorded CSV, the console page in a browser "
        "(keys and buttons), keyboard in the MuJoCo viewer (needs a display), MuJoCo Studio web viewer")  # fmt: skip
    add("--replay", type=Path, metavar="CSV", default=None, help="session CSV to replay (--input replay)")
    add("--task", type=Path, default=default_task_path("tip"),
        help="task JSON giving the proscribed sphere (and a 'cut' for the script) (default: the shipped "
             "tasks/tip.json)")  # fmt: skip
    add("--no-sphere", action="store_true", help="ignore the task's proscribed sphere")
    add("--sphere", type=float, nargs=4, metavar=("X", "Y", "Z", "R"), default=None,
        help="proscribed sphere centre and radius [m] (instead of the task's)")  # fmt: skip
    add("--task-via-points", action="store_true",
        help="preset the task's via-points as body via-points (besides the marked ones)")  # fmt: skip
    add("--no-nullspace", action="store_true",
        help="tip and trocar only: no via-point or sphere tasks (for comparison)")  # fmt: skip
    add("--duration", type=float, default=None,
        help=f"session length [s]; unset: {SCRIPT_DURATION_S:g} s scripted, the recording's length for "
        "replay, until quit for the interactive inputs")  # fmt: skip
    add("--rate", type=float, default=100.0, help="control rate [Hz]")
    add("--speed", type=float, default=0.05, help="max tip speed [m/s]")
    add("--step-mm", type=float, default=3.0, help="tip step per key press [mm] (web, keyboard, studio)")
    add("--links", type=int, default=3, help="number of links K")
    add("--record", type=Path, metavar="CSV", default=None, help="write the session as a demonstration CSV")
    add("--record-every", type=int, default=1, metavar="N", help="record every N-th control step")
    add("--video", type=Path, metavar="MP4", default=None, help="render the session to a video (headless)")
    add("--snapshot", type=Path, metavar="PNG", default=None, help="render the final state to a PNG")
    add("--http-port", type=int, default=0,
        help="port of the console page (--input web, on 127.0.0.1) or of the Studio web viewer (--input "
        "studio); 0 = first free port >= 8080")  # fmt: skip
    add("--physics", action="store_true",
        help="after the session, execute its link motion on the MuJoCo arm (shape controller, gravity) "
        "and report the same errors on the physics")  # fmt: skip
    add("--json", action="store_true", help="print the summary as JSON")


def _has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _positive(value: float, option: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{option}: must be a finite number > 0, got {value}")


def _check_output(path: Path | None, option: str) -> None:
    """Refuse an output path that cannot be a file before any work is done."""
    if path is None:
        return
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder, expected a file path")
    parent = next((p for p in path.absolute().parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise ValueError(f"{option} {path}: {parent} is not a folder")


def _check_args(args: argparse.Namespace) -> None:
    """Every option's value, before anything runs."""
    if args.input in INTERACTIVE:
        _positive(args.step_mm, "--step-mm")
    if not 0 <= args.http_port <= 65535:
        raise ValueError(f"--http-port: expected 0..65535, got {args.http_port}")
    if args.input == "replay" and args.replay is None:
        raise ValueError("--input replay needs --replay CSV (a session recorded with --record)")
    if args.duration is not None:
        _positive(args.duration, "--duration")
    _positive(args.rate, "--rate")
    if args.rate > MAX_RATE_HZ:
        raise ValueError(f"--rate: at most {MAX_RATE_HZ:g} Hz, got {args.rate:g}")
    if args.replay is not None and args.input != "replay":
        raise ValueError(f"--replay {args.replay} is read only with --input replay (got --input {args.input})")
    _positive(args.speed, "--speed")
    if args.links < 1:
        raise ValueError(f"--links: must be >= 1, got {args.links}")
    if args.record_every < 1:
        raise ValueError(f"--record-every: must be >= 1, got {args.record_every}")
    if args.sphere is not None:
        if not all(math.isfinite(v) for v in args.sphere) or args.sphere[3] <= 0:
            raise ValueError(f"--sphere: expected a finite centre and a radius > 0, got {args.sphere}")
    for path, option in ((args.record, "--record"), (args.video, "--video"), (args.snapshot, "--snapshot")):
        _check_output(path, option)
    for path, option, suffix in ((args.video, "--video", ".mp4"), (args.snapshot, "--snapshot", ".png")):
        if path is not None and path.suffix.lower() != suffix:  # before the session, not after it
            raise ValueError(f"{option} {path}: expected a {suffix} file")
    if args.input == "keyboard" and not _has_display():
        raise ValueError(
            "--input keyboard opens the MuJoCo viewer and needs a display, but neither DISPLAY nor "
            "WAYLAND_DISPLAY is set. Headless: use --input studio (MuJoCo Studio's web viewer, open the "
            "printed http://localhost:PORT/ in a browser, e.g. through `ssh -L 8080:localhost:8080`), or "
            "--input scripted / --input replay"
        )


def _params(args: argparse.Namespace, task: Task | None) -> TeleopParams:
    overrides: dict[str, Any] = {
        "n_links": args.links, "control_rate_hz": args.rate, "max_tip_speed_m_per_s": args.speed,
    }  # fmt: skip
    if args.no_nullspace:
        overrides.update(use_sphere=False, use_via_points=False)
    if args.sphere is not None:
        x, y, z, r = args.sphere
        return TeleopParams(sphere_center_m=(x, y, z), sphere_radius_m=r, **overrides)
    if task is None or args.no_sphere:
        return TeleopParams(**overrides)
    return TeleopParams.from_task(task, **overrides)


def _source(args: argparse.Namespace, controller: TeleopController, task: Task | None) -> tuple[TipInput, float | None]:
    """The tip input of ``--input`` and the session length [s] (None: until the input quits)."""
    if args.input == "scripted":
        duration = SCRIPT_DURATION_S if args.duration is None else args.duration
        return default_script(controller.tip_m, duration_s=duration, task=task), duration
    if args.input == "replay":
        src = ReplayInput.from_csv(args.replay, arm_length_m=controller.params.arm_length_m)
        return src, (src.duration_s if args.duration is None else args.duration)
    return KeyboardInput(step_m=1e-3 * args.step_mm), args.duration


def _task_points(task: Task | None) -> np.ndarray | None:
    """The task points the surgical scene is laid out around (task frame, m): via-points and cut."""
    if task is None:
        return None
    pts = [np.asarray(task.via_points_m, dtype=float).reshape(-1, 3)]
    if task.cut_m is not None:
        pts.append(np.asarray(task.cut_m, dtype=float).reshape(-1, 3))
    return np.vstack(pts)


def _raise_interrupt(signum: int, frame: Any) -> None:  # noqa: ARG001 - the signal handler signature
    """SIGTERM: end the session like Ctrl-C, once (a second one while it is being written is ignored)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def _session(args: argparse.Namespace, controller: TeleopController, task: Task | None) -> SessionLog:
    source, duration = _source(args, controller, task)
    if args.input not in INTERACTIVE:
        return run_session(controller, source, duration_s=duration, input_name=args.input)
    view = SessionView(controller.params, points_m=_task_points(task))
    if args.input == "web":
        return run_web(controller, source, duration, args.http_port, view,  # type: ignore[arg-type]
                       announce=lambda line: print(line, flush=True))  # fmt: skip
    if args.input == "keyboard":
        return run_keyboard(controller, source, duration, view)  # type: ignore[arg-type]
    return run_studio(controller, source, duration, args.http_port, view)  # type: ignore[arg-type]


def run(args: argparse.Namespace) -> int:
    """Run one session, print its summary, write the requested files. An interactive session ends on
    SIGTERM like on Ctrl-C: the steps so far are kept and written."""
    _check_args(args)
    interactive = args.input in INTERACTIVE and threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_interrupt) if interactive else None
    try:
        return _run(args)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    task = load_task(args.task) if args.task is not None else None
    controller = TeleopController(_params(args, task))
    if args.task_via_points and task is not None:
        for v in task.via_points_m:
            controller.mark(v)
    log = _session(args, controller, task)
    if args.record is not None:  # first: the session is kept even if printing fails (a closed terminal)
        args.record.parent.mkdir(parents=True, exist_ok=True)
        extra = {"task": str(args.task)} if task is not None else {}
        every = recording_step(log, args.record_every, MIN_ROWS)
        if every < args.record_every:  # a demonstration needs its rows: the session is written all the same
            print(f"--record-every {args.record_every} leaves fewer than {MIN_ROWS} of the session's "
                  f"{log.n_steps} steps: recording every {every}")
        write_demo_csv(session_demonstration(log, every=every, extra=extra), args.record)
        side = write_session_json(log, args.record, every=every)
    summary = log.summary()
    check = physics_check(log) if args.physics else None
    if check is not None:
        summary["physics"] = check
    if args.json:
        print(json.dumps(summary, indent=2))
    print(f"teleop ({args.input}): {log.summary_line()}; ended by {log.ended_by}")
    if check is not None:
        print(f"physics (MuJoCo arm, shape controller): {physics_line(check)}")
    if args.record is not None:
        print(f"recorded -> {args.record} (a demonstration: stiffflop experiment NAME --demo {args.record}), "
              f"the session's commands, sphere distances and organ forces -> {side}")
    if args.snapshot is not None:
        _write_snapshot(log, args.snapshot, task)
    if args.video is not None:
        _write_video(log, args.video, task)
    return 0


def _vias_at(log: SessionLog, t: float) -> list[np.ndarray]:
    """The via-points marked by time t [s] (preset ones always)."""
    return [v for v, tm in zip(log.via_points_m, log.marks_t_s, strict=True) if not (math.isfinite(tm) and tm > t)]


def _write_snapshot(log: SessionLog, path: Path, task: Task | None) -> None:
    view = SessionView(log.params, points_m=_task_points(task))
    view.show(log.q[-1], log.target_m[-1], _vias_at(log, math.inf))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(np.concatenate([view.render(), view.render(camera="side")], axis=1), path)
    print(f"snapshot -> {path}")


def _write_video(log: SessionLog, path: Path, task: Task | None) -> None:
    view = SessionView(log.params, points_m=_task_points(task))
    idx = np.unique(np.round(np.arange(0.0, log.t_s[-1] + 1e-9, 1.0 / VIDEO_FPS) / log.params.dt_s).astype(int))
    idx = idx[idx < log.n_steps]

    def states() -> Iterator[mujoco.MjData]:
        for i in idx:
            view.show(log.q[i], log.target_m[i], _vias_at(log, float(log.t_s[i])))
            yield view.data

    path.parent.mkdir(parents=True, exist_ok=True)
    n = write_video(iter_frames(view.model, states(), camera="console,side"), path, VIDEO_FPS)
    print(f"video -> {path} ({n} frames)")
