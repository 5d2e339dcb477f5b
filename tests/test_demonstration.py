"""Demonstration CSV files: round trip, accepted variants, units and scale, refused malformed files, the demo CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj import cli
from stiffflop_mj.transfer.demonstration import (
    DESCRIPTIVE_KEYS,
    MAX_REACH_RATIO,
    MIN_ROWS,
    Demonstration,
    read_demo_csv,
    write_demo_csv,
)
from stiffflop_mj.transfer.task import default_task_path


def _demo(n: int = 25, *, quats: bool = True, seed: int = 0) -> Demonstration:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.1, n))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Demonstration(t=t, positions=0.05 * rng.normal(size=(n, 3)), quaternions=q if quats else None,
                         demonstrator_arm_length_m=1.0 / 3.0, metadata={"task": "x.json", "seed": "7"})


def _lines(n: int = MIN_ROWS, header: str = "t,x,y,z") -> list[str]:
    """Rows t = 0.1 i s, (x, y, z) = (1, 2, 3) i cm."""
    return [header] + [f"{0.1 * i:g},{0.01 * i:g},{0.02 * i:g},{0.03 * i:g}" for i in range(n)]


def _write(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "demo.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("quats", [True, False])
def test_round_trip_is_exact(tmp_path: Path, quats: bool) -> None:
    demo = _demo(quats=quats)
    write_demo_csv(demo, tmp_path / "d.csv")
    back = read_demo_csv(tmp_path / "d.csv")
    np.testing.assert_array_equal(back.t, demo.t)
    np.testing.assert_array_equal(back.positions, demo.positions)
    if quats:
        np.testing.assert_array_equal(back.quaternions, demo.quaternions)
    else:
        assert back.quaternions is None
    assert back.demonstrator_arm_length_m == demo.demonstrator_arm_length_m
    assert back.metadata == demo.metadata
    first = (tmp_path / "d.csv").read_text().splitlines()[0]
    assert first == f"# demonstrator_arm_length_m: {1.0 / 3.0!r}"


def test_rescaled_uses_ratio_of_lengths() -> None:
    demo = _demo()
    np.testing.assert_allclose(demo.rescaled(0.15), demo.positions * 0.15 / (1.0 / 3.0))
    plain = Demonstration(t=demo.t, positions=demo.positions)
    np.testing.assert_array_equal(plain.rescaled(0.15), demo.positions)
    with pytest.raises(ValueError, match="target_arm_length_m"):
        demo.rescaled(-1.0)


def test_column_order_extra_columns_comments_and_blank_lines(tmp_path: Path) -> None:
    lines = ["# a user's own recording", "# demonstrator_arm_length_m: 0.9", "", "z, t ,force,x,y"]
    lines += [f"{0.03 * i:g},{0.1 * i:g},n/a,{0.01 * i:g},{0.02 * i:g}" for i in range(12)]
    lines.insert(8, "# a comment in the middle")
    demo = read_demo_csv(_write(tmp_path, lines))
    assert demo.n_samples == 12 and demo.demonstrator_arm_length_m == 0.9 and demo.quaternions is None
    np.testing.assert_allclose(demo.positions[5], [0.05, 0.10, 0.15])
    np.testing.assert_allclose(demo.t[5], 0.5)


def test_no_length_comment_means_target_scale(tmp_path: Path) -> None:
    demo = read_demo_csv(_write(tmp_path, _lines()))
    assert demo.demonstrator_arm_length_m is None and demo.metadata == {}


def _replace(lines: list[str], index: int, text: str) -> list[str]:
    out = list(lines)
    out[index] = text
    return out


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        (_lines()[1:], "line 1: missing header"),
        (["# only comments"], "missing header: no column names"),
        ([], "missing header: no column names"),
        (_lines(header="t,x,y"), "line 1: header is missing column(s) z"),
        (_lines(header="time,x,y,q"), "line 1: header is missing column(s) t, z"),
        (_lines(header="t,x,x,z"), "line 1: header is missing column(s) y"),
        (_lines(header="t,x,y,z,x"), "line 1: header has duplicate column(s) x"),
        (_lines(header="t,x,y,z,qw,qx"), "line 1: orientation columns come as a set qw,qx,qy,qz; missing qy, qz"),
        (_replace(_lines(), 4, "0.3,nan,0.06,0.09"), "line 5: column x: value must be finite, got nan"),
        (_replace(_lines(), 3, "0.2,0.02,inf,0.06"), "line 4: column y: value must be finite, got inf"),
        (_replace(_lines(), 6, "0.5,0.05,ten,0.15"), "line 7: column y: not a number: 'ten'"),
        (_replace(_lines(), 2, "0.1,0.01,0.02"), "line 3: expected 4 values (columns t,x,y,z), got 3"),
        (_replace(_lines(), 5, "0.3,0.04,0.08,0.12"),
         "line 6: time must be strictly increasing: t = 0.3 after t = 0.3"),
        (_replace(_lines(), 9, "0.05,0.08,0.16,0.24"), "line 10: time must be strictly increasing"),
        (_replace(_lines(), 7, "0.6,0.06,1e12,0.18"), "line 8: column y: 1e12 m is beyond any plausible arm "
                                                        "(|coordinate| <= 10 m); if the file is in millimetres"),
        (["# length_unit: mm"] + _replace(_lines(), 3, "0.2,20,40,-10001"),
         "line 5: column z: -10001 mm is beyond any plausible arm"),
        (["# length_unit: inch"] + _lines(), "line 1: length_unit must be one of m, cm, mm, got 'inch'"),
        (["# demonstrator_arm_lenght_m: 1.0"] + _lines(),
         "line 1: unknown header key 'demonstrator_arm_lenght_m' (did you mean 'demonstrator_arm_length_m'?)"),
        (["# recorded_by: me"] + _lines(), "line 1: unknown header key 'recorded_by'"),
        (["# task: a.json", "# seed: 1", "# task: b.json"] + _lines(),
         "line 3: header key 'task' given twice (first on line 1)"),
        (_lines()[:3] + ["# length_unit: mm"] + _lines()[3:],
         "line 4: header entry 'length_unit' after the column names (line 1); header entries come first"),
        (["# demonstrator_arm_length_m: 12"] + _lines(), "line 1: demonstrator_arm_length_m must be a positive"),
        (_lines(MIN_ROWS - 1), f"line 1: too few rows: {MIN_ROWS - 1} data row(s), need at least {MIN_ROWS}"),
        (["# demonstrator_arm_length_m: -2"] + _lines(), "line 1: demonstrator_arm_length_m must be a positive"),
        (["t,x,y,z,qw,qx,qy,qz"] + [f"{i},0,0,0,1,0,0,{0.5 if i == 4 else 0}" for i in range(12)],
         "line 6: orientation qw,qx,qy,qz is not a unit quaternion"),
    ],
)
def test_malformed_files_name_line_and_problem(tmp_path: Path, lines: list[str], message: str) -> None:
    path = _write(tmp_path, lines)
    with pytest.raises(ValueError) as err:
        read_demo_csv(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="demonstration file not found"):
        read_demo_csv(tmp_path / "nope.csv")


def test_dataclass_validates() -> None:
    t = np.linspace(0, 1, 20)
    with pytest.raises(ValueError, match="positions: expected shape"):
        Demonstration(t=t, positions=np.zeros((20, 2)))
    with pytest.raises(ValueError, match="strictly increasing"):
        Demonstration(t=t[::-1], positions=np.zeros((20, 3)))
    with pytest.raises(ValueError, match="at least"):
        Demonstration(t=t[:3], positions=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        Demonstration(t=t, positions=np.full((20, 3), np.nan))
    with pytest.raises(ValueError, match="unit quaternions"):
        Demonstration(t=t, positions=np.zeros((20, 3)), quaternions=np.zeros((20, 4)))
    with pytest.raises(ValueError, match="demonstrator_arm_length_m"):
        Demonstration(t=t, positions=np.zeros((20, 3)), demonstrator_arm_length_m=0.0)
    demo = Demonstration(t=t, positions=np.zeros((20, 3)))
    with pytest.raises(ValueError):
        demo.positions[0, 0] = 1.0  # read-only
    np.testing.assert_allclose(demo.resampled([0.5]), [[0, 0, 0]])


def test_demo_cli_writes_a_readable_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sub" / "demo.csv"
    assert cli.main(["demo", "--seed", "1", "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and "via-points [" in line and "irrelevant [" in line and "inside the sphere" in line
    demo = read_demo_csv(out)
    assert demo.n_samples == 100 and demo.demonstrator_arm_length_m == pytest.approx(1.0)
    assert demo.quaternions is not None
    assert demo.metadata["soft_arm_length_m"] == "0.15" and demo.metadata["seed"] == "1"
    assert demo.metadata["task"].endswith("tip.json")
    # At the start the end-effector is at the soft arm's rest tip, scaled up.
    np.testing.assert_allclose(demo.rescaled(0.15)[0], [0, 0, 0.15], atol=1e-6)


def test_demo_cli_errors_are_clean(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"via_points": []}')
    assert cli.main(["demo", "--task", str(bad), "--out", str(tmp_path / "d.csv")]) == 2
    err = capsys.readouterr().err
    assert "missing key(s)" in err and "Traceback" not in err
    assert not (tmp_path / "d.csv").exists()
    assert cli.main(["demo", "--seed", "-1", "--out", str(tmp_path / "d.csv")]) == 2
    assert "--seed: must be >= 0, got -1" in capsys.readouterr().err
    far = json.loads(default_task_path("tip").read_text())
    far["via_points"][0] = [0.0, 0.3, 0.1]
    (tmp_path / "far.json").write_text(json.dumps(far))
    assert cli.main(["demo", "--task", str(tmp_path / "far.json"), "--out", str(tmp_path / "d.csv")]) == 2
    assert "via_points[0] [0.0, 0.3, 0.1] is 0.316 m from the arm's base, beyond the tip's reach of 0.270 m" in (
        capsys.readouterr().err)
    assert not (tmp_path / "d.csv").exists()


def test_demo_cli_graze_depth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "outside.csv"
    assert cli.main(["demo", "--seed", "3", "--graze-depth", "-0.15", "-0.05", "--out", str(out)]) == 0
    assert "inside the sphere 0.00 s (0 samples" in capsys.readouterr().out
    assert cli.main(["demo", "--graze-depth", "0.3", "0.1", "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "graze_depth_fraction" in err and "Traceback" not in err
    assert not (tmp_path / "x.csv").exists()


def test_byte_order_mark_is_tolerated(tmp_path: Path) -> None:
    path = tmp_path / "bom.csv"
    path.write_text("\ufeff" + "\n".join(_lines()) + "\n", encoding="utf-8")
    assert read_demo_csv(path).n_samples == MIN_ROWS


# ------------------------------------------------------------------------------------------ units and scale


def test_length_unit_converts_to_metres(tmp_path: Path) -> None:
    mm = read_demo_csv(_write(tmp_path, ["# length_unit: mm", "t,x,y,z"]
                                        + [f"{0.1 * i:g},{10 * i},{20 * i},{30 * i}" for i in range(MIN_ROWS)]))
    metres = read_demo_csv(_write(tmp_path, _lines()))
    np.testing.assert_allclose(mm.positions, metres.positions, rtol=1e-12)
    assert "length_unit" not in mm.metadata
    cm = read_demo_csv(_write(tmp_path, ["# length_unit: cm", "t,x,y,z"]
                                        + [f"{0.1 * i:g},{i},{2 * i},{3 * i}" for i in range(MIN_ROWS)]))
    np.testing.assert_allclose(cm.positions, metres.positions, rtol=1e-12)
    write_demo_csv(mm, tmp_path / "again.csv")  # written back in metres, without a unit entry
    text = (tmp_path / "again.csv").read_text()
    assert "length_unit" not in text
    np.testing.assert_array_equal(read_demo_csv(tmp_path / "again.csv").positions, mm.positions)


def test_a_metre_scale_recording_without_its_arm_length_is_refused_when_rescaled(tmp_path: Path) -> None:
    """Positions about a metre from the origin, no demonstrator_arm_length_m: at the 0.15 m arm's own scale
    they lie far beyond anything it reaches; with the entry they rescale to the arm."""
    rows = [f"{0.1 * i:g},{0.05 * math.sin(i):.6f},0,{1.0 - 0.01 * i:g}" for i in range(MIN_ROWS)]
    path = _write(tmp_path, ["t,x,y,z"] + rows)
    plain = read_demo_csv(path)
    with pytest.raises(ValueError) as err:
        plain.rescaled(0.15)
    message = str(err.value)
    assert message.startswith(f"{path}: sample 0 (t = 0 s) lies 1 m from the base of the 0.15 m arm, beyond "
                              f"{MAX_REACH_RATIO:g} arm lengths")
    assert "without a demonstrator_arm_length_m entry" in message and "\n" not in message
    plain.rescaled(1.0)  # at a metre-long arm's scale the same positions are plausible
    path.write_text("# demonstrator_arm_length_m: 1.0\n" + path.read_text())
    rescaled = read_demo_csv(path).rescaled(0.15)
    np.testing.assert_allclose(rescaled, plain.positions * 0.15)
    wrong = Demonstration(t=plain.t, positions=plain.positions, demonstrator_arm_length_m=0.1)
    with pytest.raises(ValueError, match=r"^demonstration: sample 0 .*\(demonstrator_arm_length_m is 0\.1 m: is that"):
        wrong.rescaled(0.15)


def test_descriptive_keys_round_trip_and_others_are_refused(tmp_path: Path) -> None:
    t = np.linspace(0.0, 1.0, MIN_ROWS)
    meta = {key: f"value of {key}" for key in DESCRIPTIVE_KEYS}
    demo = Demonstration(t=t, positions=np.zeros((MIN_ROWS, 3)), metadata=meta)
    write_demo_csv(demo, tmp_path / "d.csv")
    assert read_demo_csv(tmp_path / "d.csv").metadata == meta
    with pytest.raises(ValueError, match="metadata: unknown header key 'operator'"):
        Demonstration(t=t, positions=np.zeros((MIN_ROWS, 3)), metadata={"operator": "me"})
    with pytest.raises(ValueError, match="metadata: 'length_unit' is a format key"):
        Demonstration(t=t, positions=np.zeros((MIN_ROWS, 3)), metadata={"length_unit": "mm"})
    with pytest.raises(ValueError, match="metadata: the value of 'notes' must be a single line"):
        Demonstration(t=t, positions=np.zeros((MIN_ROWS, 3)), metadata={"notes": "a\nb"})
    # free text with a colon but no one-word key is a comment, not a header entry
    lines = ["# recorded on 2024-05-01: by hand", "# https://example.org/recording", "# notes: second take"]
    lines += _lines()
    assert read_demo_csv(_write(tmp_path, lines)).metadata == {"notes": "second take"}


def test_implausible_coordinates_are_refused_in_memory() -> None:
    t = np.linspace(0.0, 1.0, MIN_ROWS)
    p = np.zeros((MIN_ROWS, 3))
    p[4, 1] = -10.5
    with pytest.raises(ValueError, match=r"positions\[4\]: \[0\.0, -10\.5, 0\.0\] m is beyond any plausible arm"):
        Demonstration(t=t, positions=p)
    with pytest.raises(ValueError, match="demonstrator_arm_length_m must be a positive length"):
        Demonstration(t=t, positions=np.zeros((MIN_ROWS, 3)), demonstrator_arm_length_m=11.0)


def test_demo_cli_checks_the_output_path_before_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["demo", "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path}: is a folder" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert cli.main(["demo", "--out", str(tmp_path / "file" / "d.csv")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
