"""Headless rendering: frames are not blank and show the arm, files are written, the default clip runs.

MUJOCO_GL=egl is set by tests/conftest.py before mujoco is imported.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import imageio.v2 as imageio
import mujoco
import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.control import shape_from_q
from stiffflop_mj.physics.scene import SceneParams, load_scene_model
from stiffflop_mj.physics.sim import place_chain
from stiffflop_mj.viz.frames import Marker, iter_frames, render_frames, write_png, write_video
from stiffflop_mj.viz.render import clip_states, render_trajectory, task_markers


@pytest.fixture(scope="module")
def scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = load_scene_model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.qpos[model.jnt_qposadr[model.joint("insertion").id]] = 0.12  # tip above the liver
    mujoco.mj_forward(model, data)
    return model, data


def test_small_frame_is_not_blank_and_shows_the_arm(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, data = scene
    frames = render_frames(model, [data], camera="side", width=64, height=48)
    assert len(frames) == 1
    frame = frames[0]
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.astype(float).std() > 15.0
    # The same view with the arm's visual geoms (group 2) hidden: the arm makes a visible difference.
    option = mujoco.MjvOption()
    option.geomgroup[2] = 0
    empty = render_frames(model, [data], camera="side", width=64, height=48, scene_option=option)[0]
    diff = np.abs(frame.astype(int) - empty.astype(int)).max(axis=2)
    assert (diff > 20).sum() >= 30  # the thin arm covers ~60 of the 3072 pixels in this view
    tip = render_frames(model, [data], camera="tip", width=64, height=48)[0]
    assert tip.astype(float).std() > 5.0


def test_cameras_tile_and_callbacks(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, data = scene
    calls = []

    def source(i: int) -> mujoco.MjData | None:
        calls.append(i)
        return data if i < 3 else None

    frames = list(iter_frames(model, source, camera="overview,tip", width=32, height=24))
    assert len(frames) == 3 and frames[0].shape == (24, 64, 3)
    assert calls == [0, 1, 2, 3]
    assert len(render_frames(model, source, camera="overview", width=32, height=24, max_frames=2)) == 2


def test_bad_render_requests_raise(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, data = scene
    too_wide = int(model.vis.global_.offwidth) + 2
    with pytest.raises(ValueError, match="offscreen"):
        render_frames(model, [data], width=too_wide, height=48)
    with pytest.raises(ValueError, match="camera"):
        render_frames(model, [data], camera="endoscope", width=64, height=48)
    with pytest.raises(ValueError, match="even"):
        write_video([np.zeros((47, 64, 3), np.uint8)], Path("x.mp4"), 10)
    with pytest.raises(ValueError, match=".mp4"):
        write_video([np.zeros((48, 64, 3), np.uint8)], Path("x.avi"), 10)
    with pytest.raises(ValueError, match="q_traj"):
        render_trajectory(np.zeros((4, 5)), ArmParams(), Path("x.mp4"))
    in_units_of_l0 = np.tile(ContinuumArm().rest_q() / ArmParams().rest_length_m, (2, 1))  # 1 m links
    with pytest.raises(ValueError, match=r"rows \[0, 1\] are not shapes of this arm"):
        render_trajectory(in_units_of_l0, ArmParams(), Path("x.mp4"))
    folded = np.tile(ContinuumArm().rest_q(), (2, 1))
    folded[1, :3] = [0.03, 0.0, -0.01]  # a link bent past pi
    with pytest.raises(ValueError, match=r"rows \[1\]"):
        render_trajectory(folded, ArmParams(), Path("x.mp4"))
    with pytest.raises(ValueError, match="mode"):
        render_trajectory(np.tile(ContinuumArm().rest_q(), (2, 1)), ArmParams(), Path("x.mp4"), mode="magic")


def test_write_video_and_png_round_trip(tmp_path: Path, scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, data = scene
    frames = render_frames(model, [data] * 5, camera="overview", width=64, height=48)
    path = tmp_path / "clip.mp4"
    assert write_video(frames, path, fps=10) == 5
    read = imageio.mimread(str(path))
    assert len(read) == 5 and read[0].shape == (48, 64, 3)
    # Lossy codec: close to the rendered frame on average.
    assert np.abs(read[0].astype(float) - frames[0].astype(float)).mean() < 12.0
    png = write_png(frames[0], tmp_path / "frame.png")
    np.testing.assert_array_equal(imageio.imread(str(png))[..., :3], frames[0])


@pytest.mark.parametrize("n_segments", [1, 3])
@pytest.mark.parametrize("n_bodies", [5, 10])
def test_kinematic_placement_matches_the_analytic_model(n_segments: int, n_bodies: int) -> None:
    params = ArmParams(n_segments=n_segments, n_bodies=n_bodies)
    arm = ContinuumArm(n_links=n_segments, rest_length_m=params.rest_length_m)
    model = load_scene_model(params, SceneParams(organs=(), pulsating=None))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(n_segments + 10 * n_bodies)
    L0 = params.rest_length_m
    # Random feasible links: bend up to 120 deg, any direction, elongation up to 60 %.
    beta = rng.uniform(0.0, 2.1, n_segments)
    alpha = rng.uniform(-np.pi, np.pi, n_segments)
    length = L0 * rng.uniform(1.0, 1.6, n_segments)
    rho = length / np.maximum(beta, 1e-9)
    q = np.stack([rho * (1 - np.cos(beta)) * np.cos(alpha), rho * (1 - np.cos(beta)) * np.sin(alpha),
                  rho * np.sin(beta)], axis=-1).reshape(-1)
    place_chain(model, data, shape_from_q(q, params.rest_length_m))
    base = data.site("base")
    R, p0 = base.xmat.reshape(3, 3), base.xpos
    ends = np.array([R.T @ (data.site(f"seg{i}_end").xpos - p0) for i in range(1, n_segments + 1)])
    expected = arm.link_frames(q)[0][1:]
    # The chain of N disks with the bend spread evenly over its hinge pairs approximates each arc (bends up
    # to 120 deg here); its segment ends agree with the analytic ones to a few percent of L0. A wrong axis,
    # sign or scale would be off by tens of percent.
    err = np.linalg.norm(ends - expected, axis=1).max() / L0
    assert err < 0.04


def test_render_trajectory_kinematic_writes_every_frame(tmp_path: Path) -> None:
    params = ArmParams(n_segments=2, n_bodies=5)
    arm = ContinuumArm(n_links=2, rest_length_m=params.rest_length_m)
    rest = arm.rest_q()
    bent = rest.copy()
    bent[:3] = [0.02, 0.0, 0.04]
    q = np.linspace(rest, bent, 6)
    path = tmp_path / "traj.mp4"
    n = render_trajectory(q, params, path, fps=6, camera="side", width=64, height=48)
    assert n == 6
    frames = imageio.mimread(str(path))
    assert len(frames) == 6
    # The arm moves: the first and last frames differ.
    assert np.abs(frames[0].astype(float) - frames[-1].astype(float)).mean() > 0.5
    assert render_trajectory(q, params, tmp_path / "longer.mp4", fps=6, duration_s=2.0, width=64,
                             height=48) == 12


def test_short_clip_runs_through_its_phases() -> None:
    events = []
    model, states = clip_states(ArmParams(n_segments=2, n_bodies=5), duration_s=2.0, fps=5, events=events)
    frames = render_frames(model, states, camera="overview", width=64, height=48)
    assert len(frames) == 10
    assert [e.what for e in events] == ["insert", "bend", "press", "jam", "release"]
    assert all(f.astype(float).std() > 10.0 for f in frames)


def test_cli_png_snapshot(tmp_path: Path) -> None:
    from stiffflop_mj.cli.main import main

    out = tmp_path / "snap.png"
    code = main(["render", "--out", str(out), "--width", "64", "--height", "48", "--duration", "1",
                 "--fps", "5", "--segments", "2", "--bodies", "5"])
    assert code == 0
    image = imageio.imread(str(out))
    assert image.shape[:2] == (48, 64) and image[..., :3].astype(float).std() > 10.0


def test_cli_names_an_unreadable_trajectory_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stiffflop_mj.cli.main import main

    garbage = tmp_path / "q.npy"
    garbage.write_bytes(b"not an array at all")
    assert main(["render", "--trajectory", str(garbage), "--out", str(tmp_path / "q.mp4")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--trajectory" in err and str(garbage) in err
    assert main(["render", "--trajectory", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "q.mp4")]) == 2
    assert "no such file" in capsys.readouterr().err
    folder = tmp_path / "video.mp4"
    folder.mkdir()
    assert main(["render", "--out", str(folder)]) == 2  # a folder, not a file name
    assert "folder" in capsys.readouterr().err
    assert not (tmp_path / "q.mp4").exists()


def test_cli_rejects_bad_output(tmp_path: Path) -> None:
    from stiffflop_mj.cli.render import run

    args = argparse.Namespace(out=tmp_path / "x.gif", duration=1.0, fps=5.0)
    with pytest.raises(ValueError, match="--out"):
        run(args)


@pytest.mark.slow
def test_full_default_clip(tmp_path: Path) -> None:
    from stiffflop_mj.cli.main import main

    out = tmp_path / "clip.mp4"
    assert main(["render", "--out", str(out), "--camera", "overview,tip", "--width", "320", "--height", "240"]) == 0
    frames = imageio.mimread(str(out), memtest=False)
    assert len(frames) == 300 and frames[0].shape == (240, 640, 3)


def test_render_trajectory_physics_mode(tmp_path: Path) -> None:
    params = ArmParams(n_segments=2, n_bodies=5)
    rest = ContinuumArm(n_links=2, rest_length_m=params.rest_length_m).rest_q()
    bent = rest.copy()
    bent[:3] = [0.015, 0.0, 0.045]
    path = tmp_path / "physics.mp4"
    n = render_trajectory(np.stack([rest, bent]), params, path, fps=4, duration_s=0.5, mode="physics",
                          width=64, height=48, settle_s=0.2, insertion_m=0.12)
    assert n == 2 and len(imageio.mimread(str(path))) == 2


def test_cli_renders_a_saved_trajectory(tmp_path: Path) -> None:
    from stiffflop_mj.cli.main import main

    rest = ContinuumArm(n_links=2, rest_length_m=ArmParams().rest_length_m).rest_q()
    bent = rest.copy()
    bent[3:] = [0.0, 0.02, 0.04]
    np.save(tmp_path / "q.npy", np.linspace(rest, bent, 4))
    out = tmp_path / "q.mp4"
    code = main(["render", "--trajectory", str(tmp_path / "q.npy"), "--out", str(out), "--width", "64",
                 "--height", "48", "--fps", "4", "--segments", "2", "--bodies", "5"])
    assert code == 0 and len(imageio.mimread(str(out))) == 4
    assert main(["render", "--trajectory", str(tmp_path / "q.npy"), "--out", str(tmp_path / "q.png")]) == 2


def test_markers_show_where_the_task_puts_them(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    """A marker in the arm base frame lands where the base site maps it: a bright green ball drawn at a
    point the arm's tip would reach colors the pixels there; a malformed marker is refused."""
    from stiffflop_mj.transfer.task import default_task_path, load_task

    model, data = scene
    site = model.site("base").id
    point = np.array([0.05, 0.0, 0.1])  # beside the arm (radius 16 mm), not inside it
    plain = render_frames(model, [data], camera="overview", width=160, height=120)[0].astype(int)
    marked = render_frames(model, [data], camera="overview", width=160, height=120,
                           markers=[Marker(tuple(point), 0.01, (0.0, 1.0, 0.0, 1.0))], marker_frame="base")[0]
    changed = np.abs(marked.astype(int) - plain).max(axis=2) > 40
    assert changed.sum() > 10
    green = marked[changed].astype(int)
    assert np.mean(green[:, 1] - green[:, 0]) > 40  # the new pixels are green
    # the same marker given in world coordinates draws the same picture
    world = data.site_xpos[site] + data.site_xmat[site].reshape(3, 3) @ point
    same = render_frames(model, [data], camera="overview", width=160, height=120,
                         markers=[Marker(tuple(world), 0.01, (0.0, 1.0, 0.0, 1.0))])[0]
    np.testing.assert_array_equal(same, marked)
    task = load_task(default_task_path("tip"))
    ms = task_markers(task, path_m=np.zeros((80, 3)) + 0.1)
    assert len(ms) == 2 + 1 + 1 + 40  # via-points, irrelevant, sphere, path dots
    with pytest.raises(ValueError, match="radius"):
        Marker((0.0, 0.0, 0.0), -1.0)
    with pytest.raises(ValueError, match="rgba"):
        Marker((0.0, 0.0, 0.0), 0.01, (0.0, 2.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="position"):
        Marker((0.0, np.nan, 0.0), 0.01)
    with pytest.raises(ValueError, match="marker_frame"):
        next(iter_frames(model, [data], markers=ms, marker_frame="nowhere"))
