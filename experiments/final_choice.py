"""Which policy should a run return? Each run's search mean and its best trial, executed again.

Run: .venv/bin/python experiments/final_choice.py OUT_DIR

OUT_DIR is one experiment's (or one variant's) output folder, with its ``runs/run_NNN`` checkpoints and the
``config.json`` that rebuilds the experiment (as ``local_search.py`` reads them). For every run it executes
the search mean after the last trial (``--final mean``, Eq. 3's policy) and the trial with the highest
return (the backends are deterministic: the trial's own return comes back), and prints both with their
via-point distances and whether each succeeds (every via-point within 2 % of the arm length, the body
never on the sphere); ``--final best`` returns the one of the two with the higher return. The last line
counts the successes of each choice over the runs, so a finished experiment tells what the other choice
would have given without running it again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import local_search  # noqa: E402  (experiments/ is not a package)

from stiffflop_mj.transfer.task import Task  # noqa: E402


def compare(checkpoint: Path) -> dict[str, Any]:
    """The search mean and the best trial of one run: their returns, via-point distances [mm], successes."""
    with np.load(checkpoint) as c:
        thetas, returns, mean = c["opt_thetas"], c["opt_returns"], c["opt_mean"]
    best = int(np.argmax(returns))
    mean_eval = local_search._evaluate(mean)
    best_eval = local_search._evaluate(thetas[best])
    if not np.isclose(best_eval[0], returns[best], rtol=0, atol=1e-6):
        raise ValueError(f"{checkpoint}: trial {best} scored {returns[best]:.6f} in the run and {best_eval[0]:.6f} "
                         "now: the experiment is not rebuilt as it ran (another code version?)")  # fmt: skip
    return {"trial": best, "mean": mean_eval, "best": best_eval}


def _line(name: str, r: dict[str, Any]) -> str:
    def part(label: str, ev: tuple[float, np.ndarray, bool]) -> str:
        return f"{label} {ev[0]:.2f}, via {np.round(ev[1], 1).tolist()} mm, {'succeeds' if ev[2] else 'fails'}"

    trial = f"best trial #{r['trial']}"
    return f"{name}: {part('search mean', r['mean'])} | {part(trial, r['best'])}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="an experiment's (or one variant's) output folder")
    args = parser.parse_args(argv)
    try:
        config, label = local_search._config_for(args.out)
        task = Task.from_dict(config["tasks"][label])
        runs = local_search._chosen_runs(args.out, "all", config)
    except (ValueError, KeyError, OSError, json.JSONDecodeError) as exc:
        parser.error(str(exc))
    local_search._init(config, task.to_dict(), label)
    rows = []
    for p in runs:
        try:
            r = compare(p / "checkpoint.npz")
        except ValueError as exc:
            parser.error(str(exc))
        rows.append(r)
        print(_line(p.name, r), flush=True)
    mean_ok = sum(r["mean"][2] for r in rows)
    best_ok = sum(r["best"][2] for r in rows)
    pick = [r["best"] if r["best"][0] > r["mean"][0] else r["mean"] for r in rows]
    print(f"{label} ({config['backend']}, {len(rows)} runs): success with the search mean (--final mean) "
          f"{mean_ok}/{len(rows)}, with the best trial {best_ok}/{len(rows)}, with the higher return of the two "
          f"(--final best) {sum(ev[2] for ev in pick)}/{len(rows)}; mean return "
          f"{np.mean([r['mean'][0] for r in rows]):.2f} -> {np.mean([ev[0] for ev in pick]):.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
