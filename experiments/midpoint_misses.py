"""Where a mid-point run passes its via-points: commanded, planned and executed, before and after the finish.

Run: .venv/bin/python experiments/midpoint_misses.py OUT_DIR

OUT_DIR is a mid-point experiment's output folder (one task), with its ``runs/run_NNN`` checkpoints and
results and the ``config.json`` that rebuilds the experiment (as ``local_search.py`` reads them). For every
run it takes the search mean after the last trial (the policy before the finish, ``--finish``) and the
policy the run returned, and prints for each the closest distance [mm] of each via-point to the policy's
commanded mid-point path, to the mid-point of the plan the planner makes of it (``MidpointPlanner``) and to
the mid-point the backend executed, with the return. A via-point the plan passes far from while the
commanded path passes it farther still is one the search carried beyond what the tip's nullspace and the
chambers give (docs/method_notes.md, the mid-point's finish).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import local_search  # noqa: E402  (experiments/ is not a package)

from stiffflop_mj.transfer.midpoint import KeptPlan  # noqa: E402
from stiffflop_mj.transfer.refinement import evaluate_policy  # noqa: E402
from stiffflop_mj.transfer.task import Task  # noqa: E402

Array = np.ndarray


def misses(theta: Array) -> dict[str, Array | float]:
    """Closest distances [mm] (J,) of the via-points to the commanded, planned and executed mid-point of the
    policy with search parameters theta, and its return (planned and executed once, as the run did)."""
    state = local_search._STATE
    prepared, config = state["prepared"], state["config"]
    policy = prepared.policy0.with_theta(theta)
    kept = KeptPlan(state["planner"])
    ev, commanded, _ = evaluate_policy(prepared, prepared.task, policy, state["backend"], config, planner=kept)
    planned = prepared.arm.point(kept.q, float(config.point_s))
    via = prepared.task.via_points_m

    def closest(path: Array) -> Array:
        return 1e3 * np.linalg.norm(path[:, None, :] - via[None], axis=-1).min(axis=0)

    return {"commanded": closest(commanded), "planned": closest(planned),
            "executed": 1e3 * ev.via_point_distance_m, "return": float(ev.ret)}  # fmt: skip


def _text(label: str, m: dict[str, Array | float]) -> str:
    parts = ", ".join(f"{k} {np.round(m[k], 2).tolist()}" for k in ("commanded", "planned", "executed"))
    return f"{label} return {m['return']:.2f}: {parts} mm"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="a mid-point experiment's output folder")
    args = parser.parse_args(argv)
    try:
        config, label = local_search._config_for(args.out)
        if config["experiment"] != "midpoint":
            raise ValueError(f"{args.out}: a {config['experiment']} experiment; this looks at mid-point runs")
        if config.get("method", "default") != "default" or config.get("init", "adapt") != "adapt":
            raise ValueError(f"{args.out}: made with --method {config.get('method')} --init {config.get('init')}; "
                             "this script rebuilds the default method's experiments only")  # fmt: skip
        task = Task.from_dict(config["tasks"][label])
        runs = [p for p in local_search._chosen_runs(args.out, "all", config) if (p / "result.npz").exists()]
    except (ValueError, KeyError, OSError, json.JSONDecodeError) as exc:
        parser.error(str(exc))
    local_search._init(config, task.to_dict(), label)
    for p in runs:
        with np.load(p / "checkpoint.npz") as c:
            mean = c["opt_mean"]
        with np.load(p / "result.npz") as r:
            final, final_return = r["final_theta"], float(r["final_return"])
        returned = misses(final)
        if not np.isclose(returned["return"], final_return, rtol=0, atol=1e-6):
            parser.error(f"{p}: the returned policy scored {final_return:.6f} in the run and "
                         f"{returned['return']:.6f} now: the experiment is not rebuilt as it ran (another code "
                         "version, or --method / --init this script does not rebuild?)")  # fmt: skip
        print(f"{p.name}: {_text('search mean', misses(mean))} | {_text('returned', returned)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
