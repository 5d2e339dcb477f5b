"""Recordings of one real module: chamber pressures in, tracked tip position out (and, optionally, the
force and moment measured on the tip).

Readers:

- the two MATLAB layouts of the STIFF-FLOP module recordings (``data/stiff-flop-module/README.md``):
  ``NoLoad`` (18 columns) and ``Load1`` (30 columns); the tip point is the tip marker minus the base
  marker (see below), pressures are made gauge by subtracting the first sample, forces and moments by
  subtracting the first sample too;
- a CSV layout for any other module (:data:`CSV_COLUMNS`): a header line naming the columns with their
  units, then one row per sample. Required: ``time_s, p1_pa, p2_pa, p3_pa, tip_x_m, tip_y_m, tip_z_m``
  (gauge pressures, tip point in the tracker frame). Optional, all or none of a group:
  ``tip_qw, tip_qx, tip_qy, tip_qz`` (tip orientation in the tracker frame), ``fx_n, fy_n, fz_n`` (force
  on the tip, tracker frame), ``mx_nm, my_nm, mz_nm`` (moment on the tip, tracker frame).

In the ``Load1`` layout the force/torque columns are in the tracker's axes (a linear fit of the tip
deflection on them explains it far better than on the same vectors turned by the tip orientation), so
forces and moments are kept in the tracker frame throughout.

The tracked point is the tip marker itself. TMTDyn further removes 14.5 mm along the tip marker's local
x (the data README), but in both recordings that axis is perpendicular to the module's axis at rest
(its component along the rest axis below 0.03) while the marker itself sits on the axis through the
base marker (1.3-1.4 mm off it, 65.8 mm above it, in both): the removal would move the point 14.5 mm off the
axis, in a different direction in each recording (the marker is turned differently about the axis in
the two). Calibration identifies where the marker sits in the fixture frame (``tip_point_m``).

Everything is returned in SI units (s, Pa, m, N, N m) as a frozen :class:`Recording`.

A sample whose tracker values are missing (NaN or inf, an empty CSV field, or a zero quaternion: the
tracker lost the marker) is left out and counted in ``Recording.untracked_samples``; in the replay the
next tracked sample's inputs then act over the whole gap, as each sample's do over the interval ending at
it (``ModuleModel.replay``). Inputs (time, pressures, force, moment) must be present in every row: a
missing one is refused, naming its row.

The module follows a pressure step within one sample, so a recording whose tip moves k samples after its
pressures change has its two streams k samples apart: :func:`align_inputs` finds k from the data (the
``Load1`` recording: 3 samples, 0.15 s; ``NoLoad``: 0) and delays the inputs by it.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["CSV_COLUMNS", "Recording", "align_inputs", "input_delay_samples", "read_recording", "write_csv"]

Array = NDArray[np.float64]

CSV_REQUIRED = ("time_s", "p1_pa", "p2_pa", "p3_pa", "tip_x_m", "tip_y_m", "tip_z_m")
CSV_GROUPS = {"quat": ("tip_qw", "tip_qx", "tip_qy", "tip_qz"), "force": ("fx_n", "fy_n", "fz_n"),
              "moment": ("mx_nm", "my_nm", "mz_nm")}
CSV_COLUMNS = CSV_REQUIRED + sum(CSV_GROUPS.values(), ())
BAR_PA = 1.0e5
# column of: time, pressures, base marker, tip marker, tip quaternion, force, moment (None: absent)
_MAT_LAYOUTS: dict[int, dict[str, int | None]] = {
    18: {"time": 0, "p": 1, "base": 4, "tip": 11, "quat": 14, "force": None, "moment": None},
    30: {"time": 6, "p": 7, "base": 10, "tip": 17, "quat": 20, "force": 24, "moment": 27},
}


@dataclass(frozen=True)
class Recording:
    """One recording: T samples. time_s (T,) [s], pressures_pa (T, 3) gauge [Pa], tip_m (T, 3) tip point
    in the tracker frame [m]; tip_quat (T, 4) (w, x, y, z) tip orientation in the tracker frame or None;
    force_n (T, 3) [N] and moment_nm (T, 3) [N m] on the tip in the tracker frame, or None;
    untracked_samples: rows of the file left out because the tracker did not see the tip."""

    name: str
    time_s: Array
    pressures_pa: Array
    tip_m: Array
    tip_quat: Array | None = None
    force_n: Array | None = None
    moment_nm: Array | None = None
    untracked_samples: int = 0

    def __post_init__(self) -> None:
        T = self.time_s.shape[0] if self.time_s.ndim == 1 else -1
        if T < 2:
            raise ValueError(f"{self.name}: expected at least 2 samples, got time of shape {self.time_s.shape}")
        shapes = {"pressures": (self.pressures_pa, 3), "tip position": (self.tip_m, 3),
                  "tip orientation": (self.tip_quat, 4), "tip force": (self.force_n, 3),
                  "tip moment": (self.moment_nm, 3)}
        for what, (arr, width) in shapes.items():
            if arr is None:
                continue
            if arr.shape != (T, width):
                raise ValueError(f"{self.name}: {what} has shape {arr.shape}, expected ({T}, {width})")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{self.name}: {what} contains NaN or inf")
        if not np.all(np.isfinite(self.time_s)) or np.any(np.diff(self.time_s) <= 0):
            raise ValueError(f"{self.name}: time must be finite and strictly increasing")
        if self.tip_quat is not None and np.any(np.abs(np.linalg.norm(self.tip_quat, axis=1) - 1.0) > 0.05):
            raise ValueError(f"{self.name}: tip orientation quaternions are not unit quaternions")

    @property
    def samples(self) -> int:
        """Number of samples T."""
        return int(self.time_s.shape[0])

    @property
    def has_force(self) -> bool:
        """Whether the recording measured a force on the tip."""
        return self.force_n is not None

    def tip_rotations(self) -> Array:
        """Tip orientation as rotation matrices (T, 3, 3), tip frame -> tracker frame."""
        if self.tip_quat is None:
            raise ValueError(f"{self.name}: no tip orientation recorded")
        return quat_to_matrix(self.tip_quat)


def quat_to_matrix(quat: Array) -> Array:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (w, x, y, z), normalized first."""
    q = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def _tracked_rows(path: Path, inputs: dict[str, Array], tracker: dict[str, Array], row_name: str,
                  first_row: int) -> NDArray[np.bool_]:
    """Rows (T,) whose tracker values (``tracker``: name -> (T, k), a "quaternion" entry also non-zero) are
    all present; ValueError naming the first row where one of the ``inputs`` (name -> (T, k)) is missing, or
    if rows drop out and fewer than :data:`MIN_SAMPLES` are left. Rows are numbered from ``first_row``."""
    for what, arr in inputs.items():
        bad = ~np.all(np.isfinite(arr.reshape(arr.shape[0], -1)), axis=1)
        if bad.any():
            raise ValueError(f"{path}: {row_name} {int(np.argmax(bad)) + first_row}: the {what} is missing (NaN, "
                             "inf or empty); inputs must be present in every row, only tracker values may drop out")
    seen = np.ones(next(iter(inputs.values())).shape[0], dtype=bool)
    for what, arr in tracker.items():
        seen &= np.all(np.isfinite(arr), axis=1)
        if what == "quaternion":
            seen &= np.linalg.norm(np.nan_to_num(arr), axis=1) > 0.5
    if not seen.all() and seen.sum() < MIN_SAMPLES:
        raise ValueError(f"{path}: the tracker saw the tip in {int(seen.sum())} of {seen.size} rows; a recording "
                         f"needs at least {MIN_SAMPLES}")
    return seen


def _read_mat(path: Path) -> Recording:
    import scipy.io

    try:
        content = scipy.io.loadmat(str(path))
    except Exception as err:  # scipy raises several types for a file that is not MATLAB
        raise ValueError(f"{path}: not a readable MATLAB .mat file ({type(err).__name__}: {err})") from err
    arrays = [v for k, v in content.items() if not k.startswith("__") and isinstance(v, np.ndarray)]
    if len(arrays) != 1:
        raise ValueError(f"{path}: expected one matrix in the .mat file, found {len(arrays)}")
    M = np.asarray(arrays[0], dtype=np.float64) if arrays[0].dtype.kind in "fiu" else None
    if M is None or M.ndim != 2 or M.shape[1] not in _MAT_LAYOUTS:
        shape = arrays[0].shape
        raise ValueError(f"{path}: expected a numeric matrix with 18 (NoLoad) or 30 (Load1) columns, "
                         f"got shape {shape}")
    if M.shape[0] < 2:
        raise ValueError(f"{path}: the matrix needs at least 2 rows, got {M.shape[0]}")
    c = _MAT_LAYOUTS[M.shape[1]]

    def cols(key: str, n: int) -> Array:
        return M[:, c[key]: c[key] + n]  # type: ignore[operator]

    inputs = {"time": M[:, c["time"]], "pressure": cols("p", 3)}
    if c["force"] is not None:
        inputs |= {"force": cols("force", 3), "moment": cols("moment", 3)}
    seen = _tracked_rows(path, inputs, {"tip marker": cols("tip", 3), "base marker": cols("base", 3),
                                        "quaternion": cols("quat", 4)}, "row", 1)  # fmt: skip
    p_abs = cols("p", 3) * BAR_PA
    force = moment = None
    if c["force"] is not None:
        force = (cols("force", 3) - M[0, c["force"]: c["force"] + 3])[seen]
        moment = ((cols("moment", 3) - M[0, c["moment"]: c["moment"] + 3]) * 1e-3)[seen]
    tip_mm = cols("tip", 3) - cols("base", 3)
    return Recording(name=str(path), time_s=(M[:, c["time"]] - M[0, c["time"]])[seen],
                     pressures_pa=(p_abs - p_abs[0])[seen], tip_m=tip_mm[seen] * 1e-3, tip_quat=cols("quat", 4)[seen],
                     force_n=force, moment_nm=moment, untracked_samples=int((~seen).sum()))


def _read_csv(path: Path) -> Recording:
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:  # utf-8-sig: a spreadsheet's byte-order mark
            rows = list(csv.reader(line for line in fh if not line.startswith("#") and line.strip()))
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text CSV file") from err
    if not rows:
        raise ValueError(f"{path}: empty file (expected a header with {', '.join(CSV_REQUIRED)})")
    header = [h.strip() for h in rows[0]]
    repeated = sorted({h for h in header if header.count(h) > 1})
    if repeated:
        raise ValueError(f"{path}: columns {repeated} appear more than once in the header")
    missing = [h for h in CSV_REQUIRED if h not in header]
    if missing:
        raise ValueError(f"{path}: header lacks columns {missing} (see the CSV layout: {', '.join(CSV_COLUMNS)})")
    unknown = [h for h in header if h not in CSV_COLUMNS]
    if unknown:
        raise ValueError(f"{path}: unknown columns {unknown} (known: {', '.join(CSV_COLUMNS)})")
    data = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ValueError(f"{path}: line {i} has {len(row)} fields, the header {len(header)}")
        values = []
        for name, v in zip(header, row, strict=True):
            try:
                values.append(float(v) if v.strip() else math.nan)  # an empty field: a value that dropped out
            except ValueError:
                raise ValueError(f"{path}: line {i}, column {name}: {v!r} is not a number") from None
        data.append(values)
    M = np.asarray(data, dtype=np.float64).reshape(-1, len(header))
    col = {h: M[:, header.index(h)] for h in header}
    groups: dict[str, Array | None] = {}
    for name, cols in CSV_GROUPS.items():
        present = [h in header for h in cols]
        if any(present) and not all(present):
            raise ValueError(f"{path}: give all of {list(cols)} or none")
        groups[name] = np.stack([col[h] for h in cols], axis=1) if all(present) else None
    tip = np.stack([col[f"tip_{a}_m"] for a in "xyz"], axis=1)
    inputs = {"time": col["time_s"], "pressure": np.stack([col[f"p{j}_pa"] for j in (1, 2, 3)], axis=1)}
    inputs |= {name: a for name, a in (("force", groups["force"]), ("moment", groups["moment"])) if a is not None}
    tracker = {"tip position": tip} | ({} if groups["quat"] is None else {"quaternion": groups["quat"]})
    seen = _tracked_rows(path, inputs, tracker, "line", 2) if M.shape[0] else np.zeros(0, dtype=bool)

    def kept(a: Array | None) -> Array | None:
        return None if a is None else a[seen]

    return Recording(name=str(path), time_s=col["time_s"][seen], pressures_pa=inputs["pressure"][seen],
                     tip_m=tip[seen], tip_quat=kept(groups["quat"]), force_n=kept(groups["force"]),
                     moment_nm=kept(groups["moment"]), untracked_samples=int((~seen).sum()))


def read_recording(path: str | Path) -> Recording:
    """A recording from a .mat (the module's MATLAB layouts) or .csv (:data:`CSV_COLUMNS`) file."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a folder, expected a .mat or .csv recording")
    if not p.is_file():
        raise ValueError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix == ".mat":
        rec = _read_mat(p)
    elif suffix == ".csv":
        rec = _read_csv(p)
    else:
        raise ValueError(f"{p}: unknown recording format {p.suffix!r} (expected .mat or .csv)")
    if not math.isfinite(float(rec.pressures_pa.max())) or rec.pressures_pa.max() <= 0:
        raise ValueError(f"{p}: the chambers are never pressurized (no gauge pressure above zero)")
    _check_plausible(rec, p)
    return rec


# what a recording of a soft module can hold, to catch a file in the wrong units
MIN_SAMPLES = 20
MAX_SAMPLE_INTERVAL_S = 1.0
MAX_TIP_SPAN_M = 1.0
GAUGE_PRESSURE_RANGE_PA = (100.0, 2.0e6)


def _check_plausible(rec: Recording, path: Path) -> None:
    """ValueError naming the file unless the recording's sizes fit a soft module tracked over time: enough
    samples, seconds, metres and pascals (a file in ms, mm or bar is refused with that hint)."""
    if rec.samples < MIN_SAMPLES:
        raise ValueError(f"{path}: {rec.samples} samples; a recording needs at least {MIN_SAMPLES}")
    dt = float(np.median(np.diff(rec.time_s)))
    if dt > MAX_SAMPLE_INTERVAL_S:
        raise ValueError(f"{path}: median sample interval {dt:g} s (more than {MAX_SAMPLE_INTERVAL_S:g} s): "
                         "time must be in seconds (was it in milliseconds?)")
    span = float(np.ptp(rec.tip_m, axis=0).max())
    if span > MAX_TIP_SPAN_M:
        raise ValueError(f"{path}: the tip moves over {span:g} m (more than {MAX_TIP_SPAN_M:g} m): positions "
                         "must be in metres (were they in millimetres?)")
    low, high = GAUGE_PRESSURE_RANGE_PA
    top = float(rec.pressures_pa.max())
    if top < low:
        raise ValueError(f"{path}: the highest gauge pressure is {top:g} Pa (below {low:g} Pa): pressures must "
                         "be gauge pressures in pascals (were they in bar?)")
    if top > high:
        i = int(np.argmax(rec.pressures_pa.max(axis=1)))
        raise ValueError(f"{path}: a gauge pressure of {top:g} Pa (above {high:g} Pa) at t = {rec.time_s[i]:g} s: "
                         "pressures must be in pascals, without outliers")


def input_delay_samples(rec: Recording, *, max_lag: int = 10) -> int:
    """How many samples the tracked tip lags the recorded inputs (pressures), 0..max_lag: the lag that best
    correlates the largest pressure change per sample with the tip's displacement per sample."""
    dp = np.abs(np.diff(rec.pressures_pa, axis=0)).max(axis=1)
    dx = np.linalg.norm(np.diff(rec.tip_m, axis=0), axis=1)
    best, best_lag = -np.inf, 0
    for k in range(0, min(max_lag, dp.size - 3) + 1):
        a, b = dp[: dp.size - k], dx[k:]
        if a.std() == 0 or b.std() == 0:
            continue
        c = float(np.corrcoef(a, b)[0, 1])
        if c > best + 1e-9:
            best, best_lag = c, k
    return best_lag


def align_inputs(rec: Recording, *, max_lag: int = 10) -> tuple[Recording, int]:
    """The recording with its inputs (pressures, tip force and moment) delayed to the tracker's clock by
    :func:`input_delay_samples` (the first inputs repeated at the start), and that delay in samples."""
    k = input_delay_samples(rec, max_lag=max_lag)
    if k == 0:
        return rec, 0

    def shift(a: Array | None) -> Array | None:
        return None if a is None else np.concatenate([np.repeat(a[:1], k, axis=0), a[:-k]])

    return replace(rec, pressures_pa=shift(rec.pressures_pa), force_n=shift(rec.force_n),
                   moment_nm=shift(rec.moment_nm)), k


def write_csv(rec: Recording, path: str | Path) -> Path:
    """Write a recording in the CSV layout (:data:`CSV_COLUMNS`); returns the path."""
    out = Path(path)
    header = list(CSV_REQUIRED)
    cols = [rec.time_s[:, None], rec.pressures_pa, rec.tip_m]
    for name, arr in (("quat", rec.tip_quat), ("force", rec.force_n), ("moment", rec.moment_nm)):
        if arr is not None:
            header += CSV_GROUPS[name]
            cols.append(arr)
    M = np.concatenate(cols, axis=1)
    with out.open("w", newline="") as fh:
        fh.write("# tip recording: time [s], gauge pressures [Pa], tip point in the tracker frame [m], "
                 "tip orientation (w, x, y, z), tip force [N] and moment [N m], all in the tracker frame\n")
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows([[f"{v:.9g}" for v in row] for row in M])
    return out
