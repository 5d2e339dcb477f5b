"""Reward-weighted EM (paper Eq. 3): the update rule, importance sampling, checkpointing, toy problems."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from stiffflop_mj.learning.rwem import RewardWeightedEM, rng_from_json, rng_state_to_json

PEAK_2D = np.array([1.5, -1.0])


def _gauss_reward(peak: np.ndarray, width: float):
    def reward(theta: np.ndarray) -> float:
        return float(np.exp(-0.5 * np.sum((theta - peak) ** 2) / width**2))

    return reward


def _run(es: RewardWeightedEM, reward, n: int) -> list[float]:
    best = []
    for _ in range(n):
        theta = es.ask()
        es.tell(theta, reward(theta))
        best.append(es.best[1])
    return best


@pytest.mark.parametrize("cov_around", ["new", "old"])
def test_2d_toy_reaches_the_peak_in_median_over_30_seeds(cov_around: str) -> None:
    reward = _gauss_reward(PEAK_2D, 1.0)  # rewards in [0, 1], start 1.8 away from the peak
    dist = []
    for seed in range(30):
        es = RewardWeightedEM(
            np.zeros(2), np.eye(2), n_best=5, min_cov=0.1, n_initial=10, cov_around=cov_around, rng=seed
        )
        _run(es, reward, 10 + 150)  # 10 initial samples, then one per iteration for 150 iterations
        dist.append(np.linalg.norm(es.mean - PEAK_2D))
    assert np.median(dist) < 0.1


def test_20d_toy_improves_monotonically_in_best_return() -> None:
    P = 20
    peak = np.linspace(-1.0, 1.5, P)
    reward = _gauss_reward(peak, 3.0)
    for seed in range(3):
        es = RewardWeightedEM(np.zeros(P), np.eye(P), n_best=5, min_cov=0.1, n_initial=10, rng=seed)
        best, mean_return = [], []
        for i in range(10 + 150):
            theta = es.ask()
            es.tell(theta, reward(theta))
            best.append(es.best[1])
            if i % 30 == 9:
                mean_return.append(reward(es.mean))
        assert np.all(np.diff(best) >= 0)
        assert best[-1] > best[9] + 0.3  # clearly better than the best initial sample
        assert np.all(np.diff(mean_return) > 0)  # the search mean climbs too, checkpoint after checkpoint
        assert mean_return[-1] > reward(np.zeros(P)) + 0.3


def test_update_follows_eq3_on_the_best_rollouts() -> None:
    rng = np.random.default_rng(0)
    P, M = 3, 4
    thetas = rng.normal(size=(9, P))
    rets = rng.uniform(0.1, 2.0, size=9)
    min_cov = np.diag([0.1, 0.2, 0.3])
    for around in ("new", "old"):
        es = RewardWeightedEM(np.ones(P), 2 * np.eye(P), n_best=M, min_cov=min_cov, n_initial=9, cov_around=around)
        for th, r in zip(thetas[:8], rets[:8], strict=True):
            es.tell(th, r)
        np.testing.assert_array_equal(es.mean, np.ones(P))  # no update before n_initial rollouts
        np.testing.assert_array_equal(es.cov, 2 * np.eye(P))
        es.tell(thetas[8], rets[8])
        best = np.argsort(-rets)[:M]
        w = rets[best] / rets[best].sum()
        mean = w @ thetas[best]
        centre = mean if around == "new" else np.ones(P)
        d = thetas[best] - centre
        cov = np.einsum("m,mi,mj->ij", w, d, d) + min_cov
        np.testing.assert_allclose(es.mean, mean, atol=1e-12)
        np.testing.assert_allclose(es.cov, cov, atol=1e-12)
        assert es.best[1] == rets.max()
        np.testing.assert_array_equal(es.best[0], thetas[np.argmax(rets)])


def test_rollouts_worse_than_the_best_m_do_not_move_the_distribution() -> None:
    es = RewardWeightedEM(np.zeros(2), np.eye(2), n_best=3, n_initial=3, rng=1)
    for th, r in [([1, 0], 3.0), ([0, 1], 2.0), ([1, 1], 1.0)]:
        es.tell(th, r)
    mean, cov = es.mean, es.cov
    es.tell([5.0, 5.0], 0.5)  # not among the 3 best: importance sampling ignores it
    np.testing.assert_array_equal(es.mean, mean)
    np.testing.assert_array_equal(es.cov, cov)
    es.tell([5.0, 5.0], 10.0)
    assert es.mean[0] > 3.0
    assert len(es.history) == 5 and es.n_told == 5
    np.testing.assert_array_equal(es.returns, [3.0, 2.0, 1.0, 0.5, 10.0])


def test_initial_asks_sample_the_initial_distribution() -> None:
    mean0 = np.array([1.0, -2.0, 0.5])
    cov0 = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 0.5]])
    es = RewardWeightedEM(mean0, cov0, n_initial=4, rng=np.random.default_rng(5))
    ref = np.random.default_rng(5)
    L = np.linalg.cholesky(cov0)
    for _ in range(4):
        th = es.ask()
        np.testing.assert_allclose(th, mean0 + L @ ref.standard_normal(3), atol=1e-12)
        es.tell(th, 1.0)
    assert not np.allclose(es.mean, mean0)  # the 4th tell triggered the first update
    # and the empirical distribution of many asks is N(mean0, cov0)
    es = RewardWeightedEM(mean0, cov0, rng=2)
    S = np.array([es.ask() for _ in range(20000)])
    np.testing.assert_allclose(S.mean(0), mean0, atol=0.05)
    np.testing.assert_allclose(np.cov(S.T), cov0, atol=0.06)


def test_zero_returns_keep_the_distribution() -> None:
    es = RewardWeightedEM(np.zeros(2), np.eye(2), n_initial=2, min_cov=0.5, rng=0)
    for _ in range(6):
        with np.errstate(all="raise"):
            es.tell(es.ask(), 0.0)
    np.testing.assert_array_equal(es.mean, np.zeros(2))
    np.testing.assert_array_equal(es.cov, np.eye(2))


def test_invalid_returns_and_shapes_raise() -> None:
    es = RewardWeightedEM(np.zeros(2), np.eye(2), rng=0)
    with pytest.raises(ValueError, match="non-negative"):
        es.tell(np.zeros(2), -0.1)
    with pytest.raises(ValueError, match="finite"):
        es.tell(np.zeros(2), float("nan"))
    with pytest.raises(ValueError, match="finite"):
        es.tell(np.zeros(2), float("inf"))
    with pytest.raises(ValueError, match="shape"):
        es.tell(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="NaN"):
        es.tell(np.array([np.nan, 0.0]), 1.0)
    with pytest.raises(ValueError, match="no rollout"):
        _ = es.best
    with pytest.raises(ValueError, match="positive definite"):
        RewardWeightedEM(np.zeros(2), -np.eye(2))
    with pytest.raises(ValueError, match="min_cov"):
        RewardWeightedEM(np.zeros(2), np.eye(2), min_cov=np.zeros(3))
    with pytest.raises(ValueError, match="cov_around"):
        RewardWeightedEM(np.zeros(2), np.eye(2), cov_around="mid")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_best"):
        RewardWeightedEM(np.zeros(2), np.eye(2), n_best=0)
    assert es.n_told == 0  # nothing was recorded by the failed tells


def test_min_cov_forms() -> None:
    for mc, expected in ((0.2, 0.2 * np.eye(2)), ([0.1, 0.3], np.diag([0.1, 0.3])), (np.eye(2), np.eye(2))):
        np.testing.assert_array_equal(RewardWeightedEM(np.zeros(2), np.eye(2), min_cov=mc).min_cov, expected)


def _roundtrip_npz(state: dict) -> dict:
    buf = io.BytesIO()
    np.savez(buf, **state)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _roundtrip_json(state: dict) -> dict:
    text = json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in state.items()})
    return json.loads(text)


@pytest.mark.parametrize("transport", [lambda s: s, _roundtrip_npz, _roundtrip_json], ids=["dict", "npz", "json"])
def test_checkpoint_resume_continues_identically(transport) -> None:
    reward = _gauss_reward(np.array([1.0, 2.0, -1.0]), 1.5)
    es = RewardWeightedEM(np.zeros(3), np.eye(3), n_initial=5, cov_around="old", rng=42)
    _run(es, reward, 12)  # checkpoint in the middle of the run
    resumed = RewardWeightedEM.from_state_dict(transport(es.state_dict()))
    np.testing.assert_array_equal(resumed.mean, es.mean)
    assert resumed.best[1] == es.best[1]
    _run(es, reward, 20)
    _run(resumed, reward, 20)
    np.testing.assert_array_equal(es.thetas, resumed.thetas)
    np.testing.assert_array_equal(es.mean, resumed.mean)
    np.testing.assert_array_equal(es.cov, resumed.cov)
    assert resumed.cov_around == "old" and resumed.n_initial == 5


def test_state_dict_is_pickle_free_and_validated() -> None:
    es = RewardWeightedEM(np.zeros(2), np.eye(2), rng=0)
    state = es.state_dict()
    assert all(isinstance(v, (np.ndarray, int, str)) for v in state.values())
    json.loads(state["rng_state"])
    bad = dict(state)
    del bad["mean"]
    with pytest.raises(ValueError, match="missing"):
        RewardWeightedEM.from_state_dict(bad)


def test_rng_json_round_trip_for_other_bit_generators() -> None:
    for bitgen in (np.random.PCG64(3), np.random.Philox(3), np.random.MT19937(3), np.random.SFC64(3)):
        g = np.random.Generator(bitgen)
        g.standard_normal(5)
        h = rng_from_json(rng_state_to_json(g))
        np.testing.assert_array_equal(g.standard_normal(7), h.standard_normal(7))


def test_no_global_random_state_and_determinism() -> None:
    before = np.random.get_state()[1].copy()
    reward = _gauss_reward(PEAK_2D, 1.0)
    runs = []
    for _ in range(2):
        es = RewardWeightedEM(np.zeros(2), np.eye(2), rng=np.random.default_rng(9))
        _run(es, reward, 30)
        runs.append(es.thetas)
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(np.random.get_state()[1], before)


# ----------------------------------------------------------------- credit groups (PoWER-style split of R)
def test_groups_update_each_block_from_its_own_best_rollouts() -> None:
    rng = np.random.default_rng(3)
    P, M, n = 5, 3, 8
    groups = np.array([1, 0, 1, 0, 0])
    thetas = rng.normal(size=(n, P))
    credits = rng.uniform(0.1, 2.0, size=(n, 2))
    min_cov = np.diag([0.1, 0.2, 0.3, 0.4, 0.5])
    for around in ("new", "old"):
        es = RewardWeightedEM(np.ones(P), 2 * np.eye(P), n_best=M, min_cov=min_cov, n_initial=n,
                              cov_around=around, groups=groups)  # fmt: skip
        for th, c in zip(thetas, credits, strict=True):
            es.tell(th, c.sum(), c)
        mean = np.ones(P)
        cov = np.zeros((P, P))
        for g in (0, 1):
            sl = np.flatnonzero(groups == g)
            best = np.argsort(-credits[:, g])[:M]  # ranked by this group's credit, not by the return
            w = credits[best, g] / credits[best, g].sum()
            mean[sl] = w @ thetas[best][:, sl]
            d = thetas[best][:, sl] - (mean[sl] if around == "new" else 1.0)
            cov[np.ix_(sl, sl)] = np.einsum("m,mi,mj->ij", w, d, d)
        np.testing.assert_allclose(es.mean, mean, atol=1e-12)
        np.testing.assert_allclose(es.cov, cov + min_cov, atol=1e-12)
        assert es.cov[0, 1] == 0.0  # no covariance across groups
        assert es.best[1] == credits.sum(1).max()
        np.testing.assert_array_equal(es.credits, credits)


def test_one_group_is_exactly_eq3() -> None:
    rng = np.random.default_rng(4)
    a = RewardWeightedEM(np.zeros(4), np.eye(4), n_best=3, n_initial=3, rng=1)
    b = RewardWeightedEM(np.zeros(4), np.eye(4), n_best=3, n_initial=3, groups=np.zeros(4, dtype=int), rng=1)
    for _ in range(20):
        th = a.ask()
        np.testing.assert_array_equal(th, b.ask())
        r = float(rng.uniform(0, 3))
        a.tell(th, r)
        b.tell(th, r, [r])
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)


def test_groups_solve_a_separable_problem_faster_than_eq3() -> None:
    """Sum of 4 independent 5-D bumps; each group is credited with its own bump's reward."""
    G, B = 4, 5
    peaks = np.linspace(-1.0, 1.0, G * B).reshape(G, B)
    groups = np.repeat(np.arange(G), B)

    def split(theta: np.ndarray) -> np.ndarray:
        return np.exp(-0.5 * np.sum((theta.reshape(G, B) - peaks) ** 2, axis=1) / 0.8**2)

    err = {"eq3": [], "groups": []}
    for seed in range(10):
        for name in err:
            es = RewardWeightedEM(np.zeros(G * B), 0.3 * np.eye(G * B), min_cov=0.003, rng=seed,
                                  groups=groups if name == "groups" else None)  # fmt: skip
            for _ in range(250):
                th = es.ask()
                c = split(th)
                es.tell(th, c.sum(), c if name == "groups" else None)
            err[name].append(np.linalg.norm(es.mean - peaks.reshape(-1)))
    assert np.median(err["groups"]) < 0.5 * np.median(err["eq3"])
    assert np.median(err["groups"]) < 0.3


def test_groups_and_credits_are_validated() -> None:
    with pytest.raises(ValueError, match="groups must have shape"):
        RewardWeightedEM(np.zeros(3), np.eye(3), groups=[0, 1])
    with pytest.raises(ValueError, match="every label"):
        RewardWeightedEM(np.zeros(3), np.eye(3), groups=[0, 2, 2])
    with pytest.raises(ValueError, match="integer labels"):
        RewardWeightedEM(np.zeros(3), np.eye(3), groups=[0.0, 0.5, 1.0])
    es = RewardWeightedEM(np.zeros(3), np.eye(3), groups=[0, 1, 1])
    assert es.n_groups == 2
    with pytest.raises(ValueError, match="credit groups"):
        es.tell(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        es.tell(np.zeros(3), 1.0, [1.0])
    with pytest.raises(ValueError, match="non-negative"):
        es.tell(np.zeros(3), 1.0, [2.0, -1.0])
    with pytest.raises(ValueError, match="non-negative"):
        es.tell(np.zeros(3), 1.0, [np.nan, 1.0])
    with pytest.raises(ValueError, match="sum to the return"):
        es.tell(np.zeros(3), 1.0, [0.5, 0.6])
    assert es.n_told == 0  # refused tells leave no trace


def test_a_group_without_credit_keeps_its_block() -> None:
    es = RewardWeightedEM(np.zeros(3), 2 * np.eye(3), n_initial=2, min_cov=0.1, groups=[0, 0, 1], rng=0)
    for _ in range(4):
        th = es.ask()
        es.tell(th, 1.0, [1.0, 0.0])
    assert es.mean[2] == 0.0 and es.cov[2, 2] == 2.0  # group 1 never earned anything
    assert es.mean[0] != 0.0 and es.cov[0, 0] < 2.0


@pytest.mark.parametrize("transport", [lambda s: s, _roundtrip_npz, _roundtrip_json], ids=["dict", "npz", "json"])
def test_grouped_checkpoint_resumes_identically(transport) -> None:
    groups = np.array([0, 0, 1, 1])
    peaks = np.array([[1.0, -1.0], [0.5, 2.0]])

    def tell(es: RewardWeightedEM, n: int) -> None:
        for _ in range(n):
            th = es.ask()
            c = np.exp(-np.sum((th.reshape(2, 2) - peaks) ** 2, axis=1))
            es.tell(th, c.sum(), c)

    es = RewardWeightedEM(np.zeros(4), np.eye(4), n_initial=5, groups=groups, rng=7)
    tell(es, 12)
    resumed = RewardWeightedEM.from_state_dict(transport(es.state_dict()))
    np.testing.assert_array_equal(resumed.groups, groups)
    tell(es, 15)
    tell(resumed, 15)
    np.testing.assert_array_equal(es.thetas, resumed.thetas)
    np.testing.assert_array_equal(es.mean, resumed.mean)
    np.testing.assert_array_equal(es.cov, resumed.cov)


def test_version_1_state_loads_as_one_group() -> None:
    es = RewardWeightedEM(np.zeros(2), np.eye(2), n_initial=2, rng=3)
    _run(es, _gauss_reward(np.ones(2), 1.0), 6)
    state = es.state_dict()
    state["version"] = 1
    del state["groups"], state["credits"]
    old = RewardWeightedEM.from_state_dict(state)
    assert old.n_groups == 1
    np.testing.assert_array_equal(old.credits[:, 0], es.returns)
    np.testing.assert_array_equal(old.mean, es.mean)


# ----------------------------------------------------------------- the exploration floor's success rule
def test_success_rule_scales_each_groups_floor_by_the_one_fifth_rule() -> None:
    """s_g x exp(1/3) when a rollout enters the group's M best, x exp(-1/12) when not, within [1, max];
    the covariance is Eq. 3's scatter plus s_g s_h Sigma_0."""
    min_cov = np.diag([0.1, 0.2, 0.3])
    es = RewardWeightedEM(np.zeros(3), np.eye(3), n_best=2, min_cov=min_cov, n_initial=2, groups=[0, 0, 1],
                          floor_rule="success", floor_scale_max=1.5, rng=0)  # fmt: skip
    up, down = np.exp(1 / 3), np.exp(-1 / 12)
    thetas = np.arange(24, dtype=float).reshape(8, 3) / 10
    credits = [(1, 1), (2, 2), (3, 0.5), (4, 0.6), (0.5, 0.7), (5, 0.1), (0.1, 0.1), (0.2, 0.1)]
    expected = np.ones(2)
    for n, (th, c) in enumerate(zip(thetas, credits, strict=True)):
        es.tell(th, sum(c), c)
        if n >= 2:  # rollouts 0, 1 come from the initial distribution: no adaptation
            for g in (0, 1):
                prev = np.array([cc[g] for cc in credits[:n]])
                entered = np.sum(prev >= c[g]) < 2  # better than the 2nd best so far (ties: earlier first)
                expected[g] = np.clip(expected[g] * (up if entered else down), 1.0, 1.5)
        np.testing.assert_allclose(es.floor_scales, expected, rtol=1e-12)
    assert expected[0] > 1.0 and expected[1] == 1.0  # group 0 kept improving, group 1 stalled
    # the covariance: each block's scatter (Eq. 3) plus the scaled floor
    credits_arr = np.array(credits)
    scatter = np.zeros((3, 3))
    for g, sl in ((0, slice(0, 2)), (1, slice(2, 3))):
        best = np.argsort(-credits_arr[:, g], kind="stable")[:2]
        w = credits_arr[best, g] / credits_arr[best, g].sum()
        d = thetas[best][:, sl] - w @ thetas[best][:, sl]
        scatter[sl, sl] = np.einsum("m,mi,mj->ij", w, d, d)
    s = expected[[0, 0, 1]]
    np.testing.assert_allclose(es.cov, scatter + min_cov * np.outer(s, s), atol=1e-12)


def test_fixed_floor_is_the_default_and_never_scales() -> None:
    a = RewardWeightedEM(np.zeros(3), np.eye(3), n_initial=2, rng=5)
    b = RewardWeightedEM(np.zeros(3), np.eye(3), n_initial=2, floor_rule="fixed", rng=5)
    reward = _gauss_reward(np.full(3, 4.0), 2.0)
    _run(a, reward, 40)
    _run(b, reward, 40)
    np.testing.assert_array_equal(a.cov, b.cov)
    np.testing.assert_array_equal(a.floor_scales, [1.0])


def test_success_rule_reaches_a_far_optimum_that_the_fixed_floor_walks_to() -> None:
    """A 10-D bump 120 floor-stds away from the start: with the floor fixed, the search creeps; with the
    success rule it gets there and still finishes precisely (the floor shrinks back towards Sigma_0)."""
    P = 10
    peak = np.full(P, 12.0 / np.sqrt(P))  # |peak| = 12, the floor std is 0.1
    reward = _gauss_reward(peak, 6.0)
    err: dict[str, list[float]] = {"fixed": [], "success": []}
    scales = []
    for seed in range(8):
        for rule in err:
            es = RewardWeightedEM(np.zeros(P), 0.01 * np.eye(P), n_best=3, min_cov=0.01, rng=seed,
                                  floor_rule=rule)  # type: ignore[arg-type]  # fmt: skip
            _run(es, reward, 300)
            err[rule].append(float(np.linalg.norm(es.mean - peak)))
            if rule == "success":
                scales.append(float(es.floor_scales[0]))
    assert np.median(err["success"]) < 0.25 * np.median(err["fixed"])
    assert np.median(err["success"]) < 1.0  # fixed: about 5
    assert np.median(scales) < 3.0  # near the optimum the floor has shrunk back towards Sigma_0


def test_a_floor_that_may_shrink_below_sigma0_finishes_more_precisely() -> None:
    """Near the optimum a fixed Sigma_0 limits the precision (its trials rarely improve on the M best);
    letting the success rule shrink it (floor_scale_min < 1) converges closer, and a far optimum is
    reached as before (the floor widens the same way)."""
    P = 10
    near = np.full(P, 0.5 / np.sqrt(P))  # 5 floor-stds away, as wide as it is far
    far = np.full(P, 12.0 / np.sqrt(P))
    err: dict[tuple[str, float], list[float]] = {}
    scales: list[float] = []
    for name, peak, width in (("near", near, 0.5), ("far", far, 6.0)):
        reward = _gauss_reward(peak, width)
        for scale_min in (1.0, 0.1):
            for seed in range(8):
                es = RewardWeightedEM(np.zeros(P), 0.01 * np.eye(P), n_best=3, min_cov=0.01, rng=seed,
                                      floor_rule="success", floor_scale_min=scale_min)  # fmt: skip
                _run(es, reward, 300)
                err.setdefault((name, scale_min), []).append(float(np.linalg.norm(es.mean - peak)))
                if name == "near" and scale_min == 0.1:
                    scales.append(float(es.floor_scales[0]))
    med = {k: float(np.median(v)) for k, v in err.items()}
    assert med["near", 0.1] < 0.5 * med["near", 1.0]  # about 0.04 against 0.13
    assert np.median(scales) < 0.5  # the floor did shrink below Sigma_0
    assert med["far", 0.1] < 1.2 * med["far", 1.0] and med["far", 0.1] < 1.0


def test_floor_scale_min_is_validated_and_checkpointed() -> None:
    for bad in (0.0, 1.5, np.nan, "x"):
        with pytest.raises(ValueError, match="floor_scale_min"):
            RewardWeightedEM(np.zeros(2), np.eye(2), floor_rule="success", floor_scale_min=bad)  # type: ignore[arg-type]
    es = RewardWeightedEM(np.zeros(2), np.eye(2), n_initial=2, floor_rule="success", floor_scale_min=0.1, rng=3)
    for _ in range(40):  # a constant return: nothing enters the M best after the first, so the floor shrinks
        es.tell(es.ask(), 1.0)
    assert es.floor_scales[0] < 1.0
    for transport in (_roundtrip_npz, _roundtrip_json):
        resumed = RewardWeightedEM.from_state_dict(transport(es.state_dict()))
        assert resumed.floor_scale_min == 0.1
        np.testing.assert_array_equal(resumed.floor_scales, es.floor_scales)
    old = es.state_dict()
    del old["floor_scale_min"]  # an incomplete state is refused, naming what is missing
    with pytest.raises(ValueError, match="floor_scales"):
        RewardWeightedEM.from_state_dict(old)


def test_floor_rule_is_validated_and_checkpointed() -> None:
    with pytest.raises(ValueError, match="floor_rule"):
        RewardWeightedEM(np.zeros(2), np.eye(2), floor_rule="adaptive")  # type: ignore[arg-type]
    for bad in (0.5, np.nan, "x"):
        with pytest.raises(ValueError, match="floor_scale_max"):
            RewardWeightedEM(np.zeros(2), np.eye(2), floor_rule="success", floor_scale_max=bad)  # type: ignore[arg-type]
    es = RewardWeightedEM(np.zeros(4), np.eye(4), n_initial=3, groups=[0, 0, 1, 1], floor_rule="success", rng=2)
    peaks = np.array([[3.0, -3.0], [2.0, 2.0]])

    def tell(opt: RewardWeightedEM, n: int) -> None:
        for _ in range(n):
            th = opt.ask()
            c = np.exp(-0.1 * np.sum((th.reshape(2, 2) - peaks) ** 2, axis=1))
            opt.tell(th, c.sum(), c)

    tell(es, 15)
    assert np.any(es.floor_scales > 1.0)
    for transport in (_roundtrip_npz, _roundtrip_json):
        resumed = RewardWeightedEM.from_state_dict(transport(es.state_dict()))
        assert resumed.floor_rule == "success"
        np.testing.assert_array_equal(resumed.floor_scales, es.floor_scales)
        a = RewardWeightedEM.from_state_dict(es.state_dict())
        tell(a, 10)
        tell(resumed, 10)
        np.testing.assert_array_equal(a.mean, resumed.mean)
        np.testing.assert_array_equal(a.floor_scales, resumed.floor_scales)
    bad = es.state_dict()
    bad["floor_scales"] = np.array([0.5, 1.0])
    with pytest.raises(ValueError, match="floor_scales"):
        RewardWeightedEM.from_state_dict(bad)
    del bad["floor_scales"]
    with pytest.raises(ValueError, match="missing"):
        RewardWeightedEM.from_state_dict(bad)
    old = es.state_dict()
    old["version"] = 2
    for k in ("floor_rule", "floor_scale_max", "floor_scales"):
        del old[k]
    v2 = RewardWeightedEM.from_state_dict(old)
    assert v2.floor_rule == "fixed" and np.all(v2.floor_scales == 1.0)


def test_returns_near_the_float_range_keep_their_weights_and_huge_parameters_are_refused() -> None:
    import warnings

    r = RewardWeightedEM(np.zeros(3), 1.0, rng=0, n_initial=3)
    for th in ([1.0] * 3, [2.0] * 3, [3.0] * 3):
        r.tell(np.array(th), 1e308)  # their sum overflows; equal returns weigh equally
    np.testing.assert_allclose(r.mean, [2.0, 2.0, 2.0])
    r = RewardWeightedEM(np.zeros(3), 1.0, rng=0, n_initial=3)
    with warnings.catch_warnings(), pytest.raises(ValueError, match="theta: the best rollouts' parameters"):
        warnings.simplefilter("ignore", RuntimeWarning)
        for th in ([1e160] * 3, [-1e160] * 3, [3.0] * 3):
            r.tell(np.array(th), 1.0)
