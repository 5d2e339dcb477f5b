"""The demonstrator arm, the hand's minimum-jerk path, and the recorded demonstration's properties."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import mujoco
import numpy as np
import pytest

from stiffflop_mj.transfer.demonstration import read_demo_csv, write_demo_csv
from stiffflop_mj.transfer.demonstrator import (
    DemonstratorDiverged,
    DemonstratorResult,
    closest_approaches,
    record_demonstration,
    sphere_incursion,
)
from stiffflop_mj.transfer.demonstrator_arm import EE_SITE, DemonstratorArm, HandImpedance, build_demonstrator_spec
from stiffflop_mj.transfer.reference_path import (
    PathStyle,
    build_reference_path,
    evaluate_minimum_jerk,
    minimum_jerk_coefficients,
)
from stiffflop_mj.transfer.task import Task, default_task_path, load_task

REST_TIP = np.array([0.0, 0.0, 0.15])


def generated_task(seed: int, *, n_via: int = 2) -> Task:
    """A plausible task around the soft arm's rest tip: via-points on a ring, the sphere below the route
    between them, the irrelevant candidate on the far side of the arm's axis."""
    rng = np.random.default_rng(seed)
    az0 = rng.uniform(0, 2 * np.pi)
    az = az0 + np.cumsum(np.r_[0.0, rng.uniform(np.radians(60), np.radians(110), n_via - 1)])
    rad = rng.uniform(0.035, 0.06, n_via)
    via = np.stack([rad * np.cos(az), rad * np.sin(az), rng.uniform(0.12, 0.145, n_via)], axis=1)
    mid_az = az.mean()
    radius = float(rng.uniform(0.015, 0.025))
    centre = [0.08 * np.cos(mid_az), 0.08 * np.sin(mid_az), 0.09]
    far = mid_az + np.pi
    irrelevant = [[0.07 * np.cos(far), 0.07 * np.sin(far), 0.10]]
    return Task(via_points_m=via, irrelevant_m=irrelevant, sphere_center_m=centre, sphere_radius_m=radius,
                alpha_per_m=100.0, duration_s=float(rng.uniform(3.0, 5.0)), steps=int(rng.integers(60, 150)))


@cache
def _record(which: str, seed: int) -> tuple[Task, DemonstratorResult]:
    task = load_task(default_task_path("tip")) if which == "tip" else generated_task(int(which[3:]))
    return task, record_demonstration(task, seed=seed, rest_tip_m=REST_TIP, soft_arm_length_m=0.15)


CASES = [("tip", 0), ("tip", 1), ("gen0", 0), ("gen1", 2), ("gen2", 3)]


# ------------------------------------------------------------------------------------------ model


def test_arm_is_wam_like_and_one_metre_long() -> None:
    arm = DemonstratorArm()
    model = build_demonstrator_spec(arm).compile()
    assert model.nq == model.nv == 7 and model.njnt == 7 and model.nu == 0
    assert all(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    assert arm.length_m == pytest.approx(1.0)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # Straight up at q = 0: the tool tip is one arm length above the shoulder.
    np.testing.assert_allclose(data.site(EE_SITE).xpos, arm.shoulder_m + [0, 0, arm.length_m], atol=1e-12)
    np.testing.assert_allclose(model.body_gravcomp[2:], 1.0)  # every link (body 1 is the fixed base)
    assert sum(model.body_mass[2:]) == pytest.approx(sum(arm.link_masses_kg))
    # WAM joint limits in radians (elbow range ~ -0.9 .. 3.1 rad).
    assert model.jnt_range[3, 0] == pytest.approx(-0.9) and model.jnt_range[3, 1] == pytest.approx(3.1)


def test_gravity_compensation_holds_the_arm() -> None:
    """With gravity on and no hand, the compensated arm stays put; uncompensated it falls."""
    q0 = np.array([0.2, 0.8, 0.1, 1.6, 0.0, 0.4, 0.0])
    drift = {}
    for gravcomp in (1.0, 0.0):
        spec = build_demonstrator_spec()
        for body in spec.bodies:
            if body.name.startswith("link"):
                body.gravcomp = gravcomp
        model = spec.compile()
        data = mujoco.MjData(model)
        data.qpos[:] = q0
        for _ in range(1000):
            mujoco.mj_step(model, data)
        drift[gravcomp] = np.abs(data.qpos - q0).max()
    assert drift[1.0] < 1e-6
    assert drift[0.0] > 0.1


def test_arm_parameters_validate() -> None:
    with pytest.raises(ValueError, match="upper_arm_m"):
        DemonstratorArm(upper_arm_m=-1.0)
    with pytest.raises(ValueError, match="link_masses_kg"):
        DemonstratorArm(link_masses_kg=(1.0,) * 6)
    with pytest.raises(ValueError, match="stiffness_n_per_m"):
        HandImpedance(stiffness_n_per_m=float("nan"))
    with pytest.raises(ValueError, match="via_offset_fraction"):
        PathStyle(via_offset_fraction=(0.4, 0.2))
    for bad in ((0.3, 0.1), (-1.0, 0.1), (0.1, 1.0), (-0.2, -0.3)):
        with pytest.raises(ValueError, match="graze_depth_fraction"):
            PathStyle(graze_depth_fraction=bad)
    assert PathStyle(graze_depth_fraction=(-0.15, -0.05)).graze_depth_fraction == (-0.15, -0.05)  # outside


# ------------------------------------------------------------------------------------------ path


def test_single_segment_is_the_classic_minimum_jerk_profile() -> None:
    t = np.linspace(0.0, 2.0, 201)
    c = minimum_jerk_coefficients([0.0, 2.0], [[1.0, 0.0], [3.0, -1.0]])
    p, v = evaluate_minimum_jerk([0.0, 2.0], c, t)
    tau = t / 2.0
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    np.testing.assert_allclose(p, np.stack([1 + 2 * s, -s], axis=1), atol=1e-12)
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / 2.0
    np.testing.assert_allclose(v, np.stack([2 * ds, -ds], axis=1), atol=1e-12)


def test_via_point_minimum_jerk_matches_a_discretized_optimum() -> None:
    """Oracle: minimize the sum of squared third differences on a fine grid subject to the knots and
    rest at both ends (a KKT system), compare with the piecewise-quintic solution."""
    knot_t = np.array([0.0, 0.7, 1.6, 2.0])
    knot_p = np.array([[0.0], [1.0], [-0.5], [0.3]])
    n = 801
    t = np.linspace(0.0, 2.0, n)
    h = t[1] - t[0]
    D3 = np.zeros((n - 3, n))
    for i in range(n - 3):
        D3[i, i : i + 4] = [-1, 3, -3, 1]
    rows, rhs = [], []
    for tk, pk in zip(knot_t, knot_p[:, 0], strict=True):
        r = np.zeros(n)
        r[int(round(tk / h))] = 1.0
        rows.append(r)
        rhs.append(pk)
    for end, sign in ((0, 1), (n - 1, -1)):  # zero velocity and acceleration at the ends
        r = np.zeros(n)
        r[end], r[end + sign] = -1.0, 1.0
        rows.append(r)
        rhs.append(0.0)
        r = np.zeros(n)
        r[end], r[end + sign], r[end + 2 * sign] = 1.0, -2.0, 1.0
        rows.append(r)
        rhs.append(0.0)
    C = np.array(rows)
    kkt = np.block([[2 * D3.T @ D3, C.T], [C, np.zeros((len(rows), len(rows)))]])
    sol = np.linalg.solve(kkt, np.r_[np.zeros(n), rhs])[:n]
    c = minimum_jerk_coefficients(knot_t, knot_p)
    p, _ = evaluate_minimum_jerk(knot_t, c, t)
    assert np.abs(p[:, 0] - sol).max() < 0.01 * np.ptp(knot_p)


def test_piecewise_quintic_is_c4_and_interpolates() -> None:
    rng = np.random.default_rng(3)
    knot_t = np.cumsum(np.r_[0.0, rng.uniform(0.3, 1.0, 4)])
    knot_p = rng.normal(size=(5, 3))
    c = minimum_jerk_coefficients(knot_t, knot_p)
    p, _ = evaluate_minimum_jerk(knot_t, c, knot_t)
    np.testing.assert_allclose(p, knot_p, atol=1e-10)
    for k in range(1, 4):  # derivatives 0..4 from both sides of each interior knot
        h = knot_t[k] - knot_t[k - 1]
        for d in range(5):
            left = sum(math.factorial(i) / math.factorial(i - d) * h ** (i - d) * c[k - 1, i] for i in range(d, 6))
            right = math.factorial(d) * c[k, d]
            np.testing.assert_allclose(left, right, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("which", ["tip", "gen0", "gen3"])
def test_reference_path_is_suboptimal_by_design(which: str) -> None:
    task = load_task(default_task_path("tip")) if which == "tip" else generated_task(int(which[3:]))
    style = PathStyle()
    for seed in range(4):
        ref = build_reference_path(task, REST_TIP, rng=np.random.default_rng(seed), style=style)
        t = np.linspace(0.0, task.duration_s, 4001)
        p, v = ref(t)
        np.testing.assert_allclose(p[[0, -1]], [REST_TIP, REST_TIP], atol=1e-12)  # starts/ends at rest tip
        np.testing.assert_allclose(v[[0, -1]], 0.0, atol=1e-12)
        d = np.linalg.norm(p - task.sphere_center_m, axis=1).min()
        lo, hi = style.graze_depth_fraction
        assert task.sphere_radius_m * (1 - hi) - 1e-6 <= d <= task.sphere_radius_m * (1 - lo) + 1e-6


# ------------------------------------------------------------------------------------------ recording


@pytest.mark.parametrize(("which", "seed"), CASES)
def test_impedance_tracks_the_hand_within_a_few_mm(which: str, seed: int) -> None:
    _, res = _record(which, seed)
    assert res.tracking_error_rms_m < 2.5e-3
    assert res.tracking_error_max_m < 6e-3
    np.testing.assert_allclose(res.demonstration.positions, res.reference_m, atol=6e-3)


def test_recording_is_the_arm_forward_kinematics() -> None:
    """Recorded positions and orientations are the end-effector's, in the task frame."""
    _, res = _record("tip", 0)
    model = build_demonstrator_spec().compile()
    data = mujoco.MjData(model)
    for n in (0, 37, 99):
        data.qpos[:] = res.q[n]
        mujoco.mj_kinematics(model, data)
        pos = data.site(EE_SITE).xpos - res.task_origin_m
        assert np.linalg.norm(pos - res.demonstration.positions[n]) < 2e-3  # both interpolated in time
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, data.site(EE_SITE).xmat)
        assert abs(abs(quat @ res.demonstration.quaternions[n]) - 1.0) < 1e-3


def test_soft_hand_tracks_worse() -> None:
    """The impedance is what moves the arm: a 10x softer hand lags several times more."""
    task, stiff = _record("tip", 0)
    soft = record_demonstration(task, seed=0, hand=HandImpedance(stiffness_n_per_m=600.0, damping_ns_per_m=80.0))
    assert soft.tracking_error_rms_m > 3 * stiff.tracking_error_rms_m


@pytest.mark.parametrize(("which", "seed"), CASES)
def test_demonstration_is_near_but_not_through_via_points(which: str, seed: int) -> None:
    task, res = _record(which, seed)
    y = res.demonstration.rescaled(0.15)  # back to soft-arm scale
    via = task.via_points_m
    pts = via if len(via) > 1 else np.vstack([via, REST_TIP])
    spacing = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.diag(np.full(len(pts), np.inf))
    spacing = spacing.min(axis=1)[: len(via)]
    closest = closest_approaches(y, via)
    assert np.all(closest > 0.05 * spacing) and np.all(closest < 0.6 * spacing)
    # ... at roughly 1/3 and 2/3 of the duration
    t_close = res.demonstration.t[np.argmin(np.linalg.norm(y[:, None] - via[None], axis=-1), axis=0)]
    expected = task.duration_s * np.arange(1, len(via) + 1) / (len(via) + 1)
    np.testing.assert_allclose(t_close, expected, atol=0.12 * task.duration_s)
    # far from the irrelevant candidate
    far = closest_approaches(y, task.irrelevant_m)
    assert np.all(far > 3 * closest.max()) and np.all(far > 0.5 * spacing.min())


@pytest.mark.parametrize("seed", [0, 3])
def test_the_default_graze_passes_the_sphere_outside_and_a_positive_depth_enters_it(seed: int) -> None:
    """The default PathStyle (graze_depth_fraction (-0.15, -0.05)): the hand's path comes within 5-15 % of
    the radius of the sphere's surface without entering it, the recording stays outside too, so the learned
    mask keeps the avoidance reward at full weight throughout, as the paper's learned mask penalizes the
    trials that enter the sphere (§5.1). A positive depth (0.08, 0.20) enters it instead, and the mask then
    dips where the demonstration grazes."""
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.refinement import RefinementConfig, demo_path, learn_mask

    task = load_task(default_task_path("tip"))
    c, r = task.sphere_center_m, task.sphere_radius_m
    ref = build_reference_path(task, REST_TIP, rng=np.random.default_rng(seed), style=PathStyle())
    d = np.linalg.norm(ref(np.linspace(0.0, task.duration_s, 4001))[0] - c, axis=1).min()
    assert r * 1.05 - 1e-6 <= d <= r * 1.15 + 1e-6
    masks = {}
    for name, st in (("outside", PathStyle()), ("inside", PathStyle(graze_depth_fraction=(0.08, 0.20)))):
        demo = record_demonstration(task, seed=seed, rest_tip_m=REST_TIP, soft_arm_length_m=0.15, style=st)
        y = demo.demonstration.rescaled(0.15)
        n_in, _, depth = sphere_incursion(demo.demonstration.t, y, c, r)
        if name == "outside":
            assert n_in == 0
        else:
            assert 1 <= n_in <= 0.2 * task.steps and 0 < depth < 0.3 * r  # briefly, shallowly
        path = demo_path(ContinuumArm(), task, demo.demonstration)
        _, _, mask = learn_mask(task, path, RefinementConfig(), np.random.default_rng(0))
        masks[name] = mask[:, -1]  # the avoidance candidate
    assert masks["outside"].min() > 0.95
    assert masks["inside"].min() < 0.5


@pytest.mark.parametrize(("which", "seed"), CASES)
def test_demonstration_grazes_the_sphere_from_outside(which: str, seed: int) -> None:
    """The recording's closest approach to the sphere is within 25 % of its radius, never inside it."""
    task, res = _record(which, seed)
    y = res.demonstration.rescaled(0.15)
    d = np.linalg.norm(y - task.sphere_center_m, axis=1).min()  # over every recorded sample
    assert task.sphere_radius_m < d < 1.25 * task.sphere_radius_m


def test_samples_at_the_task_times_and_scale() -> None:
    task, res = _record("gen1", 2)
    demo = res.demonstration
    np.testing.assert_allclose(demo.t, task.times_s)
    assert demo.quaternions is not None and demo.quaternions.shape == (task.steps, 4)
    assert res.scale == pytest.approx(1.0 / 0.15)
    assert demo.demonstrator_arm_length_m == pytest.approx(1.0)
    np.testing.assert_allclose(demo.positions[0], res.scale * REST_TIP, atol=1e-6)


def test_three_via_points_at_quarters() -> None:
    task = generated_task(5, n_via=3)
    res = record_demonstration(task, seed=4)
    y = res.demonstration.rescaled(0.15)
    t_close = res.demonstration.t[np.argmin(np.linalg.norm(y[:, None] - task.via_points_m[None], axis=-1), axis=0)]
    np.testing.assert_allclose(t_close, task.duration_s * np.array([0.25, 0.5, 0.75]), atol=0.1 * task.duration_s)
    assert res.tracking_error_max_m < 6e-3


def test_same_seed_same_csv_different_seed_different(tmp_path: Path) -> None:
    task, first = _record("tip", 0)
    again = record_demonstration(task, seed=0, rest_tip_m=REST_TIP, soft_arm_length_m=0.15)
    _, other = _record("tip", 1)
    for name, res in (("a", first), ("b", again), ("c", other)):
        write_demo_csv(res.demonstration, tmp_path / f"{name}.csv")
    a, b, c = ((tmp_path / f"{n}.csv").read_bytes() for n in "abc")
    assert a == b
    assert a != c
    diff = np.abs(read_demo_csv(tmp_path / "a.csv").positions - read_demo_csv(tmp_path / "c.csv").positions)
    assert diff.max() > 0.01  # different seeds: visibly different paths (metres, demonstrator scale)


def test_csv_round_trip_of_a_recording(tmp_path: Path) -> None:
    _, res = _record("gen0", 0)
    write_demo_csv(res.demonstration, tmp_path / "d.csv")
    text = (tmp_path / "d.csv").read_text()
    assert text.startswith("# demonstrator_arm_length_m: 1.0\n")
    back = read_demo_csv(tmp_path / "d.csv")
    np.testing.assert_array_equal(back.positions, res.demonstration.positions)
    np.testing.assert_array_equal(back.quaternions, res.demonstration.quaternions)
    assert back.metadata["soft_arm_length_m"] == "0.15"


def test_bad_arguments() -> None:
    task = generated_task(0)
    with pytest.raises(ValueError, match="rest_tip_m"):
        record_demonstration(task, rest_tip_m=(0.0, 0.15))
    with pytest.raises(ValueError, match="seed/rng"):
        record_demonstration(task, seed=1, rng=np.random.default_rng(1))
    with pytest.raises(ValueError, match="soft_arm_length_m"):
        record_demonstration(task, soft_arm_length_m=0.0)


def test_divergence_is_a_typed_error() -> None:
    """An absurdly stiff explicit spring blows up the integration; that is reported, not recorded."""
    with pytest.raises(DemonstratorDiverged, match=r"diverged at t = 0\.0\d\d s"):
        record_demonstration(generated_task(0), hand=HandImpedance(stiffness_n_per_m=1e9, damping_ns_per_m=0.0))


def test_a_path_the_demonstrator_cannot_follow_is_refused_naming_the_task(tmp_path: Path) -> None:
    """A via-point out to the side at the base's height (0.2 m away, within the soft arm's reach) takes
    the demonstrator's path outside its workspace: refused with the tracking error, not recorded."""
    path = tmp_path / "side.json"
    path.write_text('{"via_points": [[0.2, 0.0, 0.0], [-0.02, 0.07, 0.14]], "irrelevant": [[-0.06, -0.06, 0.1]], '
                    '"sphere": {"center": [0.04, 0.07, 0.09], "radius": 0.025}, "alpha": 62.5, "duration_s": 4.0, '
                    '"steps": 100}')
    with pytest.raises(ValueError, match=r"side.json: the demonstrator's tool does not follow") as err:
        record_demonstration(load_task(path), seed=0, task_reference=str(path))
    assert "tracking error max" in str(err.value) and "\n" not in str(err.value)
    ok = record_demonstration(load_task(default_task_path("tip")), seed=0)
    assert ok.tracking_error_max_m < 0.01  # the shipped task is followed within millimetres
