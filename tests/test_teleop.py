"""Live teleoperation: the per-step nullspace controller, the input sources, recording and the CLI.

Tolerances (arm of 3 x 50 mm, 100 Hz control, tip speeds <= 5 cm/s, i.e. <= 0.5 mm per step):
- tip: 0.5 mm (0.33 % of the arm length, well inside 1 %): one damped Gauss-Newton
  correction per step leaves a second-order residual of a 0.5 mm move plus what the lower-priority
  tasks' switching costs; measured max ~0.02-0.15 mm.
- trocar: 0.1 mm (1e-4 m): the top-priority task, solved exactly up to linearization; measured ~0.005-0.04 mm.
- physics (the links' motion tracked by the shape controller on the MuJoCo arm, gravity on): mean tip
  error < 2 mm (1.3 % of the arm; measured ~0.6 mm) on the default script.
- via-point: the body within 2 mm of a marked via-point once the tip is 0.5 s past it (measured
  ~0.4 mm), against > 10 mm (measured ~19 mm) without the via-point task on the same input.
- sphere: no entry (clearance > 0) where the same input without the sphere task enters by > 5 mm.
"""

import json
import time

import numpy as np
import pytest

from stiffflop_mj.kinematics import TrocarTask
from stiffflop_mj.teleop import (
    KEYMAP,
    ArmPose,
    KeyboardInput,
    ReplayInput,
    ScriptedInput,
    SessionView,
    TeleopController,
    TeleopParams,
    TipCommand,
    default_script,
    physics_check,
    recording_step,
    run_session,
    session_demonstration,
    studio_panel,
)
from stiffflop_mj.transfer import read_demo_csv, write_demo_csv

TIP_TOL_M = 5e-4
TROCAR_TOL_M = 1e-4


@pytest.fixture(scope="module")
def marked_session():
    """The default scripted session (5 s, mark at 1.5 s) with and without the via-point task."""
    out = {}
    for use in (True, False):
        ctrl = TeleopController(TeleopParams(use_via_points=use))
        script = default_script(ctrl.tip_m, duration_s=5.0)
        out[use] = (ctrl, script, run_session(ctrl, script, duration_s=5.0, input_name="scripted"))
    return out


def test_pose_matches_the_kinematics():
    """The controller's per-configuration evaluation equals ContinuumArm(with_base=True) (points, tip,
    Jacobians)."""
    params = TeleopParams()
    arm = params.arm()
    rng = np.random.default_rng(3)
    for _ in range(4):
        q = arm.rest_q()
        q[:6] = rng.normal(0.0, 0.4, 6)
        q[6:] += rng.normal(0.0, 0.02, 9)
        pose = TeleopController(params).pose(q)
        assert isinstance(pose, ArmPose)
        s = np.array([0.0, 0.37, 1.0, 1.5, 2.99, 3.0])
        np.testing.assert_allclose(pose.points(s), arm.point(q, s), atol=1e-14)
        np.testing.assert_allclose(pose.tip(), arm.forward(q)[0], atol=1e-14)
        np.testing.assert_allclose(pose.jacobians(s), arm.jacobian(q, s), atol=1e-12)


def test_tip_follows_and_trocar_holds(marked_session):
    ctrl, script, log = marked_session[True]
    cmd = np.array([script.position(t) for t in log.t_s])
    assert np.linalg.norm(log.tip_m - cmd, axis=1).max() < TIP_TOL_M  # the script is within the speed limit
    assert log.tip_error_m.max() < TIP_TOL_M
    # independent oracle: ik.TrocarTask's nearest backbone point on the full arm with base
    arm, port = ctrl.arm, np.asarray(ctrl.params.port_m)
    task = TrocarTask(port)
    dist = [np.linalg.norm(arm.point(q, task.nearest_s(arm, q)) - port) for q in log.q[::10]]
    assert max(dist) < TROCAR_TOL_M
    assert log.trocar_error_m.max() < TROCAR_TOL_M
    # the port stays on the body (past the base), the configuration within the limits
    assert all(task.nearest_s(arm, q) > 0.05 for q in log.q[::25])
    assert arm.feasible(log.q).all()


def test_marked_via_point_is_honoured(marked_session):
    ctrl, script, log = marked_session[True]
    (t_mark,) = script.mark_times_s
    assert log.marks_t_s.tolist() == [pytest.approx(t_mark)]
    via = log.via_points_m[0]
    i_mark = int(np.argmin(np.abs(log.t_s - t_mark)))
    assert np.linalg.norm(via - log.tip_m[i_mark - 1]) < 1e-3  # the tip position when marked
    after = log.t_s >= t_mark + 0.5
    tip_away = np.linalg.norm(log.tip_m[after] - via, axis=1)
    assert tip_away.min() > 0.01 and tip_away.max() > 0.025  # the tip went on, 1 to 4 cm away
    body = ctrl.arm.backbone(log.q[after][::5], 60)
    d = np.linalg.norm(body - via, axis=-1).min(axis=-1)
    assert d.max() < 2e-3
    # without the via-point task the same input leaves the via-point behind (measured ~19 mm)
    ctrl0, _, log0 = marked_session[False]
    d0 = np.linalg.norm(ctrl0.arm.backbone(log0.q[after][::5], 60) - via, axis=-1).min(axis=-1)
    assert d0.max() > 0.01
    # and the body control costs the tip nothing measurable
    assert log.tip_error_m.max() < TIP_TOL_M


def test_sphere_is_not_entered():
    """The tip sweeps sideways; pivoting in the trocar the straight body would cut through the sphere."""
    res = {}
    for use in (True, False):
        p = TeleopParams(sphere_center_m=(0.03, 0.0, 0.065), sphere_radius_m=0.012, use_sphere=use)
        ctrl = TeleopController(p)
        tip0 = ctrl.tip_m
        script = ScriptedInput([0.0, 2.0], [tip0, tip0 + [0.06, 0.0, -0.01]])
        log = run_session(ctrl, script, duration_s=2.5)
        body = ctrl.arm.backbone(log.q[::5], 60)
        res[use] = np.linalg.norm(body - p.sphere_center_m, axis=-1).min() - p.sphere_radius_m
        assert log.tip_error_m.max() < TIP_TOL_M and log.trocar_error_m.max() < TROCAR_TOL_M
    assert res[False] < -0.005  # without the inequality task the body enters by > 5 mm
    assert res[True] > 0.0


def test_physics_check_of_the_default_session(marked_session):
    _, _, log = marked_session[True]
    check = physics_check(log)
    assert check["tip_error_m"]["mean"] < 2e-3
    assert check["tip_vs_kinematic_m"]["max"] >= check["tip_vs_kinematic_m"]["mean"] > 0.0
    assert check["trocar_error_m_max"] < 1e-3
    assert len(check["via_distance_m_max"]) == 1


def test_pressures_match_the_shape_controller():
    """The actuation task's static pressure map is the shape controller's inverse statics (no gravity)."""
    from stiffflop_mj.physics.arm_model import ArmParams
    from stiffflop_mj.physics.control import ShapeController

    ctrl = TeleopController(TeleopParams())
    sc = ShapeController(ArmParams())
    rng = np.random.default_rng(5)
    for _ in range(3):
        q = ctrl.q.copy()
        q[6:] += rng.normal(0.0, 0.004, 9)
        q[8::3] += 0.01  # elongated enough for every chamber to push
        u = ctrl.pressures(q)
        assert np.all((u > 0) & (u < 1))  # inside the box, where the feedforward is not clipped
        np.testing.assert_allclose(u * ArmParams().p_max_pa, sc.feedforward(q[6:]), rtol=1e-9)


def test_actuation_limits_keep_shapes_holdable():
    """Reaching far sideways and down: without the actuation task the links bend without the elongation
    the chambers need (negative pressures); with it they stay in the pressure box, the tip unaffected."""
    res = {}
    for act in (True, False):
        ctrl = TeleopController(TeleopParams(actuation_limits=act))
        tip0 = ctrl.tip_m
        log = run_session(ctrl, ScriptedInput([0.0, 2.0], [tip0, tip0 + [0.08, 0.0, -0.05]]), duration_s=2.2)
        assert log.tip_error_m.max() < TIP_TOL_M and log.trocar_error_m.max() < TROCAR_TOL_M
        res[act] = np.array([ctrl.pressures(q) for q in log.q])
        u = log.chamber_pressures()
        beyond = int(np.sum(np.any((u < 0.0) | (u > 1.0), axis=(1, 2))))
        assert log.summary()["steps_beyond_chamber_range"] == beyond
        assert ("shapes the chambers cannot hold" in log.summary_line()) == (beyond > 0)
        if not act:  # the tip wins over the chambers' range: the summary says so
            assert beyond > 0
    assert res[False].min() < -0.05
    assert res[True].min() > -0.02 and res[True].max() < 0.92


def test_default_script_follows_a_task_cut():
    """With a task 'cut' polyline the script approaches its first point, then follows it at constant speed."""
    from stiffflop_mj.transfer.task import Task

    cut = [[0.02, 0.0, 0.15], [0.02, 0.02, 0.15], [0.02, 0.0, 0.15], [0.04, 0.0, 0.15]]
    task = Task([[0.0, 0.0, 0.1]], [], [0.1, 0.1, 0.0], 0.01, 50.0, 4.0, 10, cut_m=cut)
    tip0 = np.array([0.0, 0.0, 0.13])
    script = default_script(tip0, duration_s=4.0, task=task)
    script.start(tip0)
    np.testing.assert_allclose(script.position(0.0), tip0)
    np.testing.assert_allclose(script.position(0.3 * 4.0), cut[0], atol=1e-6)
    np.testing.assert_allclose(script.position(4.0), cut[-1])
    np.testing.assert_allclose(script.position(0.3 * 4.0 + 0.7 * 4.0 / 6), [0.02, 0.01, 0.15], atol=1e-6)
    assert script.mark_times_s.tolist() == [pytest.approx(0.6)]


def test_tip_fixture_keeps_the_target_out_of_the_sphere():
    p = TeleopParams(sphere_center_m=(0.0, 0.0, 0.2), sphere_radius_m=0.02)
    ctrl = TeleopController(p)
    clamped = ctrl.clamp_target([0.0, 0.005, 0.19])
    assert np.linalg.norm(clamped - p.sphere_center_m) == pytest.approx(0.02)
    np.testing.assert_array_equal(ctrl.clamp_target([0.1, 0.0, 0.1]), [0.1, 0.0, 0.1])


def test_recorded_session_round_trips_and_replays(marked_session, tmp_path):
    _, _, log = marked_session[True]
    path = tmp_path / "session.csv"
    write_demo_csv(session_demonstration(log, extra={"task": "tip.json"}), path)
    demo = read_demo_csv(path)
    np.testing.assert_array_equal(demo.t, log.t_s)
    np.testing.assert_array_equal(demo.positions, log.tip_m)
    assert demo.demonstrator_arm_length_m is None  # already at the soft arm's scale
    np.testing.assert_allclose(json.loads(demo.metadata["via_points_m"]), log.via_points_m, atol=1e-9)
    assert demo.metadata["task"] == "tip.json" and demo.metadata["input"] == "scripted"
    # the replay re-marks the via-point at the same time and drives the tip along the recording
    replay = ReplayInput(demo)
    np.testing.assert_allclose(replay.mark_times_s, log.marks_t_s)
    ctrl = TeleopController(TeleopParams())
    log2 = run_session(ctrl, replay, duration_s=None)
    assert log2.n_steps == log.n_steps
    assert np.linalg.norm(log2.tip_m - log.tip_m, axis=1).max() < 2 * TIP_TOL_M
    np.testing.assert_allclose(log2.via_points_m, log.via_points_m, atol=1e-3)
    # via-points preset before the session are recorded with a null mark time and not replayed
    ctrl = TeleopController(TeleopParams())
    ctrl.mark([0.0, 0.0, 0.1])
    preset = run_session(ctrl, ReplayInput(demo), duration_s=2.0)
    assert np.isnan(preset.marks_t_s[0]) and len(preset.via_points_m) == 2
    again = read_demo_csv(_write(session_demonstration(preset), tmp_path / "preset.csv"))
    np.testing.assert_allclose(ReplayInput(again).mark_times_s, [log.marks_t_s[0]])
    # decimated recording keeps the last sample
    sparse = session_demonstration(log, every=7)
    assert sparse.t[-1] == log.t_s[-1] and sparse.n_samples == len(range(0, log.n_steps, 7)) + 1


def _write(demo, path):
    write_demo_csv(demo, path)
    return path


def test_keyboard_input_steps_marks_and_quits():
    src = KeyboardInput(step_m=0.002)
    tip0 = np.array([0.0, 0.0, 0.13])
    src.start(tip0)
    right, up, page_up = 262, 265, 266  # GLFW codes
    assert (KEYMAP[right], KEYMAP[up], KEYMAP[page_up]) == ("+x", "+y", "+z")
    src.key_callback(right)
    src.key_callback(right)
    src.key_callback(up)
    src.key_callback(page_up)
    src.key_callback(ord("W"))  # a viewer key: ignored
    cmd = src.poll(0.0)
    np.testing.assert_allclose(cmd.position_m, tip0 + [0.004, 0.002, 0.002])
    assert not cmd.mark
    src.press("mark")
    assert src.poll(0.01).mark and not src.poll(0.02).mark
    src.press("home")
    np.testing.assert_allclose(src.poll(0.03).position_m, tip0)
    with pytest.raises(ValueError, match="action"):
        src.press("jump")
    # a session driven by key presses: the tip moves 1 cm in +x within the speed limit, one mark, quit
    ctrl = TeleopController(TeleopParams())
    src = KeyboardInput(step_m=0.002)
    for _ in range(5):
        src.press("+x")
    src.press("mark")

    class QuitLater:
        def start(self, tip):
            src.start(tip)

        def poll(self, t):
            if t >= 0.5:
                src.press("quit")
            return src.poll(t)

    log = run_session(ctrl, QuitLater(), duration_s=None)
    assert log.t_s[-1] == pytest.approx(0.49)
    np.testing.assert_allclose(log.tip_m[-1], ctrl.params.start_q()[3:6] + [0.01, 0.0, 0.15], atol=2e-4)
    assert len(log.via_points_m) == 1
    # mark twice, drop the last one: one via-point left, its column kept
    ctrl = TeleopController(TeleopParams())
    src = KeyboardInput()
    script = iter(["mark", "+x", "mark", "unmark"])

    class Actions:
        def start(self, tip):
            src.start(tip)

        def poll(self, t):
            action = next(script, None)
            if action is not None:
                src.press(action)
            return src.poll(t)

    log = run_session(ctrl, Actions(), duration_s=0.2)
    assert len(log.via_points_m) == 1 and log.marks_t_s.tolist() == [0.0]
    assert log.via_distances_m.shape == (log.n_steps, 1) and np.isfinite(log.via_distances_m).all()


def test_velocity_commands_and_speed_limit():
    class Velocity:
        def start(self, tip):
            pass

        def poll(self, t):
            return TipCommand(velocity_m_per_s=[0.0, 0.02, 0.0])

    ctrl = TeleopController(TeleopParams())
    tip0 = ctrl.tip_m
    log = run_session(ctrl, Velocity(), duration_s=1.0)
    np.testing.assert_allclose(log.tip_m[-1] - tip0, [0.0, 0.02 * log.t_s[-1] + 0.0002, 0.0], atol=3e-4)
    # a 3 cm jump of the command is followed at the speed limit (5 cm/s = 0.5 mm per step)
    ctrl = TeleopController(TeleopParams())
    tip0 = ctrl.tip_m
    jump = ScriptedInput([0.0, 1.0], [tip0 + [0.03, 0, 0], tip0 + [0.03, 0, 0]])
    log = run_session(ctrl, jump, duration_s=1.0)
    steps = np.linalg.norm(np.diff(log.target_m, axis=0), axis=1)
    assert steps.max() <= 0.05 / 100 + 1e-12
    np.testing.assert_allclose(log.tip_m[-1], tip0 + [0.03, 0, 0], atol=1e-4)


def test_every_step_is_solved_and_timed():
    """Each control step of a session with the trocar, a via-point and the sphere is solved and its solve
    time recorded (the rate itself is measured by experiments/bench_teleop.py, not here)."""
    p = TeleopParams(sphere_center_m=(0.03, 0.0, 0.065), sphere_radius_m=0.012)
    ctrl = TeleopController(p)
    tip0 = ctrl.tip_m
    script = ScriptedInput([0.0, 1.0], [tip0, tip0 + [0.03, 0.0, 0.0]], mark_times_s=[0.2])
    log = run_session(ctrl, script, duration_s=1.0)
    assert log.n_steps == round(1.0 * p.control_rate_hz) + 1  # t = 0 and every period to 1 s
    solve = np.asarray(log.solve_time_s)
    assert solve.shape == (log.n_steps,) and np.all(np.isfinite(solve)) and np.all(solve > 0)


def test_bad_inputs():
    with pytest.raises(ValueError, match="sphere_center_m"):
        TeleopParams(sphere_center_m=(0, 0, 0.1))
    with pytest.raises(ValueError, match="standoff_m"):
        TeleopParams(standoff_m=0.06)
    with pytest.raises(ValueError, match="port_m"):
        TeleopParams(port_m=(0, 0))
    with pytest.raises(ValueError, match="not both"):
        TipCommand(position_m=[0, 0, 0.1], velocity_m_per_s=[0, 0, 0])
    with pytest.raises(ValueError, match="position_m"):
        TipCommand(position_m=[0, np.nan, 0.1])
    with pytest.raises(ValueError, match="strictly increasing"):
        ScriptedInput([0.0, 0.0], [[0, 0, 0.1], [0, 0, 0.1]])
    with pytest.raises(ValueError, match="positions_m"):
        ScriptedInput([0.0, 1.0], [[0, 0, 0.1]])
    ctrl = TeleopController(TeleopParams())
    with pytest.raises(ValueError, match="target_m"):
        ctrl.step([0.0, 0.1])
    with pytest.raises(ValueError, match="duration_s"):
        run_session(ctrl, KeyboardInput(), duration_s=-1.0)
    with pytest.raises(ValueError, match="step_m"):
        KeyboardInput(step_m=0.0)


def test_cli_scripted_headless(tmp_path, capsys):
    from stiffflop_mj.cli.main import main

    out = tmp_path / "session.csv"
    assert main(["teleop", "--input", "scripted", "--duration", "2", "--record", str(out)]) == 0
    text = capsys.readouterr().out
    assert "teleop (scripted): 201 steps" in text and "trocar error max" in text
    demo = read_demo_csv(out)
    assert demo.n_samples == 201 and len(json.loads(demo.metadata["via_points_m"])) == 1
    assert main(["teleop", "--input", "replay", "--replay", str(out), "--no-sphere"]) == 0
    assert "teleop (replay): 201 steps" in capsys.readouterr().out


def test_cli_keyboard_without_display_fails_cleanly(monkeypatch, capsys):
    from stiffflop_mj.cli.main import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["teleop", "--input", "keyboard"]) == 2
    err = capsys.readouterr().err
    assert "needs a display" in err and "--input studio" in err
    assert main(["teleop", "--input", "replay"]) == 2
    assert "--replay CSV" in capsys.readouterr().err


def test_snapshot_render(tmp_path):
    view = SessionView(TeleopParams(sphere_center_m=(0.04, 0.07, 0.09), sphere_radius_m=0.025))
    q = TeleopParams().start_q()
    view.show(q, np.array([0.0, 0.0, 0.13]), [np.array([0.0, 0.0, 0.1])])
    frame = view.render(width=160, height=120)
    assert frame.shape == (120, 160, 3) and frame.std() > 5


def test_studio_panel_is_a_viewer_plugin():
    plugin = pytest.importorskip("mujoco.studio.plugin")
    panel = studio_panel(KeyboardInput(), status=lambda: "ok")
    assert isinstance(panel, plugin.ViewerPlugin)


@pytest.mark.slow
def test_studio_web_viewer_serves_a_page():
    """Headless MuJoCo Studio web mode: the page is served while the session syncs (binds a port)."""
    import urllib.request

    launch_web = pytest.importorskip("mujoco.studio.launch_web")
    from mujoco.studio import viewer_protocol

    view = SessionView(TeleopParams())
    view.show(TeleopParams().start_q())
    src = KeyboardInput()
    handle = launch_web.launch(viewer_protocol.ViewerConfig(gfx="web"), plugins=[studio_panel(src)])
    try:
        for _ in range(20):
            handle.sync(view.model, view.data)
            time.sleep(0.05)
        port = None
        for p in range(8080, 8100):
            try:
                page = urllib.request.urlopen(f"http://localhost:{p}/", timeout=2).read()
            except OSError:
                continue
            port = p
            break
        assert port is not None and b"<!doctype html>" in page.lower()
    finally:
        handle.close()


_KEYBOARD_SCRIPT = """
import sys, threading, time
import stiffflop_mj.teleop.inputs as ti
from stiffflop_mj.cli.main import main
made = []
init = ti.KeyboardInput.__init__
def record(self, *a, **k):
    init(self, *a, **k)
    made.append(self)
ti.KeyboardInput.__init__ = record
def press():  # GLFW key codes into the viewer's key_callback, as the viewer thread would
    while not made:
        time.sleep(0.05)
    time.sleep(1.5)
    for code in [262] * 5 + [260] + [265] * 3:
        made[0].key_callback(code)
        time.sleep(0.05)
    time.sleep(1.0)
    made[0].key_callback(269)
threading.Thread(target=press, daemon=True).start()
sys.exit(main(["teleop", "--input", "keyboard", "--record", sys.argv[1]]))
"""


@pytest.mark.slow
def test_keyboard_viewer_under_xvfb(tmp_path):
    """The MuJoCo passive viewer opens on a virtual display and the key callback drives the tip."""
    import shutil
    import subprocess
    import sys

    if shutil.which("xvfb-run") is None:
        pytest.skip("xvfb-run is not installed")
    out = tmp_path / "kbd.csv"
    proc = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 1024x768x24", sys.executable, "-c", _KEYBOARD_SCRIPT, str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "teleop (keyboard):" in proc.stdout
    demo = read_demo_csv(out)
    assert np.ptp(demo.positions[:, 0]) == pytest.approx(0.015, abs=1e-3)  # 5 presses of 3 mm in +x
    assert len(json.loads(demo.metadata["via_points_m"])) == 1


@pytest.mark.parametrize("step_mm", [0.0, -1.0, float("nan"), float("inf")])
def test_keyboard_step_must_be_a_finite_positive_length(step_mm: float, capsys) -> None:
    from stiffflop_mj.cli.main import main

    assert main(["teleop", "--input", "keyboard", f"--step-mm={step_mm}"]) == 2
    err = capsys.readouterr().err
    assert "--step-mm: must be a finite number > 0" in err and len(err.strip().splitlines()) == 1


def test_recording_step_is_the_sparsest_that_keeps_enough_rows(marked_session):
    log = marked_session[True][2]
    n = log.n_steps

    def rows(e: int) -> int:  # every e-th step and the last one (independent of recording._rows)
        return len(range(0, n, e)) + (0 if (n - 1) % e == 0 else 1)

    for every in (1, 3, 40, n // 9, n // 9 + 1, 10 * n):
        step = recording_step(log, every, 10)
        assert step <= every and rows(step) >= 10
        assert step == every or rows(step + 1) < 10  # not reduced further than needed
    assert len(session_demonstration(log, every=recording_step(log, 10 * n, 10)).t) >= 10
