"""A demonstration: time-stamped end-effector positions (and orientations) read from or written to CSV.

CSV format (what ``stiffflop demo`` writes, and what users bring with ``--demo FILE.csv``)::

    # demonstrator_arm_length_m: 1.0
    # soft_arm_length_m: 0.15
    # task: experiments/tasks/tip.json
    t,x,y,z,qw,qx,qy,qz
    0.0,0.0,0.0,1.0,1.0,0.0,0.0,0.0
    ...

- A header line naming the columns is required; ``t,x,y,z`` must be present (any order; extra columns are
  ignored); the orientation columns ``qw,qx,qy,qz`` are optional but come as a set of four.
- Lines starting with ``#`` are comments; ``# key: value`` comments are kept as metadata.
- Positions are in meters in the demonstrator's frame relative to its task origin, axes parallel to the
  soft arm's base frame. When ``demonstrator_arm_length_m`` is given, readers rescale positions to an arm of
  length L by the ratio L / demonstrator_arm_length_m (``Demonstration.rescaled``); without it the positions
  are taken to be in the soft arm's frame and scale already.
- Time in seconds, strictly increasing; at least ``MIN_ROWS`` rows; every value finite.

Malformed files are refused with a ValueError ``<path>: line <n>: <problem>``.

This module also owns the ``stiffflop demo`` subcommand (``add_arguments`` / ``run``).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "ARM_LENGTH_KEY",
    "Demonstration",
    "MIN_ROWS",
    "read_demo_csv",
    "write_demo_csv",
]

Array = NDArray[np.float64]

MIN_ROWS = 10  # fewer samples cannot support a time-indexed GMM of a few components
POSITION_COLUMNS = ("t", "x", "y", "z")
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
ARM_LENGTH_KEY = "demonstrator_arm_length_m"
_QUAT_NORM_TOL = 1e-2  # recordings with a few decimals are accepted, then normalized


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One recorded motion.

    t: (N,) [s] strictly increasing; positions: (N, 3) [m]; quaternions: optional (N, 4) unit (w, x, y, z);
    demonstrator_arm_length_m: length of the arm that recorded it (None: already at the target scale);
    metadata: free 'key: value' pairs (written as comment lines).
    """

    t: Array
    positions: Array
    quaternions: Array | None = None
    demonstrator_arm_length_m: float | None = None
    metadata: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.array(self.t, dtype=float)
        p = np.array(self.positions, dtype=float)
        if t.ndim != 1:
            raise ValueError(f"t: expected shape (N,), got {t.shape}")
        if p.shape != (t.size, 3):
            raise ValueError(f"positions: expected shape ({t.size}, 3), got {p.shape}")
        if t.size < MIN_ROWS:
            raise ValueError(f"t: need at least {MIN_ROWS} samples, got {t.size}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("t/positions: must be finite (found NaN or inf)")
        if np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0))
            raise ValueError(f"t: must be strictly increasing (t[{i + 1}] = {t[i + 1]} <= t[{i}] = {t[i]})")
        q = None
        if self.quaternions is not None:
            q = np.array(self.quaternions, dtype=float)
            if q.shape != (t.size, 4):
                raise ValueError(f"quaternions: expected shape ({t.size}, 4), got {q.shape}")
            norms = np.linalg.norm(q, axis=1)
            if not np.all(np.isfinite(q)) or np.any(np.abs(norms - 1.0) > _QUAT_NORM_TOL):
                raise ValueError("quaternions: must be finite unit quaternions (w, x, y, z)")
            q = np.where(np.abs(norms - 1.0)[:, None] > 1e-12, q / norms[:, None], q)  # idempotent
            q.setflags(write=False)
        L = self.demonstrator_arm_length_m
        if L is not None:
            L = float(L)
            if not (math.isfinite(L) and L > 0):
                raise ValueError(f"demonstrator_arm_length_m: must be a positive length, got {L}")
        for arr in (t, p):
            arr.setflags(write=False)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "quaternions", q)
        object.__setattr__(self, "demonstrator_arm_length_m", L)
        object.__setattr__(self, "metadata", {str(k): str(v) for k, v in dict(self.metadata).items()})

    @property
    def n_samples(self) -> int:
        return int(self.t.size)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def rescaled(self, target_arm_length_m: float) -> Array:
        """Positions for an arm of length L: x L / L_demo (unchanged if L_demo is None). (N, 3) [m]."""
        if not (math.isfinite(target_arm_length_m) and target_arm_length_m > 0):
            raise ValueError(f"target_arm_length_m: must be a positive length, got {target_arm_length_m}")
        if self.demonstrator_arm_length_m is None:
            return self.positions.copy()
        return self.positions * (target_arm_length_m / self.demonstrator_arm_length_m)

    def resampled(self, t: ArrayLike) -> Array:
        """Positions linearly interpolated at times t (clamped to the recorded range): (M, 3) [m]."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, self.positions[:, k]) for k in range(3)], axis=-1)


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-trip representation


def write_demo_csv(demo: Demonstration, path: str | Path) -> None:
    """Write a demonstration in the CSV format above (round-trips exactly through ``read_demo_csv``)."""
    lines: list[str] = []
    if demo.demonstrator_arm_length_m is not None:
        lines.append(f"# {ARM_LENGTH_KEY}: {_fmt(demo.demonstrator_arm_length_m)}")
    for key, value in demo.metadata.items():
        if key == ARM_LENGTH_KEY:
            continue
        for k, v in ((key, value),):
            if "\n" in k or "\n" in v or ":" in k:
                raise ValueError(f"metadata: key/value must be single-line and keys without ':', got {k!r}")
        lines.append(f"# {key}: {value}")
    cols = list(POSITION_COLUMNS) + (list(QUATERNION_COLUMNS) if demo.quaternions is not None else [])
    lines.append(",".join(cols))
    data = np.column_stack(
        [demo.t, demo.positions] + ([demo.quaternions] if demo.quaternions is not None else [])
    )
    lines.extend(",".join(_fmt(v) for v in row) for row in data)
    Path(path).write_text("\n".join(lines) + "\n")


def read_demo_csv(path: str | Path) -> Demonstration:
    """Read and validate a demonstration CSV; ValueError '<path>: line <n>: <problem>' if malformed."""
    path = Path(path)
    try:
        text = path.read_text().removeprefix("\ufeff")  # tolerate a UTF-8 byte-order mark
    except FileNotFoundError:
        raise FileNotFoundError(f"demonstration file not found: {path}") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not a demonstration CSV") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None

    def fail(lineno: int | None, problem: str) -> ValueError:
        where = f"line {lineno}: " if lineno is not None else ""
        return ValueError(f"{path}: {where}{problem}")

    metadata: dict[str, str] = {}
    header: list[str] | None = None
    header_line = 0
    rows: list[list[float]] = []
    row_lines: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if ":" in body:
                key, _, value = body.partition(":")
                if key.strip() and " " not in key.strip():
                    metadata[key.strip()] = value.strip()
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            header = [c.lower() for c in cells]
            header_line = lineno
            if all(_is_number(c) for c in cells):
                raise fail(
                    lineno,
                    f"missing header: expected column names like {','.join(POSITION_COLUMNS)}, got numbers",
                )
            missing = [c for c in POSITION_COLUMNS if c not in header]
            if missing:
                raise fail(
                    lineno,
                    f"header is missing column(s) {', '.join(missing)} "
                    f"(required: {','.join(POSITION_COLUMNS)})",
                )
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise fail(lineno, f"header has duplicate column(s) {', '.join(dup)}")
            present_q = [c for c in QUATERNION_COLUMNS if c in header]
            if present_q and len(present_q) != 4:
                absent = [c for c in QUATERNION_COLUMNS if c not in header]
                raise fail(
                    lineno, f"orientation columns come as a set qw,qx,qy,qz; missing {', '.join(absent)}"
                )
            continue
        if len(cells) != len(header):
            raise fail(
                lineno, f"expected {len(header)} values (columns {','.join(header)}), got {len(cells)}"
            )
        values: list[float] = []
        for name, cell in zip(header, cells, strict=True):
            try:
                v = float(cell)
            except ValueError:
                if name in POSITION_COLUMNS or name in QUATERNION_COLUMNS:
                    raise fail(lineno, f"column {name}: not a number: {cell!r}") from None
                v = math.nan  # extra, ignored column
            if not math.isfinite(v) and (name in POSITION_COLUMNS or name in QUATERNION_COLUMNS):
                raise fail(lineno, f"column {name}: value must be finite, got {cell}")
            values.append(v)
        if rows:
            t_prev, t_now = rows[-1][header.index("t")], values[header.index("t")]
            if t_now <= t_prev:
                raise fail(
                    lineno,
                    f"time must be strictly increasing: t = {t_now} after t = {t_prev} "
                    f"(line {row_lines[-1]})",
                )
        rows.append(values)
        row_lines.append(lineno)
    if header is None:
        raise fail(None, f"missing header: no column names (expected {','.join(POSITION_COLUMNS)})")
    if len(rows) < MIN_ROWS:
        raise fail(header_line, f"too few rows: {len(rows)} data row(s), need at least {MIN_ROWS}")
    data = np.asarray(rows, dtype=float)
    col = {name: i for i, name in enumerate(header)}
    quats = None
    if "qw" in col:
        quats = data[:, [col[c] for c in QUATERNION_COLUMNS]]
        norms = np.linalg.norm(quats, axis=1)
        bad = np.flatnonzero(np.abs(norms - 1.0) > _QUAT_NORM_TOL)
        if bad.size:
            i = int(bad[0])
            raise fail(
                row_lines[i], f"orientation qw,qx,qy,qz is not a unit quaternion (norm {norms[i]:.4g})"
            )
    length = None
    if ARM_LENGTH_KEY in metadata:
        try:
            length = float(metadata[ARM_LENGTH_KEY])
        except ValueError:
            length = math.nan
        if not (math.isfinite(length) and length > 0):
            lineno = next(i for i, raw in enumerate(text.splitlines(), 1) if ARM_LENGTH_KEY in raw)
            raise fail(
                lineno, f"{ARM_LENGTH_KEY} must be a positive length, got {metadata[ARM_LENGTH_KEY]!r}"
            )
    return Demonstration(
        t=data[:, col["t"]],
        positions=data[:, [col["x"], col["y"], col["z"]]],
        quaternions=quats,
        demonstrator_arm_length_m=length,
        metadata={k: v for k, v in metadata.items() if k != ARM_LENGTH_KEY},
    )


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``stiffflop demo``."""
    from stiffflop_mj.transfer.task import default_task_path

    parser.add_argument(
        "--task",
        type=Path,
        default=default_task_path("tip"),
        help="task geometry JSON (default: experiments/tasks/tip.json)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated hand's path (default 0)")
    parser.add_argument("--out", type=Path, required=True, help="CSV file to write (t,x,y,z,qw,qx,qy,qz)")
    parser.add_argument("--graze-depth", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                        help="how deep the path's closest approach enters the proscribed sphere, as a fraction "
                             "of its radius drawn in [LOW, HIGH]; negative values pass it outside (default "
                             "-0.15 -0.05: 5-15%% of the radius outside), positive ones enter it, "
                             "e.g. 0.08 0.20")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Record a demonstration on the rigid arm, write it to CSV, print a one-line summary."""
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.demonstrator import PathStyle, record_demonstration, summarize
    from stiffflop_mj.transfer.task import load_task

    if args.seed < 0:
        raise ValueError(f"--seed: must be >= 0, got {args.seed}")
    task = load_task(args.task)
    style = PathStyle()
    if args.graze_depth is not None:
        style = PathStyle(graze_depth_fraction=(args.graze_depth[0], args.graze_depth[1]))
    arm = ContinuumArm()
    try:
        task.check_reach(arm.reach_m)
    except ValueError as err:
        raise ValueError(f"{args.task}: {err}") from None
    y, _ = arm.forward(arm.rest_q())
    result = record_demonstration(
        task,
        seed=args.seed,
        rest_tip_m=np.asarray(y, dtype=float),
        soft_arm_length_m=arm.length_m,
        style=style,
        task_reference=str(args.task),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_demo_csv(result.demonstration, args.out)
    print(f"demo -> {args.out}: {summarize(result, task)}")
    return 0
