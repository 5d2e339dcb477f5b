"""The GMM policy: Theta packing, SPD covariances for any Theta, GMR readout against gmr."""

from __future__ import annotations

import numpy as np
import pytest

from stiffflop_mj.learning.gmm import GMM
from stiffflop_mj.learning.policy import GMMPolicy

gmr = pytest.importorskip("gmr")


def _demo_gmm(K: int = 4, D: int = 3, seed: int = 0) -> GMM:
    rng = np.random.default_rng(seed)
    t = np.tile(np.linspace(0.0, 2.0, 120), 3)
    q = np.column_stack([np.sin(np.pi * t), np.cos(0.5 * np.pi * t), 0.3 * t**2, t][:D])
    X = np.column_stack([t, q + 0.01 * rng.normal(size=q.shape)])
    return GMM(K, rng=seed).fit(X)


@pytest.fixture(params=[True, False], ids=["with-context", "q-only"])
def policy(request: pytest.FixtureRequest) -> GMMPolicy:
    return GMMPolicy.from_gmm(_demo_gmm(), explore_context=request.param)


def test_initial_policy_reproduces_the_gmm() -> None:
    g = _demo_gmm()
    pol = GMMPolicy.from_gmm(g)
    np.testing.assert_array_equal(pol.means, g.means)
    np.testing.assert_allclose(pol.covariances, g.covariances, rtol=0, atol=1e-8 * np.abs(g.covariances).max())
    t = np.linspace(0.0, 2.0, 57)
    ref = gmr.GMM(n_components=g.n_components, priors=g.priors, means=g.means, covariances=g.covariances)
    np.testing.assert_allclose(pol.predict(t), ref.predict(np.array([0]), t[:, None]), atol=1e-6)
    mean, cov = pol.predict_with_cov(t)
    m2, c2 = g.condition([0], t[:, None])
    np.testing.assert_allclose(mean, m2, atol=1e-6)
    np.testing.assert_allclose(cov, c2, atol=1e-6)
    assert pol.predict(t).shape == (57, 3)
    np.testing.assert_allclose(pol.responsibilities(t).sum(axis=1), 1.0)


def test_first_axis_is_scaled_leading_eigenvector_with_sign_convention() -> None:
    g = _demo_gmm()
    pol = GMMPolicy.from_gmm(g)
    for k in range(g.n_components):
        lam, V = np.linalg.eigh(g.covariances[k])
        a = pol.first_axes[k]
        np.testing.assert_allclose(np.linalg.norm(a) ** 2, lam[-1], rtol=1e-10)
        assert abs(abs(a @ V[:, -1]) - np.sqrt(lam[-1])) < 1e-8 * np.sqrt(lam[-1])
        j = int(np.argmax(np.abs(a)))
        assert a[j] > 0  # fixed sign: the largest-magnitude entry is positive
        # the residual holds the other eigen-directions: a is its eigenvector with the small floor value
        r = pol.residuals[k] @ a
        assert np.linalg.norm(r) < 1e-8 * np.linalg.norm(a) * lam[-1]
        np.testing.assert_allclose(np.outer(a, a) + pol.residuals[k], pol.covariances[k], atol=1e-15)
    flipped = GMMPolicy.from_params(g.priors, g.means, g.covariances)
    np.testing.assert_array_equal(flipped.first_axes, pol.first_axes)  # deterministic


def test_packing_round_trips_exactly(policy: GMMPolicy) -> None:
    theta = policy.to_theta()
    d = policy.means.shape[1] if policy.explore_context else policy.n_outputs
    assert theta.shape == (policy.n_params,) == (policy.n_components * 2 * d,)
    same = policy.with_theta(theta)
    np.testing.assert_array_equal(same.means, policy.means)
    np.testing.assert_array_equal(same.first_axes, policy.first_axes)
    np.testing.assert_array_equal(same.covariances, policy.covariances)
    rng = np.random.default_rng(3)
    other = theta + rng.normal(size=theta.size)
    np.testing.assert_array_equal(policy.with_theta(other).to_theta(), other)
    # layout [mu_1, a_1, mu_2, a_2, ...] per component
    sl = slice(None) if policy.explore_context else slice(1, None)
    np.testing.assert_array_equal(theta[:d], policy.means[0, sl])
    np.testing.assert_array_equal(theta[d : 2 * d], policy.first_axes[0, sl])
    np.testing.assert_array_equal(theta[2 * d : 3 * d], policy.means[1, sl])


def test_any_theta_gives_spd_covariances(policy: GMMPolicy) -> None:
    rng = np.random.default_rng(0)
    theta0 = policy.to_theta()
    for scale in (0.0, 0.1, 1.0, 10.0):
        for _ in range(20):
            theta = theta0 * rng.uniform(-3, 3) + scale * rng.normal(size=theta0.size)
            p = policy.with_theta(theta)
            np.testing.assert_array_equal(p.covariances, p.covariances.transpose(0, 2, 1))
            np.linalg.cholesky(p.covariances)  # raises if not positive definite
            assert np.all(np.linalg.eigvalsh(p.covariances) > 0)
            assert np.all(np.isfinite(p.predict(np.linspace(0, 2, 11))))
    zero = policy.with_theta(np.zeros_like(theta0))  # even a vanishing first axis
    assert np.all(np.linalg.eigvalsh(zero.covariances) > 0)


def test_residual_preserved_and_context_kept_when_not_explored() -> None:
    pol = GMMPolicy.from_gmm(_demo_gmm(), explore_context=False)
    theta = pol.to_theta() + 0.05
    new = pol.with_theta(theta)
    np.testing.assert_array_equal(new.residuals, pol.residuals)
    np.testing.assert_array_equal(new.means[:, 0], pol.means[:, 0])
    np.testing.assert_array_equal(new.first_axes[:, 0], pol.first_axes[:, 0])
    np.testing.assert_array_equal(new.priors, pol.priors)
    np.testing.assert_allclose(new.means[:, 1:], pol.means[:, 1:] + 0.05)


def test_shifting_a_component_mean_moves_the_readout_locally() -> None:
    pol = GMMPolicy.from_gmm(_demo_gmm())
    k = int(np.argmin(np.abs(pol.means[:, 0] - 1.0)))  # the component active around t = 1
    theta = pol.to_theta().reshape(pol.n_components, 2, -1)
    theta[k, 0, 1] += 0.2  # first q coordinate of mu_k
    new = pol.with_theta(theta.reshape(-1))
    t_k = np.array([pol.means[k, 0]])
    h = pol.responsibilities(t_k)[0, k]
    delta = new.predict(t_k) - pol.predict(t_k)
    assert delta[0, 0] > 0.2 * h * 0.5
    assert abs(delta[0, 0]) > 5 * np.abs(delta[0, 1:]).max()


def test_validation_errors() -> None:
    pol = GMMPolicy.from_gmm(_demo_gmm())
    with pytest.raises(ValueError, match="theta must have shape"):
        pol.with_theta(np.zeros(pol.n_params + 1))
    bad = pol.to_theta()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pol.with_theta(bad)
    with pytest.raises(ValueError, match="1-D"):
        pol.predict(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="priors"):
        GMMPolicy(pol.priors * 2, pol.means, pol.first_axes, pol.residuals)
    with pytest.raises(ValueError, match="first_axes"):
        GMMPolicy(pol.priors, pol.means, pol.first_axes[:, :2], pol.residuals)
    with pytest.raises(ValueError, match="residuals"):
        GMMPolicy(pol.priors, pol.means, pol.first_axes, -pol.residuals)
    with pytest.raises(ValueError, match="means"):
        GMMPolicy.from_params([1.0], [[0.0]], [[[1.0]]])
    with pytest.raises(ValueError, match="fitted"):
        GMMPolicy.from_gmm(GMM(2))
    with pytest.raises(ValueError, match="cov"):
        pol.predict_with_cov(np.zeros(3), cov="diag")


def test_policy_is_immutable() -> None:
    pol = GMMPolicy.from_gmm(_demo_gmm())
    with pytest.raises(ValueError):
        pol.means[0, 0] = 1.0  # read-only array
    with pytest.raises(AttributeError):
        pol.priors = np.ones(4) / 4  # type: ignore[misc]


def test_theta_variances_layout() -> None:
    pol = GMMPolicy.from_gmm(_demo_gmm())
    v = pol.theta_variances()
    assert v.shape == (pol.n_params,)
    d = pol.means.shape[1]
    np.testing.assert_allclose(v[:d], np.diag(pol.covariances[0]))
    np.testing.assert_allclose(v[d : 2 * d], np.diag(pol.covariances[0]))


def _readout_map(policy: GMMPolicy, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The GMR readout as an affine map of the output means, from ``predict`` alone: (T, K) per-unit
    columns and the (T, D) offset with every output mean at 0 (the readout is linear in each)."""
    K = policy.n_components
    zero = np.array(policy.means)
    zero[:, 1:] = 0.0
    base = GMMPolicy(policy.priors, zero, policy.first_axes, policy.residuals).predict(t)
    cols = np.empty((t.size, K))
    for i in range(K):
        unit = zero.copy()
        unit[i, 1:] = 1.0
        cols[:, i] = (GMMPolicy(policy.priors, unit, policy.first_axes, policy.residuals).predict(t) - base)[:, 0]
    return cols, base


def test_readout_fit_is_the_constrained_least_squares_solution() -> None:
    """Against the null-space solution of the same equality-constrained least squares (scipy), built from
    the readout measured through ``predict``: the refitted GMR passes the outputs exactly at the anchors,
    best matches them elsewhere, and keeps priors, time coordinates and covariances."""
    from scipy.linalg import lstsq, null_space

    t = np.linspace(0.0, 1.0, 90)
    Y = np.column_stack([np.sin(5 * t), np.cos(8 * t) ** 3, t**2])
    policy = GMMPolicy.from_gmm(GMM(4, rng=np.random.default_rng(1)).fit(np.column_stack([t, Y])))
    anchors = [17, 60]
    fitted = policy.with_readout_fit(t, Y, exact_at=anchors)
    H, base = _readout_map(policy, t)
    target = Y - base
    particular = lstsq(H[anchors], target[anchors])[0]
    N = null_space(H[anchors])
    z = lstsq(H @ N, target - H @ particular)[0]
    np.testing.assert_allclose(fitted.means[:, 1:], particular + N @ z, atol=1e-8)
    np.testing.assert_allclose(fitted.predict(t)[anchors], Y[anchors], atol=1e-10)
    repeated = policy.with_readout_fit(t, Y, exact_at=[60, 17, 17])  # the same constraints, in any order
    np.testing.assert_allclose(repeated.means, fitted.means, atol=1e-10)
    free = policy.with_readout_fit(t, Y)
    np.testing.assert_allclose(free.means[:, 1:], lstsq(H, target)[0], atol=1e-8)
    assert np.sum((free.predict(t) - Y) ** 2) < np.sum((policy.predict(t) - Y) ** 2)
    for name in ("priors", "first_axes", "residuals"):
        np.testing.assert_array_equal(getattr(fitted, name), getattr(policy, name))
    np.testing.assert_array_equal(fitted.means[:, 0], policy.means[:, 0])


def test_readout_fit_refuses_bad_input() -> None:
    t = np.linspace(0.0, 1.0, 20)
    Y = np.column_stack([t, t])
    policy = GMMPolicy.from_gmm(GMM(2, rng=np.random.default_rng(0)).fit(np.column_stack([t, Y])))
    with pytest.raises(ValueError, match="outputs must be finite with shape"):
        policy.with_readout_fit(t, Y[:, :1])
    with pytest.raises(ValueError, match="outputs must be finite"):
        policy.with_readout_fit(t, np.where(t[:, None] > 0.5, np.nan, Y))
    with pytest.raises(ValueError, match="exact_at"):
        policy.with_readout_fit(t, Y, exact_at=[20])
