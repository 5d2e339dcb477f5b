"""Executors of whole runs: in process (one worker), a spawn process pool, or Ray.

Each run is a pure function of its job, so the outcomes do not depend on the executor or the worker count.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import replace
from typing import Any

from stiffflop_mj.experiments.jobs import RunJob, report_to, run_job
from stiffflop_mj.experiments.progress import RunProgress
from stiffflop_mj.experiments.results import RunOutcome

__all__ = ["EXECUTORS", "execute_runs", "watch_parent"]

EXECUTORS = ("local", "ray")


def watch_parent(parent_pid: int, *, poll_s: float = 0.5, exit_fn: Callable[[int], Any] = os._exit) -> None:
    """Block until the process ``parent_pid`` is no longer this process's parent, then ``exit_fn(1)``: a
    killed experiment must not leave workers running on (they would keep writing checkpoints into a
    folder being resumed)."""
    while os.getppid() == parent_pid:
        time.sleep(poll_s)
    exit_fn(1)


def _worker_init(queue: Any, parent_pid: int) -> None:
    # Ctrl-C reaches the whole process group: the parent alone handles it and stops the workers, so that
    # a worker never turns it into one failed job and goes on with the next
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    report_to(queue)
    threading.Thread(target=watch_parent, args=(parent_pid,), daemon=True).start()


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers now (their runs resume from their checkpoints,
    which are replaced atomically)."""
    processes = list(getattr(pool, "_processes", None) or {})
    workers = [pool._processes[pid] for pid in processes]  # type: ignore[attr-defined]
    pool.shutdown(wait=False, cancel_futures=True)
    for w in workers:
        w.terminate()
    for w in workers:
        w.join(timeout=5.0)


def _in_process(jobs: list[RunJob], progress: RunProgress) -> list[RunOutcome]:
    outcomes = []
    report_to(progress)
    try:
        for j in jobs:
            outcomes.append(run_job(j))
            progress.run_done(outcomes[-1])
    finally:
        report_to(None)
    return outcomes


def _pool(jobs: list[RunJob], workers: int, progress: RunProgress) -> list[RunOutcome]:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()  # handed to the workers as they start (no manager process to outlive a kill)
    outcomes = []
    pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init,
                               initargs=(queue, os.getpid()))  # fmt: skip
    try:
        pending: set[Future[RunOutcome]] = {pool.submit(run_job, j) for j in jobs}
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            progress.drain(queue)
            for f in done:
                outcomes.append(f.result())
                progress.run_done(outcomes[-1])
    except BaseException:  # Ctrl-C, SIGTERM (as SystemExit) or a failed job: no worker runs on
        _stop_workers(pool)
        raise
    pool.shutdown(wait=True)
    progress.drain(queue)
    queue.close()
    return outcomes


def _ray(jobs: list[RunJob], workers: int, progress: RunProgress, address: str | None) -> list[RunOutcome]:
    """Whole runs as Ray tasks (one CPU each): ``address`` joins an existing cluster, else a local Ray with
    ``workers`` CPUs is started (and shut down afterwards). Run folders must be on a shared file system for
    checkpoints to survive a node; outcomes travel back in memory."""
    try:
        import ray
    except ImportError as err:
        raise ValueError("executor 'ray' needs Ray: pip install 'stiffflop-mj[distributed]'") from err
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_job)
        pending = [remote.remote(j) for j in jobs]
        outcomes = []
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ref in done:
                outcomes.append(ray.get(ref))
                progress.run_done(outcomes[-1])
        return outcomes
    finally:
        if started:
            ray.shutdown()


def execute_runs(
    jobs: list[RunJob], workers: int, progress: RunProgress, *, executor: str = "local", address: str | None = None
) -> list[RunOutcome]:
    """Run whole runs as work units; the outcomes, sorted by position in ``jobs`` (their ``key``)."""
    if executor not in EXECUTORS:
        raise ValueError(f"--executor: one of {', '.join(EXECUTORS)}, got {executor!r}")
    keyed = [replace(j, key=pos) for pos, j in enumerate(jobs)]
    if executor == "ray":
        outcomes = _ray(keyed, workers, progress, address)
    elif workers == 1 or len(keyed) <= 1:
        outcomes = _in_process(keyed, progress)
    else:
        outcomes = _pool(keyed, workers, progress)
    return sorted(outcomes, key=lambda o: o.key)
