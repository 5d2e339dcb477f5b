"""A demonstration: time-stamped end-effector positions (and orientations), and its CSV file format.

CSV format (what ``stiffflop demo`` writes, and what users bring with ``--demo FILE.csv``)::

    # demonstrator_arm_length_m: 1.0
    # task: experiments/tasks/tip.json
    t,x,y,z,qw,qx,qy,qz
    0.0,0.0,0.0,1.0,1.0,0.0,0.0,0.0
    ...

**Columns.** One line names the columns; ``t,x,y,z`` must be present (any order, any case; other columns
are ignored); the orientation columns ``qw,qx,qy,qz`` are optional but come as a set of four (a unit
quaternion, w first). Time in seconds, strictly increasing; at least ``MIN_ROWS`` rows; every value
finite.

**Units and frame.** Positions are in **metres** unless a ``length_unit`` header entry says otherwise, in
the demonstrator's frame relative to the task origin (the point the soft arm's base maps to), axes
parallel to the soft arm's base frame. No coordinate may exceed ``MAX_COORDINATE_M`` (10 m) in magnitude:
a larger one is in other units (or wrong), and the row is refused.

**Scale.** ``demonstrator_arm_length_m`` is the length L_d [m] of the arm the motion was recorded on: a
motion transferred to an arm of length L is rescaled to x L / L_d (:meth:`Demonstration.rescaled`).
Without it, the positions are at the scale of the arm they are transferred to and are not rescaled (what
``stiffflop teleop`` records). A rescaled demonstration that strays more than ``MAX_REACH_RATIO`` (3) arm
lengths from the base cannot be a motion of that arm and is refused: typically a metre-scale recording
without its ``demonstrator_arm_length_m`` entry.

**Header.** Lines starting with ``#`` are comments. A comment ``# key: value`` whose key is one word
(letters, digits, ``_``; not an address such as ``https://...``) is a header entry; header entries come
before the column line, each key once:

- format keys, which change how the file is read: ``demonstrator_arm_length_m`` (a length in metres,
  > 0 and <= 10) and ``length_unit`` (``m``, ``cm`` or ``mm``: the unit of x, y, z; default ``m``);
- descriptive keys (``DESCRIPTIVE_KEYS``), kept as ``Demonstration.metadata`` and written back: free text
  (``name``, ``description``, ``comment``, ``notes``), provenance (``source``, ``generator``, ``input``,
  ``task``, ``seed``, ``frame``), the recorder's geometry (``soft_arm_length_m``, ``soft_arm_rest_tip_m``,
  ``task_origin_in_demonstrator_base_m``, ``port_m``, ``via_points_m``, ``sphere``) and the times of a
  teleoperated session's marks (``teleop_marks_t``).

Any other key is refused, so that a misspelt format key cannot pass unnoticed; free text goes in a comment
without ``key:``. Malformed files are refused with a one-line ValueError ``<path>: line <n>: <problem>``.
"""

from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.transfer.task import MAX_COORDINATE_M

__all__ = [
    "ARM_LENGTH_KEY",
    "DESCRIPTIVE_KEYS",
    "Demonstration",
    "LENGTH_UNITS",
    "LENGTH_UNIT_KEY",
    "MAX_REACH_RATIO",
    "MIN_ROWS",
    "read_demo_csv",
    "write_demo_csv",
]

Array = NDArray[np.float64]

MIN_ROWS = 10  # fewer samples cannot support a time-indexed GMM of a few components
MAX_REACH_RATIO = 3.0  # no arm reaches this many of its lengths from its base
POSITION_COLUMNS = ("t", "x", "y", "z")
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
ARM_LENGTH_KEY = "demonstrator_arm_length_m"
LENGTH_UNIT_KEY = "length_unit"
LENGTH_UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # unit -> metres per unit
DESCRIPTIVE_KEYS = (
    "name", "description", "comment", "notes",
    "source", "generator", "input", "task", "seed", "frame",
    "soft_arm_length_m", "soft_arm_rest_tip_m", "task_origin_in_demonstrator_base_m", "port_m", "via_points_m",
    "sphere", "teleop_marks_t",
)  # fmt: skip
_FORMAT_KEYS = (ARM_LENGTH_KEY, LENGTH_UNIT_KEY)
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_QUAT_NORM_TOL = 1e-2  # recordings with a few decimals are accepted, then normalized


def _unknown_key(key: str) -> str:
    """The problem with an unknown header key, with the closest known key if it looks misspelt."""
    known = _FORMAT_KEYS + DESCRIPTIVE_KEYS
    close = difflib.get_close_matches(key, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return (f"unknown header key {key!r}{hint}; format keys: {', '.join(_FORMAT_KEYS)}; descriptive keys: "
            f"{', '.join(DESCRIPTIVE_KEYS)}; free text goes in a comment without 'key:'")


def _arm_length(value: float) -> float:
    """A demonstrator arm length [m]: finite, > 0 and <= MAX_COORDINATE_M."""
    if not (math.isfinite(value) and 0 < value <= MAX_COORDINATE_M):
        raise ValueError(f"{ARM_LENGTH_KEY} must be a positive length in metres (<= {MAX_COORDINATE_M:g}), "
                         f"got {value!r}")
    return value


def _check_metadata(metadata: dict[str, str]) -> None:
    for key, value in metadata.items():
        if key in _FORMAT_KEYS:
            raise ValueError(f"metadata: {key!r} is a format key, given by the Demonstration's own fields")
        if key not in DESCRIPTIVE_KEYS:
            raise ValueError(f"metadata: {_unknown_key(key)}")
        if "\n" in value or "\r" in value:
            raise ValueError(f"metadata: the value of {key!r} must be a single line")


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One recorded motion.

    t: (N,) [s] strictly increasing; positions: (N, 3) [m], |coordinate| <= MAX_COORDINATE_M;
    quaternions: optional (N, 4) unit (w, x, y, z); demonstrator_arm_length_m: length of the arm that
    recorded it (None: already at the scale of the arm it is transferred to); metadata: descriptive
    header entries (``DESCRIPTIVE_KEYS``); file_path: the file it was read from ('' if built in memory),
    named in error messages.
    """

    t: Array
    positions: Array
    quaternions: Array | None = None
    demonstrator_arm_length_m: float | None = None
    metadata: dict[str, str] = field(default_factory=dict)
    file_path: str = ""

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
        far = np.flatnonzero(np.abs(p).max(axis=1) > MAX_COORDINATE_M)
        if far.size:
            i = int(far[0])
            raise ValueError(f"positions[{i}]: {p[i].tolist()} m is beyond any plausible arm "
                             f"(|coordinate| <= {MAX_COORDINATE_M:g} m)")
        q = None if self.quaternions is None else _unit_quaternions(self.quaternions, t.size)
        L = self.demonstrator_arm_length_m
        if L is not None:
            L = _arm_length(float(L))
        metadata = {str(k): str(v) for k, v in dict(self.metadata).items()}
        _check_metadata(metadata)
        for arr in (t, p):
            arr.setflags(write=False)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "quaternions", q)
        object.__setattr__(self, "demonstrator_arm_length_m", L)
        object.__setattr__(self, "metadata", metadata)
        object.__setattr__(self, "file_path", str(self.file_path))

    @property
    def n_samples(self) -> int:
        return int(self.t.size)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def rescaled(self, target_arm_length_m: float) -> Array:
        """Positions for an arm of length L [m]: x L / L_demo, or x itself without L_demo: (N, 3) [m].

        ValueError if a rescaled sample lies more than ``MAX_REACH_RATIO`` L from the base: the
        demonstration is then at another scale than its header says.
        """
        L = target_arm_length_m
        if not (math.isfinite(L) and L > 0):
            raise ValueError(f"target_arm_length_m: must be a positive length, got {L}")
        if self.demonstrator_arm_length_m is None:
            out = self.positions.copy()
        else:
            out = self.positions * (L / self.demonstrator_arm_length_m)
        dist = np.linalg.norm(out, axis=1)
        far = np.flatnonzero(dist > MAX_REACH_RATIO * L)
        if far.size:
            i = int(far[0])
            if self.demonstrator_arm_length_m is None:
                why = (f"without a {ARM_LENGTH_KEY} entry it is taken at the arm's own scale; give the length "
                       f"of the arm it was recorded on as '# {ARM_LENGTH_KEY}: L'")
            else:
                why = (f"{ARM_LENGTH_KEY} is {self.demonstrator_arm_length_m:g} m: is that the length of the "
                       "arm it was recorded on?")
            raise ValueError(f"{self.file_path or 'demonstration'}: sample {i} (t = {self.t[i]:g} s) lies "
                             f"{dist[i]:.3g} m from the base of the {L:g} m arm, beyond {MAX_REACH_RATIO:g} arm "
                             f"lengths: the motion is at another scale ({why})")
        return out

    def resampled(self, t: ArrayLike) -> Array:
        """Positions linearly interpolated at times t (clamped to the recorded range): (M, 3) [m]."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, self.positions[:, k]) for k in range(3)], axis=-1)


def _unit_quaternions(quaternions: ArrayLike, n: int) -> Array:
    """Validate (n, 4) unit quaternions (w, x, y, z) -> read-only, normalized copy."""
    q = np.array(quaternions, dtype=float)
    if q.shape != (n, 4):
        raise ValueError(f"quaternions: expected shape ({n}, 4), got {q.shape}")
    norms = np.linalg.norm(q, axis=1)
    if not np.all(np.isfinite(q)) or np.any(np.abs(norms - 1.0) > _QUAT_NORM_TOL):
        raise ValueError("quaternions: must be finite unit quaternions (w, x, y, z)")
    q = np.where(np.abs(norms - 1.0)[:, None] > 1e-12, q / norms[:, None], q)  # idempotent
    q.setflags(write=False)
    return q


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-trip representation


def write_demo_csv(demo: Demonstration, path: str | Path) -> None:
    """Write a demonstration in the CSV format above, in metres (round-trips exactly through
    ``read_demo_csv``)."""
    lines: list[str] = []
    if demo.demonstrator_arm_length_m is not None:
        lines.append(f"# {ARM_LENGTH_KEY}: {_fmt(demo.demonstrator_arm_length_m)}")
    lines.extend(f"# {key}: {value}" for key, value in demo.metadata.items())
    cols = list(POSITION_COLUMNS) + (list(QUATERNION_COLUMNS) if demo.quaternions is not None else [])
    lines.append(",".join(cols))
    data = np.column_stack(
        [demo.t, demo.positions] + ([demo.quaternions] if demo.quaternions is not None else [])
    )
    lines.extend(",".join(_fmt(v) for v in row) for row in data)
    Path(path).write_text("\n".join(lines) + "\n")


class _CsvReader:
    """Line-by-line parser of the CSV format above; ``error`` names the file and line."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries: dict[str, tuple[str, int]] = {}  # header key -> (value, line)
        self.columns: list[str] | None = None
        self.columns_line = 0
        self.metres_per_unit = 1.0
        self.rows: list[list[float]] = []
        self.row_lines: list[int] = []

    def error(self, lineno: int | None, problem: str) -> ValueError:
        where = f"line {lineno}: " if lineno is not None else ""
        return ValueError(f"{self.path}: {where}{problem}")

    def feed(self, lineno: int, raw: str) -> None:
        line = raw.strip()
        if not line:
            return
        if line.startswith("#"):
            self._comment(lineno, line[1:].strip())
        elif self.columns is None:
            self._header(lineno, [c.strip() for c in line.split(",")])
        else:
            self._row(lineno, [c.strip() for c in line.split(",")])

    def _comment(self, lineno: int, body: str) -> None:
        key, colon, value = body.partition(":")
        key, value = key.strip(), value.strip()
        if not colon or not _KEY.fullmatch(key) or value.startswith("//"):
            return  # free text (an address such as https://... included)
        if self.columns is not None:
            raise self.error(lineno, f"header entry {key!r} after the column names (line {self.columns_line}); "
                                     "header entries come first")
        if key not in _FORMAT_KEYS and key not in DESCRIPTIVE_KEYS:
            raise self.error(lineno, _unknown_key(key))
        if key in self.entries:
            raise self.error(lineno, f"header key {key!r} given twice (first on line {self.entries[key][1]})")
        if key == LENGTH_UNIT_KEY:
            if value not in LENGTH_UNITS:
                raise self.error(lineno, f"{LENGTH_UNIT_KEY} must be one of {', '.join(LENGTH_UNITS)}, got {value!r}")
            self.metres_per_unit = LENGTH_UNITS[value]
        if key == ARM_LENGTH_KEY:
            try:
                _arm_length(float(value))
            except ValueError:
                raise self.error(lineno, f"{ARM_LENGTH_KEY} must be a positive length in metres "
                                         f"(<= {MAX_COORDINATE_M:g}), got {value!r}") from None
        self.entries[key] = (value, lineno)

    def _header(self, lineno: int, cells: list[str]) -> None:
        header = [c.lower() for c in cells]
        if all(_is_number(c) for c in cells):
            raise self.error(lineno, f"missing header: expected column names like {','.join(POSITION_COLUMNS)}, "
                                     "got numbers")
        missing = [c for c in POSITION_COLUMNS if c not in header]
        if missing:
            raise self.error(lineno, f"header is missing column(s) {', '.join(missing)} "
                                     f"(required: {','.join(POSITION_COLUMNS)})")
        dup = sorted({c for c in header if header.count(c) > 1})
        if dup:
            raise self.error(lineno, f"header has duplicate column(s) {', '.join(dup)}")
        present_q = [c for c in QUATERNION_COLUMNS if c in header]
        if present_q and len(present_q) != 4:
            absent = [c for c in QUATERNION_COLUMNS if c not in header]
            raise self.error(lineno, f"orientation columns come as a set qw,qx,qy,qz; missing {', '.join(absent)}")
        self.columns, self.columns_line = header, lineno

    def _row(self, lineno: int, cells: list[str]) -> None:
        header = self.columns
        assert header is not None
        if len(cells) != len(header):
            raise self.error(lineno, f"expected {len(header)} values (columns {','.join(header)}), got {len(cells)}")
        values = [self._value(lineno, name, cell) for name, cell in zip(header, cells, strict=True)]
        if self.rows:
            i = header.index("t")
            t_prev, t_now = self.rows[-1][i], values[i]
            if t_now <= t_prev:
                raise self.error(lineno, f"time must be strictly increasing: t = {t_now} after t = {t_prev} "
                                         f"(line {self.row_lines[-1]})")
        self.rows.append(values)
        self.row_lines.append(lineno)

    def _value(self, lineno: int, name: str, cell: str) -> float:
        """One cell: a finite number in a column the format reads; NaN in an ignored column it cannot parse."""
        read = name in POSITION_COLUMNS or name in QUATERNION_COLUMNS
        try:
            v = float(cell)
        except ValueError:
            if read:
                raise self.error(lineno, f"column {name}: not a number: {cell!r}") from None
            return math.nan
        if read and not math.isfinite(v):
            raise self.error(lineno, f"column {name}: value must be finite, got {cell}")
        if name in ("x", "y", "z") and abs(v) * self.metres_per_unit > MAX_COORDINATE_M:
            unit = self.entries.get(LENGTH_UNIT_KEY, ("m", 0))[0]
            hint = "; if the file is in millimetres, say so with a '# length_unit: mm' entry" if unit == "m" else ""
            raise self.error(lineno, f"column {name}: {cell} {unit} is beyond any plausible arm "
                                     f"(|coordinate| <= {MAX_COORDINATE_M:g} m){hint}")
        return v

    def demonstration(self) -> Demonstration:
        """The demonstration read, once every line is fed."""
        if self.columns is None:
            raise self.error(None, f"missing header: no column names (expected {','.join(POSITION_COLUMNS)})")
        if len(self.rows) < MIN_ROWS:
            raise self.error(self.columns_line, f"too few rows: {len(self.rows)} data row(s), need at least {MIN_ROWS}")
        data = np.asarray(self.rows, dtype=float)
        col = {name: i for i, name in enumerate(self.columns)}
        quats = None
        if "qw" in col:
            quats = data[:, [col[c] for c in QUATERNION_COLUMNS]]
            norms = np.linalg.norm(quats, axis=1)
            bad = np.flatnonzero(np.abs(norms - 1.0) > _QUAT_NORM_TOL)
            if bad.size:
                i = int(bad[0])
                raise self.error(self.row_lines[i], f"orientation qw,qx,qy,qz is not a unit quaternion "
                                                    f"(norm {norms[i]:.4g})")
        positions = data[:, [col["x"], col["y"], col["z"]]]
        if self.metres_per_unit != 1.0:
            positions = positions * self.metres_per_unit
        length = self.entries.get(ARM_LENGTH_KEY)
        return Demonstration(
            t=data[:, col["t"]],
            positions=positions,
            quaternions=quats,
            demonstrator_arm_length_m=None if length is None else float(length[0]),
            metadata={k: v for k, (v, _) in self.entries.items() if k not in _FORMAT_KEYS},
            file_path=str(self.path),
        )


def read_demo_csv(path: str | Path) -> Demonstration:
    """Read and validate a demonstration CSV (format above); positions in metres.

    FileNotFoundError if absent; ValueError '<path>: line <n>: <problem>' if malformed.
    """
    path = Path(path)
    try:
        text = path.read_text().removeprefix("\ufeff")  # tolerate a UTF-8 byte-order mark
    except FileNotFoundError:
        raise FileNotFoundError(f"demonstration file not found: {path}") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not a demonstration CSV") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    reader = _CsvReader(path)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        reader.feed(lineno, raw)
    return reader.demonstration()


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True
