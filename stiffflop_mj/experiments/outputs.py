"""Files of an experiment: the output folder's checks, JSON, returns.csv, arrays.npz, figures and video.

Layout under the output folder::

    config.json      everything needed to rerun (settings, seeds, task, package and MuJoCo versions)
    demo.csv         the demonstration used
    returns.csv      run, iteration, return (iteration 0 = the retargeted initial policy)
    arrays.npz       mask, demonstration, initial and final motions, snapshots (allow_pickle=False)
    summary.json     the figures of the experiment
    runs/run_XXX/    per-run checkpoint (checkpoint.npz) and result (result.npz)
    *.png, video.mp4 figures and the best final policy
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.experiments.results import RunSet
from stiffflop_mj.experiments.settings import ExperimentSettings
from stiffflop_mj.transfer.backends import Backend
from stiffflop_mj.transfer.objectives import Evaluation
from stiffflop_mj.transfer.refinement import Planner, Prepared
from stiffflop_mj.transfer.task import Task

__all__ = ["check_out", "check_writable", "open_out", "write_json", "write_outputs", "write_video"]

_OUT_ACTIONS = ("new", "resume", "replace")


def write_json(path: Path, data: Any) -> None:
    """``data`` as indented JSON, written atomically (numpy arrays and scalars as lists and numbers)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.integer | np.floating):
        return x.item()
    raise TypeError(type(x).__name__)


def check_writable(out: Path, option: str = "--out") -> None:
    """Refuse an output folder that is a file or lies where nothing can be written (ValueError)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{option} {out}: exists and is not a folder")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option} {out}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {out}: cannot write in {parent}")


def _differences(old: dict[str, Any], new: dict[str, Any], keys: tuple[str, ...]) -> list[str]:
    return [k for k in keys if old.get(k) != new.get(k)]


def check_out(out: Path, config: dict[str, Any], keys: tuple[str, ...], *, resume: bool, overwrite: bool) -> str:
    """What to do with the output folder, without touching it: "new" (absent or empty), "resume" (the same
    experiment, ``resume``) or "replace" (``overwrite``). Refuses (ValueError) a folder that holds another
    experiment or anything else unless ``overwrite``, and ``resume`` of another configuration."""
    check_writable(out)
    if not out.exists() or not any(out.iterdir()):
        return "new"
    cfg_path = out / "config.json"
    damaged = None
    try:
        old = json.loads(cfg_path.read_text()) if cfg_path.is_file() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        old, damaged = None, f"{type(err).__name__}: {err}"
    if not isinstance(old, dict):
        if overwrite:
            return "replace"
        if damaged is not None or cfg_path.is_file():
            raise ValueError(f"--out {out}: its config.json is damaged ({damaged or 'not a JSON object'}); "
                             "--overwrite to start the experiment over, or another --out")  # fmt: skip
        raise ValueError(f"--out {out}: the folder is not empty and holds no experiment; give another --out, or "
                         "--overwrite to delete what it holds")  # fmt: skip
    diff = _differences(old, config, keys)
    if resume and not diff:
        return "resume"
    if resume and not overwrite:
        raise ValueError(f"--resume: {out} holds a different experiment (differs in {', '.join(diff)}); "
                         "use another --out or --overwrite")  # fmt: skip
    if overwrite:
        return "replace"
    what = "this experiment" if not diff else f"a different experiment (differs in {', '.join(diff)})"
    raise ValueError(f"--out {out}: already holds {what}; use --resume to continue it, another --out or "
                     "--overwrite")  # fmt: skip


def open_out(out: Path, action: str) -> None:
    """Create the output folder, emptying it first for "replace"."""
    if action not in _OUT_ACTIONS:
        raise ValueError(f"action: one of {', '.join(_OUT_ACTIONS)}, got {action!r}")
    if action == "replace" and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def _write_arrays(path: Path, prepared: Prepared, initial: Evaluation, q_init: np.ndarray, body_init: np.ndarray,
                  runs: RunSet) -> None:  # fmt: skip
    records = runs.records
    arrays: dict[str, Any] = {
        "times_s": prepared.times_s,
        "mask": prepared.mask,
        "demo_path": prepared.demo_path_m,
        "demo_rewards": prepared.demo_rewards,
        "initial_q": q_init,
        "initial_body": body_init,
        "initial_rewards": initial.rewards,
        "runs": np.array(sorted(records), dtype=int),
    }
    if records:
        recs = [records[i] for i in sorted(records)]
        for key in ("returns", "final_q", "final_body", "final_theta", "snapshot_iters", "snapshot_rewards"):
            arrays[key] = np.stack([getattr(r, key) for r in recs])
        arrays["final_rewards"] = np.stack([r.final.rewards for r in recs])
    np.savez_compressed(path, **arrays)


def write_outputs(settings: ExperimentSettings, task: Task, prepared: Prepared, initial: Evaluation,
                  q_init: np.ndarray, body_init: np.ndarray, runs: RunSet, out: Path, *,
                  backend: Backend, planner: Planner | None = None,
                  tip_command: np.ndarray | None = None) -> list[str]:  # fmt: skip
    """returns.csv, arrays.npz, figures and the video; returns the written figure names. ``planner``
    (mid-point control) turns the policy's motion into q(t) for the video, as ``backend`` commands it."""
    with open(out / "returns.csv", "w") as f:
        f.write("run,iteration,return\n")
        for i, rec in runs.records.items():
            for it, r in enumerate(rec.returns):
                f.write(f"{i},{it},{float(r)!r}\n")
    _write_arrays(out / "arrays.npz", prepared, initial, q_init, body_init, runs)
    from stiffflop_mj.viz import plots

    rconf = settings.refinement()
    point_index = -1 if rconf.point_s is None else int(round(rconf.point_s * rconf.n_per_link))
    figures = plots.experiment_figures(task, prepared, initial, q_init, body_init, runs.records, out,
                                       point_index=point_index, tip_command=tip_command)  # fmt: skip
    if settings.video and runs.records:
        best = max(runs.records.values(), key=lambda r: r.final_return)
        try:
            q_best = best.final_q if planner is None else planner.plan(best.final_q)
            # what the arm was commanded: the physics arm holds only what its chambers can
            write_video(settings, task, backend.project(q_best), out / "video.mp4", tip_command)
            figures.append("video.mp4")
        except Exception as err:  # noqa: BLE001 - a missing GL backend must not lose the results
            print(f"warning: video not written ({err})", file=sys.stderr)
    return figures


def write_video(settings: ExperimentSettings, task: Task, q: np.ndarray, path: Path,
                tip_command: np.ndarray | None = None) -> None:  # fmt: skip
    """The video of a motion q (T, 3K) [m] with the task drawn in: via-points, irrelevant candidates, the
    sphere and (mid-point experiment) the surgeon's cut path at the tip; in the scene the experiment ran in
    (its organs, the base at the cannula's inner mouth), else in the empty cavity."""
    from stiffflop_mj.physics.arm_model import ArmParams
    from stiffflop_mj.viz.render import render_trajectory, task_markers

    params = ArmParams(n_segments=settings.n_links, rest_length_m=settings.rest_length_m)
    scene = settings.scene_params(task)
    insertion = None if scene is None else 0.5 * scene.trocar_length_m
    render_trajectory(q, params, path, fps=25, duration_s=task.duration_s, camera="overview", width=480,
                      height=360, markers=task_markers(task, path_m=tip_command), scene_params=scene,
                      insertion_m=insertion)  # fmt: skip
