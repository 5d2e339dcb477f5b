"""Mid-point control: the surgeon's cut path, the mid-point pipeline and its planner on each backend."""

import dataclasses
import itertools

import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.backends import KinematicBackend
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.midpoint import (
    MidpointFinish,
    MidpointPlanner,
    best_subset,
    cut_path,
    displaced_start,
    prepare_midpoint,
)
from stiffflop_mj.transfer.refinement import RefinementConfig, evaluate_policy, motion_floor, run_refinement
from stiffflop_mj.transfer.task import default_task_path, load_task


def test_cut_path_visits_every_corner_and_rests_there():
    task = load_task(default_task_path("midpoint"))
    path = cut_path(task)
    assert path.shape == (task.steps, 3)
    np.testing.assert_allclose(path[0], task.cut_m[0])
    np.testing.assert_allclose(path[-1], task.cut_m[-1])
    for corner in task.cut_m:  # minimum-jerk legs stop at each corner
        assert np.linalg.norm(path - corner, axis=1).min() < 2e-3
    with pytest.raises(ValueError, match="cut"):
        cut_path(dataclasses.replace(task, cut_m=None))


def test_midpoint_pipeline_keeps_the_tip_on_the_cut():
    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=2).demonstration
    config = RefinementConfig(point_s=1.5)
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config)
    assert prep.names == ["via1", "via2", "sphere"]
    assert prep.mask.shape == (task.steps, 3) and np.all(prep.mask >= 0)
    assert prep.policy0.n_outputs == 3  # the policy is over the mid-point path
    backend = KinematicBackend(arm)
    planner = MidpointPlanner(backend, tip, q_ref, 1.5, task.duration_s)
    ev, mid, body = evaluate_policy(prep, task, prep.policy0, backend, config, planner=planner)
    assert mid.shape == (task.steps, 3)  # the policy's motion is the mid-point's path
    assert np.abs(np.linalg.norm(body[:, -1] - tip, axis=1)).max() < 1e-4  # the tip follows the surgeon
    np.testing.assert_allclose(ev.point_path, body[:, 15])  # s = 1.5 with 10 samples per link
    with pytest.raises(ValueError, match="point_s"):
        prepare_midpoint(arm, task, demo, RefinementConfig())
    # the motion floor needs a policy over the arm's shapes: refused up front and by motion_floor itself
    motion = RefinementConfig(point_s=1.5, floor_shape="motion")
    with pytest.raises(ValueError, match="floor_shape: 'motion'"):
        prepare_midpoint(arm, task, demo, motion)
    with pytest.raises(ValueError, match="floor_shape 'motion': the policy must output the arm's 9"):
        motion_floor(prep, motion)


def test_the_adapted_midpoint_start_is_the_best_scored_of_its_via_point_subsets():
    """With a backend, the adapted start is moved onto the subset of via-points whose planned and executed
    start the learned objective scores highest. Oracle: every subset's start built here from the public
    pieces (the displacement, the fit) with the same draws. On the shipped task on the analytic arm moving
    onto both via-points is not the best: the chosen start scores higher than that."""
    from stiffflop_mj.transfer.adapt import mask_phases, start_displacement
    from stiffflop_mj.transfer.start import fit_policy

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    config = RefinementConfig(point_s=1.5)
    backend = KinematicBackend(arm)
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config, adapt=True)
    planner = MidpointPlanner(backend, tip, q_ref, 1.5, task.duration_s)
    policy, moved, tried = displaced_start(prep, planner, config, np.random.default_rng(5))
    t, V, mid = prep.t_norm, task.via_points_m, prep.demo_path_m
    peaks, widths = mask_phases(prep.mask, t, len(V))
    at_peaks = np.stack([np.interp(peaks, t, mid[:, d]) for d in range(3)], axis=1)

    def score(p):
        return evaluate_policy(prep, task, p, backend, config, planner=planner)[0].ret

    returns = {}
    for subset in itertools.product((False, True), repeat=len(V)):
        path = mid + start_displacement(t, peaks, widths, (V - at_peaks) * np.array(subset)[:, None])
        candidate = fit_policy(t, path / arm.rest_length_m, config, np.random.default_rng(5))
        returns[subset] = score(candidate)
        if subset == tuple(moved):
            np.testing.assert_allclose(candidate.to_theta(), policy.to_theta())
    assert score(policy) == pytest.approx(max(returns.values()))
    assert sorted(tried) == ["none", "via1", "via1+via2", "via2"]  # every subset tried
    assert tried["via1+via2"].ret == pytest.approx(returns[(True, True)]) and tried["none"].ret == pytest.approx(
        returns[(False, False)])
    assert tuple(moved) != (True, True) and score(policy) > returns[(True, True)] + 1.0
    # through prepare_midpoint: the same choice; without a backend the start is moved onto both
    chosen, _, _ = prepare_midpoint(arm, task, demo, config, adapt=True, backend=backend)
    assert score(chosen.policy0) == pytest.approx(max(score(chosen.paper_start.policy0), score(prep.policy0),
                                                      score(chosen.policy0)))
    assert score(chosen.policy0) > score(prep.policy0) + 1.0
    assert max(e.ret for e in chosen.start_candidates.values()) == pytest.approx(score(chosen.policy0))


def test_best_subset_tries_every_subset_up_to_the_limit_and_climbs_beyond():
    """Exhaustive: the argmax of an arbitrary score, "all" on a tie; beyond the limit, a local search that
    finds the maximum of a score additive over the items and stops at a local maximum otherwise."""
    rng = np.random.default_rng(0)
    table = {c: float(rng.normal()) for c in itertools.product((True, False), repeat=3)}
    calls = []

    def score(m):
        calls.append(tuple(m))
        return table[tuple(m)]

    assert tuple(best_subset(3, score)) == max(table, key=table.get) and len(calls) == 8
    assert best_subset(2, lambda m: 1.0).all()  # a tie keeps the start moved onto every via-point
    gains = np.array([0.5, -1.0, 2.0, -0.2, 0.1, -3.0])
    calls.clear()
    chosen = best_subset(6, lambda m: calls.append(1) or float(gains[m].sum()), exhaustive_up_to=4)
    np.testing.assert_array_equal(chosen, gains > 0)
    assert len(calls) < 2**6  # not exhaustive
    # a local maximum: from "all", dropping either item alone lowers the score, though "none" is best
    trap = lambda m: 1.0 if m.all() else (5.0 if not m.any() else 0.0)  # noqa: E731
    assert best_subset(5, trap, exhaustive_up_to=4).all() and not best_subset(4, trap).any()


def test_physics_plan_stays_within_the_chambers_and_the_tip_follows_the_cut():
    """On the physics arm (gravity on) the mid-point plan is smooth, within the chambers' pressure range
    under the motion's loads, and the measured tip stays within 1 % of the arm length of the command."""
    from stiffflop_mj.physics.control import clip_to_actuation
    from stiffflop_mj.transfer.backends import PhysicsBackend

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=2).demonstration
    config = RefinementConfig(point_s=1.5)
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config)
    physics = PhysicsBackend(arm, duration_s=task.duration_s)
    planner = MidpointPlanner(physics, tip, q_ref, 1.5, task.duration_s)
    mid = prep.policy0.predict(prep.t_norm) * arm.rest_length_m
    unlimited = MidpointPlanner(KinematicBackend(arm), tip, q_ref, 1.5, task.duration_s).plan(mid)
    q = planner.plan(mid)
    assert np.linalg.norm(arm.forward(q)[0] - tip, axis=1).max() < 1e-4  # still exact in the model
    lim = physics.limits(q)
    assert not lim.contains(arm, unlimited, tol=0.0).all()  # the kinematic plan asks too much of the chambers
    assert lim.values(arm, q).min() > 0.0 and lim.values(arm, q).max() < 1.0
    y_clip = arm.forward(clip_to_actuation(physics._params, unlimited))[0]
    assert np.linalg.norm(y_clip - tip, axis=1).max() > 0.01  # clipping it afterwards would spoil the cut
    body = physics.execute(q)
    assert np.linalg.norm(body[:, -1] - tip, axis=1).max() < 0.01 * arm.length_m


def test_scene_backend_measures_organ_contact_and_the_trocar():
    """In the scene laid out for the cut (the liver below its deepest point), the mid-point motion touches
    no organ and the tip follows the cut as on the arm alone; a scene laid out for a shallower cut puts
    the liver in the arm's way: the arm presses on it and the tip is pushed off the cut. The base stays
    on the trocar axis within a millimetre (the insertion servo's compliance)."""
    from stiffflop_mj.physics.arm_model import ArmParams
    from stiffflop_mj.physics.scene import scene_for_task
    from stiffflop_mj.transfer.backends import PhysicsBackend

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=2).demonstration
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=1.5))
    radius = 0.5 * ArmParams().diameter_m
    mid = prep.policy0.predict(prep.t_norm) * arm.rest_length_m
    alone = PhysicsBackend(arm, duration_s=task.duration_s)
    q = MidpointPlanner(alone, tip, q_ref, 1.5, task.duration_s).plan(mid)
    body_alone = alone.execute(q)
    clear = PhysicsBackend(arm, duration_s=task.duration_s, scene=scene_for_task(tip, arm_radius_m=radius))
    body = clear.execute(q)
    assert set(clear.last_contact_n) == {"organ_liver", "organ_balloon"}
    assert max(clear.last_contact_n.values()) == 0.0
    assert np.abs(body - body_alone).max() < 1e-3
    assert np.linalg.norm(body[:, -1] - tip, axis=1).max() < 0.01 * arm.length_m
    assert 0.0 < clear.last_trocar_error_m < 1e-3
    shallow = PhysicsBackend(arm, duration_s=task.duration_s,
                             scene=scene_for_task(tip - [0.0, 0.0, 0.03], arm_radius_m=radius))  # fmt: skip
    body = shallow.execute(q)
    assert shallow.last_contact_n["organ_liver"] > 0.5
    assert np.linalg.norm(body[:, -1] - tip, axis=1).max() > 0.01 * arm.length_m


def test_midpoint_physics_experiment_reports_the_scene(tmp_path, no_figures):
    """The physics mid-point experiment runs in the scene: its summary has the measured trocar error and
    the largest arm-organ contact force per organ; the arm alone (scene off) reports neither contact."""
    from stiffflop_mj.experiments.runner import execute_experiment
    from stiffflop_mj.experiments.settings import ExperimentSettings
    from stiffflop_mj.experiments.summary import one_line_summary

    settings = ExperimentSettings("midpoint", "physics", runs=1, iterations=1, seed=0, workers=1,
                                  task_paths=(str(default_task_path("midpoint")),), video=False, progress=False,
                                  scene=True)  # fmt: skip
    summary = execute_experiment(settings, tmp_path / "scene")
    assert set(summary["organ_contact_n_max"]) == {"organ_liver", "organ_balloon"}
    assert 0.0 < summary["trocar_error_m_max"] < 2e-3
    assert "organ contact max" in one_line_summary(summary)
    assert summary["criteria"]["runs"] == 1 and "§5.2 criteria met by" in one_line_summary(summary)
    # the shipped task's via-points are within the planner's reach of their criterion: nothing to warn of
    assert summary["warnings"] == [] and summary["criteria"]["beyond_reach"] == []
    assert np.all(np.array(summary["criteria"]["reach_m"]) <= summary["criteria"]["limits_m"]["via"])
    assert "reachable to" not in one_line_summary(summary)
    # the via limits are half the demonstration's (the paper's start's) distances, not the adapted start's
    paper, start = summary["paper_start"], summary["demo"]
    assert paper["via_point_distance_m"] != pytest.approx(start["via_point_distance_m"], abs=1e-4)
    limit = np.maximum(np.array(paper["via_point_distance_m"]) / 2, 0.01 * summary["arm_length_m"])
    assert summary["criteria"]["limits_m"]["via"] == pytest.approx(limit.tolist())
    assert f"above the paper's start ({paper['return']:.2f})" in one_line_summary(summary)
    # the start chosen among the subsets of the via-points: every one listed, the start's the highest return
    tried = summary["start_candidates"]
    assert sorted(tried) == ["none", "via1", "via1+via2", "via2"]
    assert tried["none"]["via_point_distance_m"] == pytest.approx(paper["via_point_distance_m"], abs=2e-4)
    best = max(tried.values(), key=lambda e: e["return"])  # on the arm alone; the start's figures in the scene
    assert best["via_point_distance_m"] == pytest.approx(start["via_point_distance_m"], abs=2e-4)
    config = (tmp_path / "scene" / "config.json").read_text()
    assert '"scene": true' in config
    # the finish: its corrections in the run's result, their gain in the summary and its line
    saved = np.load(tmp_path / "scene" / "runs" / "run_000" / "result.npz")
    assert saved["finish_returns"].shape == saved["finish_misses_m"].shape == (9,)
    kept = int(np.argmin(saved["finish_misses_m"]))  # no step on the sphere in this scene's corrections
    assert saved["final_via_m"].max() == pytest.approx(saved["finish_misses_m"][kept])
    assert float(saved["final_return"]) == pytest.approx(saved["finish_returns"][kept])
    finish = summary["finish"]
    assert finish["corrections"] == 8 and finish["return_change_mean"] == pytest.approx(
        saved["finish_returns"][kept] - saved["finish_returns"][0])
    assert finish["farthest_via_m"]["before"] == pytest.approx(saved["finish_misses_m"][0])
    assert finish["farthest_via_m"]["after"] == pytest.approx(saved["finish_misses_m"][kept])
    assert f"finish (8 corrections) changed {finish['runs_changed']}/1 runs: farthest via-point " in (
        one_line_summary(summary))
    alone = execute_experiment(dataclasses.replace(settings, scene=False), tmp_path / "alone")
    assert "organ_contact_n_max" not in alone and alone["trocar_error_m_max"] == 0.0


def test_a_midpoint_via_point_out_of_reach_is_refused_before_anything_runs(tmp_path, capsys):
    """With the tip on the cut, the mid-point of the shipped task reaches both via-points on the analytic
    arm and on the physics arm's chambers (the shipped task is derived from that reach); a via-point moved
    6 cm sideways is within the mid-point's reach from the base but not with the tip on the cut: refused
    with the closest distance, nothing written."""
    import json

    from stiffflop_mj.cli import main
    from stiffflop_mj.transfer.backends import PhysicsBackend
    from stiffflop_mj.transfer.midpoint import midpoint_reach

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=1.5, floor_shape="policy"))
    for backend in (KinematicBackend(arm), PhysicsBackend(arm, duration_s=task.duration_s)):
        reach = midpoint_reach(prep, tip, q_ref, backend, 1.5)
        assert np.all(reach.distance_m <= 0.02 * arm.length_m), (backend.name, reach.distance_m)
    far = json.loads(default_task_path("midpoint").read_text())
    far["via_points"][0] = [-0.06, -0.02, 0.05]
    (tmp_path / "far.json").write_text(json.dumps(far))
    out = tmp_path / "o"
    args = ["experiment", "midpoint", "--backend", "kinematic", "--runs", "1", "--iterations", "1", "--no-video",
            "--no-progress", "--task", str(tmp_path / "far.json"), "--out", str(out)]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "far: via_points[0] [-0.06, -0.02, 0.05]" in err[0]
    assert "mid-point comes no closer than" in err[0] and "success tolerance is 3 mm" in err[0]
    assert not out.exists()


def test_a_midpoint_via_point_only_an_unsmoothed_solve_holds_is_refused():
    """The reach check asks the experiment's own planner (smoothed, within the chambers' range), not a bare
    solve: a first via-point 3.4 mm from where that planner holds the mid-point while its mask is active,
    though an unsmoothed solve puts the mid-point on it then, is refused on the physics arm, and the
    simulated arm executing the planner's motion does not come within the tolerance of it either."""
    from stiffflop_mj.kinematics.ik import solve_within_limits
    from stiffflop_mj.transfer.adapt import mask_phases
    from stiffflop_mj.transfer.backends import PhysicsBackend
    from stiffflop_mj.transfer.midpoint import check_midpoint_reach, midpoint_reach

    arm = ContinuumArm()
    shipped = load_task(default_task_path("midpoint"))
    task = dataclasses.replace(shipped, via_points_m=np.array([[0.029, 0.0176, 0.0776], shipped.via_points_m[1]]))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=1.5, floor_shape="policy"))
    backend = PhysicsBackend(arm, duration_s=task.duration_s)
    peaks, widths = mask_phases(prep.mask, prep.t_norm, 2)
    active = np.abs(prep.t_norm - peaks[0]) <= widths[0] * np.sqrt(2.0 * np.log(2.0))
    target = np.tile(task.via_points_m[0], (len(prep.t_norm), 1))
    bare = solve_within_limits(arm, q_ref, tip, backend.limits, points=[(1.5, target)], iters=10, rounds=1)
    tol = 0.02 * arm.length_m
    assert np.linalg.norm(arm.point(bare[active], 1.5) - target[active], axis=1).min() < 0.5e-3
    reach = midpoint_reach(prep, tip, q_ref, backend, 1.5)
    assert reach.distance_m[0] > tol and reach.distance_m[1] <= tol
    with pytest.raises(ValueError, match=r"via_points\[0\] \[0.029, 0.0176, 0.0776\].*no closer than 3\.\d mm"):
        check_midpoint_reach(reach, task, arm, backend.name)
    measured = backend.execute(MidpointPlanner(backend, tip, q_ref, 1.5, task.duration_s).plan(target))
    index = measured.shape[1] // 2  # the backbone sample at s = K/2
    assert np.linalg.norm(measured[active, index] - target[active], axis=1).min() > tol


def test_a_midpoint_via_point_the_planner_brings_but_does_not_hold_the_point_to_is_accepted():
    """A first via-point 4.2 mm from where the planner holds the mid-point while its mask is active: with
    the experiment's corrections (the target moved by the plan's miss) the planner brings it within the
    tolerance, the experiment's check accepts it, and MuJoCo executing that plan confirms the distance."""
    from stiffflop_mj.transfer.adapt import mask_phases
    from stiffflop_mj.transfer.backends import PhysicsBackend
    from stiffflop_mj.transfer.midpoint import REACH_CORRECTIONS, check_midpoint_reach, midpoint_reach

    arm = ContinuumArm()
    shipped = load_task(default_task_path("midpoint"))
    via = np.array([0.0174, 0.0204, 0.0796])  # moved 10.3 mm from the shipped first via-point
    task = dataclasses.replace(shipped, via_points_m=np.array([via, shipped.via_points_m[1]]))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=1.5, floor_shape="policy"))
    backend = PhysicsBackend(arm, duration_s=task.duration_s)
    tol = 0.02 * arm.length_m
    held = midpoint_reach(prep, tip, q_ref, backend, 1.5)
    with pytest.raises(ValueError, match=r"via_points\[0\].*no closer than 4\.\d mm"):
        check_midpoint_reach(held, task, arm, backend.name)
    brought = midpoint_reach(prep, tip, q_ref, backend, 1.5, corrections=REACH_CORRECTIONS)
    assert brought.distance_m[0] < 0.5 * tol and np.all(brought.distance_m <= held.distance_m)
    check_midpoint_reach(brought, task, arm, backend.name)  # accepted
    np.testing.assert_allclose(arm.point(brought.plans_q[0], 1.5)[np.argmin(np.abs(task.times_s - brought.time_s[0]))],
                               brought.closest_m[0], atol=1e-12)  # fmt: skip
    peaks, widths = mask_phases(prep.mask, prep.t_norm, 2)
    active = np.abs(prep.t_norm - peaks[0]) <= widths[0] * np.sqrt(2.0 * np.log(2.0))
    measured = backend.execute(brought.plans_q[0])
    index = measured.shape[1] // 2  # the backbone sample at s = K/2
    assert np.linalg.norm(measured[active, index] - via, axis=1).min() < 0.5 * tol + 0.5e-3
    # the profile over time is that plan's point's distance from the via-point, its active minimum the reach
    np.testing.assert_allclose(brought.profile_m[0], np.linalg.norm(arm.point(brought.plans_q[0], 1.5) - via, axis=1))
    assert brought.profile_m[0, active].min() == pytest.approx(brought.distance_m[0])


def test_graze_sphere_pushes_the_centre_off_the_body_to_the_capsule_distance():
    """Against the capsule's closed form: a straight backbone on the z axis from 0 to 0.1 m and a body of
    radius R. A centre beside the shaft at (x, 0, z) grazes at x = r + R; a centre beyond the end cap moves
    along the ray from the end point to the distance r + R; a clear sphere is left where it is."""
    from stiffflop_mj.transfer.objectives import graze_sphere, sphere_clearance_m

    z = np.linspace(0.0, 0.1, 11)
    body = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)[None].repeat(3, axis=0)
    r, R = 0.01, 0.016
    np.testing.assert_allclose(graze_sphere(body, [0.01, 0.0, 0.053], r, body_radius_m=R), [r + R, 0.0, 0.053],
                               atol=1e-9)  # fmt: skip
    c = graze_sphere(body, [0.005, 0.0, 0.11], r, body_radius_m=R)
    ray = np.array([0.005, 0.0, 0.01]) / np.linalg.norm([0.005, 0.0, 0.01])
    np.testing.assert_allclose(c, [0.0, 0.0, 0.1] + (r + R) * ray, atol=1e-9)
    assert abs(sphere_clearance_m(body, c, r, body_radius_m=R).min()) < 1e-9
    clear = np.array([0.05, 0.02, 0.05])
    np.testing.assert_array_equal(graze_sphere(body, clear, r, body_radius_m=R), clear)
    with pytest.raises(ValueError, match="lies on the backbone"):
        graze_sphere(body, [0.0, 0.0, 0.05], r, body_radius_m=R)
    # a tool point (P = 1): the centre moves along the ray from the point to r + R
    tool = np.array([[[0.0, 0.0, 0.1]]])
    np.testing.assert_allclose(graze_sphere(tool, [0.0, 0.003, 0.104], r, body_radius_m=R),
                               [0.0, 0.6 * (r + R), 0.1 + 0.8 * (r + R)], atol=1e-9)  # fmt: skip
    with pytest.raises(ValueError, match="body: expected shape"):
        graze_sphere(np.zeros((3, 3)), [0.0, 0.0, 0.05], r, body_radius_m=R)


def test_the_shipped_midpoint_sphere_is_grazed_by_the_mapped_demonstration():
    """The task rule of docs/tasks.md, checked on the shipped task: the demonstration mapped onto the
    mid-point (tip on the cut) passes the sphere with its body's surface clear by less than 0.1 mm."""
    from stiffflop_mj.transfer.objectives import sphere_clearance_m

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    _, _, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=1.5, floor_shape="policy"))
    gap = sphere_clearance_m(arm.backbone(q_ref), task.sphere_center_m, task.sphere_radius_m,
                             body_radius_m=arm.radius_m)  # fmt: skip
    assert 0.0 <= gap.min() < 1e-4


def test_a_midpoint_via_point_held_only_with_the_body_on_the_sphere_is_refused():
    """The sphere put on the lower body of the shape that holds via-point 0: the mid-point still sits on
    the via-point, but only with the body's surface on the sphere, and the refusal says so."""
    from stiffflop_mj.kinematics.ik import solve_within_limits
    from stiffflop_mj.transfer.midpoint import check_midpoint_reach, midpoint_reach

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    config = RefinementConfig(point_s=1.5, floor_shape="policy")
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config)
    backend = KinematicBackend(arm)
    target = np.tile(task.via_points_m[0], (len(prep.t_norm), 1))
    q = solve_within_limits(arm, q_ref, tip, backend.limits, points=[(1.5, target)], iters=10, rounds=1)
    t = int(np.argmin(np.linalg.norm(arm.point(q, 1.5) - task.via_points_m[0], axis=1)))
    centre = arm.point(q[t], 1.0)  # on the backbone, a third of the way up: every held shape is near it
    moved = dataclasses.replace(task, sphere_center_m=centre, sphere_radius_m=0.01)
    reach = midpoint_reach(dataclasses.replace(prep, task=moved), tip, q_ref, backend, 1.5)
    assert reach.distance_m[0] > 0.02 * arm.length_m and reach.touching[0] > 0
    with pytest.raises(ValueError, match=r"via_points\[0\].*body's surface on the sphere"):
        check_midpoint_reach(reach, moved, arm, backend.name)


def test_midpoint_sphere_script_reproduces_the_shipped_sphere(tmp_path, capsys, experiment_script):
    """experiments/midpoint_sphere.py on the task with the sphere as the map left it prints the shipped
    centre (docs/tasks.md), and a task without a cut is refused in one line."""
    import json

    task = json.loads(default_task_path("midpoint").read_text())
    task["sphere"]["center"] = [0.0227, 0.0397, 0.051]
    (tmp_path / "mapped.json").write_text(json.dumps(task))
    assert experiment_script("midpoint_sphere").main(["--task", str(tmp_path / "mapped.json")]) == 0
    out = capsys.readouterr().out
    assert "clearance min -19.56 mm (step 46)" in out
    shipped = load_task(default_task_path("midpoint")).sphere_center_m.tolist()
    assert f"grazing centre {shipped} (moved 19.6 mm)" in out
    with pytest.raises(SystemExit):
        experiment_script("midpoint_sphere").main(["--task", str(default_task_path("tip"))])
    assert "not a mid-point task" in capsys.readouterr().err


def test_midpoint_criteria_count_each_rule_and_all_of_them():
    """Four runs against hand-set limits: via-points within max(half the demonstration's distance, 1 % of
    the 0.15 m arm), the body clear of the sphere, the tip within 1.5 mm of the cut, the trocar within 2 mm."""
    from stiffflop_mj.experiments.points import midpoint_criteria

    demo = [9.0e-3, 2.0e-3]  # limits: 4.5 mm (half of 9) and 1.5 mm (1 % of 0.15 m beats half of 2)
    via = [[4.4e-3, 1.4e-3], [4.6e-3, 1.0e-3], [1.0e-3, 1.6e-3], [1.0e-3, 1.0e-3]]
    crit = midpoint_criteria(via, [0, 0, 0, 3], [1.0e-3, 1.0e-3, 1.0e-3, 1.6e-3], [1e-3, 1e-3, 2.1e-3, 1e-3],
                             demo, 0.15)  # fmt: skip
    assert crit["met"] == {"sphere": 3, "via": 2, "tip": 3, "trocar": 3}
    assert crit["all"] == 1 and crit["runs"] == 4
    assert crit["limits_m"]["via"] == pytest.approx([4.5e-3, 1.5e-3])
    with pytest.raises(ValueError, match="one value per run"):
        midpoint_criteria(via, [0, 0], [0.0] * 4, [0.0] * 4, demo, 0.15)
    with pytest.raises(ValueError, match="one distance per via-point"):
        midpoint_criteria(via, [0] * 4, [0.0] * 4, [0.0] * 4, [9.0e-3], 0.15)
    # the reach check's distances: a via-point whose limit is nearer than the planner's reach is named
    reached = midpoint_criteria(via, [0] * 4, [0.0] * 4, [0.0] * 4, demo, 0.15, reach_m=[4.4e-3, 1.6e-3])
    assert reached["beyond_reach"] == [1] and reached["reach_m"] == pytest.approx([4.4e-3, 1.6e-3])
    assert midpoint_criteria(via, [0] * 4, [0.0] * 4, [0.0] * 4, demo, 0.15,
                             reach_m=[4.5e-3, 1.5e-3])["beyond_reach"] == []  # fmt: skip
    with pytest.raises(ValueError, match="reach_m"):
        midpoint_criteria(via, [0] * 4, [0.0] * 4, [0.0] * 4, demo, 0.15, reach_m=[1e-3])


def test_midpoint_control_warns_of_a_criterion_beyond_the_planners_reach():
    """Before the runs: a via-point the planner brings the mid-point no nearer than 2.1 mm to, against a
    criterion of 1.54 mm (half the paper's start's 3.08 mm), gets one line naming it and both distances;
    one within reach gets none, and a control without the reach check's distances warns of nothing."""
    from stiffflop_mj.experiments.points import MidpointControl, TipControl
    from stiffflop_mj.transfer.objectives import Evaluation

    demo = Evaluation(point_path=np.zeros((4, 3)), rewards=np.zeros((4, 3)), ret=100.0,
                      via_point_distance_m=np.array([3.08e-3, 7.3e-3]), irrelevant_distance_m=np.zeros(1),
                      violation_steps=0)  # fmt: skip
    control = MidpointControl(np.zeros((4, 3)), np.zeros((4, 9)), reach_distance_m=np.array([2.1e-3, 0.2e-3]))
    lines = control.warnings(demo, 0.15)
    assert len(lines) == 1 and lines[0].startswith("via_points[0]: ")
    assert "no closer than 2.10 mm" in lines[0] and "asks 1.54 mm" in lines[0] and "3.08 mm" in lines[0]
    assert MidpointControl(np.zeros((4, 3)), np.zeros((4, 9))).warnings(demo, 0.15) == []
    assert TipControl().warnings(demo, 0.15) == []


def test_warnings_are_printed_one_line_each_on_stderr(capsys):
    """The runner and the sweep print a sub-experiment's warnings before its runs, labelled, one per line."""
    from stiffflop_mj.experiments.runner import print_warnings

    print_warnings("cell_a/mv_4", ("via_points[0]: first", "via_points[1]: second"))
    out = capsys.readouterr()
    assert out.out == ""
    assert out.err.splitlines() == ["warning: cell_a/mv_4: via_points[0]: first",
                                    "warning: cell_a/mv_4: via_points[1]: second"]  # fmt: skip
    print_warnings("x", ())
    assert capsys.readouterr().err == ""


def test_physics_plan_is_commanded_as_planned_at_the_edge_of_the_chambers_range():
    """A refined mid-point motion that holds the mid-point near via1 at the edge of the chambers' range
    (tests/data/midpoint_edge_motion.csv): planned with the two smoothing rounds alone, the plan leaves
    the range under its own loads, the backend clips it by millimetres and the measured tip leaves the
    cut by more than 1 % of the arm length; the planner adds rounds until the backend commands the plan
    as planned, and the tip stays on the cut."""
    from pathlib import Path

    from stiffflop_mj.transfer.backends import PhysicsBackend
    from stiffflop_mj.transfer.midpoint import PLAN_TOLERANCE_M

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    _, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=1.5))
    mid = np.loadtxt(Path(__file__).parent / "data" / "midpoint_edge_motion.csv", delimiter=",")
    physics = PhysicsBackend(arm, duration_s=task.duration_s)
    two = MidpointPlanner(physics, tip, q_ref, 1.5, task.duration_s, max_rounds=2).plan(mid)
    settled = MidpointPlanner(physics, tip, q_ref, 1.5, task.duration_s)
    q = settled.plan(mid)
    assert np.abs(physics.project(two) - two).max() > 1e-3  # clipped by more than a millimetre
    assert not settled.commanded_as_planned(two) and settled.commanded_as_planned(q)
    assert np.abs(physics.project(q) - q).max() <= PLAN_TOLERANCE_M
    tip_error = lambda body: np.linalg.norm(body[:, -1] - tip, axis=1).max()  # noqa: E731
    assert tip_error(physics.execute(two)) > 0.01 * arm.length_m
    assert tip_error(physics.execute(q)) < 0.005 * arm.length_m
    assert np.linalg.norm(arm.forward(q)[0] - tip, axis=1).max() < 1e-4


def test_the_midpoint_finish_brings_the_executed_midpoint_onto_the_via_points():
    """The finish on the paper's start, which passes the shipped task's via-points 1.8 and 9.4 mm away on the
    analytic arm. There the executed mid-point is the planned one, so the corrections converge onto both.
    Oracles: the first correction made here by hand from the public pieces; the kept policy executed again;
    its priors, time coordinates and covariances are the given policy's."""
    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    config = RefinementConfig(point_s=1.5)
    assert config.finish == 8  # the default method's mid-point runs are finished
    backend = KinematicBackend(arm)
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config)
    planner = MidpointPlanner(backend, tip, q_ref, 1.5, task.duration_s)
    ev, motion, body = evaluate_policy(prep, task, prep.policy0, backend, config, planner=planner)
    assert ev.via_point_distance_m.max() > 5e-3
    policy, kept, kept_motion, kept_body, scores = MidpointFinish(planner).finish(prep, prep.policy0, ev, motion,
                                                                                  body, config)
    assert scores.shape == (9, 2) and scores[0, 0] == ev.ret and scores[0, 1] == ev.via_point_distance_m.max()
    assert kept.via_point_distance_m.max() == pytest.approx(scores[:, 1].min())
    assert kept.ret == pytest.approx(scores[np.argmin(scores[:, 1]), 0]) and kept.ret > ev.ret
    assert kept.via_point_distance_m.max() < 1e-4  # onto both via-points, within 0.1 mm
    again, m, b = evaluate_policy(prep, task, policy, backend, config, planner=planner)
    assert again.ret == pytest.approx(kept.ret) and np.allclose(b, kept_body) and np.allclose(m, kept_motion)
    np.testing.assert_array_equal(policy.priors, prep.policy0.priors)
    np.testing.assert_array_equal(policy.means[:, 0], prep.policy0.means[:, 0])
    np.testing.assert_array_equal(policy.covariances, prep.policy0.covariances)
    # the first correction by hand: the path moved by the planned mid-point's miss of each via-point around
    # its closest planned pass (on this arm the planned mid-point is the executed one)
    from stiffflop_mj.transfer.adapt import mask_phases

    t, path = prep.t_norm, motion
    planned = arm.point(planner.plan(motion), 1.5)
    np.testing.assert_allclose(planned, ev.point_path, atol=1e-9)
    peaks, widths = mask_phases(prep.mask, t, 2)
    shift = np.zeros_like(path)
    for j, v in enumerate(task.via_points_m):
        active = np.abs(t - peaks[j]) <= widths[j] * np.sqrt(2 * np.log(2))
        n = np.flatnonzero(active)[np.argmin(np.linalg.norm(planned[active] - v, axis=1))]
        shift += np.exp(-0.5 * ((t - t[n]) / widths[j]) ** 2)[:, None] * (v - planned[n])
    first = prep.policy0.with_readout_fit(t, (path + shift) / arm.rest_length_m)
    first_ev = evaluate_policy(prep, task, first, backend, config, planner=planner)[0]
    assert first_ev.ret == pytest.approx(scores[1, 0])
    assert first_ev.via_point_distance_m.max() == pytest.approx(scores[1, 1])


def test_the_finish_aims_where_the_reach_profile_lets_the_planner_bring_the_point():
    """With a reach profile that is far (1 m) everywhere but at the last active sample of each via-point's
    phase, the first correction is made there, whatever the planned pass: the hand-made correction's
    return is the finish's."""
    from stiffflop_mj.transfer.adapt import mask_phases

    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    config = RefinementConfig(point_s=1.5, finish=1)
    backend = KinematicBackend(arm)
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config)
    planner = MidpointPlanner(backend, tip, q_ref, 1.5, task.duration_s)
    ev, motion, body = evaluate_policy(prep, task, prep.policy0, backend, config, planner=planner)
    t = prep.t_norm
    peaks, widths = mask_phases(prep.mask, t, 2)
    reach = np.ones((2, t.size))
    shift = np.zeros_like(motion)
    for j, v in enumerate(task.via_points_m):
        n = np.flatnonzero(np.abs(t - peaks[j]) <= widths[j] * np.sqrt(2 * np.log(2)))[-1]
        reach[j, n] = 0.0
        shift += np.exp(-0.5 * ((t - t[n]) / widths[j]) ** 2)[:, None] * (v - ev.point_path[n])
    scores = MidpointFinish(planner, reach).finish(prep, prep.policy0, ev, motion, body, config)[-1]
    by_hand = prep.policy0.with_readout_fit(t, (motion + shift) / arm.rest_length_m)
    first = evaluate_policy(prep, task, by_hand, backend, config, planner=planner)[0]
    assert scores[1, 0] == pytest.approx(first.ret) and scores[1, 1] == pytest.approx(first.via_point_distance_m.max())
    unaimed = MidpointFinish(planner).finish(prep, prep.policy0, ev, motion, body, config)[-1]
    assert abs(unaimed[1, 0] - scores[1, 0]) > 1e-3  # the profile moved the correction
    with pytest.raises(ValueError, match=r"reach_m: one distance per via-point and sample, shape \(2, "):
        MidpointFinish(planner, reach[:, :-1]).finish(prep, prep.policy0, ev, motion, body, config)


def test_the_finish_is_the_default_methods_and_the_midpoints_only():
    assert RefinementConfig(point_s=1.5).finish == 8
    assert RefinementConfig(point_s=1.5, credit="episode").finish == 0  # the paper's Eq. 3 has none
    assert RefinementConfig().finish == 0 and "finish" not in RefinementConfig().to_dict()
    assert RefinementConfig(point_s=1.5).to_dict()["finish"] == 8
    with pytest.raises(ValueError, match="finish: only a policy over a backbone point's path"):
        RefinementConfig(finish=2)
    with pytest.raises(ValueError, match="finish: a number of corrections >= 0"):
        RefinementConfig(point_s=1.5, finish=-1)
    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    config = RefinementConfig(point_s=1.5, iterations=2)
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config)
    planner = MidpointPlanner(KinematicBackend(arm), tip, q_ref, 1.5, task.duration_s)
    with pytest.raises(ValueError, match="finish: 8 corrections need a finisher"):
        run_refinement(prep, task, config, 0, planner.backend, planner=planner)
    res = run_refinement(prep, task, config, 0, planner.backend, planner=planner, finisher=MidpointFinish(planner))
    assert res.finish_returns.shape == res.finish_misses_m.shape == (9,)
    assert res.final.via_point_distance_m.max() == pytest.approx(res.finish_misses_m.min())
    assert res.finish_returns[0] == pytest.approx(evaluate_policy(prep, task, prep.policy0.with_theta(
        run_refinement(prep, task, dataclasses.replace(config, finish=0), 0, planner.backend,
                       planner=planner).final_theta), planner.backend, config, planner=planner)[0].ret)
