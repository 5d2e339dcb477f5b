"""A session recorded as a demonstration, and a recording played back as tip input.

``session_demonstration`` turns a ``SessionLog`` into a ``Demonstration`` (t, x, y, z of the tip in the
task frame, in meters, plus metadata), which ``transfer.write_demo_csv`` writes and
``stiffflop experiment --demo`` reads. ``ReplayInput`` plays such a file back, marks included.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.teleop.inputs import ScriptedInput
from stiffflop_mj.teleop.session import SessionLog
from stiffflop_mj.transfer.demonstration import Demonstration, read_demo_csv

__all__ = ["MARKS_KEY", "ReplayInput", "session_demonstration"]

MARKS_KEY = "teleop_marks_t"  # metadata key of a recorded session: the times [s] of the marks (JSON list)


def session_demonstration(log: SessionLog, *, every: int = 1, extra: dict[str, str] | None = None) -> Demonstration:
    """The session as a demonstration: tip positions (every ``every``-th step, the last one always) at
    the soft arm's scale (no demonstrator length: the positions are already in the task frame), with
    metadata: source, input, the arm length, the port, the sphere, the marked via-points and their times
    (``teleop_marks_t``, which ``ReplayInput`` replays; null for via-points preset before the session)."""
    if not isinstance(every, int) or every < 1:
        raise ValueError(f"every: must be an integer >= 1, got {every!r}")
    idx = np.arange(0, log.n_steps, every)
    if idx[-1] != log.n_steps - 1:
        idx = np.append(idx, log.n_steps - 1)
    p = log.params
    meta = {
        "source": "stiffflop teleop",
        "input": log.input_name or "unknown",
        "soft_arm_length_m": repr(p.n_links * p.rest_length_m),
        "frame": "task frame (port at port_m; arm along +z)",
        "port_m": json.dumps(list(p.port_m)),
        "via_points_m": json.dumps(np.round(log.via_points_m, 9).tolist()),
        MARKS_KEY: json.dumps([None if not math.isfinite(x) else round(float(x), 9) for x in log.marks_t_s]),
    }
    if p.has_sphere:
        meta["sphere"] = json.dumps({"center": list(p.sphere_center_m), "radius": p.sphere_radius_m})  # type: ignore[arg-type]
    meta.update(extra or {})
    return Demonstration(t=log.t_s[idx], positions=log.tip_m[idx], metadata=meta)


def _mark_times(demo: Demonstration) -> list[float]:
    """The live marks [s] of a recording (``teleop_marks_t``; null entries, preset via-points, skipped)."""
    raw = demo.metadata.get(MARKS_KEY)
    if not raw:
        return []
    try:
        values = json.loads(raw)
        if not isinstance(values, list):
            raise TypeError(type(values).__name__)
        marks = [float(x) for x in values if x is not None]
    except (ValueError, TypeError) as err:
        raise ValueError(f"metadata {MARKS_KEY}: expected a JSON list of times, got {raw!r}") from err
    if not all(math.isfinite(x) for x in marks):
        raise ValueError(f"metadata {MARKS_KEY}: times must be finite, got {raw!r}")
    return marks


class ReplayInput(ScriptedInput):
    """A recorded session (a ``Demonstration``, e.g. from ``read_demo_csv``) played back as a script: its
    tip positions [m] at its times (shifted to start at 0), and its marks (metadata ``teleop_marks_t``).

    With ``arm_length_m`` (the session arm's K L0 [m]) the positions are those of
    ``Demonstration.rescaled``: a recording made on another arm (``demonstrator_arm_length_m``) is scaled to
    this one, and one that strays beyond the arm's reach from the task origin is refused. A session
    recorded by ``stiffflop teleop`` carries no demonstrator length and is replayed as recorded.
    """

    def __init__(self, demo: Demonstration, *, arm_length_m: float | None = None, quit_at_end: bool = True) -> None:
        if not isinstance(demo, Demonstration):
            raise ValueError(f"demo: expected a Demonstration, got {type(demo).__name__}")
        marks = _mark_times(demo)
        positions = demo.positions if arm_length_m is None else demo.rescaled(arm_length_m)
        t0 = float(demo.t[0])
        super().__init__(demo.t - t0, positions, mark_times_s=np.asarray(marks) - t0, quit_at_end=quit_at_end)
        self.demo = demo

    @classmethod
    def from_csv(cls, path: str | Path, **options: Any) -> ReplayInput:
        """Read a session (or any demonstration) CSV and replay it; errors name the file."""
        demo = read_demo_csv(path)
        try:
            return cls(demo, **options)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
