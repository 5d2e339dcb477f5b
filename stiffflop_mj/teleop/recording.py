"""A session recorded as a demonstration, and a recording played back as tip input.

``session_demonstration`` turns a ``SessionLog`` into a ``Demonstration`` (t, x, y, z of the tip in the
task frame, in meters, plus metadata), which ``transfer.write_demo_csv`` writes and
``stiffflop experiment --demo`` reads. ``ReplayInput`` plays such a file back, marks included.
``session_record`` is the rest of the session beside it, per recorded row (``write_session_json``, the
file ``session_json_path`` names next to the CSV): the applied commands, how the session ended, the
body's distance to the sphere and the arm-organ contact forces.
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

__all__ = ["MARKS_KEY", "ReplayInput", "recording_step", "session_demonstration", "session_json_path",
           "session_record", "write_session_json"]

MARKS_KEY = "teleop_marks_t"  # metadata key of a recorded session: the times [s] of the marks (JSON list)


def session_demonstration(log: SessionLog, *, every: int = 1, extra: dict[str, str] | None = None) -> Demonstration:
    """The session as a demonstration: tip positions (every ``every``-th step, the last one always) at
    the soft arm's scale (no demonstrator length: the positions are already in the task frame), with
    metadata: source, input, the arm length, the port, the sphere, the marked via-points and their times
    (``teleop_marks_t``, which ``ReplayInput`` replays; null for via-points preset before the session)."""
    idx = _rows(log, every)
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


def recording_step(log: SessionLog, every: int, min_rows: int) -> int:
    """The largest step <= ``every`` whose recorded rows (every step-th, the last one always) number at least
    ``min_rows`` (1 if the session is shorter than that)."""
    step = every
    while step > 1 and len(_rows(log, step)) < min_rows:
        step -= 1
    return step


def _rows(log: SessionLog, every: int) -> np.ndarray:
    """The recorded steps: every ``every``-th, the last one always."""
    if not isinstance(every, int) or every < 1:
        raise ValueError(f"every: must be an integer >= 1, got {every!r}")
    idx = np.arange(0, log.n_steps, every)
    return idx if idx[-1] == log.n_steps - 1 else np.append(idx, log.n_steps - 1)


def _json_ready(value: Any) -> Any:
    """``value`` with non-finite floats as None (JSON has no inf / nan)."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def session_record(log: SessionLog, *, every: int = 1) -> dict[str, Any]:
    """The session beside its demonstration CSV (JSON-ready), per recorded row (the CSV's rows): t_s,
    body_sphere_distance_m (null without a sphere; 1 um), organ_force_n {organ: [N]} (0.1 mN); and
    commands [[t_s, action, sequence number]], ended_by, via_points_m, summary."""
    idx = _rows(log, every)
    dist = log.body_sphere_distance_m[idx]
    return {
        "source": "stiffflop teleop",
        "input": log.input_name or "unknown",
        "ended_by": log.ended_by,
        "t_s": np.round(log.t_s[idx], 9).tolist(),
        "body_sphere_distance_m": np.round(dist, 6).tolist() if np.all(np.isfinite(dist)) else None,
        "organ_force_n": {n: np.round(log.organ_force_n[idx, k], 4).tolist() for k, n in enumerate(log.organ_names)},
        "commands": [[round(t, 9), a, seq] for t, a, seq in log.commands],
        "via_points_m": np.round(log.via_points_m, 9).tolist(),
        "summary": _json_ready(log.summary()),
    }


def session_json_path(csv_path: str | Path) -> Path:
    """Where ``write_session_json`` puts the session beside the CSV ``csv_path``: NAME.session.json."""
    path = Path(csv_path)
    return path.with_name(path.stem + ".session.json")


def write_session_json(log: SessionLog, csv_path: str | Path, *, every: int = 1) -> Path:
    """Write ``session_record`` next to the session's CSV (``session_json_path``); returns its path."""
    out = session_json_path(csv_path)
    out.write_text(json.dumps(session_record(log, every=every), indent=1) + "\n")
    return out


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
