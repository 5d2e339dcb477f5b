"""One run as a work unit: ``RunJob`` (picklable) and ``run_job``, the pure function of (config, seed) that
any executor runs, checkpointing after every trial so that a resumed run ends where an uninterrupted one
would."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.experiments.checkpoints import RunIdentity, load_checkpoint, load_result, save_checkpoint, save_result
from stiffflop_mj.experiments.points import PointControl, TipControl
from stiffflop_mj.experiments.results import RunOutcome, RunRecord, SceneMeasures
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import ShapeLimits
from stiffflop_mj.transfer.backends import Backend, make_backend
from stiffflop_mj.transfer.refinement import Planner, Prepared, RefinementConfig, RunState, run_refinement
from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = ["CHECKPOINT_INTERVAL_S", "RunJob", "report_to", "run_job", "shared_backend"]

CHECKPOINT_INTERVAL_S = 0.1
_BACKENDS: dict[tuple[Any, ...], Backend] = {}
_REPORT: list[Any] = [None]  # where run_job reports each trial: a queue-like object with put(), or None


def report_to(sink: Any) -> None:
    """Send every trial's (key, trials done, return) to ``sink.put`` in this process (None: nowhere)."""
    _REPORT[0] = sink


def shared_backend(name: str, arm: ContinuumArm, duration_s: float, n_per_link: int, scene: Any = None,
                   smoothing_s: float | None = None) -> Backend:
    """One backend per kind, arm, scene and plan smoothing in a process (the physics one holds a compiled
    model)."""
    key = (name, arm.n_links, arm.rest_length_m, duration_s, n_per_link, scene, smoothing_s)
    if key not in _BACKENDS:
        _BACKENDS[key] = make_backend(name, arm, duration_s=duration_s, n_per_link=n_per_link, scene=scene,
                                      smoothing_s=smoothing_s)
    return _BACKENDS[key]


@dataclass(frozen=True, eq=False)
class RunJob:
    """Run ``index`` (seed ``seed``) of a sub-experiment, with everything it needs and where it writes.
    ``key`` identifies it among the jobs of one ``execute_runs`` call (progress, outcomes)."""

    index: int
    seed: int
    task: Task
    prepared: Prepared
    config: RefinementConfig
    backend_name: str
    run_dir: str
    config_hash: str
    control: PointControl = field(default_factory=TipControl)
    scene: Any = None  # physics.scene.SceneParams: the physics arm runs in the surgical scene
    key: int = 0
    smoothing_s: float | None = None  # the physics planner's smoothing (None: the backend's)

    @property
    def identity(self) -> RunIdentity:
        return RunIdentity(self.index, self.seed, self.config_hash)

    def backend(self) -> Backend:
        """The run's backend (shared within the process)."""
        return shared_backend(self.backend_name, self.prepared.arm, self.task.duration_s, self.config.n_per_link,
                              self.scene, self.smoothing_s)  # fmt: skip

    def planner(self, backend: Backend) -> Planner | None:
        """The planner from the policy's motion to q(t) on ``backend`` (None: the motion is q(t))."""
        return self.control.planner(backend, self.task, self.config)


class _TimedBackend:
    """A backend that accounts its execution time (simulation time, apart from learning time)."""

    def __init__(self, inner: Backend, seconds: float) -> None:
        self.inner, self.name, self.arm, self.smoothing_s = inner, inner.name, inner.arm, inner.smoothing_s
        self.seconds = seconds

    def execute(self, q_traj: ArrayLike) -> Array:
        t = time.perf_counter()
        try:
            return self.inner.execute(q_traj)
        finally:
            self.seconds += time.perf_counter() - t

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits | None:
        return self.inner.limits(q_traj)

    def project(self, q_traj: ArrayLike) -> Array:
        return self.inner.project(q_traj)


def _scene_measures(backend: Any) -> SceneMeasures | None:
    """The scene's measurements of the last executed motion (the final policy's), if the backend has them."""
    if getattr(backend, "scene", None) is None or not backend.last_contact_n:
        return None
    names = tuple(sorted(backend.last_contact_n))
    return SceneMeasures(names, np.array([backend.last_contact_n[k] for k in names]),
                         float(backend.last_trocar_error_m))  # fmt: skip


def _checkpointer(job: RunJob, path: Path, backend: _TimedBackend, t_run: float) -> Callable[[RunState], None]:
    """After every trial: a checkpoint at most every CHECKPOINT_INTERVAL_S (a physics trial takes longer,
    so it loses at most the trial in flight; fast kinematic trials lose < 0.1 s) and a progress report."""
    last_save = [0.0]

    def on_iteration(st: RunState) -> None:
        now = time.perf_counter()
        if now - last_save[0] >= CHECKPOINT_INTERVAL_S or st.iteration > job.config.iterations:
            save_checkpoint(path, job.identity, st, backend.seconds, now - t_run)
            last_save[0] = now
        if _REPORT[0] is not None:
            _REPORT[0].put((job.key, st.iteration, st.returns[-1]))

    return on_iteration


def run_job(job: RunJob) -> RunOutcome:
    """One run with per-trial checkpoints in ``job.run_dir``; a finished run's result.npz is read back."""
    from stiffflop_mj.physics.sim import SimulationDiverged

    run_dir = Path(job.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    result_path, ckpt = run_dir / "result.npz", run_dir / "checkpoint.npz"
    if result_path.exists():
        return RunOutcome(job.key, load_result(result_path, job.identity))
    state, sim_s, total_s = load_checkpoint(ckpt, job.identity) if ckpt.exists() else (None, 0.0, 0.0)
    inner = job.backend()
    backend = _TimedBackend(inner, sim_s)
    t_run = time.perf_counter() - total_s
    try:
        planner = job.planner(backend)
        res = run_refinement(job.prepared, job.task, job.config, job.seed, backend, state=state,
                             on_iteration=_checkpointer(job, ckpt, backend, t_run), planner=planner,
                             finisher=job.control.finisher(planner) if job.config.finish else None)  # fmt: skip
    except SimulationDiverged as err:
        return RunOutcome(job.key, error=str(err))
    timing = np.array([backend.seconds, time.perf_counter() - t_run])
    record = RunRecord.from_result(job.index, res, timing, _scene_measures(inner))
    save_result(result_path, job.identity, record)
    return RunOutcome(job.key, record)
