"""Weighted EM, BIC and GMR against scikit-learn's GaussianMixture and the gmr package."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from stiffflop_mj.learning.gmm import GMM, NotFittedError, select_n_components

gmr = pytest.importorskip("gmr")
mixture = pytest.importorskip("sklearn.mixture")


def _dataset(kind: str, seed: int) -> tuple[np.ndarray, int]:
    rng = np.random.default_rng(seed)
    if kind == "blobs":
        K, D = 4, 3
        C = rng.normal(size=(K, D)) * 4
        X = np.concatenate([rng.multivariate_normal(c, np.diag(rng.uniform(0.3, 1.5, D)), size=150) for c in C])
    elif kind == "aniso":
        K = 3
        X = rng.normal(size=(600, 2)) @ np.array([[2.0, 0.0], [1.5, 0.3]])
        X[:200] += [8, 0]
        X[200:400] += [0, 6]
    else:  # trajectory-like data [t, q]: the policy's use case
        K = 5
        t = np.tile(np.linspace(0, 1, 150), 3)
        X = np.column_stack([t, np.sin(3 * t), np.cos(2 * t) * t, t**2]) + 0.02 * rng.normal(size=(450, 4))
    return X, K


def _random_mixture(rng: np.random.Generator, K: int, D: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    priors = rng.dirichlet(np.ones(K))
    means = rng.normal(size=(K, D)) * 2
    A = rng.normal(size=(K, D, D))
    covs = A @ A.transpose(0, 2, 1) / D + 0.05 * np.eye(D)
    return priors, means, covs


def _hard_init_params(X: np.ndarray, centers: np.ndarray, reg: float) -> tuple[np.ndarray, ...]:
    """Independent oracle of the hard-assignment initialization (nearest center, then one M-step)."""
    labels = np.argmin(((X[:, None, :] - centers[None]) ** 2).sum(-1), axis=1)
    K, D = centers.shape
    w = np.array([np.mean(labels == k) for k in range(K)])
    mu = np.array([X[labels == k].mean(0) for k in range(K)])
    cov = np.array([np.cov(X[labels == k].T, bias=True) + reg * np.eye(D) for k in range(K)])
    return w, mu, cov


# ----------------------------------------------------------------------------- EM vs scikit-learn
@pytest.mark.parametrize("kind", ["blobs", "aniso", "traj"])
@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")
def test_em_iterates_exactly_like_sklearn_from_same_initialization(kind: str) -> None:
    """Same start, same number of EM iterations: the same parameters (EM Eq. 1 is implemented exactly)."""
    X, K = _dataset(kind, 0)
    centers = X[np.random.default_rng(1).choice(len(X), K, replace=False)]
    w0, mu0, cov0 = _hard_init_params(X, centers, 1e-6)
    for n_iter in (1, 30):
        sk = mixture.GaussianMixture(
            K, tol=0.0, max_iter=n_iter, weights_init=w0, means_init=mu0, precisions_init=np.linalg.inv(cov0)
        ).fit(X)
        ours = GMM(K, init=centers, tol=0.0, max_iter=n_iter).fit(X)
        assert ours.n_iter_ == sk.n_iter_ == n_iter
        np.testing.assert_allclose(ours.means, sk.means_, atol=1e-8)
        np.testing.assert_allclose(ours.covariances, sk.covariances_, atol=1e-8)
        np.testing.assert_allclose(ours.priors, sk.weights_, atol=1e-8)
        assert ours.log_likelihood(X) == pytest.approx(sk.score(X), abs=1e-9)


@pytest.mark.parametrize("kind", ["blobs", "aniso", "traj"])
@pytest.mark.parametrize("seed", range(5))
def test_em_likelihood_not_worse_than_sklearn(kind: str, seed: int) -> None:
    X, K = _dataset(kind, seed)
    ours = GMM(K, rng=seed).fit(X)
    sk = mixture.GaussianMixture(K, random_state=seed).fit(X)
    assert ours.converged_
    assert ours.log_likelihood(X) >= sk.score(X) - 1e-3


def test_score_bic_match_sklearn_for_same_parameters() -> None:
    X, K = _dataset("blobs", 3)
    sk = mixture.GaussianMixture(K, random_state=0).fit(X)
    g = GMM.from_params(sk.weights_, sk.means_, sk.covariances_)
    np.testing.assert_allclose(g.score_samples(X), sk.score_samples(X), rtol=1e-10, atol=1e-10)
    assert g.log_likelihood(X) == pytest.approx(sk.score(X), rel=1e-12)
    assert g.bic(X) == pytest.approx(sk.bic(X), rel=1e-12)
    assert g.n_parameters() == sk._n_parameters()
    np.testing.assert_allclose(g.predict_proba(X), sk.predict_proba(X), atol=1e-10)


def test_score_samples_matches_scipy_mixture_density() -> None:
    rng = np.random.default_rng(5)
    priors, means, covs = _random_mixture(rng, 3, 4)
    X = rng.normal(size=(50, 4)) * 2
    dens = sum(p * multivariate_normal(m, c).pdf(X) for p, m, c in zip(priors, means, covs, strict=True))
    np.testing.assert_allclose(GMM.from_params(priors, means, covs).score_samples(X), np.log(dens), rtol=1e-10)


def test_em_increases_likelihood_monotonically() -> None:
    X, K = _dataset("traj", 2)
    lls = [GMM(K, rng=0, max_iter=it, tol=0.0).fit(X).log_likelihood(X) for it in (1, 2, 4, 8, 16, 32)]
    assert np.all(np.diff(lls) >= -1e-12)
    assert lls[-1] > lls[0] + 0.1


# ----------------------------------------------------------------------------- weights semantics
def test_integer_weights_equal_duplicated_rows() -> None:
    rng = np.random.default_rng(0)
    X, K = _dataset("blobs", 1)
    w = rng.integers(1, 4, size=len(X))
    centers = X[rng.choice(len(X), K, replace=False)]
    a = GMM(K, init=centers, tol=1e-10).fit(X, w)
    b = GMM(K, init=centers, tol=1e-10).fit(np.repeat(X, w, axis=0))
    np.testing.assert_allclose(a.means, b.means, atol=1e-8)
    np.testing.assert_allclose(a.covariances, b.covariances, atol=1e-8)
    np.testing.assert_allclose(a.priors, b.priors, atol=1e-8)
    assert a.n_iter_ == b.n_iter_
    # weighted likelihood and BIC follow the same frequency semantics
    assert a.log_likelihood(X, w) == pytest.approx(b.log_likelihood(np.repeat(X, w, axis=0)), rel=1e-12)
    assert a.bic(X, w) == pytest.approx(a.bic(np.repeat(X, w, axis=0)), rel=1e-12)
    # the weighted k-means++ initialization is duplication-invariant as well (same rng stream)
    c = GMM(K, rng=7).fit(X, w)
    d = GMM(K, rng=7).fit(np.repeat(X, w, axis=0))
    np.testing.assert_allclose(c.means, d.means, atol=1e-8)


def test_zero_weights_equal_removed_rows() -> None:
    rng = np.random.default_rng(1)
    X, K = _dataset("traj", 0)
    w = rng.uniform(0.2, 3.0, size=len(X))
    w[rng.random(len(X)) < 0.3] = 0.0
    keep = w > 0
    a = GMM(K, rng=3).fit(X, w)
    b = GMM(K, rng=3).fit(X[keep], w[keep])
    np.testing.assert_allclose(a.means, b.means, atol=1e-10)
    np.testing.assert_allclose(a.covariances, b.covariances, atol=1e-10)
    # and weights really change the fit
    c = GMM(K, rng=3).fit(X)
    assert np.abs(np.sort(c.means[:, 0]) - np.sort(a.means[:, 0])).max() > 1e-3


def test_weights_scale_invariance() -> None:
    X, K = _dataset("aniso", 2)
    w = np.random.default_rng(0).uniform(0.5, 2.0, len(X))
    a = GMM(K, rng=1).fit(X, w)
    b = GMM(K, rng=1).fit(X, 1e-3 * w)
    np.testing.assert_allclose(a.means, b.means, atol=1e-10)


# ----------------------------------------------------------------------------- robustness
def test_empty_component_is_reseeded() -> None:
    X, _ = _dataset("blobs", 0)
    centers = np.vstack([X[[0, 150, 300, 450]], [1e6, 1e6, 1e6]])  # the fifth center gets no sample
    g = GMM(5, init=centers).fit(X)
    assert np.all(g.priors > 1e-3)
    assert np.all(np.abs(g.means) < 100)
    assert np.isfinite(g.log_likelihood(X))


def test_collapsed_component_is_reseeded_without_regularization() -> None:
    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(size=(100, 2)), rng.normal(size=(100, 2)) + 6, [[20.0, -20.0]]])
    centers = np.array([[0.0, 0.0], [6.0, 6.0], [20.0, -20.0]])  # third center owns a single sample
    g = GMM(3, init=centers, reg_covar=0.0, max_iter=50).fit(X)
    assert np.all(np.linalg.eigvalsh(g.covariances) > 0)
    assert np.isfinite(g.log_likelihood(X))


def test_fit_is_deterministic_given_rng() -> None:
    X, K = _dataset("traj", 1)
    a = GMM(K, rng=np.random.default_rng(11), n_init=2).fit(X)
    b = GMM(K, rng=np.random.default_rng(11), n_init=2).fit(X)
    np.testing.assert_array_equal(a.means, b.means)


def test_bad_input_raises_value_error() -> None:
    X, K = _dataset("blobs", 0)
    Xn = X.copy()
    Xn[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        GMM(K).fit(Xn)
    with pytest.raises(ValueError, match="at least"):
        GMM(5).fit(X[:4])
    with pytest.raises(ValueError, match="at least"):
        GMM(3).fit(X[:10], np.r_[np.ones(2), np.zeros(8)])
    with pytest.raises(ValueError, match="non-negative"):
        GMM(K).fit(X, -np.ones(len(X)))
    with pytest.raises(ValueError, match="shape"):
        GMM(K).fit(X, np.ones(len(X) - 1))
    with pytest.raises(ValueError, match="zero"):
        GMM(K).fit(X, np.zeros(len(X)))
    with pytest.raises(ValueError, match="2-D"):
        GMM(K).fit(X[:, 0])
    with pytest.raises(ValueError, match="n_components"):
        GMM(0)
    with pytest.raises(NotFittedError):
        GMM(K).score_samples(X)
    g = GMM(K, rng=0).fit(X)
    with pytest.raises(ValueError, match="features"):
        g.score_samples(X[:, :2])
    with pytest.raises(ValueError, match="in_dims"):
        g.condition([0, 1, 2], X[:, :3])
    with pytest.raises(ValueError, match="in_dims"):
        g.condition([0, 0], X[:, :2])
    with pytest.raises(ValueError, match="in_dims"):
        g.condition([5], X[:, :1])
    with pytest.raises(ValueError, match="features"):
        g.condition([0, 1], X[:, :1])
    with pytest.raises(ValueError, match="cov"):
        g.condition([0], X[:, :1], cov="full")
    with pytest.raises(ValueError, match="positive definite"):
        GMM.from_params([1.0], [[0.0, 0.0]], [[[1.0, 2.0], [2.0, 1.0]]])
    with pytest.raises(ValueError, match="sum to 1"):
        GMM.from_params([0.5], [[0.0, 0.0]], [np.eye(2)])


# ----------------------------------------------------------------------------- BIC model selection
def test_bic_selects_true_number_of_components() -> None:
    hits = 0
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        K_true = 2 + seed % 3
        D = 2 + seed % 2
        centers = [rng.normal(size=D) * 2]
        while len(centers) < K_true:  # well separated: centers at least 6 std apart
            c = rng.uniform(-12, 12, size=D)
            if min(np.linalg.norm(c - e) for e in centers) > 6:
                centers.append(c)
        X = np.concatenate([rng.normal(size=(120, D)) * rng.uniform(0.5, 1.0) + c for c in centers])
        best, scores = select_n_components(X, range(1, 7), rng=seed, return_scores=True)
        assert set(scores) == set(range(1, 7))
        assert best.bic(X) == pytest.approx(min(scores.values()))
        hits += best.n_components == K_true
    assert hits >= 9


def test_select_n_components_deterministic_and_validated() -> None:
    X, _ = _dataset("aniso", 0)
    a = select_n_components(X, [1, 2, 3, 4], rng=np.random.default_rng(3))
    b = select_n_components(X, [1, 2, 3, 4], rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a.means, b.means)
    with pytest.raises(ValueError, match="candidates"):
        select_n_components(X[:3], [1, 5])
    with pytest.raises(ValueError, match="candidates"):
        select_n_components(X, [])


# ----------------------------------------------------------------------------- GMR vs gmr
@pytest.mark.parametrize("seed", range(6))
def test_condition_matches_gmr_for_random_mixtures_and_splits(seed: int) -> None:
    rng = np.random.default_rng(seed)
    K, D = int(rng.integers(1, 6)), int(rng.integers(2, 8))
    priors, means, covs = _random_mixture(rng, K, D)
    n_in = int(rng.integers(1, D))
    in_dims = sorted(rng.choice(D, size=n_in, replace=False).tolist())
    if seed % 2:
        in_dims = in_dims[::-1]  # any order of the inputs
    out_dims = [d for d in range(D) if d not in in_dims]
    x = rng.normal(size=(40, n_in)) * 2
    g = GMM.from_params(priors, means, covs)
    ref = gmr.GMM(n_components=K, priors=priors, means=means, covariances=covs)
    mean, cov, h = g.condition(in_dims, x, return_responsibilities=True)
    mean_eq2, cov_eq2 = g.condition(in_dims, x, cov="eq2")
    mean_only, none = g.condition(in_dims, x, cov=None)
    assert mean.shape == (40, len(out_dims)) and cov.shape == (40, len(out_dims), len(out_dims))
    assert none is None
    np.testing.assert_allclose(mean, ref.predict(np.array(in_dims), x), atol=1e-8, rtol=0)
    np.testing.assert_allclose(mean_eq2, mean, atol=1e-12)
    np.testing.assert_allclose(mean_only, mean, atol=1e-12)
    for m in range(x.shape[0]):  # independent per-query computation
        cond = ref.condition(np.array(in_dims), x[m])
        mu = cond.priors @ cond.means
        d = cond.means - mu
        total = np.einsum("k,kij->ij", cond.priors, cond.covariances) + np.einsum("k,ki,kj->ij", cond.priors, d, d)
        eq2 = np.einsum("k,kij->ij", cond.priors**2, cond.covariances)
        np.testing.assert_allclose(cov[m], total, atol=1e-8, rtol=0)
        np.testing.assert_allclose(cov_eq2[m], eq2, atol=1e-8, rtol=0)
        np.testing.assert_allclose(h[m], cond.priors, atol=1e-8)
        np.testing.assert_allclose(mean[m], mu, atol=1e-8)


def test_condition_on_fitted_trajectory_recovers_the_curve() -> None:
    X, K = _dataset("traj", 0)
    g = GMM(8, rng=0).fit(X)
    t = np.linspace(0.05, 0.95, 50)
    mean, cov = g.condition([0], t)  # 1-D queries allowed for a single input dimension
    truth = np.column_stack([np.sin(3 * t), np.cos(2 * t) * t, t**2])
    assert np.abs(mean - truth).max() < 0.02
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_condition_cache_is_invalidated_by_refit() -> None:
    X, K = _dataset("traj", 0)
    g = GMM(3, rng=0).fit(X)
    first = g.condition([0], np.array([0.5]))[0]
    g.fit(X[:200])
    again = g.condition([0], np.array([0.5]))[0]
    fresh = GMM.from_params(g.priors, g.means, g.covariances).condition([0], np.array([0.5]))[0]
    np.testing.assert_allclose(again, fresh, atol=1e-12)
    assert not np.allclose(first, again)


def test_overflowing_data_or_weights_are_refused_not_fitted_to_nan() -> None:
    import warnings

    X = np.random.default_rng(0).normal(size=(50, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(ValueError, match="X: EM overflowed"):
            GMM(2, rng=0).fit(X * 1e160)
    with pytest.raises(ValueError, match="weights: their sum overflows"):
        GMM(2, rng=0).fit(X, np.full(50, 1e308))
    assert np.all(np.isfinite(GMM(2, rng=0).fit(X).means))
