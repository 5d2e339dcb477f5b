"""Progress of the runs of an experiment on stderr: a tqdm bar, or one line per finished run."""

from __future__ import annotations

import queue as queue_module
import sys
from typing import Any

import numpy as np
from tqdm import tqdm

from stiffflop_mj.experiments.results import RunOutcome

__all__ = ["RunProgress"]


class RunProgress:
    """Trials done over all runs with the current mean return (``enabled``, on a terminal), else one line
    per finished run (``--no-progress``, or stderr redirected to a file).

    ``put((key, trials done, last return))`` is called after every trial, in process or from a worker's
    queue (``drain``); ``run_done(outcome)`` when a run ends.
    """

    def __init__(self, n_runs: int, trials_per_run: int, *, label: str, enabled: bool = True) -> None:
        self.n_runs, self.per_run, self.label, self.enabled = n_runs, trials_per_run, label, enabled
        self.trials: dict[int, int] = {}
        self.last: dict[int, float] = {}
        self.done = 0
        self.bar: Any = None
        if enabled and sys.stderr.isatty():
            self.bar = tqdm(total=n_runs * trials_per_run, desc=label, unit="trial", file=sys.stderr,
                            dynamic_ncols=True, leave=True)  # fmt: skip

    def put(self, item: tuple[int, int, float]) -> None:
        key, trials, ret = item
        step = trials - self.trials.get(key, 0)
        self.trials[key], self.last[key] = trials, ret
        if self.bar is not None:
            mean = np.mean(list(self.last.values()))
            self.bar.set_postfix(runs=f"{self.done}/{self.n_runs}", mean_return=f"{mean:.2f}", refresh=False)
            self.bar.update(step)

    def drain(self, queue: Any) -> None:
        """Take every pending report off a worker queue."""
        while True:
            try:
                item = queue.get_nowait()
            except queue_module.Empty:
                return
            self.put(item)

    def run_done(self, outcome: RunOutcome) -> None:
        self.done += 1
        if self.bar is None:
            status = "failed" if outcome.failed else "done"
            print(f"[{self.label}] run {outcome.key} {status} ({self.done}/{self.n_runs})", file=sys.stderr)
            return
        self.last.setdefault(outcome.key, float("nan"))
        self.put((outcome.key, self.per_run, self.last[outcome.key]))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
