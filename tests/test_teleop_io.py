"""`stiffflop teleop` at its edges: the viewer's MjSpec model, replayed files, options and output paths."""

import json

import numpy as np
import pytest

from stiffflop_mj.cli.main import main
from stiffflop_mj.teleop import (
    MARKS_KEY,
    MAX_VIA_MARKERS,
    ReplayInput,
    SessionView,
    TeleopParams,
    build_view_spec,
    middle_disk,
)
from stiffflop_mj.transfer import Demonstration, write_demo_csv


@pytest.mark.parametrize("n_links", [1, 3])
def test_view_model_is_the_surgical_scene_with_markers(n_links: int) -> None:
    params = TeleopParams(n_links=n_links, sphere_center_m=(0.03, 0.0, 0.07), sphere_radius_m=0.01)
    model = build_view_spec(params).compile()
    markers = [f"via{k}" for k in range(MAX_VIA_MARKERS)] + ["target"]
    assert all(model.body_mocapid[model.body(name).id] >= 0 for name in ["mount", *markers])
    assert model.nmocap == len(markers) + 1
    # the experiments' surgical scene: cavity, trocar, organs on their sensor plates
    names = {model.geom(i).name for i in range(model.ngeom)}
    assert {"floor", "wall_px", "wall_ny", "trocar_stave0", "proscribed"} <= names
    assert {model.body(i).name for i in range(model.nbody)} >= {"trocar", "organ_liver", "organ_balloon"}
    assert model.nflex == 2
    assert model.body(middle_disk(n_links)).id > 0
    assert {"overview", "side", "console"} <= {model.camera(i).name for i in range(model.ncam)}
    ids = [model.geom("proscribed").id]
    ids += [i for i in range(model.ngeom) if model.body(int(model.geom_bodyid[i])).name in markers]
    # the markers and the sphere are visual only: group 2, no contacts
    assert np.all(model.geom_group[ids] == 2)
    assert not np.any(model.geom_contype[ids]) and not np.any(model.geom_conaffinity[ids])
    assert model.geom_size[model.geom("proscribed").id][0] == pytest.approx(0.01)
    plain = build_view_spec(TeleopParams(n_links=n_links)).compile()
    assert "proscribed" not in {plain.geom(i).name for i in range(plain.ngeom)}


def test_view_layout_is_the_experiments_scene_for_the_task() -> None:
    """The task frame's origin is the cannula's inner mouth of the scene ``scene_for_task`` lays out, the
    arm along the trocar axis into the cavity, the liver under the deepest point."""
    from stiffflop_mj.physics import scene_for_task

    params = TeleopParams()
    points = np.array([[0.02, 0.01, 0.14], [-0.01, 0.03, 0.12]])
    view = SessionView(params, points_m=points)
    tip = np.array([0.0, 0.0, params.arm_length_m - params.standoff_m])
    expected = scene_for_task(np.vstack([tip, points]), arm_radius_m=0.016)
    assert view.scene == expected
    inner_mouth = expected.port_center_m + 0.5 * expected.trocar_length_m * expected.port_axis
    np.testing.assert_allclose(view.to_world([0.0, 0.0, 0.0]), inner_mouth, atol=1e-12)
    np.testing.assert_allclose(view.to_world([0.0, 0.0, 1.0]) - inner_mouth, expected.port_axis, atol=1e-12)
    np.testing.assert_allclose(view.to_task(view.to_world(points)), points, atol=1e-12)
    deepest = view.to_world(points[0])
    liver = view.data.body("organ_liver").xpos
    assert np.linalg.norm(deepest[:2] - liver[:2]) < 1e-9 and deepest[2] > liver[2]


def test_console_camera_sees_the_trocar_the_arm_and_the_task() -> None:
    """Every point of interest projects inside the console camera's image."""
    params = TeleopParams(sphere_center_m=(0.04, 0.07, 0.09), sphere_radius_m=0.025)
    via = np.array([[0.05, 0.03, 0.13], [-0.02, 0.07, 0.14]])
    view = SessionView(params, points_m=via)
    view.show(params.start_q())
    m, d = view.model, view.data
    cam = m.camera("console").id
    R = d.cam_xmat[cam].reshape(3, 3)
    half = np.tan(np.radians(m.cam_fovy[cam] / 2))
    pts = [d.body("trocar").xpos, d.site("base").xpos, d.site("tip").xpos, *view.to_world(via),
           view.to_world(np.array(params.sphere_center_m))]  # fmt: skip
    for p in pts:
        local = R.T @ (p - d.cam_xpos[cam])
        assert local[2] < 0  # in front of the camera (it looks along its -z)
        assert abs(local[0] / -local[2]) < half * 4 / 3 and abs(local[1] / -local[2]) < half


@pytest.mark.parametrize("n_links", [1, 3])
def test_view_poses_the_arm_on_the_kinematic_backbone(n_links: int) -> None:
    """The shown arm (mount at the base pose, chain on the link shapes) follows ContinuumArm(with_base),
    in the task frame; unused via-point markers are hidden (transparent), not moved away."""
    params = TeleopParams(n_links=n_links)
    arm = params.arm()
    view = SessionView(params)
    rng = np.random.default_rng(7)
    for _ in range(3):
        q = params.start_q()
        q[:3] = rng.normal(0.0, 0.3, 3)
        q[6:] += rng.normal(0.0, 0.008, 3 * n_links)
        q[8::3] += 0.01
        q = arm.clip_to_limits(q)
        target = np.array([0.01, -0.02, 0.1])
        view.show(q, target, [np.array([0.0, 0.0, 0.05])])
        frames, _ = arm.link_frames(q)
        np.testing.assert_allclose(view.to_task(view.data.site("base").xpos), frames[0], atol=1e-12)
        ends = [view.to_task(view.data.site(f"seg{i}_end").xpos) for i in range(1, n_links + 1)]
        np.testing.assert_allclose(ends, frames[1:], atol=2e-4)  # the disk chain's discretization
        np.testing.assert_allclose(view.to_task(view.data.site("tip").xpos), frames[-1], atol=2e-4)
        np.testing.assert_allclose(view.to_task(view.data.body("target").xpos), target, atol=1e-12)
        np.testing.assert_allclose(view.to_task(view.data.body("via0").xpos), [0.0, 0.0, 0.05], atol=1e-12)
        assert view.model.geom_rgba[view.model.geom("via0_geom").id, 3] > 0
        assert view.model.geom_rgba[view.model.geom("via1_geom").id, 3] == 0.0  # hidden
        assert abs(view.data.body("via1").xpos[2]) < 1.0  # not parked far away


def test_view_organ_contact_forces_when_the_arm_presses_on_the_liver() -> None:
    """An arm posed through the liver's top feels a contact force from it; one above it, none."""
    params = TeleopParams()
    q = params.start_q()
    view = SessionView(params)
    view.show(q)
    assert view.step_organs(0.05) == {"organ_balloon": 0.0, "organ_liver": 0.0}
    gap = view.data.site("tip").xpos[2] - view.data.body("organ_liver").xpos[2]
    assert gap > 0.0
    q[5] += 0.02  # 20 mm deeper: well past the 10 mm the scene leaves between the arm and the liver
    view.show(q)
    force = view.step_organs(0.05)
    assert force["organ_liver"] > 0.05 and force["organ_balloon"] == 0.0


def _demo_file(tmp_path, name, *, marks=None, scale=1.0, arm_length_m=None):
    t = np.linspace(0.0, 1.0, 20)
    pos = np.stack([0.01 * t, 0.0 * t, 0.13 + 0.01 * t], axis=1) * scale
    meta = {"source": "stiffflop teleop"} if marks is None else {"source": "stiffflop teleop", MARKS_KEY: marks}
    path = tmp_path / name
    write_demo_csv(Demonstration(t=t, positions=pos, metadata=meta, demonstrator_arm_length_m=arm_length_m), path)
    return path


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("stiffflop teleop: error: ") and len(err.splitlines()) == 1, err
    return err


def test_replay_errors_are_one_line(tmp_path, capsys) -> None:
    missing = tmp_path / "missing.csv"
    assert main(["teleop", "--input", "replay", "--replay", str(missing)]) == 2
    assert str(missing) in _one_line_error(capsys)
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("not,a,demonstration\n1,2,3\n")
    assert main(["teleop", "--input", "replay", "--replay", str(garbage)]) == 2
    assert str(garbage) in _one_line_error(capsys)
    bad_marks = _demo_file(tmp_path, "marks.csv", marks="[0.2, oops")
    assert main(["teleop", "--input", "replay", "--replay", str(bad_marks)]) == 2
    err = _one_line_error(capsys)
    assert str(bad_marks) in err and MARKS_KEY in err
    far = tmp_path / "far.csv"
    far.write_text(_demo_file(tmp_path, "near.csv").read_text().replace("0.13", "130000000000.0", 1))
    assert main(["teleop", "--input", "replay", "--replay", str(far)]) == 2
    assert str(far) in _one_line_error(capsys)


def test_replay_marks_and_errors_through_the_api(tmp_path) -> None:
    path = _demo_file(tmp_path, "ok.csv", marks=json.dumps([None, 0.25]))
    replay = ReplayInput.from_csv(path)
    assert replay.mark_times_s.tolist() == [0.25] and replay.duration_s == pytest.approx(1.0)
    with pytest.raises(ValueError, match="marks.csv: metadata teleop_marks_t"):
        ReplayInput.from_csv(_demo_file(tmp_path, "marks.csv", marks='{"a": 1}'))
    with pytest.raises(ValueError, match="demo: expected a Demonstration"):
        ReplayInput("session.csv")  # type: ignore[arg-type]


def test_replay_scales_a_recording_from_another_arm(tmp_path, capsys) -> None:
    """A demonstrator recording (1 m arm) is replayed at the session arm's scale; a metre-scale file
    without its demonstrator length is refused with the file's name."""
    session = ReplayInput.from_csv(_demo_file(tmp_path, "session.csv"), arm_length_m=0.15)
    np.testing.assert_array_equal(session.path_m, session.demo.positions)  # recorded at this arm's scale
    big = _demo_file(tmp_path, "demonstrator.csv", scale=1 / 0.15, arm_length_m=1.0)
    replay = ReplayInput.from_csv(big, arm_length_m=0.15)
    np.testing.assert_allclose(replay.path_m, session.path_m, rtol=1e-12)
    unscaled = _demo_file(tmp_path, "unscaled.csv", scale=1 / 0.15)
    assert main(["teleop", "--input", "replay", "--replay", str(unscaled)]) == 2
    err = _one_line_error(capsys)
    assert str(unscaled) in err and "demonstrator_arm_length_m" in err
    assert main(["teleop", "--input", "replay", "--replay", str(big), "--duration", "0.2"]) == 0
    assert "teleop (replay): 21 steps" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--duration", "0"], "--duration: must be a finite number > 0"),
        (["--rate", "nan"], "--rate: must be a finite number > 0"),
        (["--speed", "-1"], "--speed: must be a finite number > 0"),
        (["--links", "0"], "--links: must be >= 1"),
        (["--record-every", "0"], "--record-every: must be >= 1"),
        (["--sphere", "0", "0", "0.1", "0"], "--sphere: expected a finite centre and a radius > 0"),
        (["--rate", "100000"], "--rate: at most 1000 Hz"),
        (["--replay", "session.csv"], "is read only with --input replay"),
        (["--snapshot", "final.jpg"], "--snapshot final.jpg: expected a .png file"),
        (["--video", "session.avi"], "--video session.avi: expected a .mp4 file"),
    ],
)
def test_bad_options_fail_before_the_session(options, message, capsys) -> None:
    assert main(["teleop", *options]) == 2
    assert message in _one_line_error(capsys)


def test_output_paths_are_checked_before_the_session(tmp_path, capsys) -> None:
    assert main(["teleop", "--record", str(tmp_path)]) == 2
    assert "--record" in _one_line_error(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["teleop", "--video", str(blocker / "session.mp4")]) == 2
    assert "is not a folder" in _one_line_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing left behind


def test_a_recording_sparser_than_a_demonstration_allows_is_still_written(tmp_path, capsys) -> None:
    out = tmp_path / "r.csv"
    assert main(["teleop", "--duration", "0.5", "--record", str(out), "--record-every", "100000"]) == 0
    assert "recording every 6" in capsys.readouterr().out  # 51 steps: every 6th and the last is 10 rows
    rows = [line for line in out.read_text().splitlines() if line and not line.startswith("#")]
    assert len(rows) - 1 >= 10  # the header, then at least a demonstration's rows


def test_help_shows_every_default(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["teleop", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for shown in ("(default: scripted)", "(default: 100.0)", "(default: 0.05)", "(default: 3.0)", "(default: 3)",
                  "tip.json)"):
        assert shown in text, shown


def test_keyboard_queue_applies_every_press_once_in_order() -> None:
    """Presses that come faster than the control rate are all applied, in order: the moves queued since
    the last poll together, at most one mark / unmark / quit per poll."""
    from stiffflop_mj.teleop import KeyboardInput

    src = KeyboardInput(step_m=0.002)
    src.start(np.zeros(3))
    for seq, action in enumerate(["+x", "+x", "mark", "unmark", "+z", "mark", "home", "-y"], start=1):
        src.press(action, seq)
    first, second, third, fourth = (src.poll(0.01 * k) for k in range(4))
    np.testing.assert_allclose(first.position_m, [0.004, 0.0, 0.0])
    assert first.mark and not first.unmark
    assert second.unmark and not second.mark
    np.testing.assert_allclose(third.position_m, [0.004, 0.0, 0.002])
    assert third.mark
    np.testing.assert_allclose(fourth.position_m, [0.0, -0.002, 0.0])  # home, then -y
    assert [a for _, a, _ in src.applied] == ["+x", "+x", "mark", "unmark", "+z", "mark", "home", "-y"]
    assert [s for _, _, s in src.applied] == list(range(1, 9))
    assert [t for t, _, _ in src.applied] == [0.0, 0.0, 0.0, 0.01, 0.02, 0.02, 0.03, 0.03]


def test_console_server_routes_and_deduplicates_by_sequence_number() -> None:
    import json as _json
    import urllib.error
    import urllib.request

    from stiffflop_mj.teleop import KEY_ACTIONS, ConsoleServer, KeyboardInput

    src = KeyboardInput()
    src.start(np.zeros(3))
    server = ConsoleServer(src, lambda: {"line": "ok", "applied": len(src.applied)}, lambda: b"jpeg", port=0)
    try:
        def post(path: str, body: bytes) -> tuple[int, dict]:
            req = urllib.request.Request(server.url.rstrip("/") + path, data=body, method="POST")
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    return r.status, _json.loads(r.read())
            except urllib.error.HTTPError as err:
                return err.code, _json.loads(err.read())

        page = urllib.request.urlopen(server.url, timeout=10).read().decode()
        assert all(f'"{k}": "{a}"' in page for k, a in KEY_ACTIONS.items())
        assert urllib.request.urlopen(server.url + "frame.jpg", timeout=10).read() == b"jpeg"
        assert post("/command", b'{"seq": 1, "action": "+x"}') == (200, {"ok": True, "seq": 1, "queued": True})
        assert post("/command", b'{"seq": 1, "action": "+x"}')[1]["queued"] is False  # a resend: once only
        assert post("/command", b'{"seq": 2, "action": "mark"}')[1]["queued"] is True
        assert post("/command", b'{"seq": 3, "action": "jump"}')[0] == 400
        assert post("/command", b"not json")[0] == 400
        src.poll(0.0)
        status = _json.loads(urllib.request.urlopen(server.url + "status", timeout=10).read())
        assert status == {"line": "ok", "applied": 2, "last_seq": 2, "frame": 0}
        assert post("/closed", b"")[0] == 200 and server.closed.is_set()
        assert src.poll(0.01).quit
    finally:
        server.close()


def test_console_status_line_is_made_of_its_figures() -> None:
    from stiffflop_mj.teleop import TeleopController, console_status

    params = TeleopParams(sphere_center_m=(0.04, 0.07, 0.09), sphere_radius_m=0.025)
    c = TeleopController(params)
    info = c.step(c.tip_m + [0.001, 0.0, 0.0])
    s = console_status(1.23, info, {"organ_liver": 0.123456, "organ_balloon": 0.0}, 2, 7)
    assert s["tip_mm"] == [round(1e3 * x, 1) for x in info.tip_m]
    assert s["sphere_mm"] == round(1e3 * info.body_sphere_distance_m, 1)
    # an independent distance: the sphere to the nearest backbone sample, less both radii
    pts = np.asarray(c.arm.backbone(c.q, 200))
    expected = np.min(np.linalg.norm(pts - params.sphere_center_m, axis=1)) - 0.025 - c.arm.radius_m
    assert s["sphere_mm"] == pytest.approx(1e3 * expected, abs=0.1)
    assert s["line"] == (f"t 1.23 s | tip {s['tip_mm'][0]:.1f}, {s['tip_mm'][1]:.1f}, {s['tip_mm'][2]:.1f} mm | "
                         f"sphere {s['sphere_mm']:.1f} mm | liver 0.12 N | balloon 0.00 N | via-points 2 | commands 7")


def test_session_in_the_scene_logs_the_liver_contact_and_records_it(tmp_path) -> None:
    """A scripted tip pushed 25 mm deeper, onto the liver laid out 10 mm below the arm: the log's contact
    force rises from 0 (and the balloon's stays 0); the session file holds the same figures."""
    from stiffflop_mj.teleop import ScriptedInput, TeleopController, run_session, write_session_json

    params = TeleopParams()
    controller = TeleopController(params)
    view = SessionView(params)
    script = ScriptedInput([0.0, 1.0, 1.3], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.025], [0.0, 0.0, 0.025]], relative=True)
    log = run_session(controller, script, duration_s=1.3, view=view)
    assert log.organ_names == ("organ_balloon", "organ_liver")
    liver = log.organ_force_n[:, 1]
    assert liver[0] == 0.0 and liver[-1] > 0.1
    assert np.all(log.organ_force_n[:, 0] == 0.0)
    path = write_session_json(log, tmp_path / "s.csv", every=10)
    saved = json.loads(path.read_text())
    rows = list(range(0, log.n_steps, 10)) + ([log.n_steps - 1] if (log.n_steps - 1) % 10 else [])
    np.testing.assert_allclose(saved["t_s"], log.t_s[rows], atol=1e-9)
    np.testing.assert_allclose(saved["organ_force_n"]["organ_liver"], liver[rows], atol=6e-5)
    assert saved["body_sphere_distance_m"] is None  # no sphere
    assert saved["ended_by"] == "duration" and saved["commands"] == []


def test_zyx_matrix_is_the_kinematics_euler_matrix() -> None:
    from stiffflop_mj.kinematics.link import euler_to_matrix
    from stiffflop_mj.teleop.scene import zyx_matrix

    for eta in np.random.default_rng(3).normal(0.0, 1.5, (20, 3)):
        np.testing.assert_allclose(zyx_matrix(eta), euler_to_matrix(eta), atol=1e-14)


def test_organs_are_not_stepped_while_the_arm_is_far_and_settled() -> None:
    """Far from the organs (after the start's settling) the physics is skipped: the organs' state is
    unchanged and the forces are 0; near one, it runs."""
    params = TeleopParams()
    view = SessionView(params)
    q = params.start_q()
    body = params.arm().backbone(q, 5)
    view.show(q, forward=False)
    for _ in range(round(1.2 / params.dt_s)):
        view.step_organs(params.dt_s, body)
    before = view.data.qpos.copy()
    assert view.step_organs(params.dt_s, body) == {"organ_balloon": 0.0, "organ_liver": 0.0}
    np.testing.assert_array_equal(view.data.qpos, before)
    q[5] += 0.02  # the arm onto the liver: simulated again, with a contact force
    view.show(q, forward=False)
    assert view.step_organs(params.dt_s, params.arm().backbone(q, 5))["organ_liver"] > 0.0
    assert not np.array_equal(view.data.qpos, before)
