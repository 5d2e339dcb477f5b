"""Per-run checkpoints and results on disk (``runs/run_XXX/checkpoint.npz`` and ``result.npz``).

Each file records which run (index, seed) and which configuration (``config_hash``) it belongs to; a file
that is truncated, is not an npz archive, or belongs to another run or configuration is refused with a
one-line ValueError naming the file and the problem. Arrays are loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.experiments.results import RunRecord
from stiffflop_mj.transfer.refinement import RunState

__all__ = ["RunIdentity", "load_checkpoint", "load_result", "save_checkpoint", "save_result"]

_ID_KEYS = ("id_run", "id_seed", "id_config")


@dataclass(frozen=True)
class RunIdentity:
    """Which run a file belongs to: its index in the experiment, its seed and the configuration's hash."""

    run: int
    seed: int
    config_hash: str

    def arrays(self) -> dict[str, Any]:
        return {"id_run": np.array(self.run), "id_seed": np.array(self.seed), "id_config": np.array(self.config_hash)}


def _save(path: Path, arrays: dict[str, Any]) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _load(path: Path, identity: RunIdentity, what: str) -> dict[str, Any]:
    """Every array of ``path`` after checking it is a complete npz of this run (ValueError otherwise)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ValueError("a single array, not an archive")
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as err:
        reason = "truncated or damaged" if isinstance(err, zipfile.BadZipFile | zlib.error | EOFError) else (
            "not an npz archive")
        raise ValueError(f"{path}: not a readable {what} ({reason}); delete it to redo the run") from None
    missing = [k for k in _ID_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: not a {what} of this experiment (it records no run identity)")
    run, seed, config = int(arrays["id_run"]), int(arrays["id_seed"]), str(arrays["id_config"])
    if config != identity.config_hash:
        raise ValueError(f"{path}: a {what} of another configuration (hash {config[:12]}, this experiment's "
                         f"is {identity.config_hash[:12]})")  # fmt: skip
    if (run, seed) != (identity.run, identity.seed):
        raise ValueError(f"{path}: the {what} of run {run} (seed {seed}), found in the folder of run "
                         f"{identity.run} (seed {identity.seed})")  # fmt: skip
    return arrays


def save_checkpoint(path: Path, identity: RunIdentity, state: RunState, sim_s: float, total_s: float) -> None:
    """A run's resumable state (the optimizer's state dict is arrays, ints and strings) and its seconds."""
    arrays: dict[str, Any] = {f"opt_{k}": np.asarray(v) for k, v in state.optimizer.items()}
    arrays.update(
        returns=np.asarray(state.returns, dtype=float),
        snapshot_iters=np.asarray(state.snapshot_iters, dtype=int),
        snapshot_rewards=np.asarray(state.snapshot_rewards, dtype=float),
        time_s=np.array([sim_s, total_s]),
        **identity.arrays(),
    )
    _save(path, arrays)


def load_checkpoint(path: Path, identity: RunIdentity) -> tuple[RunState, float, float]:
    """(state, simulation seconds, total seconds) of a checkpoint of this run."""
    data = _load(path, identity, "checkpoint")
    try:
        opt = {k[4:]: (v.item() if v.ndim == 0 else v) for k, v in data.items() if k.startswith("opt_")}
        state = RunState(
            optimizer=opt,
            returns=[float(x) for x in data["returns"]],
            snapshot_iters=[int(x) for x in data["snapshot_iters"]],
            snapshot_rewards=[np.asarray(x) for x in data["snapshot_rewards"]],
        )
        sim_s, total_s = (float(x) for x in data["time_s"])
    except (KeyError, ValueError, TypeError) as err:
        raise ValueError(f"{path}: an incomplete checkpoint ({err})") from None
    if not opt:
        raise ValueError(f"{path}: an incomplete checkpoint (no optimizer state)")
    return state, sim_s, total_s


def save_result(path: Path, identity: RunIdentity, record: RunRecord) -> None:
    _save(path, {**record.to_arrays(), **identity.arrays()})


def load_result(path: Path, identity: RunIdentity) -> RunRecord:
    """The finished run's record."""
    data = _load(path, identity, "run result")
    try:
        return RunRecord.from_arrays(identity.run, data)
    except (KeyError, ValueError, TypeError) as err:
        raise ValueError(f"{path}: an incomplete run result (missing {err})") from None
