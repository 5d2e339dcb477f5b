"""Learning-stack benchmark: EM vs scikit-learn, GMR vs gmr.predict, RWEM (and CMA-ES) ask+tell overhead.

Run: .venv/bin/python experiments/bench_learning.py [--repeats 5]
Targets (issue 4): EM no slower than 1.5x scikit-learn (N = 2000, D = 10, K = 5); GMR >= 10x faster than
gmr.predict for 1000 queries; RWEM ask+tell < 1 ms for P = 60. All ratios are measured in the same run.
Pinned to one core through the BLAS/OpenMP thread variables set below before numpy is imported.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from stiffflop_mj.learning.gmm import GMM  # noqa: E402
from stiffflop_mj.learning.rwem import RewardWeightedEM  # noqa: E402


def best_time(fn: Callable[[], object], repeats: int, number: int = 1) -> float:
    """Best wall time of one call [s] over ``repeats`` batches of ``number`` calls."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return min(times)


def mixture_data(rng: np.random.Generator, N: int, D: int, K: int) -> np.ndarray:
    centers = rng.normal(size=(K, D)) * 3.0
    X = []
    for c in centers:
        A = rng.normal(size=(D, D)) / np.sqrt(D)
        X.append(c + rng.normal(size=(N // K, D)) @ (A + 0.5 * np.eye(D)))
    return np.concatenate(X)


def bench_em(repeats: int) -> None:
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    N, D, K = 2000, 10, 5
    X = mixture_data(np.random.default_rng(0), N, D, K)
    print(f"EM fit, N={N} D={D} K={K} (full covariances)")
    # 1) end to end, both with k-means initialization and scikit-learn's default tolerance 1e-3
    t_ours = best_time(lambda: GMM(K, tol=1e-3, max_iter=100, rng=0).fit(X), repeats)
    t_sk = best_time(lambda: GaussianMixture(K, tol=1e-3, max_iter=100, random_state=0).fit(X), repeats)
    g = GMM(K, tol=1e-3, max_iter=100, rng=0).fit(X)
    sk = GaussianMixture(K, tol=1e-3, max_iter=100, random_state=0).fit(X)
    print(
        f"  end to end (k-means init, tol 1e-3): ours {t_ours * 1e3:7.2f} ms ({g.n_iter_} it, "
        f"ll {g.log_likelihood(X):.4f})  sklearn {t_sk * 1e3:7.2f} ms ({sk.n_iter_} it, ll {sk.score(X):.4f})"
    )
    print(f"  -> EM time ratio ours / sklearn = {t_ours / t_sk:.2f}  (target <= 1.5)")
    # 2) the EM iterations alone: same initial parameters, exactly 50 iterations each
    centers = X[np.random.default_rng(1).choice(N, K, replace=False)]
    labels = np.argmin(((X[:, None, :] - centers[None]) ** 2).sum(-1), axis=1)
    w0 = np.bincount(labels, minlength=K) / N
    mu0 = np.array([X[labels == k].mean(0) for k in range(K)])
    cov0 = np.array([np.cov(X[labels == k].T, bias=True) + 1e-6 * np.eye(D) for k in range(K)])
    prec0 = np.linalg.inv(cov0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        t_ours = best_time(lambda: GMM(K, init=centers, tol=0.0, max_iter=50).fit(X), repeats)
        t_sk = best_time(
            lambda: GaussianMixture(
                K, tol=0.0, max_iter=50, weights_init=w0, means_init=mu0, precisions_init=prec0
            ).fit(X),
            repeats,
        )
    print(
        f"  50 EM iterations from the same start: ours {t_ours * 1e3:7.2f} ms  sklearn {t_sk * 1e3:7.2f} ms"
        f"  -> ratio {t_ours / t_sk:.2f}"
    )


def bench_gmr(repeats: int) -> None:
    import gmr

    K, D, M = 5, 10, 1000
    rng = np.random.default_rng(0)
    priors = rng.dirichlet(np.ones(K))
    means = rng.normal(size=(K, D))
    A = rng.normal(size=(K, D, D))
    covs = A @ A.transpose(0, 2, 1) / D + 0.1 * np.eye(D)
    x = rng.normal(size=(M, 1))
    ref = gmr.GMM(n_components=K, priors=priors, means=means, covariances=covs)
    ours = GMM.from_params(priors, means, covs)
    ours.condition([0], x)  # warm the per-split cache
    err = np.abs(ours.condition([0], x)[0] - ref.predict(np.array([0]), x)).max()
    t_ref = best_time(lambda: ref.predict(np.array([0]), x), repeats, number=20)
    t_mean = best_time(lambda: ours.condition([0], x, cov=None), repeats, number=20)
    t_fresh = best_time(lambda: GMM.from_params(priors, means, covs).condition([0], x, cov=None), repeats, 20)
    t_cov = best_time(lambda: ours.condition([0], x), repeats, number=20)
    t_cov_fresh = best_time(lambda: GMM.from_params(priors, means, covs).condition([0], x), repeats, 20)
    print(f"GMR, {M} queries, K={K}, 1 input -> {D - 1} outputs (max |mean - gmr| = {err:.1e})")
    print(f"  gmr.predict (means only)                 {t_ref * 1e3:7.3f} ms")
    print(f"  ours, means only                         {t_mean * 1e3:7.3f} ms  -> {t_ref / t_mean:5.1f}x faster")
    print(f"  ours, means only, new model each call    {t_fresh * 1e3:7.3f} ms  -> {t_ref / t_fresh:5.1f}x faster")
    print(f"  ours, means + full covariances           {t_cov * 1e3:7.3f} ms  -> {t_ref / t_cov:5.1f}x faster")
    print(
        f"  ours, means + covariances, new model     {t_cov_fresh * 1e3:7.3f} ms  -> {t_ref / t_cov_fresh:5.1f}x faster"
    )
    print(f"  -> GMR speed-up vs gmr.predict = {t_ref / t_mean:.1f}x  (target >= 10)")


def _time_tells(es: RewardWeightedEM, reward: Callable[[np.ndarray], float], n_hist: int, repeats: int) -> float:
    """Seconds per ask + tell once ``n_hist`` rollouts are told; a return is split evenly over the groups."""

    def credits(r: float) -> np.ndarray | None:
        return None if es.n_groups == 1 else np.full(es.n_groups, r / es.n_groups)

    for _ in range(n_hist):  # a long run's history is in place
        th = es.ask()
        r = reward(th)
        es.tell(th, r, credits(r))
    thetas = [es.ask() for _ in range(200)]
    told = [(th, reward(th)) for th in thetas]

    def step() -> None:
        for th, r in told:
            es.ask()
            es.tell(th, r, credits(r))

    return best_time(step, repeats) / len(told)


def bench_search(repeats: int) -> None:
    P, n_hist = 60, 500
    rng = np.random.default_rng(0)
    peak = rng.normal(size=P)

    def reward(theta: np.ndarray) -> float:
        return float(np.exp(-0.5 * np.sum((theta - peak) ** 2) / P))

    G = 3  # credit groups, as the phase credit of a 3-component policy
    grouped = np.repeat(np.arange(G), P // G)
    for groups, floor in ((None, "fixed"), (grouped, "fixed"), (grouped, "success")):
        es = RewardWeightedEM(np.zeros(P), np.eye(P), min_cov=0.01, groups=groups, floor_rule=floor, rng=1)
        t_rwem = _time_tells(es, reward, n_hist, repeats)
        what = "one group (Eq. 3)" if groups is None else f"{G} credit groups, {floor} floor"
        print(f"RWEM ask+tell, P={P}, {what}, after {n_hist} rollouts: {t_rwem * 1e6:7.1f} us per iteration  "
              "(target < 1000 us)")
    try:
        from stiffflop_mj.learning.cmaes import CMAES

        cm = CMAES(np.zeros(P), np.eye(P), rng=1)

        def step_cma() -> None:
            for _ in range(200):
                th = cm.ask()
                cm.tell(th, 0.5)

        t_cma = best_time(step_cma, repeats) / 200
        print(f"CMA-ES (pycma) ask+tell, P={P}: {t_cma * 1e6:7.1f} us per evaluation (reference)")
    except ImportError:
        print("CMA-ES: the optional 'cma' package is not installed")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (best is reported)")
    args = parser.parse_args()
    bench_em(args.repeats)
    bench_gmr(args.repeats)
    bench_search(args.repeats)


if __name__ == "__main__":
    main()
