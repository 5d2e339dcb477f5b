"""Variants of a task with its via-points moved at random, each put through the experiment's own task checks.

Run: .venv/bin/python experiments/moved_tasks.py [--task FILE] [--n 10] [--move-mm 6 12] [--seed 3000] [--out DIR]

Each variant moves every via-point of the task by a distance drawn uniformly in ``--move-mm`` [mm] in a
uniformly drawn direction (numpy ``default_rng(seed + k)`` for draw k); a draw that puts a via-point nearer
the sphere's surface than the via-point rule allows (the body's radius plus the success tolerance,
docs/tasks.md) is drawn again with the next k. Every kept variant is written to ``DIR/mv_K.json`` and
checked as ``stiffflop experiment`` would check it before anything runs: the settings' rules, and for a
mid-point task (one with a ``cut``) the physics arm's reach (``transfer.midpoint.midpoint_reach``, the
experiment's own planner asked to hold the mid-point on each via-point while its mask is active, tip on the
cut, body clear of the sphere). Prints per variant how far each via-point moved, the reach [mm] (mid-point
tasks), and whether the experiment accepts it or why it refuses it; for an accepted mid-point variant also
the adapted start the experiment would choose (``midpoint.displaced_start``: the via-points it is moved
onto, its executed via-point distances and return) beside the start moved onto every via-point and the
paper's ("none"), and the warning the experiment prints where the §5.2 criterion asks a via-point nearer
than that reach (``MidpointControl.warnings``, here against the paper's start on the arm alone). The first
line judges the task itself the same way; the last counts the variants accepted and those warned of.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from stiffflop_mj.experiments.plan import load_demonstration
from stiffflop_mj.experiments.points import MidpointControl
from stiffflop_mj.experiments.settings import ExperimentSettings, build_settings
from stiffflop_mj.transfer.backends import PhysicsBackend
from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.midpoint import REACH_CORRECTIONS, check_midpoint_reach, midpoint_reach, prepare_midpoint
from stiffflop_mj.transfer.objectives import SUCCESS_TOLERANCE, Evaluation
from stiffflop_mj.transfer.refinement import Prepared, RefinementConfig, evaluate_policy
from stiffflop_mj.transfer.task import Task, default_task_path, load_task


def draw(raw: dict, rng: np.random.Generator, move_m: tuple[float, float]) -> np.ndarray:
    """The task's via-points (J, 3) [m], each moved by a uniform distance in ``move_m`` along a uniform direction."""
    out = []
    for v in np.asarray(raw["via_points"], dtype=float):
        d = rng.normal(size=3)
        out.append(v + rng.uniform(*move_m) * d / np.linalg.norm(d))
    return np.array(out)


def start_line(candidates: dict) -> str:
    """The adapted start chosen (the highest return of the candidates) and, beside it, the start moved onto
    every via-point (the first tried, ``midpoint.best_subset``) and the paper's ("none"): their executed
    via-point distances [mm] and returns."""
    best = max(candidates, key=lambda k: candidates[k].ret)
    shown = [best] + [k for k in (next(iter(candidates)), "none") if k != best and k in candidates]

    def part(k: str) -> str:
        ev = candidates[k]
        on = f", {ev.violation_steps} steps on the sphere" if ev.violation_steps else ""
        return f"{k} via {np.round(ev.via_point_distance_m * 1e3, 1).tolist()} mm{on}, return {ev.ret:.2f}"

    parts = [part(k) for k in shown]
    return f", start moved onto {parts[0]} (" + "; ".join(parts[1:]) + ")" if len(parts) > 1 else f", start {parts[0]}"


def paper_start(prep: Prepared, task: Task, backend: PhysicsBackend, config: RefinementConfig,
                control: MidpointControl) -> Evaluation:
    """The paper's start executed on the arm alone: the start candidate "none" where the adapted start's
    search tried it, else evaluated here (a local search over many via-points need not try it)."""
    if "none" in prep.start_candidates:
        return prep.start_candidates["none"]
    paper = prep.paper_start if prep.paper_start is not None else prep
    planner = control.planner(backend, task, config)
    return evaluate_policy(paper, task, paper.policy0, backend, config, planner=planner)[0]


def judge(path: Path, settings: ExperimentSettings, demo: Demonstration) -> tuple[str, bool, bool]:
    """(", reach [...] mm, start ...: accepted[; warning: ...]" or ": refused: why", accepted, warned) for the
    task at ``path``, as ``stiffflop experiment`` checks it (the reach, the start and the warning: mid-point
    tasks only)."""
    line, warnings = "", []
    try:
        build_settings(settings.experiment, task_paths=(str(path),))
        task = load_task(path)
        if task.cut_m is not None:
            arm, config = settings.arm(), settings.refinement()
            backend = PhysicsBackend(arm, duration_s=task.duration_s)
            prep, tip, q_ref = prepare_midpoint(arm, task, demo, config, adapt=True, backend=backend)
            reach = midpoint_reach(prep, tip, q_ref, backend, float(config.point_s or 0.0),
                                   corrections=REACH_CORRECTIONS)
            line += f", reach {np.round(reach.distance_m * 1e3, 1).tolist()} mm"
            check_midpoint_reach(reach, task, arm, "physics")
            line += start_line(prep.start_candidates)
            control = MidpointControl(tip, q_ref, reach.profile_m, reach.distance_m)
            warnings = control.warnings(paper_start(prep, task, backend, config, control), arm.length_m)
    except ValueError as err:
        return f"{line}: refused: {err}", False, False
    return f"{line}: accepted" + "".join(f"; warning: {w}" for w in warnings), True, bool(warnings)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, default=default_task_path("midpoint"), help="task JSON (default midpoint)")
    parser.add_argument("--n", type=int, default=10, help="variants to keep (default 10)")
    parser.add_argument("--move-mm", type=float, nargs=2, default=[6.0, 12.0], metavar=("MIN", "MAX"),
                        help="range of each via-point's move [mm] (default 6 12)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=3000, help="seed of the first draw (default 3000)")
    parser.add_argument("--out", type=Path, default=Path("out/moved_tasks"), help="folder for the variants' JSON")
    args = parser.parse_args(argv)
    low, high = args.move_mm
    if args.n < 1:
        parser.error("--n: must be >= 1")
    if not (np.isfinite(low) and np.isfinite(high) and 0.0 <= low <= high):
        parser.error("--move-mm: expected 0 <= MIN <= MAX millimetres")
    try:
        base = load_task(args.task)
        raw = json.loads(args.task.read_text())
        midpoint = base.cut_m is not None
        settings = build_settings("midpoint" if midpoint else "tip", task_paths=(str(args.task),))
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    arm = settings.arm()
    room = arm.radius_m + SUCCESS_TOLERANCE * arm.length_m
    demo = load_demonstration(settings, settings.demo_task)  # as the experiment records it (master seed 0)
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"{args.task.name} (the task itself)" + judge(args.task, settings, demo)[0], flush=True)
    accepted, warned, k, kept = 0, 0, 0, 0
    while kept < args.n:
        moved = draw(raw, np.random.default_rng(args.seed + k), (low * 1e-3, high * 1e-3))
        k += 1
        if np.min(np.linalg.norm(moved - base.sphere_center_m, axis=1) - base.sphere_radius_m) < room:
            continue
        kept += 1
        path = args.out / f"mv_{k - 1}.json"
        path.write_text(json.dumps(dict(raw, via_points=np.round(moved, 4).tolist()), indent=2))
        line = f"{path.stem}: moved {np.round(np.linalg.norm(moved - base.via_points_m, axis=1) * 1e3, 1).tolist()} mm"
        verdict, ok, warn = judge(path, settings, demo)
        accepted, warned = accepted + ok, warned + warn
        print(line + verdict, flush=True)
    print(f"{accepted} of {kept} variants accepted, {warned} of them with a via-point the §5.2 criterion asks "
          f"nearer than the planner reaches ({k - kept} draws too near the sphere drawn again)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
